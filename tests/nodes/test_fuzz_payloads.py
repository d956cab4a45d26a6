"""Fuzzing the nodes' decoders: the bridge's zenoh payloads (``telemetry.decode``), the
CAN-over-zenoh gateway payloads (``gateway.decode``), the recorder's sample handling
(``Recorder.ingest``: malformed samples counted, never raised), and a follower motor's
receive path fed random and forged frames on a virtual segment: its control effort u and
its state stay finite whatever arrives.

The DBC has no float signals (the codec refuses IEEE floats), so no bit pattern of a frame
decodes to NaN or inf; what a forger can do is send a valid CRC with extreme in-range values
(+-214.7 rad, +-32.767 rad/s), which the motors must survive.
"""

from __future__ import annotations

import functools
import math
import struct
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canflock.nodes import recorder as rec_mod
from canflock.nodes.clock import SteppedClock
from canflock.nodes.leader import LeaderNode
from canflock.nodes.motor import MotorNode
from canflock.nodes.node import Lockstep
from canflock.nodes.supervisor import Supervisor
from canflock.protocol import gateway, ids, telemetry
from canflock.protocol.codec import codec
from canflock.protocol.e2e import e2e_crc
from canflock.protocol.ids import NmtCommand
from canflock.recording import layout
from canflock.rig import scenario_file as sf
from canflock.rig.rig import Rig
from canflock.sim_bus.virtual_time import VirtualSegment
from tests.fuzzing import garbage

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_fuzz_payloads")

any_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)

# --- zpayload ------------------------------------------------------------------------------------

zpayloads = st.builds(
    lambda kind, seq, t, rows, cols, values: telemetry.encode(
        kind,
        seq,
        t,
        np.array((values * (rows * cols))[: rows * cols] or [0.0] * (rows * cols)).reshape(
            rows, cols
        ),
    ),
    st.sampled_from(telemetry.Kind),
    st.integers(0, 2**32 - 1),
    any_floats,
    st.integers(0, 4),
    st.integers(0, 6),
    st.lists(any_floats, min_size=1, max_size=8),
)


@settings(max_examples=300, deadline=None)
@given(garbage(zpayloads, max_size=80))
def test_zpayload_decode_raises_only_payload_error_and_round_trips(data: bytes) -> None:
    try:
        p = telemetry.decode(data)
    except telemetry.PayloadError:
        return
    assert isinstance(p.kind, telemetry.Kind) and 0 <= p.seq < 2**32
    assert telemetry.encode(p.kind, p.seq, p.bus_time, p.array) == data


# --- gateway -------------------------------------------------------------------------------------


@st.composite
def gateway_frames(draw: st.DrawFn) -> gateway.Frame:
    extended = draw(st.booleans())
    ident = draw(st.integers(0, gateway.ID_MASK if extended else 0x7FF))
    ts = draw(any_floats)
    if draw(st.booleans()):  # remote: a DLC, no data
        return gateway.Frame(ts, ident, b"", extended, remote=True, dlc=draw(st.integers(0, 8)))
    fd = draw(st.booleans())
    n = draw(st.sampled_from(sorted(gateway.FD_LENGTHS))) if fd else draw(st.integers(0, 8))
    data = draw(st.binary(min_size=n, max_size=n))
    brs = fd and draw(st.booleans())
    return gateway.Frame(ts, ident, data, extended, fd, brs, draw(st.booleans()), False, n)


gateway_payloads = st.builds(
    gateway.encode,
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**32 - 1),
    st.lists(gateway_frames(), min_size=1, max_size=4),
)


@settings(max_examples=300, deadline=None)
@given(garbage(gateway_payloads, max_size=120))
def test_gateway_decode_raises_only_payload_error_and_round_trips(data: bytes) -> None:
    try:
        batch = gateway.decode(data)
    except gateway.PayloadError:
        return
    assert 0 < len(batch.frames) <= gateway.MAX_BATCH
    assert gateway.encode(batch.origin, batch.seq, batch.frames) == data


# --- the recorder ----------------------------------------------------------------------------------

N = 4
RIG = "fuzz"
M = len(layout.reading_names("stop", N))
SHAPES: dict[str, tuple[telemetry.Kind, tuple[int, ...]]] = {
    "leader/state": (telemetry.Kind.LEADER, (2,)),
    "sync/tracking": (telemetry.Kind.TRACKING, (N,)),
    "sync/errors": (telemetry.Kind.SYNC, (M,)),
    "sync/graph_error": (telemetry.Kind.GRAPH, (N + 1,)),
    "sync/matrix": (telemetry.Kind.MATRIX, (N + 1, N + 1)),
    "sync/J": (telemetry.Kind.COST, (3,)),
    "bus/stats": (telemetry.Kind.BUS, (5 + N,)),
    **{telemetry.motor_key(i): (telemetry.Kind.MOTOR, (4,)) for i in range(1, N + 1)},
}


