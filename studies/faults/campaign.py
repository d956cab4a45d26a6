"""``canflock faults``: the fault campaign. One scripted demo run per fault, which injects it,
watches who detects it and when, and checks the outcome and the run folder afterwards.

Every run is the real rig (``run_demo``: broker, leader, motors, zenoh router, bridge,
recorder as processes). While it runs, a ``Watch`` (the demo's ``RunHooks``) plays the fault's
script (kill -9, SIGSTOP/SIGCONT, restart, bus faults and bus-off through the broker's control
channel, a small tmpfs under the run folder) and records every detection it can see from the
supervisor's seat, on the bus clock:

- ``heartbeat lost``/``back``: the supervisor's heartbeat consumer (no heartbeat for
  ``LOSS_PERIODS`` periods; CANopen's consumer heartbeat time);
- ``EMCY safe stop``/``resumed``: a follower's emergency frames (reference timeout);
- ``presence lost``/``back``: zenoh liveliness tokens of the bridge, the recorder, ...;
- ``bus lost``: the supervisor's own bus connection failing; ``bus errors``: its receive
  error counter (REC) rising, as every node's does when error frames hit the bus;
- and afterwards from the run folder, ``reference timeout``: the first safe-stop period in a
  follower's own samples (the node-local detection, exact to its control period).

``faults_check`` turns the run folder into the outcome and the "data lost" account.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from canflock.nodes.demo import RunContext, run_demo
from canflock.protocol.ids import EmcyReason
from canflock.rig.rig import Rig

LOSS_PERIODS = 3.0  # heartbeat consumer: a node is lost after this many silent periods
POLL_S = 0.02  # the demo's run loop
ZENOH_LEASE_S = 10.0  # zenoh's default lease: how long a silent (not closed) peer may hang
PRESENCE_QUERY_S = 0.2  # how long a presence query may take
PRESENCE_POLL_S = 0.25  # look at the presence tokens at least this often
MONITOR_S = 0.05  # bus faults: the broker's statistics (error frames, node states) this often
SCHED_SLACK_S = 0.05  # bounds seen by the supervisor's loop allow this much lateness
INJECT_S = 1.5  # after the start command
DURATION_S = 4.5
OUTAGE_S = 0.8  # a frozen node's or a bus-off's length: well past the heartbeat loss time
BABBLER = {"arbitration_id": 0, "share": 1.0, "name": "babbler"}  # the highest priority, always


@dataclass(frozen=True)
class Step:
    """One action of a fault script, ``at_s`` after the start command."""

    at_s: float
    action: str  # kill | stop | cont | restart | bus_faults | bus_off
    target: str = ""  # a node or service name
    arg: Any = None  # bus_faults: the faults table; bus_off: recover_after_s


@dataclass(frozen=True)
class Fault:
    """A fault: its script, the detections it must cause, what its outcome must be."""

    name: str
    title: str
    steps: tuple[Step, ...]
    expect: tuple[str, ...]  # detection kinds, e.g. "heartbeat lost:motor-1"
    outcome: str  # the check in faults_check.OUTCOMES
    target: str = ""
    tmpfs_bytes: int | None = None  # run folder on a tmpfs of this size (disk full)
    zenoh: bool = True
    duration_s: float = DURATION_S

    @property
    def inject_s(self) -> float:
        return self.steps[0].at_s

    @property
    def restore_s(self) -> float | None:
        return self.steps[-1].at_s if len(self.steps) > 1 else None


def campaign(n: int) -> tuple[Fault, ...]:
    """Every fault of the campaign for a rig of ``n`` followers."""
    t0, back = INJECT_S, INJECT_S + OUTAGE_S
    motors = [f"motor-{i}" for i in range(1, n + 1)]
    refs = tuple(f"reference timeout:{m}" for m in motors)
    resumed = tuple(f"EMCY resumed:{m}" for m in motors)
    out: list[Fault] = [
        Fault(
            "kill-leader",
            "kill -9 leader",
            (Step(t0, "kill", "leader"),),
            ("heartbeat lost:leader", *refs),
            "followers_safe_stop",
            "leader",
        )
    ]
    for m in motors:
        out.append(
            Fault(
                f"kill-{m}",
                f"kill -9 {m}",
                (Step(t0, "kill", m),),
                (f"heartbeat lost:{m}",),
                "others_run",
                m,
            )
        )
    out += [
        Fault(
            "kill-bridge",
            "kill -9 bridge",
            (Step(t0, "kill", "bridge"),),
            ("presence lost:bridge",),
            "rig_runs",
            "bridge",
        ),
        Fault(
            "kill-recorder",
            "kill -9 recorder",
            (Step(t0, "kill", "recorder"),),
            ("presence lost:recorder",),
            "rig_runs_partial_rrd",
            "recorder",
        ),
        Fault(
            "kill-broker",
            "kill -9 bus broker",
            (Step(t0, "kill", "broker"),),
            ("bus lost",),
            "bus_gone",
            "broker",
        ),
        Fault(
            "leader-return",
            f"leader frozen {OUTAGE_S:g} s (SIGSTOP), resumed",
            (Step(t0, "stop", "leader"), Step(back, "cont", "leader")),
            ("heartbeat lost:leader", *refs, "heartbeat back:leader", *resumed),
            "all_recover",
            "leader",
        ),
        Fault(
            "freeze-motor-1",
            f"motor-1 frozen {OUTAGE_S:g} s (SIGSTOP), resumed",
            (Step(t0, "stop", "motor-1"), Step(back, "cont", "motor-1")),
            ("heartbeat lost:motor-1", "heartbeat back:motor-1"),
            "all_recover",
            "motor-1",
        ),
        Fault(
            "loss-burst",
            "bus: every frame lost for 0.2 s",
            (Step(t0, "bus_faults", arg={"loss": 1.0}), Step(t0 + 0.2, "bus_faults", arg={})),
            refs,
            "all_recover",
        ),
        Fault(
            "error-storm",
            "bus: 30 % of transmissions destroyed by error frames for 0.3 s",
            (
                Step(t0, "bus_faults", arg={"error_rate": 0.3, "seed": 1}),
                Step(t0 + 0.3, "bus_faults", arg={}),
            ),
            ("error frames",),
            "all_recover",
        ),
        Fault(
            "babbling",
            "bus: a babbling node at id 0x000 for 0.6 s",
            (
                Step(t0, "bus_faults", arg={"interference": [BABBLER]}),
                Step(t0 + 0.6, "bus_faults", arg={}),
            ),
            ("heartbeat lost:leader", *refs),
            "all_recover",
        ),
        Fault(
            "bus-off-motor-1",
            f"bus-off of motor-1, rejoins after {OUTAGE_S:g} s",
            (Step(t0, "bus_off", "motor-1", OUTAGE_S), Step(back, "none")),
            ("bus off:motor-1", "heartbeat lost:motor-1", "heartbeat back:motor-1"),
            "all_recover",
            "motor-1",
        ),
        Fault(
            "router-restart",
            "zenoh router killed (-9), back after 1 s",
            (Step(t0, "kill", "zenoh-router"), Step(t0 + 1.0, "restart", "zenoh-router")),
            ("presence lost:recorder", "presence back:recorder"),
            "rig_runs_zenoh_gap",
            "zenoh-router",
            duration_s=DURATION_S + 4.0,  # the clients retry with a growing period
        ),
        Fault(
            "bridge-restart",
            "bridge killed (-9) and restarted",
            (Step(t0, "kill", "bridge"), Step(back, "restart", "bridge")),
            ("presence lost:bridge", "presence back:bridge"),
            "rig_runs_zenoh_gap",
            "bridge",
            duration_s=DURATION_S + 3.0,  # a new bridge takes ~2 s to start
        ),
        Fault(
            "disk-full",
            "run folder on a full disk (8 MiB tmpfs)",
            (Step(t0, "fill"),),
            (),
            "disk_full",
            tmpfs_bytes=8 << 20,
        ),
    ]
    return tuple(out)


# -- watching a run ---------------------------------------------------------------------------


@dataclass
class Observation:
    """What the watch saw during one run (bus clock, seconds)."""

    started_at: float = 0.0  # the start command
    injected_at: float | None = None
    restored_at: float | None = None
    stopped_at: float | None = None  # the stop command
    events: list[tuple[float, str]] = field(default_factory=list)  # (time, "kind:subject")
    notes: list[str] = field(default_factory=list)

    def first(self, kind: str, after: float | None = None) -> float | None:
        t0 = self.injected_at if after is None else after
        times = [t for t, k in self.events if k == kind and (t0 is None or t >= t0 - 1e-6)]
        return min(times) if times else None


class Watch:
    """The demo's hooks for one fault: plays the script, records detections."""

    def __init__(self, fault: Fault, fill: Callable[[Path], str] | None = None) -> None:
        self.fault = fault
        self.obs = Observation()
        self._steps = list(fault.steps)
        self._lock = threading.Lock()
        self._lost: set[int] = set()
        self._emcy_seen = 0
        self._bus_errors = 0
        self._rec = 0
        self._subscriber: Any = None
        self._event_at: list[float] = []  # liveliness events not looked at yet
        self._present: set[str] | None = None
        self._next_presence = 0.0
        self._fill = fill
        self._monitor = any(st.action.startswith("bus_") for st in fault.steps)
        self._next_monitor = 0.0
        self._error_frames: int | None = None
        self._states: dict[str, str] = {}

    def _event(self, t: float, kind: str) -> None:
        with self._lock:
            self.obs.events.append((t, kind))

    # -- RunHooks --
    def started(self, ctx: RunContext) -> None:
        self.obs.started_at = ctx.now()
        session = ctx.services.zenoh
        if session is not None:
            from canflock.nodes.zsession import rig_key

            # a DELETE sample may name the wrong token (zenoh's liveliness has had such bugs,
            # eclipse-zenoh/zenoh#1320): an event only says "look now"; who is gone comes from
            # querying the tokens and comparing with the last answer
            def on_token(_sample: Any) -> None:
                self._event_at.append(ctx.now())

            key = rig_key(ctx.tag, "nodes", "*")
            self._subscriber = session.liveliness().declare_subscriber(key, on_token)
            self._present = self._tokens(ctx)

    def tick(self, ctx: RunContext) -> None:
        now = ctx.now()
        elapsed = now - self.obs.started_at
        while self._steps and elapsed >= self._steps[0].at_s:
            self._play(ctx, self._steps.pop(0), now)
            now = ctx.now()  # what is seen from here on is seen after the fault
        self._heartbeats(ctx, now)
        self._presence(ctx, now)
        if self._monitor and now >= self._next_monitor:
            self._next_monitor = now + MONITOR_S
            self._bus_monitor(ctx, now)
        sup = ctx.sup
        for e in sup.emergencies[self._emcy_seen :]:
            name = "leader" if e["node"] == 0 else f"motor-{e['node']}"
            if e["reason"] == EmcyReason.REFERENCE_TIMEOUT:
                self._event(e["time"], f"EMCY safe stop:{name}")
            elif e["reason"] == EmcyReason.RESUMED:
                self._event(e["time"], f"EMCY resumed:{name}")
        self._emcy_seen = len(sup.emergencies)
        if sup.bus_errors and not self._bus_errors:  # once: a lost bus does not come back
            self._event(now, "bus lost")
        self._bus_errors = sup.bus_errors
        rec = int(getattr(sup.bus, "rec", 0) or 0)
        if rec > self._rec:
            self._event(now, "bus errors")
        self._rec = rec

    def stopping(self, ctx: RunContext) -> None:
        self.obs.stopped_at = ctx.now()
        if self._subscriber is not None:
            with contextlib.suppress(Exception):
                self._subscriber.undeclare()

    # -- the parts --
    def _tokens(self, ctx: RunContext) -> set[str] | None:
        """The names holding a presence token now (None: the query failed)."""
        from canflock.nodes.zsession import rig_key

        try:
            replies = ctx.services.zenoh.liveliness().get(
                rig_key(ctx.tag, "nodes", "*"), timeout=PRESENCE_QUERY_S
            )
            return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
        except Exception:
            return None

    def _bus_monitor(self, ctx: RunContext, now: float) -> None:
        """The segment's own counters, as a bus analyser sees them: error frames, and each
        node's fault-confinement state (error passive, bus-off)."""
        try:
            bus = ctx.sup.bus.control({"op": "stats"})["bus"]  # type: ignore[attr-defined]
        except Exception:
            return
        errors = int(bus.get("error_frames", 0))
        if self._error_frames is not None and errors > self._error_frames:
            self._event(now, "error frames")
        self._error_frames = errors
        for key, node in bus.get("nodes", {}).items():
            name = key.split(":", 1)[-1]
            state = str(node.get("state"))
            if state != self._states.get(name, "error_active"):
                self._event(now, f"{state.replace('_', ' ')}:{name}")
            self._states[name] = state

    def _presence(self, ctx: RunContext, now: float) -> None:
        """Who lost or regained presence since the last look (on an event, or every
        PRESENCE_POLL_S in case one was missed)."""
        if self._present is None or not (self._event_at or now >= self._next_presence):
            return
        at = self._event_at[0] if self._event_at else now
        self._event_at.clear()
        self._next_presence = now + PRESENCE_POLL_S
        tokens = self._tokens(ctx)
        if tokens is None:
            return
        for name in sorted(self._present - tokens):
            self._event(at, f"presence lost:{name}")
        for name in sorted(tokens - self._present):
            self._event(at, f"presence back:{name}")
        self._present = tokens

    def _heartbeats(self, ctx: RunContext, now: float) -> None:
        """The supervisor's heartbeat consumer."""
        limit = LOSS_PERIODS * ctx.rig.network.heartbeat_ms / 1000.0
        for c in ctx.children:
            seen = ctx.sup.seen.get(c.node_id)
            if seen is None:
                continue
            silent = now - seen[0] > limit
            if silent and c.node_id not in self._lost:
                self._lost.add(c.node_id)
                self._event(now, f"heartbeat lost:{c.name}")
            elif not silent and c.node_id in self._lost:
                self._lost.discard(c.node_id)
                self._event(seen[0], f"heartbeat back:{c.name}")

    def _play(self, ctx: RunContext, step: Step, now: float) -> None:
        try:
            self._act(ctx, step)
        except Exception as exc:  # the campaign reports it; the run goes on
            self.obs.notes.append(f"{step.action} {step.target}: {type(exc).__name__}: {exc}")
        if step.action.startswith("bus_"):  # in force once the broker has answered
            now = ctx.now()
        if self.obs.injected_at is None:
            self.obs.injected_at = now
        elif step is self.fault.steps[-1]:
            self.obs.restored_at = now

    def _act(self, ctx: RunContext, step: Step) -> None:
        sig = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}
        if step.action in sig:
            os.kill(ctx.pid(step.target), sig[step.action])
            if step.action == "kill":
                with contextlib.suppress(Exception):
                    _reap(ctx, step.target)
        elif step.action == "restart":
            ctx.restart(step.target)
        elif step.action == "bus_faults":
            reply = ctx.sup.bus.control({"op": "faults", "faults": step.arg})  # type: ignore[attr-defined]
            if not reply.get("ok"):
                raise RuntimeError(f"the broker refused the faults: {reply}")
        elif step.action == "bus_off":
            reply = ctx.sup.bus.control(  # type: ignore[attr-defined]
                {"op": "bus_off", "node": step.target, "recover_after_s": step.arg}
            )
            if not reply.get("ok"):
                raise RuntimeError(f"the broker has no node {step.target!r}")
        elif step.action == "fill" and self._fill is not None:
            self.obs.notes.append(self._fill(ctx.run))


