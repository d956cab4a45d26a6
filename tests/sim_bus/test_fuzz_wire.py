"""Fuzzing the broker's client protocol: ``wire`` parsing (Reader, parse, check_filters) with
random and mutated records, and a real broker fed by raw-socket clients that send garbage
(garbage hello, huge lengths, valid hello then garbage, bad filters, bad control JSON, unknown
ops) while a well-behaved pair of clients goes on sending and receiving frames.

Nothing here times anything: every wait has a bounded deadline and is for an event (a socket
closed by the broker, a frame received), never for a duration.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canflock.sim_bus import wire
from canflock.sim_bus.client import SimBus
from tests.fuzzing import garbage, mutations
from tests.sim_bus.brokers import DEADLINE_S, ThreadBroker

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_fuzz_wire")

CLI = [sys.executable, "-m", "canflock.cli"]
GOOD_TX, GOOD_RX = "good-sender-0", "good-receiver-0"  # names no fuzzed request will hit

# --- valid records and bodies ------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
filter_objects = st.fixed_dictionaries(
    {"can_id": st.integers(0, wire.MAX_ID), "can_mask": st.integers(0, wire.MAX_ID)},
    optional={"extended": st.booleans()},
)
names = st.text(min_size=1, max_size=16).filter(lambda s: 0 < len(s.encode()) <= wire.MAX_NAME)
#: (identifier, data, flags, dlc) of every kind a client may send: data, remote (a DLC, no
#: data), error (a class), CAN FD (with bit-rate switch and error state indicator)
frames = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just(0), st.just(-1)),
    st.tuples(st.integers(0, 0x7FF), st.just(b""), st.just(wire.F_REMOTE), st.integers(0, 8)),
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just(wire.F_ERROR), st.just(-1)),
    st.tuples(
        st.integers(0, wire.MAX_ID),
        st.sampled_from(sorted(wire.VALID_FD_LENGTHS)).map(bytes),
        st.sampled_from([wire.F_FD, wire.F_FD | wire.F_BRS | wire.F_ESI]).map(
            lambda f: f | wire.F_EXTENDED
        ),
        st.just(-1),
    ),
)
err_masks = st.sampled_from([0, wire.ERR_MASK, 0x40])

valid_records = st.one_of(
    st.builds(wire.hello, names, st.booleans(), st.booleans(), err_masks),
    frames.map(lambda f: wire.tx(*f)),
    st.builds(
        lambda f, t, s, own: wire.rx(wire.WireFrame(f[0], f[1], f[2] | own, t, t, s, f[3])),
        frames,
        st.floats(0, 1e9),
        st.integers(0, 0xFFFF),
        st.sampled_from([0, wire.F_OWN]),
    ),
    st.builds(
        wire.welcome,
        st.integers(0, 0xFFFF),
        st.floats(0, 1e9),
        st.floats(0, 1e9),
        st.just(1_000_000),
        st.just(2_000_000),
    ),
    st.builds(wire.state, st.integers(0, 2), st.integers(0, 255), st.integers(0, 255)),
    st.lists(filter_objects, max_size=3).map(wire.filters_request),
    st.dictionaries(st.text(max_size=6), json_values, max_size=3).map(wire.control),
)
valid_bodies = valid_records.map(lambda r: r[4:])


def record(body: bytes) -> bytes:
    """A length-prefixed record of any body (no checks: the length is the body's)."""
    return struct.pack("<I", len(body)) + body


# --- wire: parse, Reader, check_filters --------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(garbage(valid_bodies, max_size=64))
def test_parse_returns_a_record_or_raises_wire_error(body: bytes) -> None:
    try:
        kind, _ = wire.parse(body)
    except wire.WireError:
        return
    assert kind in (
        wire.HELLO,
        wire.WELCOME,
        wire.TX,
        wire.RX,
        wire.STATE,
        wire.CONTROL,
        wire.REPLY,
    )


@pytest.mark.parametrize(
    "body",
    [
        b"",  # the Reader never yields one; parse of it was an IndexError
        bytes([wire.CONTROL]) + b"[" * 3000,  # nested too deep: was a RecursionError
        bytes([wire.CONTROL]) + b'{"a":' + b"9" * 4400 + b"}",  # int too long: a ValueError
        bytes([wire.CONTROL]) + b"\xff\xfe",
        bytes([wire.TX, 1]),
        bytes([wire.HELLO, wire.VERSION, 0]) + b"\xc3",
    ],
    ids=["empty", "deep-json", "long-int", "bad-utf8", "short-tx", "bad-name"],
)
def test_parse_regressions_raise_wire_error(body: bytes) -> None:
    with pytest.raises(wire.WireError):
        wire.parse(body)


@settings(max_examples=60, deadline=None)
@given(st.lists(valid_records, min_size=1, max_size=8), st.lists(st.integers(0, 400), max_size=6))
def test_reader_yields_the_same_records_however_the_stream_is_cut(
    records: list[bytes], cuts: list[int]
) -> None:
    stream = b"".join(records)
    points = sorted({c % (len(stream) + 1) for c in cuts})
    reader = wire.Reader()
    got: list[bytes] = []
    for a, b in itertools.pairwise([0, *points, len(stream)]):
        got += reader.records(stream[a:b])
    assert got == [r[4:] for r in records]


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.one_of(st.binary(max_size=40), mutations(valid_records)), min_size=1, max_size=8),
    st.integers(1, 64),
)
def test_reader_on_garbage_raises_only_wire_error(chunks: list[bytes], step: int) -> None:
    reader = wire.Reader()
    stream = b"".join(chunks)
    fed = 0
    try:
        for k in range(0, len(stream), step):
            for _ in reader.feed(stream[k : k + step]):
                pass
            fed = k + step
    except wire.WireError:
        return
    assert fed >= len(stream)  # no error: every chunk was taken


