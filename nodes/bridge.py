"""``canflock bridge``: the bus seen as synchronization state, streamed over zenoh.

The bridge listens to every frame of the bus (any bus URL), keeps the latest angle and speed of
every motor (State frames), its control effort (StateAux) and the leader's reference, and at
its own rate (default 100 Hz) computes the position matrix D (eq. 4), the graph-weighted error
E = (A o D) 1 (eq. 5-6) for the rig's topology, the sync errors in the scenario's reading, the
tracking errors, the running J (from the start command) and bus statistics (load, frame rates,
rejected and lost frames, each follower's reference age at use), and publishes them under
``canflock/<rig>/`` (layouts: ``canflock.protocol.telemetry``). It holds the liveliness token
``canflock/<rig>/nodes/bridge`` and answers ``canflock/<rig>/config`` with the scenario.
"""

from __future__ import annotations

import argparse
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from canflock.control.metrics import sync_errors
from canflock.control.topology import graph_error, position_matrix
from canflock.nodes.errors import SetupError
from canflock.nodes.scheduler import LoopStats, loop_line
from canflock.nodes.shell import Process, ZenohSession, run_node, ticks
from canflock.protocol import ids, telemetry
from canflock.protocol.e2e import Accepted, E2EReceiver
from canflock.protocol.ids import FrameKind, NmtCommand
from canflock.protocol.telemetry import Kind
from canflock.rig.rig import Rig
from canflock.sim_bus.timing import frame_bits

if TYPE_CHECKING:
    from canflock.nodes.zsession import Mode

STATS_WINDOW_S = 1.0
CONFIG_ENCODING = "application/toml"  # the scenario that canflock/<rig>/config answers with


@dataclass
class SyncState:
    """The latest view of the rig and what follows from it (pure: no bus, no clock)."""

    rig: Rig
    theta: np.ndarray = field(init=False)
    omega: np.ndarray = field(init=False)
    u: np.ndarray = field(init=False)
    seen: np.ndarray = field(init=False)
    stamp: np.ndarray = field(init=False)
    t0: float | None = None
    J: float = 0.0
    last_compute: float | None = None

    def __post_init__(self) -> None:
        n = self.rig.scenario.n
        self.theta = np.zeros(n + 1)
        self.omega = np.zeros(n + 1)
        self.u = np.zeros(n)
        self.seen = np.zeros(n + 1, dtype=bool)
        self.stamp = np.full(n + 1, math.nan)
        init = self.rig.scenario.initial.state(n)
        self.theta[1:] = init[:, 0]
        self.A = self.rig.scenario.adjacency
        self.reading = self.rig.scenario.metrics.sync_reading
        self.weight = self.rig.scenario.metrics.weight_for(n)

    def update(self, node: int, theta: float, omega: float, when: float) -> None:
        """Node 0 is the leader's reference, 1..n the followers."""
        self.theta[node], self.omega[node] = theta, omega
        self.seen[node] = True
        self.stamp[node] = when

    def compute(self, now: float) -> dict[Kind, np.ndarray]:
        """Every array of the bridge's output at time ``now`` (the running J advances)."""
        th = self.theta
        D = position_matrix(th)
        E_graph = graph_error(self.A, th)
        E = sync_errors(th[:, None], self.reading)[:, 0]
        e = th[0] - th[1:]
        if self.t0 is not None and self.last_compute is not None and now > self.t0:
            dt = now - max(self.last_compute, self.t0)
            if dt > 0:
                self.J += self.weight * float(np.abs(E).sum()) * dt
        self.last_compute = now
        since = now - self.t0 if self.t0 is not None else 0.0
        return {
            Kind.MATRIX: D,
            Kind.GRAPH: E_graph,
            Kind.SYNC: E,
            Kind.TRACKING: e,
            Kind.COST: np.array([self.J, since, self.weight]),
            Kind.LEADER: np.array([th[0], self.omega[0]]),
        }

    def samples(self, now: float) -> list[tuple[str, Kind, np.ndarray]]:
        """(key, kind, array) of every payload of one output tick at ``now``: ``compute(now)``
        under ``telemetry.KEYS``, then each follower's [theta_i, omega_i, u_i, age of its state]
        under ``telemetry.motor_key(i)`` (age NaN until its first state). Bus stats are not
        part of the sync state (``BusStats``)."""
        out = [(telemetry.KEYS[kind], kind, array) for kind, array in self.compute(now).items()]
        for i in range(1, self.rig.scenario.n + 1):
            age = now - self.stamp[i] if self.seen[i] else math.nan
            motor = np.array([self.theta[i], self.omega[i], self.u[i - 1], age])
            out.append((telemetry.motor_key(i), Kind.MOTOR, motor))
        return out


