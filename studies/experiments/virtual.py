"""The ``virtual`` mode of ``canflock experiment``: the network's effect on synchronization,
in virtual time, at the speed of the lockstep simulator.

A rig on a bus in three steps, each in its own layer:

1. ``rig_traffic``: the rig's periodic frames as the node classes send them once started
   (``canflock.nodes.leader``, ``canflock.nodes.motor``): the leader's Reference every
   reference period from t = 0; follower i's State (StateFD for the fd layout) and StateAux at
   its ticks k dt + phase_i (stagger: phase_i = i/(n+1) dt) every state_divider /
   aux_divider periods; every node's heartbeat; the supervisor on the segment as a silent
   receiver. ``frame_schedule`` (``canflock.sim_bus.schedule``) runs them through one
   ``BusModel`` with the rig's bus configuration and faults.
2. ``network_views``: what each follower knows at each tick, from the deliveries its
   acceptance filter and its E2E receiver let through (counter gaps beyond max_delta, stale
   frames): the latest reference, extrapolated by its age (theta_r + omega_r max(0, age)) while
   the age is within network.extrapolate_s, else the safe stop; the tick of each neighbour's
   latest state. Values as the frames carry them (the DBC's scales).
3. ``simulate_network`` (``canflock.control.netsim``): the compiled network kernel.

With the same rig and faults this is the node classes stepped in lockstep on a
``VirtualSegment``, sample for sample (tests/studies/test_netsim.py): the same frames in the same
order through the same model and random draws, the same E2E decisions, the same numerics. The
motors' emergency frames (safe stop entered or left) depend on the run; ``rig_schedule`` finds
them by rerunning the schedule until they settle. Where this differs from a demo run:

- the start is ideal: every node starts at t = 0 (in a demo the supervisor's START frame
  reaches the nodes between their ticks, and each runs its first tick off its grid);
- periods are never missed in virtual time, so network.drive_hold_periods never applies;
- the leader must be ideal (f(t)): a motor leader's frames depend on its own plant, run those
  rigs in the realtime mode.

A motor measures a reference's age from its receipt (the Reference frame carries no send
time): a constant delay, however long, is never detected and never causes a safe stop; gaps
in the stream of references (losses, jitter, a babbling node, the leader's bus-off) do.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from canflock.control.law import listen_graph
from canflock.control.netsim import (
    MODE_SAFE_STOP,
    MODE_TRACKING,
    MODE_WAITING,
    NetworkRun,
    NetworkViews,
    WireGrid,
    simulate_network,
)
from canflock.protocol import ids
from canflock.protocol.codec import SignalSpec, codec
from canflock.protocol.e2e import E2EReceiver
from canflock.rig.rig import Network, Rig
from canflock.sim_bus.config import BusConfig
from canflock.sim_bus.schedule import Schedule, Stream, frame_schedule
from canflock.studies.experiments.point import PointResult

SUPERVISOR = "supervisor"


@functools.cache
def motor_max_delta() -> int:
    """The counter step a motor's E2E receiver accepts (the receiver's default)."""
    return E2EReceiver().max_delta


def motor_name(i: int) -> str:
    return f"motor-{i}"


def node_names(n: int) -> list[str]:
    """The nodes of a rig on the segment, in the order they step at a common instant (the
    order of ``tests/nodes/test_nodes_lockstep.Rig4``): leader, motors, supervisor."""
    return ["leader", *(motor_name(i) for i in range(1, n + 1)), SUPERVISOR]


def phases(n: int, dt: float, stagger: bool) -> np.ndarray:
    """phase_i of followers 1..n, computed as ``MotorNode`` does."""
    return np.array([i / (n + 1) * dt if stagger else 0.0 for i in range(1, n + 1)])


def tick_times(phase_s: float, dt: float, K: int) -> np.ndarray:
    """phase + k dt, k = 0..K: the deadlines ``Lockstep`` steps a motor at (origin + k period)."""
    return phase_s + np.arange(K + 1) * dt


def heartbeat_times(ticks: np.ndarray, period_s: float) -> np.ndarray:
    """The ticks at which ``NodeBase.heartbeat`` sends: the first one, then the first tick at or
    after the previous heartbeat + period (now >= next, next = now + period)."""
    out: list[float] = []
    k = 0
    while k < ticks.size:
        t = float(ticks[k])
        out.append(t)
        k = int(np.searchsorted(ticks, t + period_s, side="left"))
    return np.array(out)


def _state_id(net: Network, j: int) -> int:
    return ids.state_fd_id(j) if net.layout == "fd" else ids.state_id(j)


@dataclass(frozen=True, eq=False)
class Traffic:
    """The periodic frames of a rig: nodes in step order, streams, the run's last instant, and
    each follower's ticks and state ticks (the tick of each State instance)."""

    nodes: tuple[str, ...]
    streams: tuple[Stream, ...]
    until_s: float
    leader_ticks: np.ndarray
    ticks: tuple[np.ndarray, ...]
    state_ticks: tuple[np.ndarray, ...]

    def with_emergencies(self, emcy: tuple[np.ndarray, ...]) -> Traffic:
        """The traffic plus follower i's emergency frames at the tick indices emcy[i - 1]
        (sent before the tick's State, as ``MotorNode.step`` does)."""
        streams: list[Stream] = []
        c = codec()
        for st in self.streams:
            if st.name.startswith("state-"):
                i = int(st.name.removeprefix("state-"))
                if emcy[i - 1].size:
                    fid = ids.emcy_id(i)
                    times = self.ticks[i - 1][emcy[i - 1]]
                    streams.append(Stream(f"emcy-{i}", st.node, fid, c.by_id(fid).length, times))
            streams.append(st)
        return dataclasses.replace(self, streams=tuple(streams))


