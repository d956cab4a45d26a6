"""Acceptance filters in the broker: python-can's set_filters / can_filters, applied when routing."""

from __future__ import annotations

import json
import signal
import socket
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.nodes.launch import NodeProcess
from canflock.sim_bus import wire
from canflock.sim_bus.broker import EXT_KEY, ClientConn
from canflock.sim_bus.client import MATCH_NOTHING, SimBus, broker_filters

MOTOR = [{"can_id": 0x080, "can_mask": 0x7FF}, {"can_id": 0x020, "can_mask": 0x7FF}]
SUPERVISOR = [{"can_id": 0x700, "can_mask": 0x700}, {"can_id": 0x080, "can_mask": 0x780}]


def join(name: str, **kw: object) -> SimBus:
    return can.Bus(interface="simbus", channel="rig", name=name, **kw)  # type: ignore[return-value]


def msg(ident: int, extended: bool = False, data: bytes = b"\x01") -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=extended)


def drain(bus: SimBus, quiet_s: float = 0.3) -> list[can.Message]:
    """Everything the bus delivers until it stays quiet for quiet_s."""
    out = []
    while (m := bus.recv(quiet_s)) is not None:
        out.append(m)
    return out


def keys(messages: list[can.Message]) -> list[tuple[int, bool]]:
    return sorted((m.arbitration_id, m.is_extended_id) for m in messages)


def expected(filters: Any, sent: list[can.Message]) -> list[tuple[int, bool]]:
    """What python-can's own software filter passes: the oracle for the broker's."""
    oracle = SimpleNamespace(_filters=filters or None)
    return keys([m for m in sent if can.BusABC._matches_filters(oracle, m)])  # type: ignore[arg-type]


def stats(bus: SimBus) -> dict[str, Any]:
    return bus.control({"op": "stats"})


def send_all(bus: SimBus, messages: list[can.Message], listener: SimBus) -> None:
    """Send, and wait until an unfiltered listener has them all (so all are routed)."""
    for m in messages:
        bus.send(m)
    got = [listener.recv(2.0) for _ in messages]
    assert keys([m for m in got if m is not None]) == keys(messages)


# --- the broker process --------------------------------------------------------------------------
def test_filtered_nodes_get_only_their_frames_and_the_rest_is_counted(
    broker: NodeProcess,
) -> None:
    motor = join("motor", can_filters=MOTOR)
    supervisor = join("supervisor", can_filters=SUPERVISOR)
    listener, sender = join("listener"), join("sender")
    try:
        sent = [msg(i) for i in (0x020, 0x080, 0x081, 0x0FF, 0x181, 0x182, 0x300, 0x701, 0x7FF)]
        send_all(sender, sent, listener)
        got_motor, got_supervisor = drain(motor), drain(supervisor)
        assert keys(got_motor) == [(0x020, False), (0x080, False)] == expected(MOTOR, sent)
        assert keys(got_supervisor) == expected(SUPERVISOR, sent)
        assert [i for i, _ in keys(got_supervisor)] == [0x080, 0x081, 0x0FF, 0x701, 0x7FF]
        reply = stats(listener)
        clients, counters = reply["clients"], reply["broker"]
        assert clients["motor"]["filters"] == 2 and clients["motor"]["filtered"] == 7
        assert clients["supervisor"]["filtered"] == 4
        assert clients["listener"]["filters"] == 0 and clients["listener"]["filtered"] == 0
        assert counters["frames_filtered"] == 7 + 4
        assert counters["frames_out"] == len(sent) + 2 + 5  # filtered frames are never sent
        assert reply["bus"]["nodes"]["0:motor"]["rx_frames"] == len(sent)  # the wire saw them
    finally:
        for bus in (motor, supervisor, listener, sender):
            bus.shutdown()


