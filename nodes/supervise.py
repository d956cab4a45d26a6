"""``canflock supervise``: the loop of a supervisor that starts, watches and stops a rig whose
nodes run elsewhere (containers, systemd, a shell per motor).

``supervise`` waits for the heartbeat of the leader and of every follower (and, with
``--wait-for``, for the zenoh presence of the bridge or the recorder), sends the NMT start
(CiA 301: the supervisor is the rig's NMT master), heartbeats while the rig runs, consumes every
node's heartbeat (a node not heard for ``silent_s``, the consumer time, is silent), and sends
the NMT stop at the end (the duration, or SIGINT/SIGTERM). It runs on an injected clock, so a
test steps it; ``run_supervise`` is the process around it. The bus side is
``canflock.nodes.supervisor``'s ``Supervisor``, the same node as in the demo.

Exit codes of ``canflock supervise``: 0 the rig ran and every node kept its heartbeat; 1 a
node missed the start or went silent (no heartbeat for ``silent_s``) during the run, or the run
was interrupted before it started; 2 a bad scenario or option, or a bus that cannot be opened.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.errors import SetupError
from canflock.protocol.ids import NmtCommand, NmtState
from canflock.sim_bus.capabilities import bus_time

if TYPE_CHECKING:
    import can

    from canflock.nodes.buslog import BusLog, Rotation
    from canflock.nodes.supervisor import Supervisor
    from canflock.rig.rig import Rig

POLL_S = 0.02  # the loop's period: read the bus, heartbeat, check ages
SILENT_PERIODS = 10  # a node is silent after this many heartbeat periods without one
STOP_WAIT_S = 3.0  # after STOP: how long to wait for the nodes' heartbeats to end
STOP_RESEND_S = 1.0  # ... resending STOP this often to the nodes that still beat


@dataclass(frozen=True)
class SuperviseConfig:
    """What ``supervise`` watches: the CAN nodes by id, and its times in seconds.

    duration_s None: run until ``stop()``."""

    nodes: Mapping[int, str]
    start_timeout_s: float
    duration_s: float | None
    silent_s: float
    status_every_s: float = 2.0


@dataclass
class Outcome:
    """What ``supervise`` saw."""

    silent_s: float = math.inf  # a longer gap makes a node silent (SuperviseConfig.silent_s)
    started: bool = False
    missed_start: list[str] = field(default_factory=list)
    gaps: dict[str, float] = field(default_factory=dict)  # name -> longest heartbeat gap, s
    ran_s: float = 0.0
    not_stopped: list[str] = field(default_factory=list)  # still beating after STOP
    interrupted: bool = False  # stopped before the start

    @property
    def silent(self) -> dict[str, float]:
        """name -> longest silence (s) of the nodes whose gap was longer than ``silent_s``."""
        return {name: gap for name, gap in self.gaps.items() if gap > self.silent_s}

    @property
    def exit_code(self) -> int:
        return 0 if self.started and not self.silent else 1


class _Watch:
    """The supervisor's view of the rig: the latest heartbeat of every node on its clock."""

    def __init__(
        self, sup: Supervisor, config: SuperviseConfig, clock: Clock, say: Callable[[str], None]
    ) -> None:
        self.sup, self.config, self.clock, self.say = sup, config, clock, say
        self.last: dict[int, float] = {}  # node -> clock time its latest heartbeat was read
        self._stamp: dict[int, float] = {}
        self._emcy = 0

    def poll(self) -> float:
        """Read the bus; the clock's time."""
        self.sup.listen(bus_time(self.sup.bus))
        now = self.clock.now()
        for node, (t, _nmt) in self.sup.seen.items():
            if node in self.config.nodes and self._stamp.get(node) != t:
                self._stamp[node] = t
                self.last[node] = now
        for e in self.sup.emergencies.since(self._emcy):
            name = self.config.nodes.get(e["node"], f"node {e['node']}")
            self.say(f"EMCY from {name}: code 0x{e['code']:04X}, reason {e['reason']}")
        self._emcy = len(self.sup.emergencies)
        return now

    def heartbeat(self, nmt: int) -> None:
        self.sup.heartbeat(bus_time(self.sup.bus), nmt)

    def missing(self) -> list[str]:
        return [name for node, name in self.config.nodes.items() if node not in self.last]

    def safe_stops(self) -> int:
        return self.sup.errors(list(self.config.nodes))


