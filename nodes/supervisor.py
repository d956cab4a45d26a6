"""``canflock demo``: start, watch and stop the whole rig, each node its own OS process.

1. Writes the resolved scenario into the run folder (``scenario.toml``) so every process reads
   the same rig.
2. Starts the simulated bus broker (default; it logs the whole bus in candump format) or uses
   the given bus URL (SocketCAN: the supervisor logs the bus itself).
3. Starts the leader and every motor with ``subprocess`` (never fork), joins the bus itself,
   and waits for every node's heartbeat before it sends the start command.
4. Runs for the duration or until Ctrl-C/SIGTERM with a live status line; a node that dies
   is reported by name.
5. Sends the stop command, lets every node write its statistics, stops what is still running,
   and summarizes the run (J and convergence against the lockstep simulator, reference latency
   per follower, loop lateness, frames lost and rejected, bus load).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import can
import tomli_w

from canflock.nodes import runfolder
from canflock.nodes.buslog import BusLog
from canflock.nodes.node import NodeBase
from canflock.nodes.summary import summarize_run
from canflock.protocol import ids
from canflock.protocol.e2e import Accepted
from canflock.protocol.ids import Command, NmtState
from canflock.rig.rig import Rig

CLI = [sys.executable, "-m", "canflock.cli"]


@dataclass
class Child:
    """A node process."""

    name: str
    node_id: int
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    argv: list[str] = field(default_factory=list)
    heartbeat_seen: float | None = None
    status: int = 0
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
    emcy: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # what went wrong beside the run


class Supervisor(NodeBase):
    """The supervisor's own node on the bus: heartbeats, emergencies, commands."""

    def __init__(self, bus: can.BusABC, rig: Rig) -> None:
        super().__init__("supervisor", ids.SUPERVISOR_NODE, bus, rig.network.heartbeat_ms / 1000)
        self.seen: dict[int, tuple[float, int, int]] = {}  # node -> (time, nmt, status)
        self.emergencies: list[dict[str, Any]] = []
        self.writer: can.Listener | None = None

    def command(self, command: int, target: int = ids.TARGET_ALL) -> None:
        self.send_protected(
            ids.COMMAND_ID,
            {"command": int(command), "target": target, "argument": 0, "argument2": 0},
        )

    def listen(self, now: float) -> None:
        for msg, result in self.poll(now):
            if self.writer is not None:
                self.writer.on_message_received(msg)
            if not isinstance(result, Accepted):
                continue
            kind, node = ids.classify(msg.arbitration_id)
            if kind == ids.FrameKind.HEARTBEAT and node is not None:
                self.seen[node] = (msg.timestamp, result.value.nmt_state, result.value.status)
            elif kind == ids.FrameKind.EMCY and node is not None:
                v = result.value
                self.emergencies.append(
                    {
                        "node": node,
                        "time": msg.timestamp,
                        "code": v.error_code,
                        "reason": v.reason,
                        "detail": v.detail,
                    }
                )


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
    t_start: float  # time.monotonic() of the start command

    def now(self) -> float:
        """The bus clock."""
        return bus_clock(self.sup.bus)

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
                c.proc = subprocess.Popen([*CLI, *c.argv], stdout=c.log, stderr=subprocess.STDOUT)
                c.exit_code = None
                return
        self.services.restart(name, self.logs)


def bus_clock(bus: can.BusABC) -> float:
    """A simulated segment's shared clock, else the wall clock (epoch s, as SocketCAN)."""
    now = getattr(bus, "now", None)
    return float(now()) if callable(now) else time.time()


def write_scenario(run: Path, data: dict[str, Any]) -> Path:
    path = run / "scenario.toml"
    with path.open("wb") as fh:
        tomli_w.dump(data, fh)
    return path


@dataclass
class Services:
    """The processes that are not CAN nodes: zenoh router, bus broker, bridge, recorder."""

    procs: dict[str, tuple[subprocess.Popen[bytes], IO[bytes]]] = field(default_factory=dict)
    argv: dict[str, list[str]] = field(default_factory=dict)
    zenoh: Any = None  # the supervisor's own zenoh session
    token: Any = None

    def start(self, name: str, argv: list[str], logs: Path) -> subprocess.Popen[bytes]:
        """Start (or, after it ended, restart: its log goes on) the service ``name``."""
        log = (logs / f"{name}.log").open("ab")
        proc = subprocess.Popen([*CLI, *argv], stdout=log, stderr=subprocess.STDOUT)
        self.procs[name] = (proc, log)
        self.argv[name] = argv
        return proc

    def restart(self, name: str, logs: Path) -> subprocess.Popen[bytes]:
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