class BusStats:
    """Load, frame rates and reference age over a sliding window."""

    def __init__(self, bitrate: float, n: int) -> None:
        self.bitrate = bitrate
        self.n = n
        self.frames: deque[tuple[float, int, bool]] = deque()  # (time, bits, is_reference)
        self.ref_times: dict[int, float] = {}  # reference counter -> when the bridge saw it
        self.ages: list[deque[float]] = [deque(maxlen=500) for _ in range(n)]
        self.first: float | None = None  # the first frame: the window is shorter until it fills

    def frame(self, when: float, data_len: int, is_fd: bool, is_reference: bool) -> None:
        if self.first is None:
            self.first = when
        self.frames.append((when, frame_bits(data_len, fd=is_fd), is_reference))

    def reference(self, counter: int, when: float) -> None:
        self.ref_times[counter] = when

    def aux(self, follower: int, ref_counter: int, when: float) -> None:
        seen = self.ref_times.get(ref_counter)
        if seen is not None and 0 <= when - seen < 0.5:
            self.ages[follower - 1].append(when - seen)

    def vector(self, now: float, rejected: int, lost: int) -> np.ndarray:
        while self.frames and self.frames[0][0] < now - STATS_WINDOW_S:
            self.frames.popleft()
        bits = sum(b for _, b, _ in self.frames)
        refs = sum(1 for _, _, r in self.frames if r)
        ages = [float(np.median(a)) if a else math.nan for a in self.ages]
        span = STATS_WINDOW_S if self.first is None else min(STATS_WINDOW_S, now - self.first)
        span = max(span, 1e-3)
        return np.array(
            [
                bits / self.bitrate / span,
                len(self.frames) / span,
                rejected,
                lost,
                refs / span,
                *ages,
            ]
        )


class BridgeNode:
    """Bus in, zenoh out (see the module docstring). ``step(now)`` is one output tick."""

    def __init__(self, rig: Rig, bus: can.BusABC, publish: Any, rate_hz: float, now: float) -> None:
        self.name = "bridge"
        self.rig = rig
        self.bus = bus
        self.publish = publish  # publish(key, bytes)
        self.period_s = 1.0 / rate_hz
        self.origin_s = now
        self.done = False
        self.state = SyncState(rig)
        self.receiver = E2EReceiver(max_age_s=None)
        self.stats = BusStats(rig.bus.bitrate, rig.scenario.n)
        self.seq: dict[str, int] = {}
        self.frames = 0
        self.last_frame_s = -math.inf
        self.published = 0
        self.ticks = 0

    def ingest(self, msg: can.Message) -> None:
        """Fold one frame into the state."""
        self.frames += 1
        self.last_frame_s = max(self.last_frame_s, msg.timestamp)
        fid = msg.arbitration_id
        self.stats.frame(msg.timestamp, len(msg.data), msg.is_fd, fid == ids.REFERENCE_ID)
        result = self.receiver.feed_message(msg, msg.timestamp)
        if not isinstance(result, Accepted):
            return
        v = result.value
        kind, node = ids.classify(fid)
        if kind == FrameKind.REFERENCE:
            self.state.update(0, v.angle_rad, v.speed_rad_s, msg.timestamp)
            self.stats.reference(v.counter, msg.timestamp)
        elif kind in (FrameKind.STATE, FrameKind.STATE_FD) and node is not None:
            if node <= self.rig.scenario.n:
                self.state.update(node, v.angle_rad, v.speed_rad_s, msg.timestamp)
                if kind == FrameKind.STATE_FD:
                    self.state.u[node - 1] = v.control_effort
                    self.stats.aux(node, v.ref_counter, msg.timestamp)
        elif kind == FrameKind.STATE_AUX and node is not None and node <= self.rig.scenario.n:
            self.state.u[node - 1] = v.control_effort
            self.stats.aux(node, v.ref_counter, msg.timestamp)
        elif (
            kind == FrameKind.NMT
            and v.command_specifier == NmtCommand.START
            and v.node_id == ids.NMT_ALL
            and self.state.t0 is None
        ):
            self.state.t0 = msg.timestamp

    def drain(self) -> None:
        """Every frame waiting on the bus."""
        while True:
            try:
                msg = self.bus.recv(0.0)
            except can.CanError:
                return
            if msg is None:
                return
            self.ingest(msg)

    def _put(self, key: str, kind: Kind, now: float, array: np.ndarray) -> None:
        seq = self.seq.get(key, 0)
        self.publish(key, telemetry.encode(kind, seq, now, array))
        self.seq[key] = seq + 1
        self.published += 1

    def step(self, now: float) -> None:
        """Read the bus, compute, publish. The samples carry the time of the state they show:
        the tick's time, or the newest frame's when the tick runs late (a stalled bridge
        reads frames past its deadline)."""
        self.drain()
        now = max(now, self.last_frame_s)
        for key, kind, array in self.state.samples(now):
            self._put(key, kind, now, array)
        if self.ticks % 10 == 0:
            self._put(
                telemetry.KEYS[Kind.BUS],
                Kind.BUS,
                now,
                self.stats.vector(now, self.receiver.rejected, self.receiver.lost),
            )
        self.ticks += 1

    def report(self, loop: LoopStats | None) -> str:
        """The summary line: frames in, samples out and the loop's timing."""
        return f"bridge: {self.frames} frames in, {self.published} samples out; {loop_line(loop)}"

    def arrays(self) -> dict[str, np.ndarray]:
        return {}

    def statistics(self, loop: dict[str, Any] | None) -> dict[str, Any]:
        return {
            "name": "bridge",
            "frames_in": self.frames,
            "published": self.published,
            "seq": dict(self.seq),  # per key: samples published (the next sequence number)
            "ticks": self.ticks,
            "J": self.state.J,
            "rejected": {r.value: n for r, n in self.receiver.rejections.items() if n},
            "loop": loop,
        }