def test_set_filters_at_runtime_changes_what_arrives(broker: NodeProcess) -> None:
    node, listener, sender = join("node"), join("listener"), join("sender")
    try:
        both = [msg(0x100), msg(0x200)]
        send_all(sender, both, listener)
        assert keys(drain(node)) == [(0x100, False), (0x200, False)]

        node.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        assert stats(node)["clients"]["node"]["filters"] == 1  # in effect when set_filters returns
        send_all(sender, both, listener)
        assert keys(drain(node)) == [(0x200, False)]

        # frames already on their way (routed under the old filters) obey the new ones too
        send_all(sender, both, listener)
        node.set_filters([{"can_id": 0x100, "can_mask": 0x7FF}])
        send_all(sender, both, listener)
        assert keys(drain(node)) == [(0x100, False)]  # the 0x200 routed before, the 0x100 after

        # frames already read from the socket, waiting in the node, obey the new ones too
        node.set_filters(None)
        send_all(sender, [msg(0x100), msg(0x200), msg(0x300)], listener)
        time.sleep(0.05)
        first = node.recv(2.0)  # reads all that arrived; returns the first (0x100 wins)
        assert first is not None and first.arbitration_id == 0x100
        node.set_filters([{"can_id": 0x300, "can_mask": 0x7FF}])
        assert keys(drain(node)) == [(0x300, False)]

        node.filters = None  # the property setter: everything again
        assert stats(node)["clients"]["node"]["filters"] == 0
        send_all(sender, both, listener)
        assert keys(drain(node)) == [(0x100, False), (0x200, False)]
        assert stats(node)["clients"]["node"]["filtered"] == 3
    finally:
        for bus in (node, listener, sender):
            bus.shutdown()


def test_constructor_filters_take_effect_at_connect(broker: NodeProcess, run_dir: Path) -> None:
    motor = join("motor", can_filters=MOTOR)
    try:
        assert motor.filters == MOTOR
        assert stats(motor)["clients"]["motor"]["filters"] == 2  # before any frame
        with pytest.raises(ValueError, match="can_mask"):
            join("broken", can_filters=[{"can_id": 0x10}])
        with pytest.raises(ValueError, match="integer"):
            join("broken", can_filters=[{"can_id": "0x10", "can_mask": 0x7FF}])
        reply = stats(motor)
        assert set(reply["clients"]) == {"motor"} and reply["broker"]["clients_total"] == 1
    finally:
        motor.shutdown()
    broker.send_signal(signal.SIGTERM)
    assert broker.wait(timeout=60) == 0  # a hang guard
    final = json.loads((run_dir / "stats.json").read_text())
    assert final["broker"]["frames_filtered"] == 0


def test_the_extended_flag(broker: NodeProcess) -> None:
    flt = {
        "std": [{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}],
        "ext": [{"can_id": 0x123, "can_mask": 0x1FFFFFFF, "extended": True}],
        "any": [{"can_id": 0x123, "can_mask": 0x7FF}],
        "wide": [{"can_id": 0x1ABCD000, "can_mask": 0x1FFFF000, "extended": True}],
    }
    nodes = {name: join(name, can_filters=f) for name, f in flt.items()}
    listener, sender = join("listener"), join("sender")
    try:
        sent = [
            msg(0x123),
            msg(0x123, extended=True),
            msg(0x1ABCD123, extended=True),
            msg(0x1ABCDFFF, extended=True),
            msg(0x124),
            msg(0x0ABCD123, extended=True),
        ]
        send_all(sender, sent, listener)
        got = {name: keys(drain(bus)) for name, bus in nodes.items()}
        assert got == {name: expected(f, sent) for name, f in flt.items()}
        assert got["std"] == [(0x123, False)]
        assert got["ext"] == [(0x123, True)]
        assert got["any"] == [(0x123, False), (0x123, True), (0x0ABCD123, True), (0x1ABCD123, True)]
        assert got["wide"] == [(0x1ABCD123, True), (0x1ABCDFFF, True)]
    finally:
        for bus in (*nodes.values(), listener, sender):
            bus.shutdown()


def test_receive_own_messages_are_filtered_too(broker: NodeProcess) -> None:
    a = join("a", receive_own_messages=True, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}])
    b = join("b")
    try:
        send_all(a, [msg(0x100), msg(0x200)], b)
        own = drain(a)
        assert [(m.arbitration_id, m.is_rx) for m in own] == [(0x100, False)]
        a.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        send_all(a, [msg(0x100), msg(0x200)], b)
        assert [(m.arbitration_id, m.is_rx) for m in drain(a)] == [(0x200, False)]
        assert stats(a)["clients"]["a"]["filtered"] == 2
    finally:
        a.shutdown()
        b.shutdown()


