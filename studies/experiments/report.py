"""The output folder of a sweep, from ``plan.json`` and ``results.jsonl`` alone.

``write_report(out)`` writes ``results.csv`` and ``results.json`` (one row per run of the plan,
every input and metric; the last record of a run wins), ``plots/*.png`` (J and convergence
time against each axis with the spread over repetitions, reference latency histograms, bus
load against the follower count, one mode against another) and ``report.md`` with the plots
inlined, the medians per point, the flagged points and, for sweeps with several modes, the
difference between the modes per point. ``canflock experiment report OUT`` calls it again.

report.md is the template ``report.md.j2`` (beside this module) filled from ``report_data``:
the plan, the counts, and the tables' rows as numbers (None where there is none), which the
template formats.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from canflock.rig.sweep import MEASURED
from canflock.studies.experiments.plots import median, mode_pairs, num, write_plots
from canflock.studies.experiments.results import PLAN, RESULTS, read_records
from canflock.studies.report import render

PACKAGE = __package__ or "canflock.studies.experiments"

FIRST = ("point", "label", "mode", "rep", "seed", "status", "error")
RIG = ("followers", "controller_kind", "bitrate", "layout", "control_hz", "reference_hz",
       "duration_s")  # fmt: skip
METRICS = (
    "J", "t_track_all_s_0.01", "t_track_all_s_0.05", "t_sync_s_0.01", "t_sync_s_0.05",
    "steady_error_max_rad", "max_error_max_rad", "chattering_max_per_s", "diverged_at_s",
    "safe_stops", "frames_lost", "frames_rejected", "bus_load", "latency_p50_s",
    "latency_p99_s", "latency_max_s", "latency_n", "latency_worst_p99_s", "loop_lateness_p50_s",
    "loop_lateness_p99_s", "bound_reference_s", "bound_state_s", "bound_utilization",
    "bound_schedulable", "bound_delay_q99_s", "bound_limit_s", "flagged", "flag", "rrd",
)  # fmt: skip


class ReportError(Exception):
    """An output folder without a sweep in it."""


def load(out: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(plan, records): the plan and, in plan order, the last record of each of its runs."""
    try:
        plan = json.loads((out / PLAN).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ReportError(f"{out}: no sweep here ({PLAN}: {exc})") from None
    last = {}
    for rec in read_records(out):
        if rec["sweep"] == plan["hash"]:
            last[(rec["point"], rec["mode"], int(rec["rep"]))] = rec
    ordered = []
    for mode in plan["modes"]:
        for p in plan["points"]:
            for rep in range(plan["repetitions"]):
                if (p["id"], mode, rep) in last:
                    ordered.append(last[(p["id"], mode, rep)])
    return plan, ordered


def columns(plan: dict[str, Any], rows: Sequence[dict[str, Any]]) -> list[str]:
    """Ids, axis values, rig settings, metrics in a fixed order, then the rest sorted."""
    present = {k for r in rows for k in r}
    axes = [a["label"] for a in plan["axes"]]
    head = [*FIRST, *(a for a in axes if a not in FIRST)]
    head += [k for k in (*RIG, *METRICS) if k in present and k not in head]
    return head + sorted(present - set(head))


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_tables(out: Path, plan: dict[str, Any], records: Sequence[dict[str, Any]]) -> list[Path]:
    """results.csv and results.json, one row per run."""
    rows = [r["row"] for r in records]
    cols = columns(plan, rows)
    full = [{c: r.get(c) for c in cols} for r in rows]
    with (out / "results.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for r in full:
            w.writerow([_cell(r[c]) for c in cols])
    (out / "results.json").write_text(json.dumps(full, indent=1) + "\n")
    return [out / "results.csv", out / "results.json"]


# --- statistics ---------------------------------------------------------------------------------


def per_point(
    plan: dict[str, Any], records: Sequence[dict[str, Any]]
) -> list[tuple[dict[str, Any], str, list[dict[str, Any]]]]:
    """(point, mode, ok rows) in plan order, for the points with at least one record."""
    by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for rec in records:
        by[(rec["point"], rec["mode"])].append(rec["row"])
    out = []
    for mode in plan["modes"]:
        for p in plan["points"]:
            rows = by.get((p["id"], mode))
            if rows:
                out.append((p, mode, [r for r in rows if r.get("status") == "ok"]))
    return out


# --- report.md ---------------------------------------------------------------------------------


def _finite(v: float) -> float | None:
    """A table value for the template: None where there is no number (shown as "-")."""
    return v if math.isfinite(v) else None


def median_row(p: dict[str, Any], mode: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """One line of "Medians per point": the medians over the ok runs, the point's bound."""

    def med(key: str) -> float | None:
        return _finite(median(r.get(key) for r in rows))

    bound = p["bound"] or {}
    return {
        "id": p["id"],
        "label": p["label"],
        "mode": mode,
        "runs": len(rows),
        "J": med("J"),
        "t_all_s": med("t_track_all_s_0.05"),
        "latency_p99_s": med("latency_worst_p99_s"),
        "limit_s": _finite(num(bound.get("limit_s"))),
        "utilization": _finite(num(bound.get("utilization"))),
        "bus_load": med("bus_load"),
        "safe_stops": med("safe_stops"),
        "flagged": sum(bool(r.get("flagged")) for r in rows),
    }


def mode_rows(plan: dict[str, Any], records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The lines of "Modes against <first mode>": per point run in the first mode and another,
    the medians of both and the ratio of J."""
    first = plan["modes"][0]
    out = []
    for p, by in mode_pairs(plan, records):
        if first not in by:
            continue

        def of(key: str, mode: str, by: dict[str, list[dict[str, Any]]] = by) -> float:
            return median(r.get(key) for r in by[mode])

        j0 = of("J", first)
        for mode in plan["modes"][1:]:
            if mode not in by:
                continue
            j = of("J", mode)
            out.append(
                {
                    "label": p["label"],
                    "mode": mode,
                    "J_first": _finite(j0),
                    "J": _finite(j),
                    "J_ratio": _finite(j / j0 if j0 else math.nan),
                    "t_all_first_s": _finite(of("t_track_all_s_0.05", first)),
                    "t_all_s": _finite(of("t_track_all_s_0.05", mode)),
                    "latency_first_p99_s": _finite(of("latency_worst_p99_s", first)),
                    "latency_p99_s": _finite(of("latency_worst_p99_s", mode)),
                    "lateness_p99_s": _finite(of("loop_lateness_p99_s", mode)),
                }
            )
    return out


def report_data(
    out: Path,
    plan: dict[str, Any],
    records: Sequence[dict[str, Any]],
    plots: Sequence[tuple[str, Path]],
) -> dict[str, Any]:
    """What ``report.md.j2`` is filled from."""
    n_runs = sum(
        len(plan["modes"]) * plan["repetitions"] for p in plan["points"] if not p["skipped"]
    )
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") != "ok"]
    return {
        "plan": plan,
        "runs": {
            "ok": len(ok),
            "failed": len(failed),
            "of": n_runs,
            "unfinished": len(records) < n_runs,
        },
        "flagged": sorted({(r["row"]["label"], r["mode"]) for r in ok if r["row"].get("flagged")}),
        "medians": [median_row(p, mode, rows) for p, mode, rows in per_point(plan, records)],
        "measured": any(m in MEASURED for m in plan["modes"]),
        "first": plan["modes"][0],
        "modes": mode_rows(plan, records) if mode_pairs(plan, records) else None,
        "plots": [{"title": t, "path": path.relative_to(out).as_posix()} for t, path in plots],
        "failed": [
            {
                "label": r["row"].get("label", r["point"]),
                "mode": r["mode"],
                "rep": r["rep"],
                "error": r.get("error", ""),
            }
            for r in failed
        ],
        "skipped": [p for p in plan["points"] if p["skipped"]],
        "files": {"results": RESULTS, "plan": PLAN},
    }


def markdown(
    out: Path,
    plan: dict[str, Any],
    records: Sequence[dict[str, Any]],
    plots: Sequence[tuple[str, Path]],
) -> str:
    """The report's text: ``report.md.j2`` filled from ``report_data``."""
    return render(PACKAGE, "report.md.j2", **report_data(out, plan, records, plots))


def write_report(out: Path) -> list[Path]:
    """Tables, plots and report.md of the folder ``out``; the files written."""
    plan, records = load(out)
    files = write_tables(out, plan, records)
    plots = write_plots(out, plan, records)
    (out / "report.md").write_text(markdown(out, plan, records, plots))
    return [*files, *(p for _, p in plots), out / "report.md"]
