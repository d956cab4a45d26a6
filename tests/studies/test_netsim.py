"""The virtual mode against the real node classes stepped in lockstep on a VirtualSegment.

``StartedRig`` is ``test_nodes_lockstep.Rig4`` (leader, motors, supervisor on one segment, the
same ``Lockstep`` driver) except for the start: every node gets START at t = 0, before its first
tick, as the virtual mode assumes. Then both are the same run, sample for sample, under every
fault model, because the schedule feeds the same frames in the same order through the same
bus model (and its random draws). Rig4 itself starts on the supervisor's START frame, which
lands between the nodes' ticks: that costs about 1-2 % of J over 2 s (checked below too).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import can
import numpy as np
import pytest

from canflock.control.metrics import summarize
from canflock.nodes.clock import SteppedClock
from canflock.nodes.leader import LeaderNode
from canflock.nodes.motor import MotorNode
from canflock.nodes.node import Lockstep
from canflock.nodes.summary import _hold
from canflock.nodes.supervisor import Supervisor
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.protocol.e2e import E2EReceiver, E2ESender
from canflock.protocol.ids import NmtCommand
from canflock.rig import scenario_file as sf
from canflock.rig.rig import Rig
from canflock.sim_bus.timing import frame_bits
from canflock.sim_bus.virtual_time import VirtualSegment
from canflock.studies.experiments.virtual import (
    VirtualRun,
    e2e_accepted,
    heartbeat_times,
    run_virtual,
    simulate_virtual,
    with_seed,
)
from tests.nodes.test_nodes_lockstep import Rig4

FLOCK = "topology.follower_coupling=0.5"


class StartedRig:
    """Leader, motors and supervisor on one virtual segment, all started at t = 0."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.seg = VirtualSegment(rig.bus)
        self.leader = LeaderNode(rig, self.seg.connect("leader"), 0.0)
        n = rig.scenario.n
        self.motors = [
            MotorNode(rig, i, self.seg.connect(f"motor-{i}"), 0.0) for i in range(1, n + 1)
        ]
        self.sup = Supervisor(self.seg.connect("supervisor"), rig)
        data = (
            codec()
            .by_id(ids.NMT_ID)
            .encode({"command_specifier": int(NmtCommand.START), "node_id": ids.NMT_ALL})
        )
        start = can.Message(
            timestamp=0.0, arbitration_id=ids.NMT_ID, data=data, is_extended_id=False
        )
        # what the nodes do with an NMT start received at t = 0, before their first tick
        for node in (self.leader, *self.motors):
            node.handle_nmt(node.receiver.feed_message(start, 0.0).value, 0.0, 0.0)  # type: ignore[union-attr]
        self.steps = Lockstep([self.leader, *self.motors], SteppedClock(0.0), self.seg.advance_to)

    def close(self) -> None:
        for node in (self.leader, *self.motors, self.sup):
            node.bus.shutdown()


@contextmanager
def both(overrides: list[str], duration_s: float = 1.0) -> Iterator[tuple[StartedRig, VirtualRun]]:
    """The same rig run by the node classes (started at 0) and in the virtual mode."""
    rig = sf.load_rig("set-a", [f"scenario.duration_s={duration_s}", *overrides])
    vr = simulate_virtual(rig)
    real = StartedRig(rig)
    try:
        real.steps.run_until(vr.traffic.until_s)
        yield real, vr
    finally:
        real.close()


CASES = {
    "ideal": [],
    "ideal-flocking": [FLOCK],
    "fixed-2ms": ["bus.faults.delay.kind='fixed'", "bus.faults.delay.value_s=0.002", FLOCK],
    "loss-10pct": ["bus.faults.loss=0.1", "bus.faults.seed=3", FLOCK],
    "loss-30pct-e2e-gaps": ["bus.faults.loss=0.3", "bus.faults.seed=1", FLOCK],
    "uniform-jitter": ["bus.faults.delay.kind='uniform'", "bus.faults.delay.high_s=0.003", FLOCK],
    "normal-delay-safe-stop": [
        "bus.faults.delay.kind='normal'",
        "bus.faults.delay.mean_s=0.03",
        "bus.faults.delay.std_s=0.02",
        FLOCK,
    ],
    "babbling-idiot": [
        "bus.faults.interference=[{arbitration_id=0x010,share=1.0,start_s=0.4,stop_s=0.5}]",
        FLOCK,
    ],
    "error-frames": ["bus.faults.error_rate=0.05", FLOCK],
    "fd-layout": ["network.layout='fd'", "bus.fd=true", "bus.faults.loss=0.05", FLOCK],
    "dividers-500hz": ["network.reference_hz=500.0", "network.state_divider=2", FLOCK],
    "no-stagger-pid": ["network.stagger=false", "controller.kind='pid'"],
}