def test_more_filters_than_the_broker_takes_are_applied_by_the_node(
    broker: NodeProcess,
) -> None:
    many = [{"can_id": 0x100 + k, "can_mask": 0x7FF} for k in range(wire.MAX_FILTERS + 1)]
    node, listener, sender = join("node", can_filters=many), join("listener"), join("sender")
    try:
        assert stats(node)["clients"]["node"]["filters"] == 0  # not offloaded
        sent = [msg(0x100), msg(0x100 + wire.MAX_FILTERS), msg(0x100 + wire.MAX_FILTERS + 1)]
        send_all(sender, sent, listener)
        assert keys(drain(node)) == expected(many, sent) == keys(sent[:2])
        node.set_filters(many[:2])  # offloaded again
        assert stats(node)["clients"]["node"]["filters"] == 2
        send_all(sender, sent, listener)
        assert keys(drain(node)) == keys(sent[:1])
    finally:
        for bus in (node, listener, sender):
            bus.shutdown()


def raw_client(run_dir: Path, name: str) -> tuple[socket.socket, wire.Reader]:
    """A client speaking the protocol by hand, past HELLO and WELCOME."""
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.settimeout(5.0)
    raw.connect(str(run_dir / "run" / "rig.sock"))
    raw.sendall(wire.hello(name, False, False))
    reader = wire.Reader()
    records: list[tuple[int, Any]] = []
    while not records:
        records = reader.feed(raw.recv(65536))
    assert records[0][0] == wire.WELCOME
    return raw, reader


def next_record(raw: socket.socket, reader: wire.Reader) -> tuple[int, Any]:
    records: list[tuple[int, Any]] = []
    while not records:
        chunk = raw.recv(65536)
        assert chunk, "the broker closed the connection"
        records = reader.feed(chunk)
    return records[0]


BAD_REQUESTS: list[dict[str, Any]] = [
    {"op": "filters", "filters": [{"can_id": "0x80", "can_mask": 0x7FF}]},
    {"op": "filters", "filters": [{"can_id": 0x80, "can_mask": 0x20000000}]},
    {"op": "filters", "filters": [{"can_id": -1, "can_mask": 0x7FF}]},
    {"op": "filters", "filters": [{"can_id": True, "can_mask": 0x7FF}]},
    {"op": "filters", "filters": [{"can_id": 0x80, "can_mask": 0x7FF, "extended": "yes"}]},
    {"op": "filters", "filters": [{"can_id": 0x80, "can_mask": 0x7FF, "mask": 1}]},
    {"op": "filters", "filters": [{"can_id": 0x80}]},
    {"op": "filters", "filters": [0x80]},
    {"op": "filters", "filters": {"can_id": 0x80, "can_mask": 0x7FF}},
    {"op": "filters", "filters": [{"can_id": k, "can_mask": 0x7FF} for k in range(65)]},
    {"op": "filters"},
    {"op": "filters", "filters": [], "seq": "1"},
    {"op": "filters", "filters": [], "extra": 1},
]


def test_an_invalid_filter_list_drops_that_client_only(broker: NodeProcess, run_dir: Path) -> None:
    a, b = join("a"), join("b", can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}])
    try:
        good, reader = raw_client(run_dir, "good")
        good.sendall(wire.control({"op": "filters", "filters": [], "seq": 7}))
        assert next_record(good, reader) == (
            wire.REPLY,
            {"op": "filters", "ok": True, "count": 0, "seq": 7},
        )
        for k, request in enumerate(BAD_REQUESTS, start=1):
            raw, _ = raw_client(run_dir, f"bad{k}")
            raw.sendall(wire.control(request))
            assert raw.recv(65536) == b"", request  # closed by the broker
            raw.close()
            assert stats(a)["broker"]["clients_dropped_garbage"] == k
        names = set(stats(a)["clients"])
        assert names == {"a", "b", "good"}
        a.send(msg(0x10, data=b"ok"))
        m = b.recv(2.0)
        assert m is not None and m.data == b"ok"
        (kind, frame) = next_record(good, reader)
        assert kind == wire.RX and frame.arbitration_id == 0x10
        assert a.control({"op": "ping"})["op"] == "pong"
        good.close()
    finally:
        a.shutdown()
        b.shutdown()