def rig_traffic(network: Network, n: int, dt: float, K: int, reference_hz: float) -> Traffic:
    """The frames the leader and n motors send over K control periods (module docstring)."""
    c = codec()
    hb_s = network.heartbeat_ms / 1000.0
    phase = phases(n, dt, network.stagger)
    ticks = tuple(tick_times(float(phase[i]), dt, K) for i in range(n))
    until = max(float(t[-1]) for t in ticks)
    period = 1.0 / reference_hz
    leader_ticks = np.arange(math.floor(until / period) + 2) * period
    leader_ticks = leader_ticks[leader_ticks <= until]

    def stream(name: str, node: str, frame_id: int, times: np.ndarray, track: bool) -> Stream:
        m = c.by_id(frame_id)
        return Stream(name, node, frame_id, m.length, times, fd=m.is_fd, track=track)

    streams = [
        stream("reference", "leader", ids.REFERENCE_ID, leader_ticks, True),
        stream(
            "heartbeat-leader",
            "leader",
            ids.heartbeat_id(ids.LEADER_NODE),
            heartbeat_times(leader_ticks, hb_s),
            False,
        ),
    ]
    state_ticks = []
    for i in range(1, n + 1):
        t = ticks[i - 1]
        k = np.arange(K + 1)
        every = k if network.layout == "fd" else k[k % network.state_divider == 0]
        state_ticks.append(every)
        streams.append(stream(f"state-{i}", motor_name(i), _state_id(network, i), t[every], True))
        if network.layout != "fd":
            aux = t[k % network.aux_divider == 0]
            streams.append(stream(f"aux-{i}", motor_name(i), ids.aux_id(i), aux, False))
        streams.append(
            stream(
                f"heartbeat-{i}",
                motor_name(i),
                ids.heartbeat_id(i),
                heartbeat_times(t, hb_s),
                False,
            )
        )
    return Traffic(
        nodes=tuple(node_names(n)),
        streams=tuple(streams),
        until_s=until,
        leader_ticks=leader_ticks,
        ticks=ticks,
        state_ticks=tuple(state_ticks),
    )


EMERGENCY_PASSES = 4


