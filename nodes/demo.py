"""``canflock demo``: start, watch and stop the whole rig, each node its own OS process.

1. Writes the resolved scenario into the run folder (``scenario.toml``) so every process reads
   the same rig.
2. Starts the simulated bus broker (default; it logs the whole bus in candump format) or uses
   the given bus URL (SocketCAN: the supervisor logs the bus itself).
3. Starts the leader and every motor (``canflock.nodes.launch``: forked from a fork server
   that imported the nodes' modules once, or each a new interpreter), joins the bus itself
   (as the ``Supervisor`` node), and waits for every node's heartbeat before it sends the
   start command.
4. Runs for the duration or until Ctrl-C/SIGTERM with a live status line; a node that dies
   is reported by name.
5. Sends the stop command, lets every node write its statistics, stops what is still running,
   and summarizes the run (J and convergence against the lockstep simulator, reference latency
   per follower, loop lateness, frames lost and rejected, bus load).

``run_demo`` waits on an injected clock (``canflock.nodes.clock``); ``RunHooks`` let the fault
campaign act on the running rig.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import can
import tomli_w

from canflock.nodes import runfolder
from canflock.nodes.buslog import (
    DEFAULT_BUS_LOG,
    NEVER,
    BusLog,
    Rotation,
    log_format,
    long_run_rotation,
)
from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.launch import Launcher, Mode, NodeProcess
from canflock.nodes.retention import DEFAULT as DEFAULT_RETENTION
from canflock.nodes.retention import ROTATE_S, Keeper, Retention
from canflock.nodes.samples import PART_ROWS
from canflock.nodes.supervisor import Supervisor, join_bus, zenoh_alive
from canflock.protocol import ids
from canflock.protocol.ids import NmtCommand, NmtState
from canflock.recording.parts import recorded
from canflock.rig.rig import Rig
from canflock.sim_bus.capabilities import bus_time
from canflock.sim_bus.url import parse_url

START_POLL_S = 0.05  # the start-up loop: heartbeats and presence
RUN_POLL_S = 0.02  # the run loop: heartbeats, EMCY, hooks, status
STOP_WAIT_S = 5.0  # after STOP: how long the nodes have to exit on their own
#: the services in the order they are stopped: the bridge before the recorder (which gets the
#: bridge's last samples); the gateways before the brokers they are joined to
STOP_ORDER = ("bridge", "recorder", "gateway-a", "gateway-b", "broker", "broker-b", "zenoh-router")


@dataclass
class Child:
    """A node process."""

    name: str
    node_id: int
    proc: NodeProcess
    log: IO[bytes]
    argv: list[str] = field(default_factory=list)
    heartbeat_seen: float | None = None
    exit_code: int | None = None
    expected_exit: bool = False


@dataclass
class DemoResult:
    """What ``run_demo`` returns."""

    exit_code: int
    run: Path
    summary: dict[str, Any] | None
    dead: dict[str, str] = field(default_factory=dict)
    missed_start: list[str] = field(default_factory=list)
    emcy: list[dict[str, Any]] = field(default_factory=list)  # the newest EMCY_KEPT
    emcy_total: int = 0  # every EMCY seen
    warnings: list[str] = field(default_factory=list)  # what went wrong beside the run
    picture: str | None = None  # how demo.png was made (canflock.recording.snapshot)


class RunHooks(Protocol):
    """Called by ``run_demo`` while the rig runs (the fault campaign injects through it)."""

    def started(self, ctx: RunContext) -> None: ...  # right after the start command

    def tick(self, ctx: RunContext) -> None: ...  # every pass of the run loop (~50 Hz)

    def stopping(self, ctx: RunContext) -> None: ...  # right after the stop command


@dataclass
class RunContext:
    """The running rig as ``RunHooks`` see it."""

    sup: Supervisor
    children: list[Child]
    services: Services
    run: Path
    rig: Rig
    tag: str  # the rig's zenoh name
    url: str  # the bus
    logs: Path
    t_start: float  # the demo's clock at the start command

    def now(self) -> float:
        """The bus clock."""
        return bus_time(self.sup.bus)

    def pid(self, name: str) -> int:
        """The process id of node or service ``name`` (KeyError if there is none)."""
        for c in self.children:
            if c.name == name:
                return c.proc.pid
        return self.services.procs[name][0].pid

    def restart(self, name: str) -> None:
        """Start node or service ``name`` again (it must have ended); its log goes on."""
        for c in self.children:
            if c.name == name:
                if c.proc.poll() is None:
                    raise RuntimeError(f"{name} is still running")
                c.proc = self.services.launcher.start(c.argv, c.log)
                c.exit_code = None
                return
        self.services.restart(name, self.logs)


def write_scenario(run: Path, data: dict[str, Any]) -> Path:
    """The resolved scenario every process of the run reads: run/scenario.toml."""
    path = run / "scenario.toml"
    with path.open("wb") as fh:
        tomli_w.dump(data, fh)
    return path


@dataclass
class Services:
    """The processes that are not CAN nodes: zenoh router, bus broker, bridge, recorder."""

    launcher: Launcher
    procs: dict[str, tuple[NodeProcess, IO[bytes]]] = field(default_factory=dict)
    argv: dict[str, list[str]] = field(default_factory=dict)
    zenoh: Any = None  # the supervisor's own zenoh session
    token: Any = None

    def start(self, name: str, argv: list[str], logs: Path) -> NodeProcess:
        """Start (or, after it ended, restart: its log goes on) the service ``name``."""
        log = (logs / f"{name}.log").open("ab")
        proc = self.launcher.start(argv, log)
        self.procs[name] = (proc, log)
        self.argv[name] = argv
        return proc

    def restart(self, name: str, logs: Path) -> NodeProcess:
        """Start ``name`` again with its arguments (it must have ended)."""
        proc, log = self.procs.pop(name)
        if proc.poll() is None:
            raise RuntimeError(f"{name} is still running")
        log.close()
        return self.start(name, self.argv[name], logs)

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        """SIGTERM (the service flushes and exits), SIGKILL after the timeout."""
        if name not in self.procs:
            return None
        proc, log = self.procs.pop(name)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
        return proc.returncode

    def close(self) -> None:
        for name in list(self.procs):
            proc, log = self.procs.pop(name)
            if proc.poll() is None:
                proc.kill()
            log.close()
        with contextlib.suppress(Exception):
            if self.token is not None:
                self.token.undeclare()
            if self.zenoh is not None:
                self.zenoh.close()


@dataclass(frozen=True)
class DemoPlan:
    """What a demo run starts, decided before anything is written or started."""

    rig: Rig
    run: Path
    url: str  # the leader's bus (and everyone's, without a gateway hop)
    follower_url: str  # the followers' bus
    own_broker: bool  # a simulated segment of the demo's own (no --bus)
    zenoh: bool
    view: str | None
    tag: str  # the rig's name on zenoh and the segment's name
    duration_s: float  # inf: until stopped
    bus_log: str = DEFAULT_BUS_LOG  # the bus log's format: bus<bus_log> (nodes.buslog)
    part_rows: int = PART_ROWS  # the nodes' samples go to parts of this many rows
    bus_log_rotate: Rotation = NEVER  # its segments bus-NNNN<bus_log>, when on
    split_s: float = 0.0  # the recording in parts demo-NNNN.rrd of this much bus time (0: one)
    retention: Retention = DEFAULT_RETENTION  # what a long run keeps whole (nodes.retention)

    @property
    def thins(self) -> bool:
        return self.retention.thins_run(self.duration_s)

    @property
    def hop(self) -> bool:
        return self.follower_url != self.url

    @property
    def zenoh_services(self) -> tuple[str, ...]:
        """The services that announce themselves on zenoh before the start."""
        return (
            ("bridge", "recorder", "gateway-a", "gateway-b") if self.hop else ("bridge", "recorder")
        )


def plan_demo(
    rig: Rig,
    run: Path,
    bus_url: str | None,
    duration_s: float | None,
    zenoh: bool,
    view: str | None,
    bus_log: str = DEFAULT_BUS_LOG,
    part_rows: int = PART_ROWS,
    bus_log_rotate: Rotation | None = None,
    split_s: float | None = None,
    retention: Retention | None = None,
) -> DemoPlan:
    """The plan of a run; ValueError for one that cannot work (BusLogError, a ValueError, for
    a bus log format that cannot be written). ``bus_log_rotate`` None: every ``ROTATE_S`` for
    a run that ``retention`` thins, else ``long_run_rotation``; ``split_s`` None: the
    recording splits as the bus log rotates by time (0: one file); ``retention`` None: the
    default ``Retention()``."""
    log_format(f"bus{bus_log}")
    hop = rig.network.gateway_hop
    if hop and not (zenoh and bus_url is None):
        raise ValueError(
            "network.gateway_hop needs zenoh and the simulated bus (no --no-zenoh, --bus)"
        )
    tag = f"demo-{os.getpid()}-{int(time.time() * 1000) % 100000}"
    url = bus_url or f"simbus:{tag}"
    duration = duration_s if duration_s is not None else rig.scenario.duration_s
    retention = DEFAULT_RETENTION if retention is None else retention
    if bus_log_rotate is not None:
        rotate = bus_log_rotate
    elif retention.thins_run(duration):
        rotate = Rotation(every_s=ROTATE_S)
    else:
        rotate = long_run_rotation(duration)
    return DemoPlan(
        rig, run, url, f"simbus:{tag}-b" if hop else url, bus_url is None, zenoh, view, tag,
        duration, bus_log, part_rows, rotate,
        (rotate.every_s or 0.0) if split_s is None else split_s, retention,
    )  # fmt: skip


def run_demo(
    rig: Rig,
    data: dict[str, Any],
    run: Path,
    bus_url: str | None,
    duration_s: float | None,
    status: Callable[[str], Any] | None = None,
    stop_flag: Callable[[], bool] | None = None,
    zenoh: bool = True,
    view: str | None = None,
    hooks: RunHooks | None = None,
    screenshot: bool = True,
    clock: Clock | None = None,
    launch: Mode = "fork",
    bus_log: str = DEFAULT_BUS_LOG,
    part_rows: int = PART_ROWS,
    bus_log_rotate: Rotation | None = None,
    split_s: float | None = None,
    retention: Retention | None = None,
) -> DemoResult:
    """Run the rig (see the module docstring). ``status(text)`` receives the live status line;
    ``stop_flag()`` ends the run early (Ctrl-C). With ``zenoh`` the bridge and the recorder run
    too (demo.rrd, and with ``screenshot`` demo.png, in the run folder); ``view`` ("spawn" or a
    viewer URL) shows the recording live. ``hooks`` (the fault campaign) is called once the
    rig has started and at every pass of the run loop. ``clock``: what the demo waits on (the
    wall clock by default). ``launch``: how the processes start (``canflock.nodes.launch``).
    ``bus_log``: the bus log's suffix, its format (bus.log.gz, gzip-compressed candump, by
    default); ``part_rows``: the rows of the nodes' sample parts; ``bus_log_rotate``: the bus
    log's rotation into segments (default: ``long_run_rotation``); ``split_s``: the
    recording's parts (default: as the bus log's time rotation); ``retention``: what a long
    run keeps whole (``canflock.nodes.retention``; default ``Retention()``). ``duration_s``
    inf: until stopped."""
    plan = plan_demo(  # before anything
        rig, run, bus_url, duration_s, zenoh, view, bus_log, part_rows, bus_log_rotate, split_s,
        retention,
    )  # fmt: skip
    launcher = Launcher(launch)  # a fork server imports while the run folder is made
    run.mkdir(parents=True, exist_ok=True)
    (run / "nodes").mkdir(exist_ok=True)
    (run / "logs").mkdir(exist_ok=True)
    demo = Demo(
        plan, write_scenario(run, data), clock or WallClock(spin_s=0.0), status, stop_flag,
        launcher,
    )  # fmt: skip
    try:
        demo.start_services()
        demo.join()
        demo.start_nodes()
        if not demo.wait_ready():
            return demo.finish(0.0, screenshot)
        ctx = demo.start()
        if hooks is not None:
            hooks.started(ctx)
        ran = demo.watch(ctx, hooks)
        demo.sup.nmt(NmtCommand.STOP)
        if hooks is not None:
            hooks.stopping(ctx)
        return demo.finish(ran, screenshot)
    finally:
        demo.close()


class Demo:
    """One run of ``run_demo``: its processes, its supervisor node and what it found."""

    def __init__(
        self,
        plan: DemoPlan,
        scenario_path: Path,
        clock: Clock,
        status: Callable[[str], Any] | None,
        stop_flag: Callable[[], bool] | None,
        launcher: Launcher,
    ) -> None:
        self.plan, self.scenario, self.clock = plan, str(scenario_path), clock
        self.status, self.stop_flag = status, stop_flag
        self.logs = plan.run / "logs"
        self.children: list[Child] = []
        self.services = Services(launcher)
        self.writer: BusLog | None = None
        self.result = DemoResult(1, plan.run, None)
        self.endpoint = ""
        self._sup: Supervisor | None = None
        self.keeper: Keeper | None = None

    @property
    def sup(self) -> Supervisor:
        assert self._sup is not None, "join() first"
        return self._sup

    def stopped(self) -> bool:
        return bool(self.stop_flag and self.stop_flag())

    def sleep(self, s: float) -> None:
        self.clock.sleep_until(self.clock.now() + s)

    # -- starting ---------------------------------------------------------------------------
    def start_services(self) -> None:
        """The zenoh router (and the supervisor's presence), the brokers, the gateways."""
        p, run, start = self.plan, self.plan.run, self.services.start
        if p.zenoh:
            from canflock.nodes.zsession import free_port, loopback, open_session, rig_key

            self.endpoint = loopback(free_port())
            start("zenoh-router", ["zenoh-router", "--listen", self.endpoint], self.logs)
            self.services.zenoh = open_session("client", [self.endpoint])
            self.services.token = self.services.zenoh.liveliness().declare_token(
                rig_key(p.tag, "nodes", "supervisor")
            )
        rotate = ["--log-rotate", p.bus_log_rotate.spec()] if p.bus_log_rotate.on else []
        segments = [("broker", p.url, "bus")] if p.own_broker else []
        segments += [("broker-b", p.follower_url, "bus-b")] if p.hop else []
        for name, url, stem in segments:
            start(name, [
                "bus", "serve", url.split(":", 1)[1], self.scenario,
                "--log", str(run / f"{stem}{p.bus_log}"), *rotate,
                "--stats-out", str(run / f"{stem}.json"),
            ], self.logs)  # fmt: skip
        if p.hop:  # the followers' segment, joined to the leader's by two gateways
            for name, seg_url in (("gateway-a", p.url), ("gateway-b", p.follower_url)):
                start(name, [
                    "gateway", self.scenario, "--segment", name.rsplit("-", 1)[1],
                    "--bus", seg_url, "--rig", p.tag, "--connect", self.endpoint,
                    "--out", str(run / "nodes"),
                ], self.logs)  # fmt: skip

    def join(self) -> None:
        """The supervisor's node on the leader's bus; the bridge and the recorder."""
        p = self.plan
        broker = self.services.procs.get("broker", (None, None))[0]
        bus = join_bus(p.url, p.rig, filtered=p.own_broker, alive=_alive(broker), clock=self.clock)
        self._sup = Supervisor(bus, p.rig)
        if not p.own_broker:  # no broker to log the bus: the supervisor logs every frame
            self.writer = BusLog(
                p.run / f"bus{p.bus_log}", parse_url(p.url).segment, who="canflock demo",
                rotate=p.bus_log_rotate,
            )  # fmt: skip
            self.sup.writer = self.writer
        if p.zenoh:
            zargs = ["--rig", p.tag, "--connect", self.endpoint]
            nodes = str(p.run / "nodes")
            self.services.start(
                "bridge", ["bridge", self.scenario, "--bus", p.url, "--out", nodes, *zargs],
                self.logs,
            )  # fmt: skip
            view = p.view
            rec = [
                "view" if view else "record",  # view: a live viewer, and the file as well
                self.scenario,
                *(["--connect-viewer", view] if view and view != "spawn" else []),
                *zargs, "--out", str(p.run / "demo.rrd"),
                *(["--split-every", f"{p.split_s:g}s"] if p.split_s else []),
            ]  # fmt: skip
            self.services.start("recorder", rec, self.logs)

    def start_nodes(self) -> None:
        """The leader and every motor; pids.json names every process."""
        p = self.plan
        presence = ["--rig", p.tag, "--connect", self.endpoint] if p.zenoh else []
        out = ["--out", str(p.run / "nodes"), "--part-rows", str(p.part_rows), *presence]
        spec = [("leader", ids.LEADER_NODE, ["leader", self.scenario, "--bus", p.url, *out])]
        spec += [
            (
                f"motor-{i}",
                i,
                ["motor", "--id", str(i), self.scenario, "--bus", p.follower_url, *out],
            )
            for i in range(1, p.rig.scenario.n + 1)
        ]
        for name, node_id, argv in spec:
            log = (self.logs / f"{name}.log").open("ab")
            proc = self.services.launcher.start(argv, log)
            self.children.append(Child(name, node_id, proc, log, argv))
        pids = {c.name: c.proc.pid for c in self.children}
        pids |= {name: proc.pid for name, (proc, _) in self.services.procs.items()}
        pids_file = p.run / "pids.json"
        pids_file.write_text(json.dumps({"bus": p.url, "rig": p.tag, **pids}, indent=1))

    def wait_ready(self) -> bool:
        """Wait for every heartbeat (CAN) and for the zenoh services' presence; False (and
        who was missing in the result) when they are not all there in time."""
        p, children = self.plan, self.children
        deadline = self.clock.now() + p.rig.network.start_timeout_s
        while self.clock.now() < deadline and not self.stopped():
            self.listen()
            if all(c.heartbeat_seen for c in children) and self.zenoh_ready():
                break
            if any(c.exit_code is not None for c in children):
                break
            if self.status:
                up = sum(1 for c in children if c.heartbeat_seen)
                self.status(f"starting: {up}/{len(children)} nodes up")
            self.sleep(START_POLL_S)
        missed = [c.name for c in children if not c.heartbeat_seen]
        if p.zenoh and not self.zenoh_ready():
            missed += [n for n in p.zenoh_services if not self.zenoh_ready((n,))]
        self.result.missed_start = missed
        return not missed

    def zenoh_ready(self, names: tuple[str, ...] | None = None) -> bool:
        """True when the zenoh services (or just ``names``) hold their presence tokens."""
        return zenoh_alive(self.services.zenoh, self.plan.tag, names or self.plan.zenoh_services)

    # -- running ----------------------------------------------------------------------------
    def start(self) -> RunContext:
        """Send the start command; the context the hooks see."""
        self.sup.nmt(NmtCommand.START)
        t_start = self.clock.now()
        (self.plan.run / "started").write_text(f"{bus_time(self.sup.bus):.6f}\n")
        p = self.plan
        if p.thins:
            self.keeper = Keeper(
                p.run, p.rig, p.retention, ("bus", "bus-b") if p.hop else ("bus",),
                p.run / "demo.rrd" if p.zenoh else None,
            )  # fmt: skip
            self.keeper.start()
        return RunContext(
            self.sup, self.children, self.services, p.run, p.rig, p.tag, p.url, self.logs, t_start
        )

    def watch(self, ctx: RunContext, hooks: RunHooks | None) -> float:
        """Heartbeat and watch the rig until the duration is over, it is stopped or every
        node has ended; how long it ran (s)."""
        duration = self.plan.duration_s
        while self.clock.now() - ctx.t_start < duration and not self.stopped():
            self.listen()
            self.sup.heartbeat(bus_time(self.sup.bus), NmtState.OPERATIONAL)
            if hooks is not None:
                hooks.tick(ctx)
            if all(c.exit_code is not None for c in self.children):
                break
            if self.status:
                self.status(self.status_line(self.clock.now() - ctx.t_start))
            self.sleep(RUN_POLL_S)
        return self.clock.now() - ctx.t_start

    def listen(self) -> None:
        """Read the bus (heartbeats, EMCY) and see which processes ended."""
        sup = self.sup
        sup.listen(bus_time(sup.bus))
        by_id = {c.node_id: c for c in self.children}
        for node, (t, _nmt) in sup.seen.items():
            c = by_id.get(node)
            if c is not None:
                c.heartbeat_seen = t
        for c in self.children:
            if c.exit_code is None and c.proc.poll() is not None:
                c.exit_code = c.proc.returncode
                if self.keeper is not None:
                    self.keeper.ended(c.name)

    def status_line(self, elapsed: float) -> str:
        children, sup = self.children, self.sup
        dead = [c.name for c in children if c.exit_code is not None and not c.expected_exit]
        stops = sup.errors([c.node_id for c in children if c.name.startswith("motor")])
        d = self.plan.duration_s
        of = f"/{d:.1f} s" if math.isfinite(d) else " s (Ctrl-C stops)"
        return (
            f"running {elapsed:5.1f}{of} | nodes "
            f"{len(children) - len(dead)}/{len(children)} alive"
            f"{' (dead: ' + ', '.join(dead) + ')' if dead else ''} | "
            f"safe stop {stops} | EMCY {len(sup.emergencies)} | bus frames seen {sup.received}"
        )

    # -- stopping ---------------------------------------------------------------------------
    def finish(self, ran: float, screenshot: bool) -> DemoResult:
        """Stop everything in order, take the picture, summarize."""
        result, run = self.result, self.plan.run
        self._stop_nodes()
        result.emcy, result.emcy_total = list(self.sup.emergencies), len(self.sup.emergencies)
        with contextlib.suppress(can.CanError):
            self.sup.bus.shutdown()
        if self.writer is not None:
            self.writer.stop()
        for name in STOP_ORDER:
            code = self.services.stop(name, timeout=20.0)
            if code not in (None, 0) and name not in result.dead:
                result.dead[name] = f"exited with code {code}"
        if self.keeper is not None:
            self.keeper.stop()
            if self.keeper.error:
                result.warnings.append(f"retention stopped thinning: {self.keeper.error}")
        if screenshot and recorded(run / "demo.rrd"):
            self._screenshot()
        self._summarize(ran)
        result.exit_code = 1 if result.dead or result.missed_start else 0
        return result

    def _stop_nodes(self) -> None:
        """Let the nodes end on the stop command; SIGTERM, then SIGKILL, for the others."""
        result, children = self.result, self.children
        for c in children:
            if c.exit_code is not None:
                result.dead[c.name] = f"exited with code {c.exit_code} during the run"
        deadline = self.clock.now() + STOP_WAIT_S
        while self.clock.now() < deadline and any(c.proc.poll() is None for c in children):
            self.listen()
            self.sleep(RUN_POLL_S)
        for c in children:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        for c in children:
            try:
                c.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                c.proc.kill()
                result.dead.setdefault(c.name, "did not stop; killed")

    def _screenshot(self) -> None:
        from canflock.recording.snapshot import SnapshotError, take_snapshot

        run = self.plan.run
        try:
            self.result.picture = take_snapshot(run / "demo.rrd", run / "demo.png").describe()
        except (SnapshotError, OSError) as exc:  # the run itself is fine: say so, go on
            self.result.warnings.append(f"no screenshot of demo.rrd: {exc}")

    def _summarize(self, ran: float) -> None:
        result, run = self.result, self.plan.run
        summary = None
        if not result.missed_start:
            from canflock.nodes.summary import summarize_run  # the lockstep simulator: numba

            def progress(done: int, windows: int) -> None:
                if self.status:
                    self.status(f"summary: {done}/{windows} windows of the run read")

            keeper = self.keeper if self.keeper is not None and not self.keeper.error else None
            summary = summarize_run(
                run, self.plan.rig, result.dead, ran, progress=progress,
                live=keeper.live if keeper is not None else None,
            )  # fmt: skip
            if self.keeper is not None:
                summary["retention"] = self.keeper.report()
            summary["emcy"] = result.emcy
            summary["emcy_total"] = result.emcy_total
            summary["missed_start"] = result.missed_start
            try:
                text = json.dumps(summary, indent=1, default=str)
                runfolder.write_text(run / "summary.json", text)
            except OSError as exc:
                result.warnings.append(f"cannot write summary.json: {exc.strerror or exc}")
        if runfolder.disk_full(run):
            missing = [
                c.name for c in self.children if not (run / "nodes" / f"{c.name}.json").exists()
            ]
            result.warnings.append(
                f"the disk under {run} is full: files may be missing"
                + (f" (no statistics from {', '.join(missing)})" if missing else "")
            )
        result.summary = summary

    def close(self) -> None:
        """Whatever still runs is killed; every log and zenoh is closed."""
        for c in self.children:
            if c.proc.poll() is None:
                c.proc.kill()
            c.log.close()
        self.services.close()


def _alive(proc: NodeProcess | None) -> Callable[[], bool] | None:
    """Whether a broker we started still runs (None: no broker of ours)."""
    if proc is None:
        return None
    return lambda: proc.poll() is None
