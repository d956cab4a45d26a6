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

The campaign itself is data: ``faults.toml`` beside this module (``campaign(n)`` reads it and
checks it). ``canflock.studies.faults.check`` turns a run folder into the outcome and the "data
lost" account, ``canflock.studies.faults.run`` plays the whole campaign.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import threading
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeGuard

from canflock.nodes.buslog import Rotation
from canflock.nodes.demo import RunContext, run_demo
from canflock.protocol.ids import EmcyReason, MotorStatus
from canflock.rig.rig import Rig
from canflock.sim_bus.capabilities import BrokerControl, receive_errors

LOSS_PERIODS = 3.0  # heartbeat consumer: a node is lost after this many silent periods
POLL_S = 0.02  # the demo's run loop
ZENOH_LEASE_S = 10.0  # zenoh's default lease: how long a silent (not closed) peer may hang
PRESENCE_QUERY_S = 0.2  # how long a presence query may take
PRESENCE_POLL_S = 0.25  # look at the presence tokens at least this often
MONITOR_S = 0.05  # bus faults: the broker's statistics (error frames, node states) this often
SCHED_SLACK_S = 0.05  # bounds seen by the supervisor's loop allow this much lateness
#: every run rotates its files within its few seconds, so that a kill -9 hits a rotated run
#: and the check reads its newest files: sample parts of 250 rows (0.5 s at the campaign's
#: 500 Hz: the killed node has some), bus log segments and recording parts of 2 s of bus time
PART_ROWS = 250
ROTATE = Rotation(every_s=2.0)

# What a step may do (faults.toml's `action`): whether it names a target (a node or service)
# and what its `arg` is (None: it takes none)
ACTIONS: dict[str, tuple[bool, str | None]] = {
    "kill": (True, None),  # SIGKILL
    "stop": (True, None),  # SIGSTOP
    "cont": (True, None),  # SIGCONT
    "restart": (True, None),  # start the node or service again
    "bus_faults": (False, "a table"),  # the broker's fault table, as a scenario's [bus.faults]
    "bus_off": (True, "a number"),  # the broker puts the target bus-off; recover_after_s
    "fill": (False, None),  # fill the run folder's disk
    "none": (False, None),  # marks the end of the fault
}
ARGS: dict[str, type | tuple[type, ...]] = {"a table": dict, "a number": (int, float)}


@dataclass(frozen=True)
class Outcome:
    """What a fault's run must end in (``canflock.studies.faults.check`` checks it): the words
    of the campaign table ("{target}": the fault's target), and the state the followers are in
    at the end: those in ``followers`` ("others": every follower but the fault's target; "all";
    None: not looked at) in ``state``."""

    says: str
    followers: str | None
    state: str = MotorStatus.RUNNING.name


SAFE_STOP = MotorStatus.SAFE_STOP.name
OUTCOMES = {
    "followers_safe_stop": Outcome(
        "every follower brought its motor to a safe stop", "others", SAFE_STOP
    ),
    "bus_gone": Outcome(
        "every node lost the bus; every follower safe-stopped on its own timer", "others", SAFE_STOP
    ),
    "others_run": Outcome("the other followers kept running; {target} reported dead", "others"),
    "rig_runs": Outcome("the CAN rig ran on; the recording stops at the kill", "all"),
    "rig_runs_partial_rrd": Outcome(
        "the CAN rig ran on; the recording reads up to the kill", "all"
    ),
    "all_recover": Outcome("detected, then every node recovered and ran to the end", "all"),
    "rig_runs_zenoh_gap": Outcome("the CAN rig ran on; the recording has a counted gap", "all"),
    # no samples to look at (the disk refused them): the check is the heartbeats
    "disk_full": Outcome("the rig ran to the end; writes refused with a clear error", None),
}


@dataclass(frozen=True)
class Step:
    """One action of a fault script, ``at_s`` after the start command."""

    at_s: float
    action: str  # one of ACTIONS
    target: str = ""  # a node or service name
    arg: Any = None  # bus_faults: the faults table; bus_off: recover_after_s