def run_demo(
    rig: Rig,
    data: dict[str, Any],
    run: Path,
    bus_url: str | None,
    duration_s: float | None,
    status: Any = None,
    stop_flag: Any = None,
    zenoh: bool = True,
    view: str | None = None,
    hooks: RunHooks | None = None,
    screenshot: bool = True,
) -> DemoResult:
    """Run the rig (see the module docstring). ``status(text)`` receives the live status line;
    ``stop_flag()`` ends the run early (Ctrl-C). With ``zenoh`` the bridge and the recorder run
    too (demo.rrd, and with ``screenshot`` demo.png, in the run folder); ``view`` ("spawn" or a
    viewer URL) shows the recording live. ``hooks`` (the fault campaign) is called once the
    rig has started and at every pass of the run loop."""
    hop = rig.network.gateway_hop
    if hop and not (zenoh and bus_url is None):  # before anything is written or started
        raise ValueError(
            "network.gateway_hop needs zenoh and the simulated bus (no --no-zenoh, --bus)"
        )
    run.mkdir(parents=True, exist_ok=True)
    (run / "nodes").mkdir(exist_ok=True)
    scenario_path = write_scenario(run, data)
    duration = duration_s if duration_s is not None else rig.scenario.duration_s
    own_broker = bus_url is None
    tag = f"demo-{os.getpid()}-{int(time.time() * 1000) % 100000}"
    url = bus_url or f"simbus:{tag}"
    follower_url = f"simbus:{tag}-b" if hop else url  # the followers' segment
    children: list[Child] = []
    services = Services()
    logs = run / "logs"
    logs.mkdir(exist_ok=True)
    writer = None
    result = DemoResult(1, run, None)
    presence: list[str] = []
    try:
        if zenoh:
            from canflock.nodes.zsession import free_port, loopback, open_session, rig_key

            endpoint = loopback(free_port())
            services.start("zenoh-router", ["zenoh-router", "--listen", endpoint], logs)
            services.zenoh = open_session("client", [endpoint])
            services.token = services.zenoh.liveliness().declare_token(
                rig_key(tag, "nodes", "supervisor")
            )
            presence = ["--rig", tag, "--zenoh", endpoint]
        if own_broker:
            services.start("broker", [
                "bus", "serve", url.split(":", 1)[1], "--scenario", str(scenario_path),
                "--log", str(run / "bus.log"), "--stats-out", str(run / "bus.json"), "--quiet",
            ], logs)  # fmt: skip
        if hop:  # the followers' segment, joined to the leader's by two gateways
            seg_b = follower_url.split(":", 1)[1]
            services.start("broker-b", [
                "bus", "serve", seg_b, "--scenario", str(scenario_path),
                "--log", str(run / "bus-b.log"), "--stats-out", str(run / "bus-b.json"), "--quiet",
            ], logs)  # fmt: skip
            for name, seg_url in (("gateway-a", url), ("gateway-b", follower_url)):
                services.start(name, [
                    "gateway", "--segment", name.rsplit("-", 1)[1], "--bus", seg_url,
                    "--scenario", str(scenario_path), "--rig", tag, "--connect", endpoint,
                    "--out", str(run / "nodes"),
                ], logs)  # fmt: skip
        sup_bus = join_bus(
            url, rig, services.procs.get("broker", (None, None))[0], filtered=own_broker
        )
        sup = Supervisor(sup_bus, rig)
        if not own_broker:  # no broker to log the bus: the supervisor logs every frame
            writer = BusLog(run / "bus.log", channel=url, who="canflock demo")
            sup.writer = writer
        if zenoh:
            zargs = ["--rig", tag, "--connect", endpoint]
            services.start(
                "bridge",
                ["bridge", str(scenario_path), "--bus", url, "--out", str(run / "nodes"), *zargs],
                logs,
            )
            rec = [
                "view" if view else "record",  # view: a live viewer, and the file as well
                *(["--connect-viewer", view] if view and view != "spawn" else []),
                *zargs,
                "--scenario",
                str(scenario_path),
                "--out",
                str(run / "demo.rrd"),
            ]
            services.start("recorder", rec, logs)
        common = [str(scenario_path), "--bus", url, "--out", str(run / "nodes"), *presence]
        spec = [("leader", ids.LEADER_NODE, ["leader", *common])]
        on_b = [str(scenario_path), "--bus", follower_url, "--out", str(run / "nodes"), *presence]
        spec += [
            (f"motor-{i}", i, ["motor", "--id", str(i), *on_b])
            for i in range(1, rig.scenario.n + 1)
        ]
        for name, node_id, argv in spec:
            log = (logs / f"{name}.log").open("ab")
            proc = subprocess.Popen([*CLI, *argv], stdout=log, stderr=subprocess.STDOUT)
            children.append(Child(name, node_id, proc, log, argv))
        pids = {c.name: c.proc.pid for c in children}
        pids |= {name: proc.pid for name, (proc, _) in services.procs.items()}
        (run / "pids.json").write_text(json.dumps({"bus": url, "rig": tag, **pids}, indent=1))
        # wait for every heartbeat (CAN) and for the bridge and recorder (zenoh liveliness)
        deadline = time.monotonic() + rig.network.start_timeout_s
        while time.monotonic() < deadline and not (stop_flag and stop_flag()):
            _listen(sup, writer, children)
            ready = all(c.heartbeat_seen for c in children) and _zenoh_ready(services, tag, hop=hop)
            if ready or any(c.exit_code is not None for c in children):
                break
            if status:
                up = sum(1 for c in children if c.heartbeat_seen)
                status(f"starting: {up}/{len(children)} nodes up")
            time.sleep(0.05)
        result.missed_start = [c.name for c in children if not c.heartbeat_seen]
        if zenoh and not _zenoh_ready(services, tag, hop=hop):
            result.missed_start += [n for n in _services(hop) if not _zenoh_ready(services, tag, n)]
        if result.missed_start:
            return _finish(result, sup, children, services, writer, rig, run, 0.0, screenshot)
        sup.command(Command.START)
        t_start = time.monotonic()
        (run / "started").write_text(f"{bus_clock(sup_bus):.6f}\n")
        ctx = RunContext(sup, children, services, run, rig, tag, url, logs, t_start)
        if hooks is not None:
            hooks.started(ctx)
        while time.monotonic() - t_start < duration and not (stop_flag and stop_flag()):
            _listen(sup, writer, children)
            sup.heartbeat(bus_clock(sup_bus), NmtState.OPERATIONAL, 0)
            if hooks is not None:
                hooks.tick(ctx)
            if all(c.exit_code is not None for c in children):
                break
            if status:
                status(_status_line(time.monotonic() - t_start, duration, sup, children))
            time.sleep(0.02)
        ran = time.monotonic() - t_start
        sup.command(Command.STOP)
        if hooks is not None:
            hooks.stopping(ctx)
        return _finish(result, sup, children, services, writer, rig, run, ran, screenshot)
    finally:
        for c in children:
            if c.proc.poll() is None:
                c.proc.kill()
            c.log.close()
        services.close()