def supervise(
    sup: Supervisor,
    config: SuperviseConfig,
    clock: Clock,
    stop: Callable[[], bool],
    say: Callable[[str], None],
    ready: Callable[[], bool] | None = None,
) -> Outcome:
    """Wait for every node, START, watch, STOP (see the module docstring).

    ``say(line)`` receives the progress and status lines; ``ready()`` (zenoh presence of
    other nodes) must hold too before the start. The nodes are sent STOP in every case, so
    none of them waits for a start that will not come."""
    out = Outcome(silent_s=config.silent_s)
    watch = _Watch(sup, config, clock, say)
    if _wait_for_nodes(watch, stop, ready, out):
        sup.nmt(NmtCommand.START)
        out.started = True
        _watch_run(watch, stop, out)
    _stop(watch, out)
    return out


def _wait_for_nodes(
    watch: _Watch, stop: Callable[[], bool], ready: Callable[[], bool] | None, out: Outcome
) -> bool:
    """True when every node is up before the start timeout; else the missing ones in out."""
    config, clock, total = watch.config, watch.clock, len(watch.config.nodes)
    t0 = clock.now()
    shown: tuple[list[str], bool] | None = None
    next_show = next_ready = t0
    others = ready is None
    while True:
        now = watch.poll()
        missing = watch.missing()
        if not others and ready is not None and now >= next_ready:
            others = ready()
            next_ready = now + 0.5
        if not missing and others:
            watch.say(f"all {total} nodes up after {now - t0:.1f} s: START")
            return True
        if stop() or now - t0 >= config.start_timeout_s:
            out.missed_start = missing + ([] if others else ["zenoh presence (--wait-for)"])
            out.interrupted = stop()
            return False
        if (missing, others) != shown or now >= next_show:
            watch.say(
                f"waiting: {total - len(missing)}/{total} nodes up"
                + (f", missing {', '.join(missing)}" if missing else "")
                + ("" if others else ", zenoh presence not yet")
            )
            shown, next_show = (missing, others), now + config.status_every_s
        watch.heartbeat(NmtState.PRE_OPERATIONAL)
        clock.sleep_until(now + POLL_S)


def _watch_run(watch: _Watch, stop: Callable[[], bool], out: Outcome) -> None:
    """Heartbeat and watch every node until the duration is over or ``stop()``."""
    config, clock, total = watch.config, watch.clock, len(watch.config.nodes)
    t_start = clock.now()
    silent: set[int] = set()
    next_show = t_start + config.status_every_s
    while True:
        now = watch.poll()
        elapsed = now - t_start
        if stop() or (config.duration_s is not None and elapsed >= config.duration_s):
            out.ran_s = elapsed
            return
        watch.heartbeat(NmtState.OPERATIONAL)
        for node, name in config.nodes.items():
            age = now - watch.last[node]
            out.gaps[name] = max(out.gaps.get(name, 0.0), age)
            if age > config.silent_s:
                if node not in silent:
                    silent.add(node)
                    watch.say(f"{name} went silent: no heartbeat for {age:.1f} s")
            elif node in silent:
                silent.discard(node)
                watch.say(f"{name} is back")
        if now >= next_show:
            of = f"/{config.duration_s:g}" if config.duration_s is not None else ""
            dead = ", ".join(config.nodes[n] for n in sorted(silent))
            watch.say(
                f"running {elapsed:.1f}{of} s | nodes {total - len(silent)}/{total} beating"
                + (f" (silent: {dead})" if dead else "")
                + f" | safe stop {watch.safe_stops()} | EMCY {len(watch.sup.emergencies)}"
                + f" | frames seen {watch.sup.received}"
            )
            next_show = now + config.status_every_s
        clock.sleep_until(now + POLL_S)