@dataclass(frozen=True)
class Fault:
    """A fault: its script, the detections it must cause, what its outcome must be, how long
    its run is (``campaign`` builds them from ``faults.toml``)."""

    name: str
    title: str
    steps: tuple[Step, ...]
    expect: tuple[str, ...]  # detection kinds, e.g. "heartbeat lost:motor-1"
    outcome: str  # one of OUTCOMES
    target: str = ""
    tmpfs_bytes: int | None = None  # run folder on a tmpfs of this size (disk full)
    zenoh: bool = True
    duration_s: float = field(kw_only=True)  # the run, from the start command

    @property
    def inject_s(self) -> float:
        return self.steps[0].at_s

    @property
    def restore_s(self) -> float | None:
        return self.steps[-1].at_s if len(self.steps) > 1 else None


# -- the campaign: faults.toml --------------------------------------------------------------------

TIME = re.compile(r"^(inject|back)(?:\s*\+\s*(\d+(?:\.\d*)?|\.\d+))?$")  # a step's named time
TIMES = ("inject_s", "outage_s", "duration_s")  # [times]
FAULT_KEYS = {"name": str, "title": str, "steps": list, "expect": list, "outcome": str}
FAULT_OPTIONAL = {"each": str, "target": str, "tmpfs_mib": int, "extra_duration_s": (int, float)}
STEP_KEYS = {"at": (int, float, str), "action": str}
STEP_OPTIONAL = {"target": str, "arg": (dict, int, float, str)}


class CampaignError(ValueError):
    """A fault table that cannot be played, naming the fault and the key (the shipped table is
    checked by the tests)."""


def campaign(n: int, table: dict[str, Any] | None = None) -> tuple[Fault, ...]:
    """Every fault of the campaign (``faults.toml``, or ``table``) for a rig of n followers;
    CampaignError for a table that cannot be played."""
    data = table if table is not None else load_table()
    times = _times(data)
    motors = [f"motor-{i}" for i in range(1, n + 1)]
    raws = data.get("fault")
    if not isinstance(raws, list) or not raws:
        raise CampaignError("the fault table has no [[fault]] entries")
    extra = sorted(set(data) - {"times", "fault"})
    if extra:
        raise CampaignError(f"the fault table: unknown key {extra[0]!r}")
    out: list[Fault] = []
    for k, raw in enumerate(raws, 1):
        if not isinstance(raw, dict):
            raise CampaignError(f"fault #{k}: not a table")
        where = f"fault {raw['name']!r}" if isinstance(raw.get("name"), str) else f"fault #{k}"
        _keys(raw, FAULT_KEYS, FAULT_OPTIONAL, where)
        if raw.get("each", "motor") != "motor":
            raise CampaignError(f"{where}: each: {raw['each']!r} (the only one is 'motor')")
        for motor in motors if raw.get("each") == "motor" else [None]:
            out.append(_fault(raw, times, motors, motor, where))
    names = [f.name for f in out]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise CampaignError(f"fault {twice[0]!r}: name: more than one fault has it")
    return tuple(out)


def load_table() -> dict[str, Any]:
    """The shipped fault table (``canflock/studies/faults/faults.toml``)."""
    text = resources.files(__package__ or "canflock.studies.faults").joinpath("faults.toml")
    return tomllib.loads(text.read_text(encoding="utf-8"))


def _times(data: dict[str, Any]) -> dict[str, float]:
    times = data.get("times")
    if not isinstance(times, dict):
        raise CampaignError("the fault table has no [times]")
    for key in TIMES:
        value = times.get(key)
        if not _is_number(value) or value < 0:
            raise CampaignError(f"[times]: {key}: a number >= 0 (got {value!r})")
    if set(times) - set(TIMES):
        raise CampaignError(f"[times]: unknown key {sorted(set(times) - set(TIMES))[0]!r}")
    return {key: float(times[key]) for key in TIMES}