@st.composite
def samples(draw: st.DrawFn) -> tuple[str, bytes]:
    """(key, payload): mostly a known key with its payload, mutated, of another key, or random."""
    sub = draw(st.one_of(st.sampled_from(sorted(SHAPES)), st.text(max_size=12)))
    key = draw(st.sampled_from([f"canflock/{RIG}/", "canflock/other/", ""])) + sub
    kind, shape = SHAPES.get(sub, (telemetry.Kind.MOTOR, (4,)))
    seq = draw(st.one_of(st.integers(0, 20), st.integers(0, 2**32 - 1)))
    t = draw(st.one_of(st.floats(0.0, 50.0), any_floats))
    values = np.full(shape, draw(any_floats))
    valid = st.just(telemetry.encode(kind, seq, t, values))
    return key, draw(st.one_of(valid, garbage(valid, max_size=300), zpayloads))


@pytest.fixture(scope="module")
def recorder(tmp_path_factory: pytest.TempPathFactory) -> Any:
    path = tmp_path_factory.mktemp("rec") / "fuzz.rrd"
    r = rec_mod.Recorder(RIG, N, layout.reading_names("stop", N), None, path, None)
    yield r
    r.close()


def dropped_and_logged(s: dict[str, Any]) -> int:
    return (
        s["logged"] + s["unknown_key"] + s["malformed"] + s["mismatched"] + s["duplicates"]
        + s["out_of_order"]
    )  # fmt: skip


@pytest.mark.filterwarnings("error::RuntimeWarning")  # e.g. a bus time that overflows int64 ns
@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(samples(), min_size=1, max_size=20))
def test_recorder_counts_every_sample_and_never_raises(
    recorder: rec_mod.Recorder, batch: list[tuple[str, bytes]]
) -> None:
    before = recorder.stats()
    logged = 0
    for key, data in batch:
        ok = recorder.ingest(key, data, arrival=100.0)
        assert isinstance(ok, bool)
        logged += ok
    after = recorder.stats()
    assert after["received"] - before["received"] == len(batch)
    assert after["logged"] - before["logged"] == logged
    assert dropped_and_logged(after) == after["received"]  # every sample: logged or counted
    assert recorder.flush() == logged  # the buffered rows decode and go out


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_recorder_counts_a_bus_time_outside_datetime64_ns_as_malformed(
    recorder: rec_mod.Recorder,
) -> None:
    """A finite bus time of 1e300 s was logged, and its int64 nanoseconds overflowed in flush
    (a RuntimeWarning and a garbage timestamp in the recording)."""
    before = recorder.stats()["malformed"]
    bad = (math.nan, math.inf, -math.inf, 1e300, -1e300, 9.3e9)
    for t in bad:
        data = telemetry.encode(telemetry.Kind.LEADER, 1, t, np.zeros(2))
        assert not recorder.ingest(f"canflock/{RIG}/leader/state", data)
    assert recorder.stats()["malformed"] - before == len(bad)
    recorder.flush()


# --- a follower motor's receive path ---------------------------------------------------------------

MESSAGES = {m.frame_id: m for m in codec()}
TARGET_IDS = sorted(
    {ids.REFERENCE_ID, ids.NMT_ID, ids.sdo_rx_id(1)}
    | {f(n) for n in range(1, N + 2) for f in (ids.state_id, ids.aux_id, ids.state_fd_id)}
    | {ids.heartbeat_id(n) for n in (1, 2, ids.LEADER_NODE)}
    | {ids.emcy_id(1), ids.emcy_id(ids.LEADER_NODE)}
)


@st.composite
def rogue_frames(draw: st.DrawFn) -> tuple[int, bytes, int]:
    """(id, data, counter offset): random, or forged with a valid crc (raw values anywhere in
    their type, extremes often) and a counter near the leader's (so that some are accepted)."""
    frame_id = draw(st.one_of(st.sampled_from(TARGET_IDS), st.integers(0, 0x7FF)))
    msg = MESSAGES.get(frame_id)
    if msg is None or draw(st.integers(0, 4)) == 0:
        return frame_id, draw(st.binary(max_size=64)), 0
    raws = []
    for s in msg.signals:
        extremes = [s.raw_min, s.raw_max, s.type_min, s.type_max, 0]
        if s.name == "command_specifier":  # STOP would end the run: keep to harmless ones
            raws.append(draw(st.sampled_from([0, NmtCommand.START, 9, 0xFF])))
        else:
            raws.append(
                draw(st.one_of(st.sampled_from(extremes), st.integers(s.raw_min, s.raw_max)))
            )
    data = msg.struct.pack(*raws)
    return frame_id, data, draw(st.integers(0, 3))