@functools.lru_cache(maxsize=4)
def _cached_schedule(
    network: Network, bus: BusConfig, n: int, dt: float, K: int, reference_hz: float
) -> tuple[Traffic, Schedule, bool]:
    """(traffic, schedule, consistent): see ``rig_schedule``."""
    base = rig_traffic(network, n, dt, K, reference_hz)
    receivers = [motor_name(i) for i in range(1, n + 1)]
    emcy: tuple[np.ndarray, ...] = tuple(np.empty(0, dtype=np.int64) for _ in range(n))
    consistent = False
    for _ in range(EMERGENCY_PASSES):
        traffic = base.with_emergencies(emcy)
        sched = frame_schedule(bus, traffic.nodes, traffic.streams, receivers, traffic.until_s)
        found = tuple(emergency_ticks(reference_modes(network, traffic, sched)))
        consistent = all(np.array_equal(a, b) for a, b in zip(found, emcy, strict=True))
        if consistent:
            break
        emcy = found
    for d in sched.streams.values():  # shared between calls: nobody may change them
        for a in (d.release_s, d.start_s, d.end_s, d.lost, d.deliver_s):
            a.setflags(write=False)
    return traffic, sched, consistent


def rig_schedule(rig: Rig) -> tuple[Traffic, Schedule, bool]:
    """The rig's traffic, its schedule on the rig's bus, and whether they are consistent.

    The motors' emergency frames (safe stop entered or left) depend on when references
    arrive, which depends on the bus, which they load: the schedule is rerun with the
    emergencies it implies until they no longer change (at most EMERGENCY_PASSES runs; a
    run without safe stops needs one). ``consistent`` is False if that did not settle.

    The schedule depends on the bus, the network settings and the shape of the run (followers,
    control period, duration), not on the controller, the plants or the reference: the last
    few are kept, so that the points of a sweep over controllers share one bus run.
    """
    s = rig.scenario
    return _cached_schedule(rig.network, rig.bus, s.n, s.dt, s.steps, rig.reference_hz)


# --- what each follower knows ----------------------------------------------------------------


def _grid(spec: SignalSpec) -> WireGrid:
    return WireGrid(spec.scale, spec.lo, spec.hi, spec.raw_min, spec.raw_max)


def _grids(frame_id: int) -> tuple[WireGrid, WireGrid]:
    m = codec().by_id(frame_id)
    by = {sig.name: sig for sig in m.signals}
    return _grid(by["angle_rad"]), _grid(by["speed_rad_s"])


def e2e_accepted(received: np.ndarray, max_delta: int | None = None) -> np.ndarray:
    """Which of the received instances (indices in send order, increasing; the E2E counter is
    the index mod 256) an ``E2EReceiver`` accepts: a counter step of 0, or beyond max_delta
    (default: the motors'), is rejected; after such a gap the frame that follows the rejected
    one by 1 resyncs."""
    if max_delta is None:
        max_delta = motor_max_delta()
    ok = np.ones(received.size, dtype=bool)
    if received.size < 2:
        return ok
    c = received & 255
    step = np.diff(c) & 255
    bad = (step == 0) | (step > max_delta)
    if not bad.any():
        return ok
    first = int(np.argmax(bad)) + 1
    last, cand = int(c[first - 1]), -1
    for m in range(first, received.size):
        x = int(c[m])
        lost = ((x - last) & 255) - 1
        if lost < 0 or (lost >= max_delta and (cand < 0 or x != (cand + 1) & 255)):
            ok[m] = False
            if lost >= 0:
                cand = x
            continue
        last, cand = x, -1
    return ok


@dataclass(frozen=True, eq=False)
class Received:
    """The instances of one stream a follower accepted: instance index and delivery time,
    in delivery order, and how many it rejected (E2E)."""

    index: np.ndarray
    deliver_s: np.ndarray
    rejected: int


def received(deliver_s: np.ndarray, ticks: np.ndarray, max_age_s: float) -> Received:
    """What a motor polling at ``ticks`` accepts of a stream delivered at ``deliver_s`` (NaN:
    not delivered): frames are polled at the first tick at or after delivery; the E2E receiver
    rejects a stale one (|poll - delivery| > max_age_s) and counter gaps (``e2e_accepted``)."""
    idx = np.flatnonzero(np.isfinite(deliver_s) & (deliver_s <= ticks[-1]))
    d = deliver_s[idx]
    poll = ticks[np.searchsorted(ticks, d, side="left")]
    fresh = np.abs(poll - d) <= max_age_s
    idx, d = idx[fresh], d[fresh]
    ok = e2e_accepted(idx)
    return Received(idx[ok], d[ok], int(np.count_nonzero(~fresh) + np.count_nonzero(~ok)))