@pytest.mark.parametrize("length", [0, wire.MAX_RECORD + 1, 2**31, 2**32 - 1])
def test_a_record_length_out_of_range_is_refused_at_its_header(length: int) -> None:
    """No allocation, no waiting for the body: the 4 length bytes alone raise."""
    reader = wire.Reader()
    with pytest.raises(wire.WireError, match="record length"):
        reader.records(struct.pack("<I", length))


def test_a_reply_may_exceed_max_record_but_a_client_record_may_not() -> None:
    big = {"op": "stats", "pad": "x" * (2 * wire.MAX_RECORD)}
    body = wire.control(big, wire.REPLY)
    assert wire.Reader(wire.MAX_REPLY).feed(body) == [(wire.REPLY, big)]
    with pytest.raises(wire.WireError):
        wire.Reader().feed(body)
    with pytest.raises(wire.WireError):
        wire.control(big)  # a CONTROL request stays within MAX_RECORD


filter_requests = st.one_of(
    st.fixed_dictionaries(
        {"op": st.just("filters"), "filters": json_values}, optional={"seq": json_values}
    ),
    st.fixed_dictionaries(
        {
            "op": st.just("filters"),
            "filters": st.lists(st.one_of(filter_objects, json_values), max_size=4),
        }
    ),
    st.dictionaries(st.text(max_size=8), json_values, max_size=4),
)


@settings(max_examples=100, deadline=None)
@given(filter_requests)
def test_check_filters_returns_filters_or_raises_wire_error(request: dict[str, Any]) -> None:
    try:
        out = wire.check_filters(request)
    except wire.WireError:
        return
    assert isinstance(out, tuple) and len(out) <= wire.MAX_FILTERS
    for can_id, mask, ext in out:
        assert can_id == can_id & mask and 0 <= mask <= wire.MAX_ID and ext in (-1, 0, 1)


# --- a real broker (in a thread: its exceptions are seen) and raw-socket clients ---------------


def good_pair(path: Path) -> tuple[SimBus, SimBus]:
    tx = SimBus(channel=str(path), name=GOOD_TX)
    rx = SimBus(channel=str(path), name=GOOD_RX)
    return tx, rx