def _reap(ctx: RunContext, name: str) -> None:
    """Wait for a killed process, so its exit is seen now."""
    for c in ctx.children:
        if c.name == name:
            c.proc.wait(timeout=5.0)
            return
    ctx.services.procs[name][0].wait(timeout=5.0)


# -- a full disk --------------------------------------------------------------------------------


class TmpfsError(RuntimeError):
    """The disk-full fault needs a tmpfs: root, or a user+mount namespace."""


def mount_tmpfs(path: Path, size: int) -> None:
    """Mount a tmpfs of ``size`` bytes on ``path`` (needs root)."""
    if os.geteuid() != 0:
        raise TmpfsError("the disk-full fault mounts a small tmpfs: run it as root")
    if shutil.which("mount") is None:
        raise TmpfsError("no mount command")
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise TmpfsError(f"cannot mount a tmpfs on {path}: {done.stderr.strip()}")


def unmount(path: Path, keep: Path) -> None:
    """Copy what the tmpfs holds (but the ballast) to ``keep``, then unmount it."""
    (path / "ballast").unlink(missing_ok=True)
    if keep.exists():
        shutil.rmtree(keep)
    shutil.copytree(path, keep)
    subprocess.run(["umount", "-l", str(path)], capture_output=True, check=False)


def fill_disk(run: Path) -> str:
    """Fill the run folder's file system (leaves a few hundred bytes)."""
    ballast = run / "ballast"
    written = 0
    with ballast.open("wb") as fh, contextlib.suppress(OSError):
        block = b"\0" * 65536
        while True:
            fh.write(block)
            fh.flush()
            written += len(block)
    with contextlib.suppress(OSError), ballast.open("ab") as fh:
        for _ in range(64):
            fh.write(b"\0" * 1024)
            fh.flush()
    return f"filled the disk: {written // 1024} KiB ballast"


