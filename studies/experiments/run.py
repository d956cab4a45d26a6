"""Running a sweep (``canflock experiment``): results.jsonl, resume, one row per run.

``run_sweep(plan, out)`` runs every (point, mode, repetition) of the plan that the output
folder does not have yet and appends each finished run to ``out/results.jsonl`` (one JSON line,
flushed and fsynced), so an interrupted sweep resumes where it stopped; failed runs are run
again. ``virtual`` runs go to a process pool (``jobs``, spawn context); ``realtime`` and
``vcan`` runs use the real clock and run one at a time, after the virtual ones. ``stop()``
ends the sweep after the run in progress (a measured run in progress is not kept: Ctrl-C
reaches the demo's node processes too). At the end the tables, plots and report are written
(``canflock.studies.experiments.report``).

A mode is a function ``RunRequest -> PointResult`` (``canflock.studies.experiments.modes``);
tests pass their own.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import queue
import shutil
import signal
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from canflock.rig import scenario_file
from canflock.rig.sweep import MEASURED
from canflock.studies.experiments.modes import (
    MODE_FUNCTIONS,
    Mode,
    RunRequest,
    check_vcan,
    vcan_mode,
)
from canflock.studies.experiments.plan import Plan, Point
from canflock.studies.experiments.point import PointResult
from canflock.studies.experiments.results import (
    LATENCY_EDGES_S,
    PLAN,
    RESULTS,
    append_record,
    done_keys,
    read_records,
)

Progress = Callable[[str, int], None]


# --- one run as one row ------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """What a worker needs for one run (picklable: the mode is a module-level function)."""

    request: RunRequest
    mode: Mode
    inputs: dict[str, Any]
    bound: dict[str, Any]
    sweep_hash: str


def execute(task: Task) -> dict[str, Any]:
    """Run one task; its results.jsonl record (status "failed" with the error if the mode
    raised). KeyboardInterrupt passes through."""
    req = task.request
    start = time.perf_counter()
    record: dict[str, Any] = {
        "sweep": task.sweep_hash,
        "point": req.point,
        "mode": req.mode,
        "rep": req.rep,
        "seed": req.seed,
    }
    try:
        result = task.mode(req)
        rrd = _recording(req, result)
        row, hist = to_row(task.inputs, task.bound, result)
        row["rrd"] = rrd
        record.update(status="ok", row=row, hist=hist)
    except Exception as exc:
        last = traceback.format_exception_only(exc)[-1].strip()
        record.update(status="failed", error=last, row={**task.inputs, "error": last}, hist={})
    record["row"].update(point=req.point, mode=req.mode, rep=req.rep, seed=req.seed)
    record["row"]["status"] = record["status"]
    record["wall_s"] = time.perf_counter() - start
    return record


def _recording(req: RunRequest, result: PointResult) -> str | None:
    """The run's .rrd (rep 0 with rrd asked for): the trajectory replayed, or the demo's own."""
    if req.rrd is None:
        return None
    req.rrd.parent.mkdir(parents=True, exist_ok=True)
    if result.trajectory is not None:
        from canflock.studies.reproduce.recording import record_trajectory

        record_trajectory(result.trajectory, f"p{req.point}", req.rrd)
    elif result.run_dir is not None and (result.run_dir / "demo.rrd").exists():
        shutil.copyfile(result.run_dir / "demo.rrd", req.rrd)
    else:
        return None
    return str(req.rrd.relative_to(req.rrd.parent.parent))


def _pct(x: np.ndarray) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def _worst(values: list[float | None]) -> float | None:
    ok = [v for v in values if v is not None and math.isfinite(v)]
    return max(ok) if ok else None


def _hist(x: np.ndarray) -> list[int]:
    x = x[np.isfinite(x)]
    clipped = np.clip(x, LATENCY_EDGES_S[0], LATENCY_EDGES_S[-1])
    return [int(c) for c in np.histogram(clipped, LATENCY_EDGES_S)[0]]


def metric_columns(m: Mapping[str, Any]) -> dict[str, Any]:
    """The control metrics of a ``Summary.as_dict()`` as flat columns (per-follower lists as
    their maximum)."""
    out: dict[str, Any] = {"J": m.get("J")}
    for reading, v in (m.get("J_by_reading") or {}).items():
        out[f"J_{reading}"] = v
    for band, v in (m.get("t_track_all_s") or {}).items():
        out[f"t_track_all_s_{band}"] = v
    for band, v in (m.get("t_sync_s") or {}).items():
        out[f"t_sync_s_{band}"] = v
    for key, col in (
        ("steady_state_error_rad", "steady_error_max_rad"),
        ("max_error_rad", "max_error_max_rad"),
        ("chattering_per_s", "chattering_max_per_s"),
    ):
        out[col] = _worst(list(m.get(key) or []))
    out["diverged_at_s"] = m.get("diverged_at_s")
    return out


def to_row(
    inputs: Mapping[str, Any], bound: Mapping[str, Any], r: PointResult
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(row, histograms) of one run: inputs, metrics, bus, latency (per follower and
    overall), loop lateness (worst follower), the analysis bound and the flag.

    flagged: the worst follower's reference latency p99 exceeds the Reference frame's
    worst-case response time plus the added delay's p99 (``Bound.limit_s``). p99, not max:
    one late wake-up of the OS is not a property of the bus; the p99 of wire time + delay is
    at most R + the delay's p99 whenever the analysis holds.
    """
    row: dict[str, Any] = dict(inputs)
    row.update(metric_columns(r.metrics))
    row.update(
        bus_load=r.bus_load,
        frames_lost=r.frames_lost,
        frames_rejected=r.frames_rejected,
        safe_stops=r.safe_stops,
    )
    hist: dict[str, Any] = {}
    for q in ("p50", "p99", "max", "worst_p99"):
        row[f"latency_{q}_s"] = None  # present in every row, None without latency data
    row["latency_n"] = 0
    per = {i: _pct(np.asarray(x, dtype=float)) for i, x in sorted(r.reference_latency_s.items())}
    if r.reference_latency_s:
        every = np.concatenate([np.asarray(x, dtype=float) for x in r.reference_latency_s.values()])
        row.update({f"latency_{q}_s": v for q, v in _pct(every).items()})
        row["latency_n"] = int(np.isfinite(every).sum())
        row["latency_worst_p99_s"] = _worst([p["p99"] for p in per.values()])
        for i, p in per.items():
            row.update({f"latency_{q}_s_f{i}": v for q, v in p.items()})
        hist["latency"] = _hist(every)
    late: dict[int, dict[str, float | None]] = {}
    if r.loop_lateness_s is not None:
        late = {i: _pct(np.asarray(x, dtype=float)) for i, x in r.loop_lateness_s.items()}
        ticks = [np.asarray(x, dtype=float) for x in r.loop_lateness_s.values()]
        if ticks:
            hist["lateness"] = _hist(np.concatenate(ticks))
    elif isinstance(r.extra.get("loop_lateness"), Mapping):
        late = dict(r.extra["loop_lateness"])
    row["loop_lateness_p50_s"] = _worst([v.get("p50") for v in late.values()])
    row["loop_lateness_p99_s"] = _worst([v.get("p99") for v in late.values()])
    for key, value in r.extra.items():
        if key not in row and (value is None or isinstance(value, (bool, int, float, str))):
            row[key] = value
    row.update({f"bound_{k}": v for k, v in bound.items()})
    limit = bound.get("limit_s")
    seen = row.get("latency_worst_p99_s")
    row["flagged"] = False
    row["flag"] = ""
    if limit is not None and seen is not None and seen > limit + 1e-9:
        row["flagged"] = True
        row["flag"] = f"latency p99 {seen * 1e6:.0f} us > bound {limit * 1e6:.0f} us"
    return {k: _plain(v) for k, v in row.items()}, hist


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def inputs_of(point: Point, mode: str, rep: int, seed: int) -> dict[str, Any]:
    """The input columns of a run: ids, the axis values and the rig's main settings."""
    rig = point.rig
    row: dict[str, Any] = {"point": point.id, "label": point.label, "mode": mode, "rep": rep}
    row["seed"] = seed
    for k, v in point.axes.items():
        row[k] = v if isinstance(v, (bool, int, float, str)) else json.dumps(v, sort_keys=True)
    for k, v in (
        ("followers", rig.scenario.n),
        ("controller_kind", rig.scenario.controller.kind),
        ("bitrate", rig.bus.bitrate),
        ("layout", rig.network.layout),
        ("control_hz", rig.scenario.rates.control_hz),
        ("reference_hz", rig.reference_hz),
        ("duration_s", rig.scenario.duration_s),
    ):
        row.setdefault(k, v)
    return row