def exchange(tx: SimBus, rx: SimBus, k: int) -> None:
    """tx sends a frame only it sends (the sequence number k), rx receives it."""
    data = struct.pack("<Q", k)
    tx.send(can.Message(arbitration_id=0x7EE, data=data, is_extended_id=False))
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        m = rx.recv(0.5)
        if m is not None and m.arbitration_id == 0x7EE and bytes(m.data) == data:
            return
    raise AssertionError(f"the good frame {k} did not arrive")


def play(path: Path, stream: list[bytes]) -> list[tuple[int, Any]]:
    """Connect, send ``stream`` (chunk by chunk), close our side, read until the broker closes
    the connection; the records it answered with (they must parse)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(DEADLINE_S)
    s.connect(str(path))
    received = bytearray()
    try:
        try:
            for chunk in stream:
                s.sendall(chunk)
            s.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass  # dropped while still sending: the broker had seen enough
        while True:
            try:
                got = s.recv(65536)
            except ConnectionResetError:
                break
            except TimeoutError:
                raise AssertionError("the broker neither dropped nor closed the client") from None
            if not got:
                break
            received += got
    finally:
        s.close()
    reader = wire.Reader(wire.MAX_REPLY)
    return reader.feed(bytes(received))


def hello(name: str = "fuzz") -> bytes:
    return wire.hello(name, False, False)


control_ops = st.sampled_from(
    ["stats", "faults", "bus_off", "ping", "filters", "", "STATS", "nope", "faults "]
)
control_objects = st.one_of(
    st.fixed_dictionaries(
        {"op": st.one_of(control_ops, json_values)},
        optional={
            "faults": st.one_of(
                json_values,
                st.dictionaries(
                    st.sampled_from(
                        [
                            "loss",
                            "error_rate",
                            "delay",
                            "interference",
                            "bus_off",
                            "seed",
                            "error_ids",
                            "nope",
                        ]
                    ),
                    json_values,
                    max_size=3,
                ),
            ),
            "node": json_values,
            "recover_after_s": st.one_of(json_values, st.sampled_from([math.nan, math.inf, -1.0])),
            "filters": json_values,
            "seq": json_values,
        },
    ),
    json_values,
)
control_bodies = st.one_of(
    control_objects.map(lambda o: bytes([wire.CONTROL]) + json.dumps(o).encode()),
    mutations(control_objects.map(lambda o: bytes([wire.CONTROL]) + json.dumps(o).encode())),
    st.binary(max_size=64).map(lambda b: bytes([wire.CONTROL]) + b),
)


@st.composite
def raw_clients(draw: st.DrawFn) -> tuple[str, list[bytes]]:
    """(what the client does, the chunks it sends)."""
    kind = draw(
        st.sampled_from(
            ["random", "garbage-hello", "huge", "then-garbage", "filters", "control", "frames"]
        )
    )
    if kind == "random":
        return kind, [draw(st.binary(min_size=1, max_size=200))]
    if kind == "garbage-hello":
        return kind, [
            draw(mutations(st.builds(wire.hello, names, st.booleans(), st.booleans(), err_masks)))
        ]
    if kind == "huge":
        head = [hello()] if draw(st.booleans()) else []
        length = draw(st.integers(wire.MAX_RECORD + 1, 2**32 - 1))
        return kind, [*head, struct.pack("<I", length) + draw(st.binary(max_size=32))]
    if kind == "then-garbage":
        bodies = draw(st.lists(garbage(valid_bodies, max_size=48), min_size=1, max_size=6))
        return kind, [hello(), *(record(b) for b in bodies if b)]
    if kind == "frames":  # valid frames of every kind, CAN FD ones from a classic client too
        first = wire.hello("fuzz", draw(st.booleans()), draw(st.booleans()), draw(err_masks))
        sent = draw(st.lists(frames.map(lambda f: wire.tx(*f)), min_size=1, max_size=6))
        return kind, [first, *sent]
    if kind == "filters":
        bodies = draw(st.lists(filter_requests, min_size=1, max_size=3))
        return kind, [
            hello(),
            *(record(bytes([wire.CONTROL]) + json.dumps(b).encode()) for b in bodies),
        ]
    bodies = draw(st.lists(control_bodies, min_size=1, max_size=4))
    return kind, [hello(), *(record(b) for b in bodies)]


@pytest.fixture(scope="module")
def fuzzed_broker(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[ThreadBroker, SimBus, SimBus]]:
    tb = ThreadBroker(tmp_path_factory.mktemp("fuzzbus") / "b.sock")
    tx, rx = good_pair(tb.path)
    yield tb, tx, rx
    tx.shutdown()
    rx.shutdown()
    tb.close()


_seq = itertools.count()


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(raw_clients())
def test_a_fuzzing_client_is_dropped_or_answered_and_the_good_clients_go_on(
    fuzzed_broker: tuple[ThreadBroker, SimBus, SimBus], client: tuple[str, list[bytes]]
) -> None:
    tb, tx, rx = fuzzed_broker
    kind, stream = client
    stats = tb.broker.stats
    before = (stats.clients_dropped_garbage, stats.clients_gone, stats.frames_rejected)
    replies = play(tb.path, stream)
    assert tb.alive(), tb.errors
    garbage_drops = stats.clients_dropped_garbage - before[0]
    gone = stats.clients_gone - before[1]
    assert garbage_drops + gone == 1  # every client that ends is counted, once
    if kind == "huge":  # refused at its length, whatever came before
        assert garbage_drops == 1
    if kind == "frames":  # valid frames never drop a client; CAN FD ones need an fd client
        fd_client = bool(stream[0][4 + 2] & 2)
        fd_frames = sum(1 for r in stream[1:] if r[4 + 5] & wire.F_FD)  # TX flags
        assert garbage_drops == 0
        assert stats.frames_rejected - before[2] == (0 if fd_client else fd_frames)
    if kind == "filters":
        requests = [json.loads(c[5:]) for c in stream[1:]]
        bad = 0
        for r in requests:  # the first malformed filters request drops the client
            try:
                if r.get("op") == "filters":
                    wire.check_filters(r)
            except wire.WireError:
                bad = 1
                break
        assert garbage_drops == bad
    for k, value in replies:
        assert k in (wire.WELCOME, wire.REPLY, wire.STATE, wire.RX)
        if k == wire.REPLY:
            assert isinstance(value, dict) and "op" in value
    tx.control({"op": "faults", "faults": {}})  # undo any valid fault request it made
    exchange(tx, rx, next(_seq))
    assert tb.alive(), tb.errors


# --- regressions: each of these stopped the broker (or dropped an innocent client) -------------


@pytest.fixture
def tbroker(tmp_path: Path) -> Iterator[ThreadBroker]:
    tb = ThreadBroker(tmp_path / "b.sock")
    yield tb
    tb.close()


def _welcomed(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(DEADLINE_S)
    s.connect(str(path))
    s.sendall(hello())
    head = s.recv(4 + wire._WELCOME.size, socket.MSG_WAITALL)
    assert wire.Reader().feed(head)[0][0] == wire.WELCOME
    return s


def _until_closed(s: socket.socket) -> list[tuple[int, Any]]:
    got = bytearray()
    try:
        while chunk := s.recv(65536):
            got += chunk
    except ConnectionResetError:
        pass
    s.close()
    return wire.Reader(wire.MAX_REPLY).feed(bytes(got))


@pytest.mark.parametrize(
    "body",
    [
        bytes([wire.TX, 1, 2]),  # short TX after the welcome: struct.error on the hot path
        bytes([wire.CONTROL]) + b"[" * 3000,  # RecursionError in json.loads
    ],
    ids=["short-tx", "deep-json"],
)
def test_a_malformed_record_after_the_welcome_drops_only_that_client(
    tbroker: ThreadBroker, body: bytes
) -> None:
    tx, rx = good_pair(tbroker.path)
    try:
        s = _welcomed(tbroker.path)
        s.sendall(record(body))
        _until_closed(s)
        assert tbroker.alive(), tbroker.errors
        assert tbroker.broker.stats.clients_dropped_garbage == 1
        exchange(tx, rx, 1)
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.parametrize(
    "request_",
    [
        {"op": "faults", "faults": {"interference": [{"arbitration_id": 1.5, "period_s": 0.001}]}},
        {
            "op": "faults",
            "faults": {"interference": [{"arbitration_id": 1, "dlc": 2.5, "share": 0.1}]},
        },
        {
            "op": "faults",
            "faults": {"delay": {"kind": "histogram", "edges_s": [0, 1e-3], "weights": [math.nan]}},
        },
        {"op": "bus_off", "node": GOOD_RX, "recover_after_s": math.nan},
        {"op": "bus_off", "node": GOOD_RX, "recover_after_s": -1.0},
    ],
    ids=["float-id", "float-dlc", "nan-weights", "nan-recovery", "negative-recovery"],
)
def test_a_fault_request_the_model_cannot_run_is_answered_with_an_error(
    tbroker: ThreadBroker, request_: dict[str, Any]
) -> None:
    tx, rx = good_pair(tbroker.path)
    try:
        reply = tx.control(request_)
        assert reply["op"] == "error", reply
        exchange(tx, rx, 1)
        exchange(tx, rx, 2)
        assert tbroker.alive(), tbroker.errors
        assert tbroker.broker.stats.clients_dropped_garbage == 0
    finally:
        tx.shutdown()
        rx.shutdown()


def test_stats_of_a_full_rig_reach_the_client_that_asks(tbroker: ThreadBroker) -> None:
    """20 clients (16 motors, leader, bridge, supervisor, recorder): the stats reply is larger
    than MAX_RECORD; the asking client was dropped as if it had sent garbage."""
    buses = [SimBus(channel=str(tbroker.path), name=f"motor-{k}") for k in range(20)]
    try:
        stats = buses[0].control({"op": "stats"})
        assert len(stats["clients"]) == 20
        assert tbroker.broker.stats.clients_dropped_garbage == 0
    finally:
        for b in buses:
            b.shutdown()


# --- the broker as its own process ---------------------------------------------------------------


def test_the_broker_process_survives_every_kind_of_garbage(tmp_path: Path) -> None:
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp_path / "run")}
    path = tmp_path / "run" / "fz.sock"
    proc = subprocess.Popen(
        [*CLI, "bus", "serve", "fz"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env
    )
    try:
        deadline = time.monotonic() + DEADLINE_S
        while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None and path.exists()
        tx, rx = good_pair(path)
        garbage_streams = [
            [b"\xff\xff\xff\x7fGARBAGE"],  # a huge length
            [record(b"\x01\x09\x00x")],  # HELLO of an unknown version
            [record(bytes([wire.TX, 0, 0, 0, 0, 0, 0]))],  # TX before HELLO
            [hello(), record(bytes([wire.TX, 1, 2]))],  # short TX
            [hello(), record(bytes([wire.CONTROL]) + b"[" * 3000)],  # deep JSON
            [hello(), record(bytes([wire.CONTROL]) + b"not json")],
            [hello(), wire.control({"op": "filters", "filters": [{"can_id": -1, "can_mask": 0}]})],
            [hello(), record(bytes([wire.WELCOME]) + bytes(24))],  # a broker's record
            [hello(), hello()],  # a second HELLO
        ]
        try:
            for k, stream in enumerate(garbage_streams):
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(DEADLINE_S)
                s.connect(str(path))
                for chunk in stream:
                    s.sendall(chunk)
                _until_closed(s)  # the broker closes it: we never shut our side
                assert proc.poll() is None
                exchange(tx, rx, k)
            answered = [
                tx.control({"op": "nope"}),
                tx.control(
                    {
                        "op": "faults",
                        "faults": {"interference": [{"arbitration_id": 0.5, "period_s": 1}]},
                    }
                ),
                tx.control({"op": "bus_off", "node": GOOD_RX, "recover_after_s": math.inf}),
            ]
            assert [r["op"] for r in answered] == ["error"] * 3
            exchange(tx, rx, 99)
            stats = tx.control({"op": "stats"})["broker"]
            assert stats["clients_dropped_garbage"] == len(garbage_streams)
        finally:
            tx.shutdown()
            rx.shutdown()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=DEADLINE_S) == 0, proc.stderr.read() if proc.stderr else ""