# -- running one fault ----------------------------------------------------------------------------


@dataclass
class FaultRun:
    """One fault's run: the observation and the run folder."""

    fault: Fault
    run: Path
    obs: Observation
    exit_code: int
    summary: dict[str, Any] | None
    dead: dict[str, str]
    warnings: list[str] = field(default_factory=list)
    error: str | None = None


def run_fault(
    fault: Fault, rig: Rig, data: dict[str, Any], out: Path, status: Any = None
) -> FaultRun:
    """Run the demo with ``fault`` into ``out/<fault name>``."""
    run = out / fault.name
    if run.exists():
        shutil.rmtree(run)
    data = {**data, "scenario": {**data.get("scenario", {}), "duration_s": fault.duration_s}}
    mounted = None
    if fault.tmpfs_bytes is not None:
        mounted = out / f".{fault.name}-tmpfs"
        mount_tmpfs(mounted, fault.tmpfs_bytes)
    watch = Watch(fault, fill_disk)
    try:
        result = run_demo(
            rig,
            data,
            mounted or run,
            None,
            fault.duration_s,
            status=status,
            zenoh=fault.zenoh,
            hooks=watch,
            screenshot=False,
        )
        code, summary, dead, error = result.exit_code, result.summary, result.dead, None
        warnings = result.warnings
    except Exception as exc:  # the campaign reports it and goes on with the next fault
        code, summary, dead, error = 1, None, {}, f"{type(exc).__name__}: {exc}"
        warnings = []
    finally:
        if mounted is not None:
            unmount(mounted, run)
            with contextlib.suppress(OSError):
                mounted.rmdir()
    return FaultRun(fault, run, watch.obs, code, summary, dead, warnings, error)


def select(faults: Sequence[Fault], names: Sequence[str] | None) -> list[Fault]:
    """The faults named (all when None); ValueError naming an unknown one."""
    if not names:
        return list(faults)
    by = {f.name: f for f in faults}
    unknown = [n for n in names if n not in by]
    if unknown:
        raise ValueError(f"unknown fault {unknown[0]!r} (known: {', '.join(by)})")
    return [by[n] for n in names]