# --- the output folder ------------------------------------------------------------------------

OWN_FILES = (RESULTS, PLAN, "sweep.toml", "results.csv", "results.json", "report.md")
OWN_DIRS = ("plots", "runs", "rrd")


def clear(out: Path) -> None:
    """Remove what a sweep wrote into ``out`` (nothing else)."""
    for name in OWN_FILES:
        (out / name).unlink(missing_ok=True)
    for name in OWN_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


# --- the sweep ---------------------------------------------------------------------------------


@dataclass
class Outcome:
    """What ``run_sweep`` did: runs in the plan, already done before, run now, failed now."""

    total: int
    already: int
    ran: int = 0
    failed: int = 0
    interrupted: bool = False
    files: list[Path] = field(default_factory=list)


def run_sweep(
    plan: Plan,
    out: Path,
    *,
    modes: Mapping[str, Mode] | None = None,
    jobs: int = 1,
    fresh: bool = False,
    rrd: bool | None = None,
    progress: Progress | None = None,
    stop: Callable[[], bool] | None = None,
    report: bool = True,
) -> Outcome:
    """Run what ``out`` does not have yet (see the module docstring); write the report."""
    functions = dict(MODE_FUNCTIONS) | dict(modes or {})
    if "vcan" in plan.sweep.modes and functions["vcan"] is vcan_mode:
        check_vcan()
    out.mkdir(parents=True, exist_ok=True)
    if fresh:
        clear(out)
    (out / PLAN).write_text(json.dumps(plan.to_json(), indent=1, sort_keys=True) + "\n")
    if plan.sweep.path is not None:
        shutil.copyfile(plan.sweep.path, out / "sweep.toml")
    h = plan.sweep.hash
    done = done_keys(read_records(out), h)
    want_rrd = plan.sweep.rrd if rrd is None else rrd
    tasks: list[Task] = []
    runs = list(plan.runs())
    for point, mode, rep in runs:
        if (point.id, mode, rep) in done:
            continue
        seed = plan.sweep.seed + rep
        data = point.run_data(seed)
        request = RunRequest(
            point=point.id,
            label=point.label,
            mode=mode,
            rep=rep,
            seed=seed,
            rig=scenario_file.rig_from_dict(data, plan.sweep.base_label),
            data=data,
            run_dir=out / "runs" / f"{point.id}-{mode}-r{rep}",
            rrd=out / "rrd" / f"{point.id}-{mode}.rrd" if want_rrd and rep == 0 else None,
        )
        inputs = inputs_of(point, mode, rep, seed)
        tasks.append(Task(request, functions[mode], inputs, point.bound.as_dict(), h))
    outcome = Outcome(total=len(runs), already=len(runs) - len(tasks))
    stopped = stop or (lambda: False)

    def keep(record: dict[str, Any]) -> None:
        append_record(out, record)
        outcome.ran += 1
        outcome.failed += record["status"] != "ok"
        if progress:
            progress(f"{record['mode']} {record['row'].get('label', '')} r{record['rep']}", 1)

    virtual = [t for t in tasks if t.request.mode not in MEASURED]
    measured = [t for t in tasks if t.request.mode in MEASURED]
    if jobs > 1 and len(virtual) > 1:
        outcome.interrupted = _pool(virtual, jobs, keep, stopped)
    else:
        outcome.interrupted = _sequential(virtual, keep, stopped)
    if not outcome.interrupted:
        outcome.interrupted = _sequential(measured, keep, stopped)
    if report:
        from canflock.studies.experiments.report import write_report

        outcome.files = write_report(out)
    return outcome


