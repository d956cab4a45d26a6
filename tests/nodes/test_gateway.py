"""The gateway: its payload codec and filters (pure), and two simulated segments joined over
zenoh by two real gateway processes and a router."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from canflock.nodes import gateway as gwm
from canflock.nodes.gateway import Gateway, parse_filter
from canflock.nodes.launch import NodeProcess
from canflock.nodes.zsession import free_port, loopback, open_session
from canflock.protocol import gateway as wire
from canflock.protocol.gateway import ENCODING, Frame, PayloadError, decode, encode
from canflock.sim_bus.url import open_bus
from tests.launching import launcher
from tests.waiting import wait_for


# --- pure ---------------------------------------------------------------------------------------
@st.composite
def frames(draw: st.DrawFn) -> Frame:
    extended = draw(st.booleans())
    fid = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    ts = draw(st.floats(allow_nan=False, allow_infinity=False))
    kind = draw(st.sampled_from(["classic", "fd", "remote"]))
    if kind == "remote":
        dlc = draw(st.integers(0, 8))
        return Frame(ts, fid, b"", extended, remote=True, dlc=dlc)
    if kind == "fd":
        n = draw(st.sampled_from(sorted(wire.FD_LENGTHS)))
        data = draw(st.binary(min_size=n, max_size=n))
        return Frame(ts, fid, data, extended, fd=True, brs=draw(st.booleans()), dlc=n)
    data = draw(st.binary(max_size=8))
    return Frame(ts, fid, data, extended, error=draw(st.booleans()), dlc=len(data))


@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**32 - 1),
    st.lists(frames(), min_size=1, max_size=20),
)
def test_payload_round_trips(origin: int, seq: int, fs: list[Frame]) -> None:
    b = decode(encode(origin, seq, fs))
    assert (b.origin, b.seq, b.frames) == (origin, seq, tuple(fs))


@given(st.binary(max_size=64))
def test_decode_of_random_bytes_is_a_batch_or_a_payload_error(data: bytes) -> None:
    with contextlib.suppress(PayloadError):
        decode(data)


def test_decode_is_strict() -> None:
    good = encode(7, 1, [Frame(1.5, 0x123, b"\x01\x02", dlc=2)])
    assert decode(good).frames[0].data == b"\x01\x02"
    for bad in (good[:-1], good + b"\x00", b"\x02" + good[1:], good[:2] + b"\x00\x00" + good[4:]):
        with pytest.raises(PayloadError):
            decode(bad)
    with pytest.raises(PayloadError):  # 9 bytes in a classic frame
        encode(7, 1, [Frame(0.0, 0x1, bytes(9), dlc=9)])
    with pytest.raises(PayloadError):  # a standard id above 0x7FF
        encode(7, 1, [Frame(0.0, 0x800, b"")])


def test_filters_parse_ids_ranges_and_masks() -> None:
    f = parse_filter("0x080,0x180-0x18F,0x700/0x780")
    passed = {i for i in range(0x800) if f(i)}
    assert passed == {0x080, *range(0x180, 0x190), *range(0x700, 0x780)}
    assert parse_filter(None)(0x7FF) and parse_filter("")(0x1FFFFFFF)
    odd = parse_filter("0x103-0x2F1")
    assert {i for i in range(0x800) if odd(i)} == set(range(0x103, 0x2F2))
    for bad in ("0x18F-0x180", "zz", "0x1-", "0x40000000"):
        with pytest.raises(gwm.FilterError):
            parse_filter(bad)


def msg(fid: int, data: bytes, ts: float = 0.0) -> can.Message:
    return can.Message(timestamp=ts, arbitration_id=fid, data=data, is_extended_id=False)


def test_gateway_never_echoes_and_counts_gaps_and_reorders() -> None:
    a, b = Gateway("a"), Gateway("b")
    p0 = a.take(msg(0x10, b"x"), 0.0)
    assert p0 is not None and b.take(msg(0x11, b"y"), 0.0) is not None
    assert a.receive(p0, 0.0) == [] and a.counts["own_origin"] == 1  # its own payload
    out = b.receive(p0, 0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x10, b"x")]
    # what b injected, if it came back from its bus, is not republished
    assert b.take(out[0], 0.1) is None and b.counts["echo_suppressed"] == 1
    assert b.take(out[0], 0.2) is not None  # a second, local, copy is forwarded
    p = [a.take(msg(0x10, bytes([k])), 1.0) for k in range(1, 5)]
    for k in (0, 2, 1, 3):  # seq 1, 3, 2, 4: one gap (seq 2 missed), then 2 late
        data = p[k]
        assert data is not None
        b.receive(data, 1.0)
    assert (b.counts["gaps"], b.counts["missed"], b.counts["reorders"]) == (1, 1, 1)
    assert b.receive(b"\x01junk", 1.0) == [] and b.counts["payload_errors"] == 1


def test_batching_collects_until_the_deadline_or_the_count() -> None:
    g = Gateway("a", batch_s=0.001, batch_max=3)
    assert g.take(msg(1, b""), 0.0) is None and not g.due(0.0005) and g.due(0.001)
    data = g.flush()
    assert data is not None and len(decode(data).frames) == 1
    assert g.take(msg(1, b""), 0.0) is None and g.take(msg(2, b""), 0.0) is None
    full = g.take(msg(3, b""), 0.0)
    assert full is not None and [f.arbitration_id for f in decode(full).frames] == [1, 2, 3]


# --- real processes -----------------------------------------------------------------------------
@dataclass
class Net:
    """Two brokers (segments a and b), a router, and gateways started on demand."""

    tmp: Path
    env: dict[str, str]
    endpoint: str
    procs: list[NodeProcess] = field(default_factory=list)
    gateways: dict[str, NodeProcess] = field(default_factory=dict)
    buses: list[can.BusABC] = field(default_factory=list)

    def start(self, *argv: str) -> NodeProcess:
        log = (self.tmp / f"{len(self.procs)}-{argv[0]}.log").open("wb")
        p = launcher().start(list(argv), log, env=self.env)
        log.close()
        self.procs.append(p)
        return p

    def logs(self) -> str:
        return "".join(f"--- {f.name}\n{f.read_text()}" for f in sorted(self.tmp.glob("*.log")))

    def gateway(self, segment: str, *extra: str) -> None:
        self.gateways[segment] = self.start(
            "gateway", "--bus", f"simbus:{segment}", "--rig", "t", "--connect", self.endpoint,
            "--out", str(self.tmp / "out"), *extra,
        )  # fmt: skip

    def bus(self, segment: str, name: str) -> can.BusABC:
        b = open_bus(f"simbus:{segment}", name=name, connect_timeout=120.0)
        self.buses.append(b)
        return b

    def wait_up(self, session: Any, *segments: str) -> None:
        deadline = time.monotonic() + 120
        for s in segments:
            while not list(session.liveliness().get(f"canflock/t/nodes/gateway-{s}", timeout=1.0)):
                assert time.monotonic() < deadline, f"gateway {s} did not come up"
                assert self.gateways[s].poll() is None, self.logs()
                time.sleep(0.05)

    def stop_gateways(self) -> dict[str, dict[str, Any]]:
        out = {}
        for s, p in self.gateways.items():
            p.send_signal(signal.SIGINT)
            assert p.wait(timeout=30) == 0, self.logs()
            out[s] = json.loads((self.tmp / "out" / f"gateway-{s}.json").read_text())
        return out


@pytest.fixture
def net(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Net]:
    run = tmp_path / "run"
    monkeypatch.setenv("CANFLOCK_RUN_DIR", str(run))
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(run)}
    n = Net(tmp_path, env, loopback(free_port()))
    n.start("zenoh-router", "--listen", n.endpoint)
    n.start("bus", "serve", "a", "--quiet")
    n.start("bus", "serve", "b", "--quiet")
    yield n
    for b in n.buses:
        b.shutdown()
    for p in reversed(n.procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=20)


def collect(bus: can.BusABC, until: Callable[[list[can.Message]], bool]) -> list[can.Message]:
    got: list[can.Message] = []
    deadline = time.monotonic() + 120
    while not until(got):
        assert time.monotonic() < deadline, f"only {len(got)} frames arrived"
        m = bus.recv(0.1)
        if m is not None:
            got.append(m)
    return got


def drain(bus: can.BusABC, quiet_s: float = 0.5) -> list[can.Message]:
    got = []
    while (m := bus.recv(quiet_s)) is not None:
        got.append(m)
    return got


def test_frames_cross_segments_both_ways_with_no_echo(net: Net) -> None:
    net.gateway("a")
    net.gateway("b")
    tx_a, rx_a, tx_b, rx_b = (net.bus(s, n) for s, n in
                              (("a", "tx"), ("a", "rx"), ("b", "tx"), ("b", "rx")))  # fmt: skip
    session = open_session("client", [net.endpoint])
    seen_a: list[Any] = []
    sub = session.declare_subscriber(
        "canflock/t/can/a/frames", lambda s: seen_a.append(decode(s.payload.to_bytes()))
    )
    try:
        net.wait_up(session, "a", "b")
        sent_a = [
            can.Message(arbitration_id=0x100 + k, data=bytes([k, 1, 2]), is_extended_id=False)
            for k in range(10)
        ]
        sent_a.append(can.Message(arbitration_id=0x1ABCDEF, data=b"ext", is_extended_id=True))
        sent_a.append(
            can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False)
        )
        for m in sent_a:
            tx_a.send(m)
        local_a = collect(rx_a, lambda g: len(g) >= len(sent_a))
        got_b = collect(rx_b, lambda g: len(g) >= len(sent_a))

        def key(m: can.Message) -> tuple[Any, ...]:
            data = b"" if m.is_remote_frame else bytes(m.data)
            return (m.arbitration_id, data, m.is_extended_id, m.is_remote_frame, m.dlc, m.is_fd)

        # b carries what segment a carried (its arbitration order; simbus keeps no remote DLC)
        assert sorted(map(key, local_a)) == sorted(map(key, sent_a)) or all(
            m.dlc == 0 for m in local_a if m.is_remote_frame
        )
        # every one of them (segment b arbitrates again what gateway b queued: a frame that
        # waited behind another may win on b)
        assert sorted(map(key, got_b)) == sorted(map(key, local_a))
        # the payloads carry the frames in a's order with their receive times on segment a
        # (the test's own subscriber may get them after gateway b did: wait for them)
        wait_for(lambda: sum(len(b.frames) for b in seen_a) >= len(local_a), what="batches")
        frames_a = [f for b in seen_a for f in b.frames]
        assert [f.timestamp for f in frames_a] == [m.timestamp for m in local_a]
        assert [f.arbitration_id for f in frames_a] == [m.arbitration_id for m in local_a]
        assert [b.seq for b in seen_a] == list(range(len(seen_a)))
        sent_b = [can.Message(arbitration_id=0x200 + k, data=b"b", is_extended_id=False)
                  for k in range(5)]  # fmt: skip
        for m in sent_b:
            tx_b.send(m)
        back = collect(rx_a, lambda g: len(g) >= len(sent_b))
        assert [key(m) for m in back] == [key(m) for m in sent_b]
        # nothing echoes: segment a carries exactly what was sent on it and what came from b
        assert drain(rx_a) == [] and len(drain(rx_b)) == len(sent_b)
    finally:
        sub.undeclare()
        session.close()
    stats = net.stop_gateways()
    a, b = stats["a"], stats["b"]
    assert a["to_zenoh_frames"] == len(sent_a) and a["from_zenoh_frames"] == len(sent_b)
    assert b["to_zenoh_frames"] == len(sent_b) and b["from_zenoh_frames"] == len(sent_a)
    for s in (a, b):
        assert s["gaps"] == s["reorders"] == s["bus_send_failed"] == s["payload_errors"] == 0


def test_filters_per_direction_and_malformed_payloads(net: Net) -> None:
    net.gateway("a", "--to-zenoh", "0x100-0x1FF")
    net.gateway("b", "--from-zenoh", "0x100-0x17F,0x700/0x780")
    tx_a, rx_b = net.bus("a", "tx"), net.bus("b", "rx")
    session = open_session("client", [net.endpoint])
    stats_b: list[dict[str, Any]] = []
    sub = session.declare_subscriber(
        "canflock/t/gateway/b/stats", lambda s: stats_b.append(json.loads(s.payload.to_bytes()))
    )
    try:
        net.wait_up(session, "a", "b")
        session.put("canflock/t/can/x/frames", b"\x01\x00\x05junk", encoding=ENCODING)  # malformed
        session.put("canflock/t/can/x/frames", b"\x01\x00\x05junk")  # not a batch's encoding
        ids = [0x050, 0x120, 0x17F, 0x180, 0x1A0, 0x705, 0x123]
        for i in ids:
            tx_a.send(can.Message(arbitration_id=i, data=b"f", is_extended_id=False))
        got = collect(rx_b, lambda g: len(g) >= 3)
        assert sorted(m.arbitration_id for m in got) == [0x120, 0x123, 0x17F]  # by arbitration
        assert drain(rx_b) == []
        deadline = time.monotonic() + 120
        while not stats_b or stats_b[-1]["payload_errors"] < 1:  # published every second
            assert time.monotonic() < deadline, "no stats showing the malformed payload"
            time.sleep(0.1)
    finally:
        sub.undeclare()
        session.close()
    stats = net.stop_gateways()
    a, b = stats["a"], stats["b"]
    # 0x705 is outside a's acceptance filter, so the bus never hands it over
    assert a["to_zenoh_frames"] == 5 and a["payload_errors"] == b["payload_errors"] == 1
    assert a["wrong_encoding"] == b["wrong_encoding"] == 1
    assert b["filtered_from_zenoh"] == 2 and b["from_zenoh_frames"] == 3


def test_a_rig_split_across_two_segments_runs_through_the_gateways(net: Net) -> None:
    """Leader and supervisor on a, two motors on b: heartbeats, start, references and states
    all cross the gateways; the followers run and accept references."""
    import tomli_w

    from canflock.rig import scenario_file

    _, data = scenario_file.load_raw("set-a")
    scenario = net.tmp / "two.toml"
    scenario.write_text(tomli_w.dumps(scenario_file.scale_followers(data, 2)))
    net.gateway("a")
    net.gateway("b")
    session = open_session("client", [net.endpoint])
    try:
        net.wait_up(session, "a", "b")
    finally:
        session.close()
    out = net.tmp / "nodes"
    common = (str(scenario), "--out", str(out))
    nodes = [net.start("leader", *common, "--bus", "simbus:a")]
    nodes += [net.start("motor", "--id", str(i), *common, "--bus", "simbus:b") for i in (1, 2)]
    sup = net.start("supervise", str(scenario), "--bus", "simbus:a", "--duration", "2",
                    "--start-timeout", "120")  # fmt: skip
    assert sup.wait(timeout=300) == 0, net.logs()
    for p in nodes:
        p.wait(timeout=60)
    stats = net.stop_gateways()
    for i in (1, 2):
        m = json.loads((out / f"motor-{i}.json").read_text())
        assert m["t0"] is not None and m["frames"]["accepted"] > 100, m
    assert stats["a"]["to_zenoh_frames"] > 100 and stats["b"]["to_zenoh_frames"] > 100
    assert stats["a"]["bus_send_failed"] == stats["b"]["bus_send_failed"] == 0
