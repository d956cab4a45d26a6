"""The node code on a stepped clock and a virtual-time segment: the same leader and motor
classes the processes run, stepped in lockstep (no wall clock anywhere)."""

from __future__ import annotations

from collections.abc import Iterator

import can
import numpy as np
import pytest

from canflock.control.metrics import summarize
from canflock.control.simulate import simulate
from canflock.nodes.clock import SteppedClock
from canflock.nodes.leader import LeaderNode
from canflock.nodes.motor import MotorNode
from canflock.nodes.node import Lockstep
from canflock.nodes.supervisor import Supervisor
from canflock.protocol import ids
from canflock.protocol.e2e import E2ESender
from canflock.protocol.ids import EmcyReason, MotorStatus, NmtCommand
from canflock.rig import scenario_file as sf
from canflock.rig.rig import Rig
from canflock.sim_bus.virtual_time import VirtualSegment


class Rig4:
    """A leader, four motors and a supervisor on one virtual segment."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.seg = VirtualSegment(rig.bus)
        self.clock = SteppedClock(0.0)
        self.leader = LeaderNode(rig, self.seg.connect("leader"), 0.0)
        self.motors = [
            MotorNode(rig, i, self.seg.connect(f"motor-{i}"), 0.0)
            for i in range(1, rig.scenario.n + 1)
        ]
        self.sup = Supervisor(self.seg.connect("supervisor"), rig)
        self.steps = Lockstep([self.leader, *self.motors], self.clock, self.seg.advance_to)

    def start(self, at: float = 0.01) -> None:
        self.steps.run_until(at)
        self.sup.nmt(NmtCommand.START)

    def run(self, until: float) -> None:
        self.steps.run_until(until)
        self.sup.listen(self.clock.now())

    def close(self) -> None:
        for node in (self.leader, *self.motors, self.sup):
            node.bus.shutdown()


@pytest.fixture
def rig4() -> Iterator[Rig4]:
    r = Rig4(sf.load_rig("set-a", ["scenario.duration_s=2.0"]))
    yield r
    r.close()


def theta_matrix(r: Rig4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = min(len(m.samples) for m in r.motors)
    a = [m.samples.as_dict() for m in r.motors]
    t = a[0]["t"][:T]
    ref = r.leader.log.as_dict()
    theta = np.vstack([np.interp(t, ref["t"], ref["theta"]), *(x["theta"][:T] for x in a)])
    u = np.vstack([x["u"][:T] for x in a])
    return t, theta, u


def test_followers_converge_and_match_the_lockstep_simulator(rig4: Rig4) -> None:
    rig4.start()
    rig4.run(2.0)
    assert all(m.status == MotorStatus.RUNNING for m in rig4.motors)
    t, theta, u = theta_matrix(rig4)
    cfg = rig4.rig.scenario.metrics
    demo = summarize(t, theta, u, cfg)
    lock = simulate(rig4.rig.scenario.replace(duration_s=float(t[-1]))).summary()
    assert demo.t_track_all(0.01) < 0.5
    assert pytest.approx(lock.J, rel=0.1) == demo.J  # one tick of reference delay apart
    assert all(np.isfinite(m.samples.array()[:, 3]).all() for m in rig4.motors)
    assert all(m.receiver.rejected == 0 for m in rig4.motors)


def test_leader_loss_brings_every_follower_to_a_safe_stop_and_back(rig4: Rig4) -> None:
    rig4.start()
    rig4.run(0.5)
    rig4.leader.done = True  # the leader stops broadcasting (as if it died)
    extrapolate = rig4.rig.network.extrapolate_s
    rig4.run(0.5 + extrapolate + 0.01)
    assert all(m.status == MotorStatus.SAFE_STOP for m in rig4.motors)
    stops = [e for e in rig4.sup.emergencies if e["reason"] == EmcyReason.REFERENCE_TIMEOUT]
    assert sorted(e["node"] for e in stops) == [1, 2, 3, 4]
    assert all(0.5 + 0.9 * extrapolate < e["time"] < 0.5 + extrapolate + 0.005 for e in stops)
    rig4.run(1.0)
    assert all(abs(m.plant.state.omega) < 1e-2 for m in rig4.motors)  # brought to rest
    # references return: every follower resumes and says so
    rig4.leader.done = False
    rig4.steps.run_until(1.5)
    rig4.sup.listen(rig4.clock.now())
    assert all(m.status == MotorStatus.RUNNING for m in rig4.motors)
    assert sum(e["reason"] == EmcyReason.RESUMED for e in rig4.sup.emergencies) == 4


def test_bad_crc_and_replayed_frames_are_rejected_and_counted(rig4: Rig4) -> None:
    rogue = rig4.seg.connect("rogue")
    rig4.start()
    rig4.run(0.3)
    sender = E2ESender()
    good = sender.frame(ids.REFERENCE_ID, {"angle_rad": 50.0, "speed_rad_s": 30.0})
    bad_crc = bytes([good[0] ^ 0xFF]) + good[1:]
    for data in (bad_crc, good, good):  # the second good one replays the first's counter
        rogue.send(can.Message(arbitration_id=ids.REFERENCE_ID, data=data, is_extended_id=False))
        rig4.run(rig4.clock.now() + 0.002)
    rig4.run(0.6)
    for m in rig4.motors:
        rej = {r.value: n for r, n in m.receiver.rejections.items() if n}
        assert rej.get("bad_crc") == 1
        assert rej.get("repeated", 0) + rej.get("skipped", 0) >= 1
        assert np.isfinite(m.samples.array()[:, 3]).all()
        assert m.status == MotorStatus.RUNNING
    rogue.shutdown()


def test_stop_command_ends_every_node(rig4: Rig4) -> None:
    rig4.start()
    rig4.run(0.2)
    rig4.sup.nmt(NmtCommand.STOP)
    rig4.run(0.25)
    assert rig4.leader.done and all(m.done for m in rig4.motors)


def test_a_motor_leader_tracks_f_and_the_followers_track_it() -> None:
    """The paper's M0 as a motor: its own plant and PID track sin t; followers follow it."""
    r = Rig4(sf.load_rig("set-a", ["scenario.duration_s=2.0", "leader.kind=motor"]))
    try:
        r.start()
        r.run(2.0)
        log = r.leader.log.as_dict()
        late = log["t"] > 0.5
        assert np.max(np.abs(log["theta"][late] - log["target"][late])) < 0.01
        assert not np.allclose(log["theta"], log["target"])  # measured, not f(t)
        assert all(m.status == MotorStatus.RUNNING for m in r.motors)
        for m in r.motors:
            s = m.samples.as_dict()
            tail = s["t"] > 1.0
            ref = np.interp(s["t"][tail], log["t"], log["theta"])
            assert np.max(np.abs(ref - s["theta"][tail])) < 0.01
    finally:
        r.close()


