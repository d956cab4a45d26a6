"""``canflock supervise``: the supervisor of ``canflock demo`` as a node of its own.

For rigs whose nodes are started by something else (containers, systemd, a shell per
motor): it joins the bus (retrying until the broker or the interface is there), waits for the
heartbeat of the leader and of every follower of the scenario (and, with ``--wait-for``, for
the zenoh presence of the bridge or the recorder), sends the start command, heartbeats while
the rig runs, watches every node's heartbeat, and sends the stop command at the end
(``--duration`` or SIGINT/SIGTERM). The bus side is ``canflock.nodes.supervisor.Supervisor``,
the same node as in the demo.

Exit codes: 0 the rig ran and every node kept its heartbeat; 1 a node missed the start or went
silent (no heartbeat for ``--silent-after`` seconds) during the run, or the run was interrupted
before it started; 2 a bad scenario or option, or a bus that cannot be opened.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import can

    from canflock.nodes.clock import Clock
    from canflock.nodes.supervisor import Supervisor
    from canflock.rig.rig import Rig

POLL_S = 0.02  # the loop's period: read the bus, heartbeat, check ages
SILENT_PERIODS = 10  # a node is silent after this many heartbeat periods without one
STOP_WAIT_S = 3.0  # after STOP: how long to wait for the nodes' heartbeats to end
STOP_RESEND_S = 1.0  # ... resending STOP this often to the nodes that still beat


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import add_scenario_args
    from canflock.nodes.presence import add_presence_args

    p = sub.add_parser(
        "supervise", help="start, watch and stop a rig whose nodes run elsewhere",
        description="Join the bus, wait for the heartbeat of the leader and of every follower "
        "of the scenario, send the start command, heartbeat and watch every node while the rig "
        "runs (a status line every few seconds), and send the stop command after --duration or "
        "on SIGINT/SIGTERM. Exits 0 when every node started and kept its heartbeat, 1 when a "
        "node missed the start or went silent during the run, 2 on a bad scenario.",
    )  # fmt: skip
    add_scenario_args(p)
    p.add_argument("--bus", help="bus URL (default: the scenario's bus.url)")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop the rig after S seconds (default, or 0: run until SIGINT/SIGTERM)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        metavar="S",
        help="wait at most S seconds for every node (default: the scenario's "
        "network.start_timeout_s)",
    )
    p.add_argument(
        "--silent-after",
        type=float,
        metavar="S",
        help=f"a node without a heartbeat for S seconds is reported silent (default: "
        f"{SILENT_PERIODS} heartbeat periods)",
    )
    p.add_argument(
        "--status-every",
        type=float,
        default=2.0,
        metavar="S",
        help="print a status line every S seconds (default 2)",
    )
    p.add_argument("--log", type=Path, help="write every frame of the bus to this candump file")
    add_presence_args(p)
    p.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="NAME",
        help="also wait for this node's zenoh presence before the start, e.g. bridge or "
        "recorder (repeatable; needs --zenoh)",
    )
    p.set_defaults(func=_run)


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

    started: bool = False
    missed_start: list[str] = field(default_factory=list)
    silent: dict[str, float] = field(default_factory=dict)  # name -> longest silence, s
    ran_s: float = 0.0
    not_stopped: list[str] = field(default_factory=list)  # still beating after STOP
    interrupted: bool = False  # stopped before the start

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
        from canflock.nodes.supervisor import bus_clock

        self.sup.listen(bus_clock(self.sup.bus))
        now = self.clock.now()
        for node, (t, _nmt, _status) in self.sup.seen.items():
            if node in self.config.nodes and self._stamp.get(node) != t:
                self._stamp[node] = t
                self.last[node] = now
        for e in self.sup.emergencies[self._emcy :]:
            name = self.config.nodes.get(e["node"], f"node {e['node']}")
            self.say(f"EMCY from {name}: code 0x{e['code']:04X}, reason {e['reason']}")
        self._emcy = len(self.sup.emergencies)
        return now

    def heartbeat(self, nmt: int) -> None:
        from canflock.nodes.supervisor import bus_clock

        self.sup.heartbeat(bus_clock(self.sup.bus), nmt, 0)

    def missing(self) -> list[str]:
        return [name for node, name in self.config.nodes.items() if node not in self.last]

    def safe_stops(self) -> int:
        from canflock.protocol.ids import MotorStatus

        seen = self.sup.seen
        return sum(
            1 for n in self.config.nodes if n in seen and seen[n][2] == MotorStatus.SAFE_STOP
        )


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
    from canflock.protocol.ids import Command

    out = Outcome()
    watch = _Watch(sup, config, clock, say)
    if _wait_for_nodes(watch, stop, ready, out):
        sup.command(Command.START)
        out.started = True
        _watch_run(watch, stop, out)
    _stop(watch, out)
    return out


def _wait_for_nodes(
    watch: _Watch, stop: Callable[[], bool], ready: Callable[[], bool] | None, out: Outcome
) -> bool:
    """True when every node is up before the start timeout; else the missing ones in out."""
    from canflock.protocol.ids import NmtState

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
    from canflock.protocol.ids import NmtState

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
            if age > config.silent_s:
                out.silent[name] = max(out.silent.get(name, 0.0), age)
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
    from canflock.protocol.ids import Command

    sup, clock = watch.sup, watch.clock
    sup.command(Command.STOP)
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
                sup.command(Command.STOP, n)
            next_resend = now + STOP_RESEND_S
        clock.sleep_until(now + POLL_S)
    out.not_stopped = [watch.config.nodes[n] for n in beating]


class _Signals:
    """SIGINT/SIGTERM: set the flag; while ``interrupt`` also raise KeyboardInterrupt (to leave
    a blocking join at once)."""

    def __init__(self) -> None:
        self.flag = False
        self.interrupt = True

    def __call__(self, _signum: int, _frame: FrameType | None) -> None:
        self.flag = True
        if self.interrupt:
            raise KeyboardInterrupt


def _options(args: argparse.Namespace) -> tuple[Rig, str, SuperviseConfig]:
    """The rig, bus URL and configuration of the arguments, or UsageError."""
    from canflock.cli.common import (
        UsageError,
        check_bus_url,
        check_output_file,
        load_rig,
    )
    from canflock.protocol import ids

    rig = load_rig(args)
    url = args.bus or rig.bus.url
    check_bus_url(url)
    if args.log is not None:
        check_output_file(args.log, "--log")
    for key in ("duration", "start_timeout", "silent_after", "status_every"):
        value = getattr(args, key)
        if value is not None and not (value >= 0 if key == "duration" else value > 0):
            flag = "--" + key.replace("_", "-")
            raise UsageError(f"{flag}: must be {'>= 0' if key == 'duration' else '> 0'}")
    if args.wait_for and not (args.zenoh or args.zenoh_config):
        raise UsageError("--wait-for needs --zenoh ENDPOINT (or --zenoh-config)")
    nodes = {ids.LEADER_NODE: "leader"} | {i: f"motor-{i}" for i in range(1, rig.scenario.n + 1)}
    heartbeat_s = rig.network.heartbeat_ms / 1000
    config = SuperviseConfig(
        nodes=nodes,
        start_timeout_s=args.start_timeout or rig.network.start_timeout_s,
        duration_s=args.duration or None,
        silent_s=args.silent_after or SILENT_PERIODS * heartbeat_s,
        status_every_s=args.status_every,
    )
    return rig, url, config


def _say(line: str) -> None:
    print(f"supervise: {line}", file=sys.stderr, flush=True)


def join_bus(url: str, rig: Rig, log: Path | None, deadline: float) -> can.BusABC:
    """The supervisor's bus, retried until ``deadline`` (monotonic); UsageError after it."""
    from canflock.cli.common import UsageError
    from canflock.nodes import supervisor

    while True:
        try:  # the broker's own log has every frame: without --log, heartbeats and EMCY only
            return supervisor.join_bus(url, rig, None, filtered=log is None)
        except Exception as exc:
            if time.monotonic() >= deadline:
                raise UsageError(f"cannot join the bus {url}: {exc}") from None
            _say(f"no bus {url} yet ({exc}); retrying")


