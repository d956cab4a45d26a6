"""The fault campaign's judgement: from a ``FaultRun`` (what the watch saw and the run folder it
left) to one row of the table: detections with their bound and measured delay, the outcome
checks, and the account of data lost.

"Data lost" counts what the receivers missed: reference frames a follower never got (its E2E
counter gaps), split into those inside the fault's window (the frames the fault destroyed) and
outside it (which must be none), samples the recorder missed (sequence gaps), lines missing
from the bus log. Every file left in the run folder must read back completely.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from canflock.nodes.buslog import bus_log_files, log_format, read_frames
from canflock.nodes.samples import (
    SamplesError,
    iter_parts,
    part_files,
    read_samples,
    sample_names,
)
from canflock.protocol.codec import codec
from canflock.protocol.ids import REFERENCE_ID, MotorStatus
from canflock.rig.rig import Rig
from canflock.studies.faults.campaign import (
    LOSS_PERIODS,
    MONITOR_S,
    OUTCOMES,
    POLL_S,
    SCHED_SLACK_S,
    ZENOH_LEASE_S,
    Fault,
    FaultRun,
    Observation,
)

WINDOW_SLACK_S = 0.1  # frames missed this long after the fault ended still count as its own


@dataclass
class Detection:
    kind: str  # e.g. "heartbeat lost:leader"
    bound_s: float
    measured_s: float | None  # None: not seen

    @property
    def ok(self) -> bool:
        return self.measured_s is not None


@dataclass
class Row:
    """One fault's line of the campaign table."""

    name: str
    title: str
    detections: list[Detection]
    outcome: str
    failures: list[str] = field(default_factory=list)
    data_lost: str = ""
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict[str, Any]:
        return {
            "fault": self.name,
            "title": self.title,
            "ok": self.ok,
            "detections": [vars(d) for d in self.detections],
            "outcome": self.outcome,
            "failures": self.failures,
            "data_lost": self.data_lost,
            "figures": self.figures,
        }


def bound_s(kind: str, rig: Rig) -> float:
    """The design bound of a detection (from the fault, or its end for ``... back``)."""
    hb = rig.network.heartbeat_ms / 1000.0
    ref = 1.0 / rig.reference_hz
    dt = rig.scenario.dt
    what = kind.split(":", 1)[0]
    seen = POLL_S + SCHED_SLACK_S  # the supervisor's next pass, late by up to the slack
    return {
        # the last heartbeat left up to one period before the fault; then LOSS_PERIODS of
        # silence; then the supervisor's next pass
        "heartbeat lost": LOSS_PERIODS * hb + seen,
        "heartbeat back": hb + seen,
        # the last reference up to one reference period before the fault, extrapolation, the
        # follower's next tick
        "reference timeout": ref + rig.network.extrapolate_s + dt,
        "EMCY safe stop": ref + rig.network.extrapolate_s + dt + 0.001,
        # from SIGCONT / the fault's end: the sender is scheduled again, then the next
        # reference and the follower's next tick
        "EMCY resumed": ref + dt + 0.001 + SCHED_SLACK_S,
        "presence lost": ZENOH_LEASE_S,  # a closed link is seen at once; a hung peer by lease
        "presence back": ZENOH_LEASE_S,
        "bus lost": seen,  # the next receive after the socket closed
        "error frames": MONITOR_S + seen,  # the next look at the segment's counters
        "bus off": MONITOR_S + seen,
    }[what]


# -- the run folder -----------------------------------------------------------------------------


def load_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def recorder_stats(run: Path) -> dict[str, Any] | None:
    """The recorder's final counters: the last JSON line of its log."""
    log = run / "logs" / "recorder.log"
    if not log.exists():
        return None
    for line in reversed(log.read_text(errors="replace").splitlines()):
        if line.startswith("{"):
            try:
                out: dict[str, Any] = json.loads(line)
                return out
            except ValueError:
                return None
    return None


def read_bus_log(log: Path | Sequence[Path]) -> tuple[int, str | None]:
    """Frames in a bus log, one file or its segments in order (``bus_log_files``), and the
    first problem (None: every line of a candump log is a frame; any other format: it reads
    to its end), naming the segment."""
    files = [log] if isinstance(log, Path) else list(log)
    if not files:
        return 0, "no bus log"
    total, first = 0, None
    for path in files:
        n, problem = _read_bus_log_file(path)
        total += n
        if problem is not None and first is None:
            first = problem if len(files) == 1 else f"{path.name}: {problem}"
    return total, first