def _is_number(value: Any) -> TypeGuard[float]:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _keys(
    raw: dict[str, Any], required: dict[str, Any], optional: dict[str, Any], where: str
) -> None:
    """Every key of ``required`` there, no other key than those and ``optional``, each of its
    type (CampaignError naming ``where`` and the key)."""
    for key in required:
        if key not in raw:
            raise CampaignError(f"{where}: missing key {key!r}")
    for key, value in raw.items():
        kind = required.get(key, optional.get(key))
        if kind is None:
            raise CampaignError(f"{where}: unknown key {key!r}")
        if not isinstance(value, kind) or isinstance(value, bool):
            raise CampaignError(f"{where}: {key}: {value!r} is of the wrong type")


def _fault(
    raw: dict[str, Any],
    times: dict[str, float],
    motors: list[str],
    motor: str | None,
    where: str,
) -> Fault:
    def text(key: str, s: str) -> str:
        """``s`` with "{motor}" (each = "motor") and "{outage_s...}" filled in."""
        try:
            return s.replace("{motor}", motor or "{motor}").format(outage_s=times["outage_s"])
        except (KeyError, IndexError, ValueError) as exc:
            raise CampaignError(f"{where}: {key}: cannot fill in {s!r} ({exc!r})") from None

    if raw["outcome"] not in OUTCOMES:
        known = ", ".join(OUTCOMES)
        raise CampaignError(f"{where}: outcome: unknown {raw['outcome']!r} (known: {known})")
    expect: list[str] = []
    for kind in raw["expect"]:
        if not isinstance(kind, str):
            raise CampaignError(f"{where}: expect: {kind!r} is no detection kind")
        if kind.endswith(":{motors}"):
            expect += [kind.replace("{motors}", m) for m in motors]
        else:
            expect.append(text("expect", kind))
    duration_s = times["duration_s"] + raw.get("extra_duration_s", 0.0)
    steps = tuple(
        _step(s, times, text, f"{where}: step {k}") for k, s in enumerate(raw["steps"], 1)
    )
    _check_times(steps, duration_s, where)
    return Fault(
        text("name", raw["name"]),
        text("title", raw["title"]),
        steps,
        tuple(expect),
        raw["outcome"],
        text("target", raw.get("target", "")),
        tmpfs_bytes=raw["tmpfs_mib"] << 20 if "tmpfs_mib" in raw else None,
        duration_s=duration_s,
    )


def _step(raw: Any, times: dict[str, float], text: Callable[[str, str], str], where: str) -> Step:
    if not isinstance(raw, dict):
        raise CampaignError(f"{where}: not a table")
    _keys(raw, STEP_KEYS, STEP_OPTIONAL, where)
    action = raw["action"]
    if action not in ACTIONS:
        raise CampaignError(f"{where}: action: unknown {action!r} (known: {', '.join(ACTIONS)})")
    targeted, kind = ACTIONS[action]
    if targeted and "target" not in raw:
        raise CampaignError(f"{where}: missing key 'target' ({action} names its target)")
    if not targeted and "target" in raw:
        raise CampaignError(f"{where}: target: {action} takes none")
    arg = times["outage_s"] if raw.get("arg") == "outage" else raw.get("arg")
    fits = arg is None if kind is None else isinstance(arg, ARGS[kind])
    if not fits:
        raise CampaignError(f"{where}: arg: {action} takes {kind or 'none'} (got {arg!r})")
    return Step(_at(raw["at"], times, where), action, text("target", raw.get("target", "")), arg)


def _at(at: float | str, times: dict[str, float], where: str) -> float:
    if not isinstance(at, str):
        return float(at)
    m = TIME.match(at.strip())
    if m is None:
        raise CampaignError(f"{where}: at: {at!r} (a number, inject, back or inject + S)")
    base = times["inject_s"] + (times["outage_s"] if m.group(1) == "back" else 0.0)
    return base + float(m.group(2) or 0.0)