@pytest.mark.parametrize("overrides", CASES.values(), ids=CASES.keys())
def test_the_virtual_mode_is_the_node_classes_in_lockstep(overrides: list[str]) -> None:
    with both(overrides) as (real, vr):
        for i, m in enumerate(real.motors):
            a = m.samples.as_dict()
            np.testing.assert_array_equal(a["t"], vr.traffic.ticks[i])  # t = k dt + phase_i
            np.testing.assert_array_equal(a["theta"], vr.run.theta[i])
            np.testing.assert_array_equal(a["omega"], vr.run.omega[i])
            np.testing.assert_array_equal(a["u"], vr.run.u[i])
            np.testing.assert_array_equal(
                a["ref_theta"][vr.run.mode[i] == 1], vr.views.views.theta0[i][vr.run.mode[i] == 1]
            )
        assert [m.safe_stops for m in real.motors] == vr.run.safe_stops().tolist()
        assert [m.receiver.rejected for m in real.motors] == [
            vr.views.rejected[i] for i in range(1, 5)
        ]
        model = real.seg.model
        assert model.stats.frames == vr.schedule.stats.frames  # emergencies included
        assert model.stats.lost_frames == vr.schedule.stats.lost_frames
        assert model.stats.error_frames == vr.schedule.stats.error_frames
        assert model.load() == vr.schedule.stats.load
        assert vr.consistent


def test_reference_latency_is_what_the_motors_logged() -> None:
    overrides = [
        "bus.faults.delay.kind='uniform'",
        "bus.faults.delay.high_s=0.002",
        "bus.faults.loss=0.05",
    ]
    with both(overrides) as (real, vr):
        log = real.leader.log.as_dict()
        for i, m in enumerate(real.motors, start=1):
            rx = m.rx_log.as_dict()
            got = vr.views.references[i]
            np.testing.assert_array_equal(rx["rx_timestamp"], got.deliver_s)
            np.testing.assert_array_equal(rx["counter"], got.index & 255)
            np.testing.assert_array_equal(
                log["sent_at"][got.index], vr.traffic.leader_ticks[got.index]
            )
            np.testing.assert_array_equal(
                vr.views.latency_s[i], rx["rx_timestamp"] - log["sent_at"][got.index]
            )


def test_rig4_starting_on_the_start_frame_agrees_within_its_start_offset() -> None:
    """Rig4 starts on START sent at 10 ms: each node's first tick comes at the next tick of its
    waiting grid (11 ms, off its run grid), motor 1 skips period 0. J (on the demo's grid,
    as ``nodes.summary`` scores a run) within 3 % over 2 s; measured 0.9-2.2 %."""
    for overrides in ([], ["bus.faults.delay.kind='fixed'", "bus.faults.delay.value_s=0.002"]):
        rig = sf.load_rig("set-a", ["scenario.duration_s=2.0", *overrides])
        r = Rig4(rig)
        try:
            r.start()
            r.run(2.012)
            have = [m.samples.as_dict() for m in r.motors]
        finally:
            r.close()
        s = rig.scenario
        end = min(float(a["t"][-1]) for a in have)
        t = np.arange(round(end / s.dt) + 1) * s.dt
        theta = np.empty((s.n + 1, t.size))
        theta[0] = s.reference.evaluate(t)[0]
        for i, a in enumerate(have):
            theta[i + 1] = np.interp(t, a["t"], a["theta"])
        u = np.vstack([_hold(t, a["t"], a["u"]) for a in have])
        cfg = replace(s.metrics, horizon_s=2.0)
        j_rig4 = summarize(t, theta, u, cfg).J
        traj = simulate_virtual(rig).run.trajectory
        j_virtual = summarize(traj.t, traj.theta, traj.u, cfg).J
        assert j_virtual == pytest.approx(j_rig4, rel=0.03)


# --- the point result --------------------------------------------------------------------------


def test_run_virtual_fills_the_point_result() -> None:
    rig = sf.load_rig("set-a", ["scenario.duration_s=1.0", "bus.faults.loss=0.1"])
    res = run_virtual(rig, seed=7)
    assert res.mode == "virtual" and res.loop_lateness_s is None
    assert res.trajectory is not None and res.trajectory.theta.shape == (5, 1001)
    assert res.metrics["J"] == pytest.approx(res.trajectory.summary().J)
    frame_s = frame_bits(8) / rig.bus.bitrate
    assert sorted(res.reference_latency_s) == [1, 2, 3, 4]
    for lat in res.reference_latency_s.values():
        assert lat.min() >= frame_s - 1e-12
        assert 0.8 * 1001 < lat.size < 0.95 * 1001  # about 10 % lost
    assert 0.6 < res.bus_load < 0.8
    assert res.frames_lost == res.extra["bus"]["lost_frames"] > 0
    assert res.safe_stops == 0
    assert res.frames_rejected == sum(res.extra["rejected_by_follower"].values())