def scenario_text(source: str, overrides: list[str]) -> str:
    """The resolved scenario as TOML text (what ``canflock/<rig>/config`` answers)."""
    import tomli_w

    from canflock.rig import scenario_file

    _, data = scenario_file.load_raw(source)
    if overrides:
        data = scenario_file.apply_overrides(data, overrides)
    return tomli_w.dumps(data)


def _publisher(session: Any, rig: str) -> Callable[[str, bytes], None]:
    """``publish(key, data)`` on ``canflock/<rig>/<key>``, one zenoh publisher per key."""
    from canflock.nodes.zsession import rig_key

    publishers: dict[str, Any] = {}

    def publish(key: str, data: bytes) -> None:
        pub = publishers.get(key)
        if pub is None:
            pub = publishers[key] = session.declare_publisher(
                rig_key(rig, key), encoding=telemetry.ENCODING
            )
        pub.put(data)

    return publish


def _build(proc: Process) -> BridgeNode:
    """The bridge of a process: its publishers and the config queryable on its session."""
    from canflock.nodes.zsession import rig_key

    args, session = proc.args, proc.session
    text = scenario_text(args.scenario, args.overrides)
    config = rig_key(args.rig, "config")
    queryable = session.declare_queryable(
        config, lambda q: q.reply(config, text.encode(), encoding=CONFIG_ENCODING)
    )
    proc.on_close = queryable.undeclare
    return BridgeNode(
        proc.rig, proc.bus, _publisher(session, args.rig), args.rate, proc.clock.now()
    )


def main(args: argparse.Namespace) -> int:
    """``canflock bridge``: run until SIGINT or SIGTERM."""
    from canflock.nodes.zsession import rig_key
    from canflock.rig.scenario_file import load_rig

    def check(_rig: Rig) -> None:
        if not 0 < args.rate <= 1000:
            raise SetupError(f"--rate: must be in (0, 1000] Hz (got {args.rate})")
        rig_key(args.rig)

    mode: Mode = "peer" if args.listen else "client"
    return run_node(
        args,
        "bridge",
        _build,
        ticks,
        rig=lambda: load_rig(args.scenario, args.overrides),
        check=check,
        session=ZenohSession(mode, args.connect, args.listen, args.zenoh_config),
        bus_url=args.bus,
    )