def _services(hop: bool) -> tuple[str, ...]:
    return ("bridge", "recorder", "gateway-a", "gateway-b") if hop else ("bridge", "recorder")


def _zenoh_ready(services: Services, rig: str, name: str | None = None, hop: bool = False) -> bool:
    """True when the bridge, the recorder and the gateways (or just ``name``) hold their
    tokens."""
    return zenoh_alive(services.zenoh, rig, (name,) if name else _services(hop))


def zenoh_alive(session: Any, rig: str, names: Sequence[str]) -> bool:
    """True when every node of ``names`` holds its presence token (no session: True)."""
    if session is None:
        return True
    from canflock.nodes.zsession import rig_key

    try:
        replies = session.liveliness().get(rig_key(rig, "nodes", "*"), timeout=1.0)
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
    except Exception:
        return False
    return all(n in alive for n in names)


def join_bus(
    url: str, rig: Rig, broker: subprocess.Popen[bytes] | None, filtered: bool
) -> can.BusABC:
    from canflock.nodes.shell import open_node_bus

    deadline = time.monotonic() + 20.0
    while True:
        try:
            bus = open_node_bus(url, "supervisor", rig)
            break
        except Exception:
            if broker is not None and broker.poll() is not None:
                raise RuntimeError("the simulated bus broker did not start") from None
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    if filtered:  # heartbeats and emergencies only
        filters: list[can.typechecking.CanFilter] = [
            {"can_id": 0x700, "can_mask": 0x780, "extended": False}
        ]
        filters += [
            {"can_id": ids.emcy_id(n), "can_mask": 0x7FF, "extended": False} for n in ids.EMCY_NODES
        ]
        bus.set_filters(filters)
    return bus