def test_the_seed_replaces_the_bus_seed_only() -> None:
    rig = sf.load_rig(
        "set-a", ["scenario.duration_s=0.5", "bus.faults.loss=0.2", "scenario.seed=5"]
    )
    a, b = run_virtual(rig, seed=1), run_virtual(rig, seed=1)
    assert a.trajectory is not None and b.trajectory is not None
    np.testing.assert_array_equal(a.trajectory.theta, b.trajectory.theta)
    assert a.trajectory.scenario.seed == 5
    lost = [
        simulate_virtual(with_seed(rig, seed)).schedule.streams["reference"].lost
        for seed in (1, 1, 2)
    ]
    np.testing.assert_array_equal(lost[0], lost[1])
    assert not np.array_equal(lost[0], lost[2])
    assert run_virtual(rig).frames_lost == run_virtual(rig, seed=rig.bus.faults.seed).frames_lost


def test_a_motor_leader_needs_the_realtime_mode() -> None:
    rig = sf.load_rig("set-a", ["scenario.duration_s=0.5", "leader.kind=motor"])
    with pytest.raises(ValueError, match="realtime"):
        run_virtual(rig)


def test_j_grows_with_a_fixed_delay() -> None:
    """APF+SMC (set A), 0, 2 and 5 ms of added delay: the sync error J grows a little (about
    1 % and 4 % over 10 s), the tracking error a lot (the motors cannot see a constant delay)."""
    runs = [
        run_virtual(
            sf.load_rig(
                "set-a",
                [
                    "scenario.duration_s=4.0",
                    "bus.faults.delay.kind='fixed'",
                    f"bus.faults.delay.value_s={d}",
                ],
            )
        ).metrics
        for d in (0.0, 0.002, 0.005)
    ]
    js = [m["J"] for m in runs]
    track = [m["J_by_reading"]["track"] for m in runs]
    assert js[0] < js[1] < js[2]
    assert track[0] < track[1] < track[2]
    assert track[2] > 1.5 * track[0]


def test_a_gap_in_the_references_brings_a_safe_stop_a_constant_delay_does_not() -> None:
    """A babbling node holds the bus 100 ms (> extrapolate_s = 50 ms): every follower stops and
    resumes (and may stop once more while the leader's queue, first in first out as a SocketCAN
    socket's, drains the references it queued during the gap). 100 ms of constant delay: the
    age since receipt never grows, so no safe stop."""
    gap = "bus.faults.interference=[{arbitration_id=0x010,share=1.0,start_s=0.4,stop_s=0.5}]"
    res = run_virtual(sf.load_rig("set-a", ["scenario.duration_s=1.0", gap]))
    assert 4 <= res.safe_stops <= 8  # 4 followers, once or twice each
    traj = res.trajectory
    assert traj is not None
    stopped = (traj.t > 0.46) & (traj.t < 0.5)
    assert np.all(np.abs(traj.omega[1:, stopped]) < np.abs(traj.omega[1:, traj.t == 0.45]))
    assert (
        res.metrics["J"]
        > run_virtual(sf.load_rig("set-a", ["scenario.duration_s=1.0"])).metrics["J"]
    )
    late = [
        "scenario.duration_s=1.0",
        "bus.faults.delay.kind='fixed'",
        "bus.faults.delay.value_s=0.1",
    ]
    assert run_virtual(sf.load_rig("set-a", late)).safe_stops == 0


# --- pieces ------------------------------------------------------------------------------------


def test_heartbeats_follow_the_node_rule() -> None:
    ticks = 0.0002 + np.arange(1001) * 0.001
    hb = heartbeat_times(ticks, 0.1)
    nxt, want = -np.inf, []
    for t in ticks.tolist():
        if t >= nxt:
            want.append(t)
            nxt = t + 0.1
    np.testing.assert_array_equal(hb, want)


@pytest.mark.parametrize("seed", range(5))
def test_e2e_acceptance_is_the_receivers(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sent = np.arange(3000)
    keep = rng.random(sent.size) > (0.1 + 0.5 * (sent // 500 % 2))  # bursts of heavy loss
    got = sent[keep]
    rx = E2EReceiver(max_age_s=None)
    tx = E2ESender()
    want = []
    for k in sent:
        data = tx.frame(ids.REFERENCE_ID, {"angle_rad": 0.0, "speed_rad_s": 0.0})
        if keep[k]:
            want.append(type(rx.feed(ids.REFERENCE_ID, data, 0.0, 0.0)).__name__ == "Accepted")
    np.testing.assert_array_equal(e2e_accepted(got), want)