@pytest.mark.parametrize(
    "coupling",
    ["topology.follower_coupling=0.0", "topology.follower_coupling=0.5"],
    ids=["star", "flocking"],
)
def test_frames_the_acceptance_filter_would_stop_change_nothing(coupling: str) -> None:
    """On SocketCAN a socket queues frames from the moment it is bound, before its filter is
    set: a motor must ignore heartbeats, emergencies and non-neighbour states it gets."""
    overrides = ["scenario.duration_s=1.0", coupling]
    runs = []
    for filtered in (True, False):
        r = Rig4(sf.load_rig("set-a", overrides))
        try:
            if not filtered:
                for m in r.motors:
                    m.bus.set_filters(None)  # every frame of the segment reaches every motor
            r.start()
            r.run(0.5)
            runs.append([m.samples.as_dict()["theta"] for m in r.motors])
            assert all(m.received > 0 for m in r.motors)
        finally:
            r.close()
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_nmt_pre_operational_stops_a_motors_pdos_until_the_next_start(rig4: Rig4) -> None:
    """CiA 301: PDOs only in operational. Motor 2 put in pre-operational sends no State and
    takes no Reference (it extrapolates, then stops safely, as with a lost reference) until
    the master starts it again; the others run on. Its heartbeat says so."""
    rig4.start()
    rig4.run(0.3)
    m2 = rig4.motors[1]
    rig4.sup.nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 2)
    rig4.run(0.31)
    sent = m2.sent
    assert m2.nmt_state == ids.NmtState.PRE_OPERATIONAL
    assert rig4.sup.seen[2][1] == ids.NmtState.PRE_OPERATIONAL  # beaten at once
    rig4.run(0.8)
    assert m2.sent - sent <= 6  # heartbeats (and its safe stop's EMCY), no PDOs
    assert m2.status == MotorStatus.SAFE_STOP and rig4.sup.in_error[2]
    assert all(m.status == MotorStatus.RUNNING for m in rig4.motors if m is not m2)
    rig4.sup.nmt(NmtCommand.START, 2)
    rig4.run(1.2)
    assert m2.nmt_state == ids.NmtState.OPERATIONAL and m2.status == MotorStatus.RUNNING
    assert m2.sent - sent > 300 and not rig4.sup.in_error[2]  # EMCY error reset
    assert m2.t0 == rig4.motors[0].t0  # a second start is no new run


def test_a_master_quick_stop_brakes_the_motor_and_enable_operation_resumes(rig4: Rig4) -> None:
    """The CiA 402 controlword over SDO (a python-canopen-free raw expedited download):
    quick stop brakes the motor with the safe stop's u; enable operation gives it back the law."""
    from canflock.protocol import cia402

    rig4.start()
    rig4.run(0.3)
    m1 = rig4.motors[0]

    def controlword(word: int) -> None:  # SDO expedited download, 2 bytes, of 0x6040:00
        data = bytes([0x2B, 0x40, 0x60, 0x00]) + word.to_bytes(2, "little") + b"\0\0"
        rig4.sup.bus.send(
            can.Message(arbitration_id=ids.sdo_rx_id(1), data=data, is_extended_id=False)
        )

    controlword(0x0002)  # quick stop
    rig4.run(0.5)
    assert m1.power.state == cia402.State.QUICK_STOP_ACTIVE
    a = m1.samples.as_dict()
    late = a["t"] > 0.32
    assert np.allclose(a["u"][late], -m1.network.stop_gain * a["omega"][late] / m1.b_nom)
    controlword(0x000F)  # enable operation (from quick stop active, option 6)
    rig4.run(0.7)
    assert m1.power.state == cia402.State.OPERATION_ENABLED
    assert m1.sdo.statistics()["aborts"] == {}
    assert [w["name"] for w in m1.sdo.statistics()["writes"]] == ["Controlword"] * 2