def _listen(sup: Supervisor, writer: can.Listener | None, children: list[Child]) -> None:
    now = bus_clock(sup.bus)
    sup.listen(now)
    by_id = {c.node_id: c for c in children}
    for node, (t, _nmt, st) in sup.seen.items():
        c = by_id.get(node)
        if c is not None:
            c.heartbeat_seen = t
            c.status = st
    for c in children:
        if c.exit_code is None and c.proc.poll() is not None:
            c.exit_code = c.proc.returncode


def _status_line(elapsed: float, duration: float, sup: Supervisor, children: list[Child]) -> str:
    dead = [c.name for c in children if c.exit_code is not None and not c.expected_exit]
    stops = sum(1 for c in children if c.name.startswith("motor") and c.status == 3)
    return (
        f"running {elapsed:5.1f}/{duration:.1f} s | nodes {len(children) - len(dead)}/"
        f"{len(children)} alive{' (dead: ' + ', '.join(dead) + ')' if dead else ''} | "
        f"safe stop {stops} | EMCY {len(sup.emergencies)} | bus frames seen {sup.received}"
    )


def _finish(
    result: DemoResult,
    sup: Supervisor,
    children: list[Child],
    services: Services,
    writer: Any,
    rig: Rig,
    run: Path,
    ran: float,
    screenshot: bool = True,
) -> DemoResult:
    """Stop everything in order and summarize."""
    for c in children:
        if c.exit_code is not None:
            result.dead[c.name] = f"exited with code {c.exit_code} during the run"
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(c.proc.poll() is None for c in children):
        _listen(sup, writer, children)
        time.sleep(0.02)
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    for c in children:
        try:
            c.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            c.proc.kill()
            result.dead.setdefault(c.name, "did not stop; killed")
    result.emcy = list(sup.emergencies)
    with contextlib.suppress(can.CanError):
        sup.bus.shutdown()
    if writer is not None:
        writer.stop()
    # the bridge before the recorder (which gets the bridge's last samples); the gateways
    # before the brokers they are joined to
    for name in (
        "bridge",
        "recorder",
        "gateway-a",
        "gateway-b",
        "broker",
        "broker-b",
        "zenoh-router",
    ):
        code = services.stop(name, timeout=20.0)
        if code not in (None, 0) and name not in result.dead:
            result.dead[name] = f"exited with code {code}"
    if screenshot and (run / "demo.rrd").exists():
        from canflock.recording.snapshot import SnapshotError, snapshot

        try:
            snapshot(run / "demo.rrd", run / "demo.png")
        except (SnapshotError, OSError) as exc:  # the run itself is fine: say so, go on
            result.warnings.append(f"no screenshot of demo.rrd: {exc}")
    summary = summarize_run(run, rig, result.dead, ran) if not result.missed_start else None
    if summary is not None:
        summary["emcy"] = result.emcy
        summary["missed_start"] = result.missed_start
        try:
            runfolder.write_text(run / "summary.json", json.dumps(summary, indent=1, default=str))
        except OSError as exc:
            result.warnings.append(f"cannot write summary.json: {exc.strerror or exc}")
    if runfolder.disk_full(run):
        missing = [c.name for c in children if not (run / "nodes" / f"{c.name}.json").exists()]
        result.warnings.append(
            f"the disk under {run} is full: files may be missing"
            + (f" (no statistics from {', '.join(missing)})" if missing else "")
        )
    result.summary = summary
    result.exit_code = 1 if result.dead or result.missed_start else 0
    return result