# --- no process: the compiled filters against python-can's own matching ---------------------------
def test_check_filters_keeps_them_compiled() -> None:
    assert wire.check_filters({"op": "filters", "filters": None}) == ()
    assert wire.check_filters({"op": "filters", "filters": []}) == ()
    assert wire.check_filters(
        {
            "op": "filters",
            "filters": [
                {"can_id": 0x7FF, "can_mask": 0x700},
                {"can_id": 0x1ABCD123, "can_mask": 0x1FFFFFFF, "extended": True},
                {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},
            ],
            "seq": 3,
        }
    ) == ((0x700, 0x700, -1), (0x1ABCD123, 0x1FFFFFFF, 1), (0x123, 0x7FF, 0))
    for request in BAD_REQUESTS:
        with pytest.raises(wire.WireError):
            wire.check_filters(request)
    widest = [
        {"can_id": wire.MAX_ID, "can_mask": wire.MAX_ID, "extended": False}
        for _ in range(wire.MAX_FILTERS)
    ]
    record = wire.filters_request(widest, seq=2**53)  # the largest request fits in a record
    assert len(record) <= wire.MAX_RECORD + 4
    assert wire.Reader().feed(record)[0][1]["filters"] == widest


def test_filters_no_frame_can_match_become_a_filter_nothing_passes() -> None:
    never = [
        {"can_id": 0x80000080, "can_mask": 0xFFFFFFFF},  # identifier bits beyond 29
        {"can_id": 0x80, "can_mask": 0x7FF, "extended": None},  # python-can: never equal
    ]
    assert broker_filters(never) == [MATCH_NOTHING]
    assert broker_filters(never + MOTOR) == MOTOR
    assert broker_filters([{"can_id": -1, "can_mask": 0x7FF}]) == [
        {"can_id": 0x7FF, "can_mask": 0x7FF}
    ]
    assert broker_filters(MOTOR + MOTOR) == MOTOR
    assert broker_filters(None) == broker_filters([]) == []


def accepts(filters: Any, ident: int, extended: bool) -> bool:
    """The broker's verdict for a frame under these python-can filters (via the wire)."""
    hw = broker_filters(filters)
    assert hw is not None
    conn = ClientConn(sock=None)  # type: ignore[arg-type]
    conn.set_filters(wire.check_filters(wire.Reader().feed(wire.filters_request(hw))[0][1]))
    if conn.verdicts is None:
        return True
    key = (ident | EXT_KEY) if extended else ident
    first = conn.accepts(key)
    assert conn.verdicts[key] is first  # memoized
    return first


near = st.sampled_from([0x000, 0x020, 0x080, 0x0FF, 0x123, 0x700, 0x7FF, 0x1ABCD123, 0x1FFFFFFF])
masks = st.sampled_from([0, 0x700, 0x780, 0x7FF, 0x1FFFF000, 0x1FFFFFFF, 0xFFFFFFFF, -1])
filters_st = st.lists(
    st.fixed_dictionaries(
        {
            "can_id": near | st.integers(-(2**32), 2**33),
            "can_mask": masks | st.integers(-(2**32), 2**33),
        },
        optional={"extended": st.sampled_from([True, False, None, 0, 1])},
    ),
    max_size=6,
)


@settings(max_examples=400)
@given(
    filters_st, st.lists(st.tuples(near | st.integers(0, 0x1FFFFFFF), st.booleans()), max_size=8)
)
def test_the_broker_passes_exactly_what_python_can_passes(
    filters: list[dict[str, Any]], frames: list[tuple[int, bool]]
) -> None:
    for raw_id, extended in frames:
        ident = raw_id if extended else raw_id & 0x7FF
        m = msg(ident, extended)
        assert accepts(filters, ident, extended) == bool(expected(filters, [m])), (filters, m)


def test_the_verdict_memo_is_bounded() -> None:
    conn = ClientConn(sock=None)  # type: ignore[arg-type]
    conn.set_filters(((0x100, 0x1FFFFF00, 1),))
    for ident in range(10_000):
        assert conn.accepts(ident | EXT_KEY) == (0x100 <= ident <= 0x1FF)
    assert conn.verdicts is not None and 0 < len(conn.verdicts) <= 4096
    conn.set_filters(())
    assert conn.verdicts is None