def latest(rx: Received, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position in rx, -1 if none; True where there is one) of the latest accepted instance
    delivered by each tick (a frame delivered at the tick instant is seen)."""
    pos = np.searchsorted(rx.deliver_s, ticks, side="right") - 1
    return pos, pos >= 0


def max_age_s(network: Network) -> float:
    """The largest frame age a motor's E2E receiver accepts (``MotorNode``)."""
    return max(0.05, network.extrapolate_s)


@dataclass(frozen=True, eq=False)
class ReferenceView:
    """A follower's reference at each tick: ``has`` one, the position in ``rx`` of the latest
    (where has), its age since receipt (where has) and the mode (MODE_*)."""

    rx: Received
    has: np.ndarray
    pos: np.ndarray
    age: np.ndarray
    mode: np.ndarray


def reference_view(network: Network, deliver_s: np.ndarray, ticks: np.ndarray) -> ReferenceView:
    """The reference a follower polling at ``ticks`` uses (deliveries to it: ``deliver_s``)."""
    rx = received(deliver_s, ticks, max_age_s(network))
    pos, has = latest(rx, ticks)
    pos = pos[has]
    age = ticks[has] - rx.deliver_s[pos]
    mode = np.full(ticks.size, MODE_WAITING, dtype=np.int64)
    mode[has] = np.where(age <= network.extrapolate_s, MODE_TRACKING, MODE_SAFE_STOP)
    return ReferenceView(rx, has, pos, age, mode)


def reference_modes(network: Network, traffic: Traffic, sched: Schedule) -> list[np.ndarray]:
    """The mode of every follower at each of its ticks."""
    ref = sched.streams["reference"]
    return [
        reference_view(network, ref.deliver_s[sched.row(motor_name(i))], ticks).mode
        for i, ticks in enumerate(traffic.ticks, start=1)
    ]


def emergency_ticks(modes: list[np.ndarray]) -> list[np.ndarray]:
    """The ticks at which each follower sends an emergency frame: entering the safe stop and
    leaving it (``MotorNode._set_status``)."""
    out = []
    for mode in modes:
        stop = mode == MODE_SAFE_STOP
        change = np.flatnonzero(stop[1:] != stop[:-1]) + 1
        out.append(np.concatenate((np.flatnonzero(stop[:1]), change)).astype(np.int64))
    return out


@dataclass(frozen=True, eq=False)
class ViewsResult:
    """The views and what building them found, per follower (1..n): the references it
    accepted, their latency (delivery - release, s) and the frames its E2E receiver rejected."""

    views: NetworkViews
    references: dict[int, Received]
    latency_s: dict[int, np.ndarray]
    rejected: dict[int, int]