def _check_times(steps: tuple[Step, ...], duration_s: float, where: str) -> None:
    """Steps in time order, inside the run."""
    if not steps:
        raise CampaignError(f"{where}: steps: none")
    for k, st in enumerate(steps, 1):
        if not 0.0 <= st.at_s < duration_s:
            raise CampaignError(
                f"{where}: step {k}: at: {st.at_s:g} s is outside the run (0..{duration_s:g} s)"
            )
        if k > 1 and st.at_s < steps[k - 2].at_s:
            raise CampaignError(f"{where}: step {k}: at: {st.at_s:g} s is before step {k - 1}")


def select(faults: Sequence[Fault], names: Sequence[str] | None) -> list[Fault]:
    """The faults named (all when None); ValueError naming an unknown one."""
    if not names:
        return list(faults)
    by = {f.name: f for f in faults}
    unknown = [n for n in names if n not in by]
    if unknown:
        raise ValueError(f"unknown fault {unknown[0]!r} (known: {', '.join(by)})")
    return [by[n] for n in names]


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
        self._sent_at = 0.0  # when the first step's action was sent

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
        for e in sup.emergencies.since(self._emcy_seen):
            name = "leader" if e["node"] == 0 else f"motor-{e['node']}"
            if e["reason"] == EmcyReason.REFERENCE_TIMEOUT:
                self._event(e["time"], f"EMCY safe stop:{name}")
            elif e["reason"] == EmcyReason.RESUMED:
                self._event(e["time"], f"EMCY resumed:{name}")
        self._emcy_seen = len(sup.emergencies)
        if sup.bus_errors and not self._bus_errors:  # once: a lost bus does not come back
            self._event(now, "bus lost")
        self._bus_errors = sup.bus_errors
        rec = receive_errors(sup.bus)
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
        if not isinstance(ctx.sup.bus, BrokerControl):
            return
        try:
            bus = ctx.sup.bus.control({"op": "stats"})["bus"]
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
        sent = now
        try:
            self._act(ctx, step)
        except Exception as exc:  # the campaign reports it; the run goes on
            self.obs.notes.append(f"{step.action} {step.target}: {type(exc).__name__}: {exc}")
        if step.action.startswith("bus_"):  # in force once the broker has answered
            now = ctx.now()
        if self.obs.injected_at is None:
            self.obs.injected_at = now
            self._sent_at = sent
        elif step is self.fault.steps[-1]:
            if step.action == "none":
                # the fault ends on its own (a bus-off's recovery timer, started when the
                # broker took the request): at its scheduled offset from the request, not
                # when this loop, perhaps late on a loaded host, got here; what came back in
                # between is then counted
                now = self._sent_at + step.at_s - self.fault.steps[0].at_s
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
            reply = _broker(ctx).control({"op": "faults", "faults": step.arg})
            if not reply.get("ok"):
                raise RuntimeError(f"the broker refused the faults: {reply}")
        elif step.action == "bus_off":
            reply = _broker(ctx).control(
                {"op": "bus_off", "node": step.target, "recover_after_s": step.arg}
            )
            if not reply.get("ok"):
                raise RuntimeError(f"the broker has no node {step.target!r}")
        elif step.action == "fill" and self._fill is not None:
            self.obs.notes.append(self._fill(ctx.run))


def _broker(ctx: RunContext) -> BrokerControl:
    """The supervisor's bus as the broker's control channel (bus faults, bus-off)."""
    bus = ctx.sup.bus
    if not isinstance(bus, BrokerControl):
        raise RuntimeError(f"the bus ({type(bus).__name__}) has no broker to take faults")
    return bus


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


def probe_tmpfs(folder: Path) -> None:
    """Mount a small tmpfs under ``folder`` and unmount it: a TmpfsError now if the disk-full
    fault cannot run (not after the other faults ran)."""
    probe = folder / ".tmpfs-probe"
    mount_tmpfs(probe, 1 << 20)
    subprocess.run(["umount", str(probe)], check=False, capture_output=True)
    probe.rmdir()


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
            part_rows=PART_ROWS,
            bus_log_rotate=ROTATE,
            split_s=ROTATE.every_s,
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