def _sequential(
    tasks: list[Task], keep: Callable[[dict[str, Any]], None], stop: Callable[[], bool]
) -> bool:
    """Run tasks here, one after the other; True if interrupted."""
    for task in tasks:
        if stop():
            return True
        try:
            record = execute(task)
        except KeyboardInterrupt:
            return True
        if task.request.mode in MEASURED and stop():
            return True  # Ctrl-C reached the demo's nodes as well: this run is not kept
        keep(record)
    return False


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop


def _pool(
    tasks: list[Task], jobs: int, keep: Callable[[dict[str, Any]], None], stop: Callable[[], bool]
) -> bool:
    """Run tasks in ``jobs`` spawned processes, at most ``jobs`` at a time; True if
    interrupted (the runs in progress at ``stop()`` are kept, a KeyboardInterrupt drops them)."""
    ctx = multiprocessing.get_context("spawn")
    done: queue.SimpleQueue[Any] = queue.SimpleQueue()
    pending = list(reversed(tasks))
    size = min(jobs, len(tasks))
    with ctx.Pool(size, initializer=_ignore_sigint) as pool:
        busy = 0
        try:
            while True:
                while pending and busy < size and not stop():
                    pool.apply_async(
                        execute, (pending.pop(),), callback=done.put, error_callback=done.put
                    )
                    busy += 1
                if busy == 0:
                    return bool(pending)
                record = done.get()
                busy -= 1
                if isinstance(record, BaseException):
                    raise record
                keep(record)
        except KeyboardInterrupt:
            pool.terminate()
            return True