def _stop(watch: _Watch, out: Outcome) -> None:
    """Send STOP; wait until the nodes' heartbeats end, resending it to those still beating."""
    sup, clock = watch.sup, watch.clock
    sup.nmt(NmtCommand.STOP)
    t_stop = clock.now()
    quiet_s = 3 * sup.heartbeat_s
    next_resend = t_stop + STOP_RESEND_S
    while True:
        now = watch.poll()
        beating = [n for n, t in watch.last.items() if now - t <= quiet_s]
        if not beating or now - t_stop >= STOP_WAIT_S:
            break
        if now >= next_resend:
            for n in beating:
                sup.nmt(NmtCommand.STOP, n)
            next_resend = now + STOP_RESEND_S
        clock.sleep_until(now + POLL_S)
    out.not_stopped = [watch.config.nodes[n] for n in beating]


@dataclass(frozen=True)
class SuperviseProcess:
    """Where ``canflock supervise`` runs: its bus, its log (rotated by ``log_rotate``, None:
    never), its zenoh presence."""

    url: str
    log: Path | None = None
    rig_name: str = "canflock"
    zenoh: Sequence[str] = ()
    zenoh_config: str | None = None
    wait_for: Sequence[str] = ()
    log_rotate: Rotation | None = None


def run_supervise(
    rig: Rig,
    config: SuperviseConfig,
    where: SuperviseProcess,
    say: Callable[[str], None],
    clock: Clock | None = None,
) -> Outcome | None:
    """The supervisor as a process: join the bus (trying again until the start timeout),
    announce itself on zenoh, ``supervise`` until the duration or SIGINT/SIGTERM. None when
    interrupted before it joined; SetupError for a bus or zenoh that cannot be opened."""
    import can

    from canflock.nodes.presence import Presence
    from canflock.nodes.stop import Stop
    from canflock.nodes.supervisor import Supervisor, zenoh_alive
    from canflock.nodes.zsession import ZenohSetupError

    clock = clock or WallClock(spin_s=0.0)
    stop = Stop().install()
    t0 = clock.now()  # joining the bus counts in the start timeout
    bus: can.BusABC | None = None
    writer: BusLog | None = None
    presence: Presence | None = None
    try:
        try:
            with stop.interruptible():
                bus = _join(where, rig, config.start_timeout_s, say, clock)
                writer = _writer(where)
                presence = Presence(
                    where.rig_name, "supervisor", list(where.zenoh), where.zenoh_config
                )
        except KeyboardInterrupt:
            say("interrupted before the start")
            return None
        except (ZenohSetupError, OSError) as exc:
            raise SetupError(str(exc)) from None
        sup = Supervisor(bus, rig)
        sup.writer = writer
        session = presence.session

        def ready() -> bool:
            return zenoh_alive(session, where.rig_name, where.wait_for)

        left = max(0.0, config.start_timeout_s - (clock.now() - t0))
        cfg = SuperviseConfig(config.nodes, left, config.duration_s, config.silent_s,
                              config.status_every_s)  # fmt: skip
        return supervise(sup, cfg, clock, stop, say, ready if where.wait_for else None)
    finally:
        if bus is not None:
            with contextlib.suppress(can.CanError):
                bus.shutdown()
        if writer is not None:
            writer.stop()
        if presence is not None:
            presence.close()


def _join(
    where: SuperviseProcess, rig: Rig, timeout_s: float, say: Callable[[str], None], clock: Clock
) -> can.BusABC:
    """The supervisor's bus; without a log of its own, heartbeats and EMCY only (the broker's
    log has every frame)."""
    from canflock.nodes.supervisor import join_bus

    try:
        return join_bus(where.url, rig, filtered=where.log is None, clock=clock,
                        timeout_s=timeout_s, say=say)  # fmt: skip
    except Exception as exc:
        raise SetupError(f"cannot join the bus {where.url}: {exc}") from None


def _writer(where: SuperviseProcess) -> BusLog | None:
    """The bus log (any format by its suffix, ``canflock.nodes.buslog``) with the bus's name
    in its channel column."""
    from canflock.nodes.buslog import NEVER, BusLog, BusLogError
    from canflock.sim_bus.url import parse_url

    if where.log is None:
        return None
    where.log.parent.mkdir(parents=True, exist_ok=True)
    try:
        return BusLog(
            where.log, parse_url(where.url).segment, who="canflock supervise",
            rotate=where.log_rotate or NEVER,
        )  # fmt: skip
    except BusLogError as exc:
        raise SetupError(f"--log: {exc}") from None