def _run(args: argparse.Namespace) -> int:
    import can

    from canflock.cli.common import UsageError, fail_usage
    from canflock.nodes.clock import WallClock
    from canflock.nodes.presence import Presence
    from canflock.nodes.supervisor import Supervisor, zenoh_alive
    from canflock.nodes.zsession import ZenohSetupError

    try:
        rig, url, config = _options(args)
    except UsageError as exc:
        return fail_usage(exc)
    signals = _Signals()
    signal.signal(signal.SIGINT, signals)
    signal.signal(signal.SIGTERM, signals)
    names = ", ".join(config.nodes.values())
    _say(f"{rig.scenario.name} on {url}: waiting for {names}")
    writer: Any = None
    presence: Presence | None = None
    bus: can.BusABC | None = None
    deadline = time.monotonic() + config.start_timeout_s  # the join counts in the timeout
    try:
        try:
            bus = join_bus(url, rig, args.log, deadline)
            if args.log is not None:
                args.log.parent.mkdir(parents=True, exist_ok=True)
                writer = can.CanutilsLogWriter(args.log, channel=url)
            presence = Presence(args.rig, "supervisor", args.zenoh, args.zenoh_config)
        except KeyboardInterrupt:
            _say("interrupted before the start")
            return 1
        finally:
            signals.interrupt = False
        sup = Supervisor(bus, rig)
        sup.writer = writer

        def ready() -> bool:
            return zenoh_alive(presence.session, args.rig, args.wait_for)

        left = max(0.0, deadline - time.monotonic())
        clock = WallClock(spin_s=0.0)
        out = supervise(
            sup,
            dataclasses.replace(config, start_timeout_s=left),
            clock,
            lambda: signals.flag,
            _say,
            ready if args.wait_for else None,
        )
    except UsageError as exc:
        return fail_usage(exc)
    except (ZenohSetupError, OSError) as exc:
        return fail_usage(UsageError(str(exc)))
    finally:
        if bus is not None:
            with contextlib.suppress(can.CanError):
                bus.shutdown()
        if writer is not None:
            writer.stop()
        if presence is not None:
            presence.close()
    _report(out, config.start_timeout_s)
    return out.exit_code


def _report(out: Outcome, start_timeout_s: float) -> None:
    missing = ", ".join(out.missed_start) or "-"
    if out.interrupted:
        _say(f"interrupted before the start (not up yet: {missing}); STOP sent")
        return
    if not out.started:
        _say(f"missed the start (no heartbeat within {start_timeout_s:g} s): {missing}; STOP sent")
        return
    for name, age in out.silent.items():
        _say(f"{name} went silent during the run (longest gap {age:.1f} s without a heartbeat)")
    if out.not_stopped:
        _say(f"warning: still beating after STOP: {', '.join(out.not_stopped)}")
    verdict = "FAILED: a node went silent" if out.silent else "ok"
    _say(f"ran {out.ran_s:.1f} s, STOP sent: {verdict}")