def _read_bus_log_file(path: Path) -> tuple[int, str | None]:
    if not path.exists():
        return 0, f"no {path.name}"
    if log_format(path) != ".log":
        n = 0
        try:
            for _ in can.LogReader(path):
                n += 1
        except Exception as exc:
            return n, f"frame {n + 1}: {exc or type(exc).__name__}"
        return n, None
    data = path.read_bytes()
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    problem = "the last line is cut" if data[-1:] not in (b"\n", b"") else None
    n = 0
    try:
        for _ in can.CanutilsLogReader(path):
            n += 1
    except Exception as exc:
        problem = f"line {n + 1}: {exc}"
    if problem is None and n != len(lines):
        problem = f"{len(lines) - n} lines are no frames"
    return n, problem


def check_rrd(path: Path, complete: bool) -> str | None:
    """None when the recording reads back, else what is wrong. Each of its files (one, or the
    parts of ``--split-every``: ``canflock.recording.parts.find``) loads in rerun (``rerun rrd
    verify`` without its footer check: the recorder writes no footer) and reads with
    ``canflock.recording.read``. complete: the recorder closed every file; else (a recorder
    killed, as by kill -9) every file but the newest, which reads up to its last whole
    message."""
    from canflock.recording import parts
    from canflock.recording.read import RecordingError, read
    from canflock.recording.viewer import rerun_binary

    files = parts.find(path)
    if not files[0].exists():
        return f"no {path.name}"
    binary = rerun_binary()
    if binary is None:
        return "no rerun binary to check the recording"
    for i, file in enumerate(files):
        cmd = [binary, "rrd", "verify", "--check-footers", "false", str(file)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
        if done.returncode != 0:
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["?"]
            return f"{file.name}: rerun rrd verify failed: {tail[0][:160]}"
        try:
            rec = read(file)
        except RecordingError as exc:
            return str(exc)
        if (complete or i < len(files) - 1) and not rec.complete:
            return f"{file.name}: not closed by the recorder (cut short)"
    return None


def unreadable_parts(run: Path) -> list[str]:
    """The nodes' sample parts (``nodes/<name>/part-*.npz``) that do not read back whole, the
    newest of each node too (a kill -9 of its writer included), and gaps in their numbering;
    [] when every part reads."""
    out = []
    nodes = run / "nodes"
    for name in sample_names(nodes) if nodes.is_dir() else []:
        files = part_files(nodes, name)
        numbers = [int(p.stem.split("-")[1]) for p in files]
        if numbers != list(range(len(numbers))):
            out.append(f"nodes/{name}: parts missing between {numbers[0]} and {numbers[-1]}")
        try:
            for _ in iter_parts(nodes, name):
                pass
        except SamplesError as exc:
            out.append(str(exc).replace(str(run) + "/", ""))
    return out


def tracebacks(run: Path) -> list[str]:
    """Logs with a Python traceback (a crash is never an acceptable outcome)."""
    logs = run / "logs"
    if not logs.is_dir():
        return []
    return [p.stem for p in sorted(logs.glob("*.log")) if b"Traceback" in p.read_bytes()]


@dataclass
class Follower:
    name: str
    stats: dict[str, Any] | None
    arrays: dict[str, np.ndarray] | None

    def status_at(self, t_bus: float) -> str | None:
        """The follower's status in its last period before bus time ``t_bus`` (RUNNING also
        for EXTRAPOLATING: running on an extrapolated reference), None without samples."""
        if self.arrays is None or not np.isfinite(self.arrays["t0"][0]):
            return None
        t = self.arrays["t0"][0] + self.arrays["sample_t"]
        k = np.searchsorted(t, t_bus) - 1
        if k < 0:
            return None
        st = MotorStatus(int(self.arrays["sample_status"][k]))
        return MotorStatus.RUNNING.name if st == MotorStatus.EXTRAPOLATING else st.name


def followers(run: Path, n: int) -> list[Follower]:
    out = []
    for i in range(1, n + 1):
        name = f"motor-{i}"
        stats = load_json(run / "nodes" / f"{name}.json")
        try:
            arrays = read_samples(run / "nodes", name)
        except SamplesError:
            arrays = None
        out.append(Follower(name, stats, arrays))
    return out


def first_safe_stop(f: Follower, after: float) -> float | None:
    """Bus time of the follower's first safe-stop period at or after ``after``."""
    if f.arrays is None or not np.isfinite(f.arrays["t0"][0]):
        return None
    t = f.arrays["t0"][0] + f.arrays["sample_t"]
    hit = np.nonzero((f.arrays["sample_status"] == MotorStatus.SAFE_STOP) & (t >= after))[0]
    return float(t[hit[0]]) if hit.size else None


def reference_gaps(f: Follower, window: tuple[float, float]) -> tuple[int, int]:
    """Reference frames the follower missed (E2E counter gaps, 8-bit counter): inside the
    fault's window and outside it."""
    if f.arrays is None or f.arrays["rx_counter"].size < 2:
        return 0, 0
    return counter_gaps(f.arrays["rx_counter"], f.arrays["rx_rx_timestamp"], window)


def counter_gaps(counters: Any, ts: Any, window: tuple[float, float]) -> tuple[int, int]:
    """Frames missing from a sequence of 8-bit E2E counters received at times ``ts``: those
    whose gap overlaps ``window`` and the others."""
    c: np.ndarray = np.asarray(counters, dtype=np.int64)
    missed = (np.diff(c) - 1) % 256
    t = np.asarray(ts, dtype=float)
    inside = (t[1:] >= window[0]) & (t[:-1] <= window[1])
    return int(missed[inside].sum()), int(missed[~inside].sum())


def wire_reference_gaps(log: Path | Sequence[Path], window: tuple[float, float]) -> tuple[int, int]:
    """Reference frames missing from the bus log (one file or its segments in order; E2E
    counter gaps): the bus lost them for every receiver, or never carried them. Inside the
    fault's window and outside it."""
    if isinstance(log, Path) and not log.exists():
        return 0, 0
    msg = codec().by_id(REFERENCE_ID)
    counters, ts = [], []
    try:
        for m in read_frames(log):
            if m.arbitration_id == REFERENCE_ID and len(m.data) == msg.length:
                counters.append(msg.decode(bytes(m.data)).counter)
                ts.append(m.timestamp)
    except Exception:
        pass  # a cut last line: the frames before it count
    return counter_gaps(counters, ts, window) if len(counters) > 1 else (0, 0)


# -- judging one run ----------------------------------------------------------------------------


def judge(fr: FaultRun, rig: Rig) -> Row:
    """The table row of one fault run (see the module docstring): its detections, its
    outcome's checks and its data-lost account, each from what the watch saw and the run
    folder."""
    f, obs = fr.fault, fr.obs
    row = Row(f.name, f.title, [], "")
    if fr.error:
        row.failures.append(f"the run failed: {fr.error}")
    row.failures += obs.notes if f.outcome != "disk_full" else []
    if obs.injected_at is None:
        row.failures.append("the fault was never injected (the run ended first)")
        return row
    t_inj = obs.injected_at
    t_end = obs.restored_at if obs.restored_at is not None else t_inj
    motors = followers(fr.run, rig.scenario.n)
    row.detections = detections(f, obs, motors, rig, (t_inj, t_end))
    row.failures += [f"not detected: {d.kind}" for d in row.detections if not d.ok]
    rec = recorder_stats(fr.run)
    row.outcome, failures, finals = outcome(fr, motors, rec)
    row.failures += failures
    row.failures += unreadable_parts(fr.run)
    lost = data_lost(fr, motors, rec, (t_inj, t_end))
    row.data_lost = lost.text
    row.failures += lost.failures
    row.figures = {
        "hb_period_s": rig.network.heartbeat_ms / 1000.0,
        "finals": finals,
        "refs_missed_in_fault": lost.refs_in_fault,
        "refs_missed_outside": lost.refs_outside,
        "refs_refused": lost.refs_refused,
        "refs_not_on_the_bus": list(lost.refs_not_on_the_bus),
        "recorder": None if rec is None else {k: rec[k] for k in ("logged", "missed", "restarts")},
        "samples_lost": lost.samples_lost,
        "bus_log_frames": lost.bus_log_frames,
        "bus_frames": lost.bus_frames,
        "dead": fr.dead,
        "warnings": fr.warnings,
        "events": [(round(t - t_inj, 6), k) for t, k in obs.events],
    }
    return row


def detections(
    f: Fault, obs: Observation, motors: list[Follower], rig: Rig, fault: tuple[float, float]
) -> list[Detection]:
    """Each detection the fault must cause, with its bound and its delay: from the fault's start
    ``fault[0]`` (from its end ``fault[1]`` for "... back" and "... resumed"). A follower's
    reference timeout is read from its own samples, the rest from what the watch saw."""
    t_inj, t_end = fault
    out = []
    for kind in f.expect:
        what, _, who = kind.partition(":")
        since = t_end if what.endswith(("back", "resumed")) else t_inj
        if what == "reference timeout":
            m = next((x for x in motors if x.name == who), None)
            seen = first_safe_stop(m, t_inj) if m is not None else None
        else:
            seen = obs.first(kind, since)
        delay = None if seen is None else max(0.0, seen - since)
        out.append(Detection(kind, bound_s(kind, rig), delay))
    return out


def outcome(
    fr: FaultRun, motors: list[Follower], rec: dict[str, Any] | None
) -> tuple[str, list[str], dict[str, str | None]]:
    """(the outcome's words, the failures of its checks, every follower's state at the end).
    Checked: no crash, finite control efforts, a recording that reads back, the followers'
    states at the end (``OUTCOMES``), and what the outcome itself asks for."""
    f, obs, run = fr.fault, fr.obs, fr.run
    want = OUTCOMES[f.outcome]
    failures = []
    # the state of the rig just before the stop command (after it the leader falls silent)
    t_stop = (obs.stopped_at or math.inf) - 0.05
    finals = {m.name: m.status_at(t_stop) for m in motors}
    for name in tracebacks(run):
        failures.append(f"{name} crashed (traceback in logs/{name}.log)")
    for m in motors:
        if m.arrays is not None and not np.all(np.isfinite(m.arrays["sample_u"])):
            failures.append(f"{m.name}: a non-finite control effort")
    if f.zenoh and f.outcome != "disk_full":
        bad_rrd = check_rrd(run / "demo.rrd", complete=f.target != "recorder")
        if bad_rrd:
            failures.append(bad_rrd)
    if f.outcome == "disk_full":
        lost = sorted({k.split(":", 1)[1] for _, k in obs.events if k.startswith("heartbeat lost")})
        if lost:
            failures.append(f"heartbeats lost on a full disk: {', '.join(lost)}")
    for m in motors:
        held = want.followers == "all" or (want.followers == "others" and m.name != f.target)
        if held and finals.get(m.name) != want.state:
            failures.append(f"{m.name} was {finals.get(m.name) or 'without samples'} at the end")
    no_gap = rec is not None and rec["missed"] + rec["restarts"] == 0
    if f.outcome == "rig_runs_zenoh_gap" and no_gap:
        failures.append("the recorder counted no gap and no restart")
    if f.outcome == "disk_full":
        failures += disk_full_checks(run, fr.warnings)
    return want.says.format(target=f.target), failures, finals


@dataclass
class DataLost:
    """What the receivers of one run missed (see the module docstring): the row's words, the
    failures (frames lost outside the fault, a bus log short of frames), the counts."""

    text: str
    failures: list[str]
    refs_in_fault: int  # reference frames the followers missed
    refs_outside: int
    refs_refused: int  # refused by the followers (late or bad), counted
    refs_not_on_the_bus: tuple[int, int]  # in the fault, outside it
    samples_lost: int | None  # by the recorder (None: no account)
    bus_log_frames: int
    bus_frames: int | None  # the bus's own count (None: no bus.json)


def data_lost(
    fr: FaultRun, motors: list[Follower], rec: dict[str, Any] | None, fault: tuple[float, float]
) -> DataLost:
    """The data-lost account of one run whose fault lasted from ``fault[0]`` to ``fault[1]``."""
    f, run = fr.fault, fr.run
    window = (fault[0], fault[1] + WINDOW_SLACK_S)
    if (f.target == "leader" and f.restore_s is None) or f.target == "broker":
        window = (fault[0], math.inf)  # nothing comes back: everything after is the fault's
    if f.outcome == "disk_full":  # the disk stays full: the parts the nodes could not write
        window = (fault[0], math.inf)  # from then on are missing, their receptions with them
    inside, outside, refused = _references_missed([m for m in motors if m.name != f.target], window)
    bus = load_json(run / "bus.json")
    log = bus_log_files(run)
    logged, log_problem = read_bus_log(log)
    bus_frames = bus["bus"]["frames"] if bus else None
    wire_in, wire_out = wire_reference_gaps(log, window)
    parts = [f"refs missed: {inside} in the fault, {outside} outside"]
    if outside:
        parts[0] += f" ({refused} refused by the followers as late or bad, counted)"
    parts.append(f"refs the bus never carried: {wire_in} in the fault, {wire_out} outside")
    if bus and bus["bus"]["lost_frames"]:
        parts.append(f"bus dropped {bus['bus']['lost_frames']}")
    zenoh_lost = samples_lost(run, rec)
    if zenoh_lost is not None:
        parts.append(f"recorder missed {zenoh_lost} samples")
    if rec is not None and rec["restarts"]:
        parts.append(f"the recorder saw the bridge restart ({rec['restarts']} keys)")
    if bus_frames is None and logged:
        parts.append(f"bus.log {logged} frames, to the fault")
    if bus_frames is not None and f.outcome != "disk_full":
        parts.append(f"bus.log {logged}/{bus_frames - bus['bus']['lost_frames']}")
    failures = []
    # outside the fault the bus must have carried every reference, and a follower may miss
    # one only by refusing it (counted: late on an overloaded host, or bad)
    whole_log = f.target != "broker" and f.outcome != "disk_full"
    if wire_out and whole_log:
        failures.append(f"{wire_out} reference frames lost on the bus outside the fault")
    if outside > refused:
        failures.append(f"{outside - refused} reference frames lost outside the fault")
    if log_problem and f.outcome != "disk_full" and f.target != "broker":
        failures.append(f"bus.log: {log_problem}")
    if f.target == "broker" and log_problem and "cut" not in log_problem:
        failures.append(f"bus.log: {log_problem}")
    # the log is a receiver too: a frame lost for every receiver is not in it
    on_wire = None if bus is None else bus_frames - bus["bus"]["lost_frames"]
    if on_wire is not None and logged != on_wire and f.outcome != "disk_full":
        failures.append(f"bus.log has {logged} of the {on_wire} frames received")
    return DataLost(
        "; ".join(parts), failures, inside, outside, refused, (wire_in, wire_out), zenoh_lost,
        logged, bus_frames,
    )  # fmt: skip


def _references_missed(motors: list[Follower], window: tuple[float, float]) -> tuple[int, int, int]:
    """Reference frames the followers missed inside ``window`` and outside it, and those they
    refused (late or bad, counted)."""
    inside = outside = refused = 0
    for m in motors:
        i, o = reference_gaps(m, window)
        inside, outside = inside + i, outside + o
        if m.stats is not None:
            refused += sum(m.stats["frames"]["rejected"].values())
    return inside, outside, refused


def samples_lost(run: Path, rec: dict[str, Any] | None) -> int | None:
    """Samples the bridge published and the recorder never got: its counted gaps, and per key
    what the bridge published after the recorder's last sample (None: no account)."""
    bridge = load_json(run / "nodes" / "bridge.json")
    if rec is None or bridge is None or "seq" not in bridge:
        return None
    tail = 0
    for key, k in rec["keys"].items():
        published = bridge["seq"].get(key)  # both name keys below canflock/<rig>/
        if published is not None:
            tail += max(0, published - 1 - k["last_seq"])
    return int(rec["missed"]) + tail


def disk_full_checks(run: Path, warnings: list[str]) -> list[str]:
    """A full disk: a clear message (the supervisor's, or a node's log where it got written),
    and every file that is there reads back completely."""
    out = []
    said = [w for w in warnings if "full" in w or "No space" in w]
    said += [
        p.stem
        for p in sorted((run / "logs").glob("*.log"))
        if b"No space left" in p.read_bytes() or b"disk is full" in p.read_bytes()
    ]
    if not said:
        out.append("nothing says the disk is full")
    for p in sorted(run.rglob("*.json")):
        try:
            json.loads(p.read_text())
        except ValueError:
            out.append(f"{p.relative_to(run)} is not complete JSON")
    for p in sorted(run.rglob("*.npz")):
        try:
            with np.load(p) as z:
                [z[k] for k in z.files]
        except Exception:
            out.append(f"{p.relative_to(run)} does not read back")
    if log := bus_log_files(run):
        _, problem = read_bus_log(log)
        if problem:
            out.append(f"{log[0].name if len(log) == 1 else 'the bus log'}: {problem}")
    if (run / "demo.rrd").exists():
        bad = check_rrd(run / "demo.rrd", complete=False)
        if bad:
            out.append(bad)
    return out