def forge(frame_id: int, data: bytes, counter: int) -> bytes:
    msg = MESSAGES.get(frame_id)
    if msg is None or not msg.protected or len(data) != msg.length:
        return data
    body = data[:1] + bytes([counter & 0xFF]) + data[2:]
    return bytes([e2e_crc(frame_id, body)]) + body[1:]


@functools.cache
def rig_of(layout: str) -> Rig:
    """Set A with flocking (each motor reads its neighbours' states) in either layout."""
    fd = ["bus.fd=true", "network.layout=fd"] if layout == "fd" else []
    return sf.load_rig("set-a", ["scenario.duration_s=1.0", "topology.follower_coupling=0.5", *fd])


@settings(max_examples=6, deadline=None)
@given(
    st.sampled_from(["classic", "fd"]),
    st.lists(st.lists(rogue_frames(), min_size=1, max_size=12), min_size=1, max_size=25),
)
def test_no_frame_makes_a_followers_effort_or_state_non_finite(
    layout: str, bursts: list[list[tuple[int, bytes, int]]]
) -> None:
    rig = rig_of(layout)
    seg = VirtualSegment(rig.bus)
    clock = SteppedClock(0.0)
    leader = LeaderNode(rig, seg.connect("leader"), 0.0)
    motors = [
        MotorNode(rig, i, seg.connect(f"motor-{i}"), 0.0) for i in range(1, rig.scenario.n + 1)
    ]
    sup = Supervisor(seg.connect("supervisor"), rig)
    rogue = seg.connect("rogue")
    steps = Lockstep([leader, *motors], clock, seg.advance_to)
    try:
        steps.run_until(0.01)
        sup.nmt(NmtCommand.START)
        steps.run_until(0.05)
        for burst in bursts:
            for frame_id, raw, dc in burst:
                counter = leader.sender.next_counter(ids.REFERENCE_ID) + dc
                data = forge(frame_id, raw, counter)
                fd = len(data) > 8 or (frame_id in MESSAGES and MESSAGES[frame_id].is_fd)
                if fd and len(data) not in gateway.FD_LENGTHS:
                    data = data[:8]
                    fd = False
                rogue.send(
                    can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=fd)
                )
            steps.run_until(clock.now() + 0.004)
        steps.run_until(clock.now() + 0.05)
        for m in motors:
            a = m.samples.array()
            assert a.size and np.isfinite(a[:, 1:5]).all(), m.name  # theta, omega, u, current
            assert math.isfinite(m.u)
            assert math.isfinite(m.plant.state.theta) and math.isfinite(m.plant.state.omega)
            # every frame is judged: by the E2E receiver, or (an SDO request) by the SDO server
            assert m.received == m.receiver.accepted + m.receiver.rejected + m.sdo.requests
    finally:
        for bus in (leader.bus, *(m.bus for m in motors), sup.bus, rogue):
            bus.shutdown()


def test_the_rogue_burst_reaches_the_motors() -> None:
    """The fuzz above means something: forged frames are received, some accepted, and the
    receive counters of a motor add up."""
    rig = sf.load_rig("set-a", ["scenario.duration_s=1.0"])
    seg = VirtualSegment(rig.bus)
    clock = SteppedClock(0.0)
    leader = LeaderNode(rig, seg.connect("leader"), 0.0)
    motor = MotorNode(rig, 1, seg.connect("motor-1"), 0.0)
    sup = Supervisor(seg.connect("supervisor"), rig)
    rogue = seg.connect("rogue")
    steps = Lockstep([leader, motor], clock, seg.advance_to)
    ref = MESSAGES[ids.REFERENCE_ID]
    try:
        steps.run_until(0.01)
        sup.nmt(NmtCommand.START)
        steps.run_until(0.05)
        rx0 = motor.receiver.accepted
        for _ in range(20):
            counter = leader.sender.next_counter(ids.REFERENCE_ID)
            extreme = ref.struct.pack(0, 0, *(s.raw_max for s in ref.signals[2:]))
            rogue.send(
                can.Message(
                    arbitration_id=ids.REFERENCE_ID,
                    data=forge(ids.REFERENCE_ID, extreme, counter),
                    is_extended_id=False,
                )
            )
            rogue.send(
                can.Message(
                    arbitration_id=ids.REFERENCE_ID,
                    data=struct.pack("<Q", 2**64 - 1),
                    is_extended_id=False,
                )
            )
            steps.run_until(clock.now() + 0.003)
        assert motor.receiver.accepted > rx0
        assert motor.receiver.rejected >= 20
        assert np.isfinite(motor.samples.array()[:, 1:5]).all()
    finally:
        for bus in (leader.bus, motor.bus, sup.bus, rogue):
            bus.shutdown()