def network_views(rig: Rig, traffic: Traffic, sched: Schedule) -> ViewsResult:
    """What every follower knows at each of its ticks (module docstring, step 2)."""
    s = rig.scenario
    net = rig.network
    n, K = s.n, s.steps
    ref_angle, ref_speed = _grids(ids.REFERENCE_ID)
    xd, vd, _ = s.reference.evaluate(traffic.leader_ticks)
    ref_theta, ref_omega = ref_angle.apply(xd), ref_speed.apply(vd)
    adj = listen_graph(s.controller, s.adjacency)
    ref = sched.streams["reference"]
    mode = np.empty((n, K + 1), dtype=np.int64)
    theta0 = np.full((n, K + 1), np.nan)
    omega0 = np.full((n, K + 1), np.nan)
    nbr = np.full((n, n, K + 1), -1, dtype=np.int64)
    references: dict[int, Received] = {}
    latency: dict[int, np.ndarray] = {}
    rejected: dict[int, int] = {}
    for i in range(1, n + 1):
        ticks = traffic.ticks[i - 1]
        row = sched.row(motor_name(i))
        rv = reference_view(net, ref.deliver_s[row], ticks)
        references[i] = rv.rx
        latency[i] = rv.rx.deliver_s - ref.release_s[rv.rx.index]
        rejected[i] = rv.rx.rejected
        j = rv.rx.index[rv.pos]
        th, om = ref_theta[j], ref_omega[j]
        theta0[i - 1, rv.has] = th + om * np.maximum(0.0, rv.age)
        omega0[i - 1, rv.has] = om
        mode[i - 1] = rv.mode
        for jn in range(1, n + 1):
            if jn == i or adj[i, jn] == 0.0:
                continue
            st = sched.streams[f"state-{jn}"]
            rxs = received(st.deliver_s[row], ticks, max_age_s(net))
            rejected[i] += rxs.rejected
            pos, has = latest(rxs, ticks)
            nbr[i - 1, jn - 1, has] = traffic.state_ticks[jn - 1][rxs.index[pos[has]]]
    angle, speed = _grids(_state_id(net, 1))
    views = NetworkViews(
        phase_s=phases(n, s.dt, net.stagger),
        mode=mode,
        theta0=theta0,
        omega0=omega0,
        nbr_tick=nbr,
        angle=angle,
        speed=speed,
    )
    return ViewsResult(views, references, latency, rejected)


# --- one point -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class VirtualRun:
    """A rig run in virtual time: its traffic, schedule, views and the network run."""

    rig: Rig
    traffic: Traffic
    schedule: Schedule
    consistent: bool
    views: ViewsResult
    run: NetworkRun


def with_seed(rig: Rig, seed: int | None) -> Rig:
    """The rig with bus.faults.seed replaced (None: unchanged; scenario.seed is kept)."""
    if seed is None:
        return rig
    faults = dataclasses.replace(rig.bus.faults, seed=seed)
    return dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, faults=faults))


def simulate_virtual(rig: Rig) -> VirtualRun:
    """Run a rig in virtual time (module docstring); ValueError for a motor leader."""
    if rig.leader.kind != "ideal":
        raise ValueError(
            f"the virtual mode needs an ideal leader (leader.kind = {rig.leader.kind!r}): a "
            "motor leader's frames depend on its own plant; use the realtime mode"
        )
    if rig.network.gateway_hop:
        raise ValueError(
            "network.gateway_hop runs real gateway processes over zenoh, which the virtual "
            "mode does not model: use the realtime mode"
        )
    traffic, sched, consistent = rig_schedule(rig)
    views = network_views(rig, traffic, sched)
    run = simulate_network(rig.scenario, views.views, rig.network.stop_gain)
    return VirtualRun(rig, traffic, sched, consistent, views, run)


def run_virtual(rig: Rig, seed: int | None = None) -> PointResult:
    """One point of a sweep in the virtual mode (``canflock.studies.experiments.point``).

    seed: replaces bus.faults.seed if given. metrics: the scenario's metrics on the trajectory
    (on the common grid, as a demo run is scored); reference_latency_s: per follower, delivery
    - release of every reference it accepted; bus_load, frames_lost: the bus model's;
    frames_rejected: E2E rejections of all followers; safe_stops: transitions into the safe
    stop, all followers.
    """
    vr = simulate_virtual(with_seed(rig, seed))
    st = vr.schedule.stats
    stops = vr.run.safe_stops()
    return PointResult(
        mode="virtual",
        metrics=vr.run.trajectory.summary().as_dict(),
        reference_latency_s=vr.views.latency_s,
        loop_lateness_s=None,
        bus_load=st.load,
        frames_lost=st.lost_frames,
        frames_rejected=sum(vr.views.rejected.values()),
        safe_stops=int(stops.sum()),
        trajectory=vr.run.trajectory,
        extra={
            "bus": dataclasses.asdict(st),
            "safe_stops_by_follower": {i + 1: int(v) for i, v in enumerate(stops)},
            "rejected_by_follower": dict(vr.views.rejected),
            "emergencies_consistent": vr.consistent,
        },
    )
