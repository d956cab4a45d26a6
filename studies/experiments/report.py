"""The output folder of a sweep, from ``plan.json`` and ``results.jsonl`` alone.

``write_report(out)`` writes ``results.csv`` and ``results.json`` (one row per run of the plan,
every input and metric; the last record of a run wins), ``plots/*.png`` (J and convergence
time against each axis with the spread over repetitions, reference latency histograms, bus
load against the follower count, one mode against another) and ``report.md`` with the plots
inlined, the medians per point, the flagged points and, for sweeps with several modes, the
difference between the modes per point. ``canflock experiment report OUT`` calls it again.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from canflock.rig.sweep import MEASURED
from canflock.studies.experiments.plots import median, mode_pairs, num, write_plots
from canflock.studies.experiments.run import PLAN, RESULTS, read_records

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


def _fmt(v: float, scale: float = 1.0, digits: int = 4) -> str:
    return "-" if not math.isfinite(v) else f"{v * scale:.{digits}g}"


def _fixed(v: float, scale: float, decimals: int = 0) -> str:
    """Microseconds and percent: fixed decimals."""
    return "-" if not math.isfinite(v) else f"{v * scale:.{decimals}f}"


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


def _table(head: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return lines


def markdown(
    out: Path,
    plan: dict[str, Any],
    records: Sequence[dict[str, Any]],
    plots: Sequence[tuple[str, Path]],
) -> str:
    """The report's text."""
    n_runs = sum(
        len(plan["modes"]) * plan["repetitions"] for p in plan["points"] if not p["skipped"]
    )
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") != "ok"]
    seeds = f"{plan['seed']}..{plan['seed'] + plan['repetitions'] - 1}"
    lines = [f"# Sweep {plan['name']}", ""]
    if plan["description"]:
        lines += [plan["description"], ""]
    lines += [
        f"- base scenario: `{plan['base']}`; modes: {', '.join(plan['modes'])}; "
        f"repetitions: {plan['repetitions']} (seeds {seeds}); duration: "
        f"{plan['duration_s'] if plan['duration_s'] is not None else 'the base scenario'}"
        f"{' s' if plan['duration_s'] is not None else ''}; sweep hash `{plan['hash']}`",
        "- axes: "
        + "; ".join(
            f"**{a['label']}** ({a['kind']}): {', '.join(map(str, a['values']))}"
            for a in plan["axes"]
        ),
        f"- runs: {len(ok)} ok, {len(failed)} failed, of {n_runs}"
        + (" (the sweep did not finish: run it again to resume)" if len(records) < n_runs else ""),
        "",
        "Latency is the reference frame's, from the leader's send to a follower's receipt; the "
        "bound is the response-time analysis of the point's frame set (Davis et al. 2007) plus "
        "the 99th percentile of the added delay. A run is flagged when its worst follower's "
        "latency p99 exceeds it.",
        "",
    ]
    skipped = [p for p in plan["points"] if p["skipped"]]
    flagged = sorted({(r["row"]["label"], r["mode"]) for r in ok if r["row"].get("flagged")})
    lines += ["## Flagged points", ""]
    lines += [f"- {label} ({mode})" for label, mode in flagged] or ["None."]
    lines += ["", "## Medians per point", ""]
    body = []
    for p, mode, rows in per_point(plan, records):

        def med(key: str, rows: list[dict[str, Any]] = rows) -> float:
            return median(r.get(key) for r in rows)

        bound = p["bound"] or {}
        body.append(
            [
                f"`{p['id']}`",
                p["label"],
                mode,
                f"{len(rows)}",
                _fmt(med("J")),
                _fmt(med("t_track_all_s_0.05"), digits=3),
                _fixed(med("latency_worst_p99_s"), 1e6),
                _fixed(num(bound.get("limit_s")), 1e6),
                _fixed(num(bound.get("utilization")), 100, 1),
                _fixed(med("bus_load"), 100, 1),
                _fmt(med("safe_stops"), digits=3),
                f"{sum(bool(r.get('flagged')) for r in rows)}",
            ]
        )
    lines += _table(
        [
            "id",
            "point",
            "mode",
            "runs",
            "J",
            "t all 0.05 (s)",
            "latency p99 (us)",
            "bound + delay (us)",
            "model util. (%)",
            "bus load (%)",
            "safe stops",
            "flagged",
        ],
        body,
    )
    if any(m in MEASURED for m in plan["modes"]):
        lines += [
            "",
            "Bus load is the bus's own measure: in the measured modes the broker's, over its "
            "whole life (the start-up before the start command included), so it reads below the "
            "modelled utilization of the frame set.",
        ]
    pairs = mode_pairs(plan, records)
    if pairs:
        first = plan["modes"][0]
        lines += ["", f"## Modes against {first}", ""]
        lines += ["Medians per point; ratio = other mode / " + first + ".", ""]
        body = []
        for p, by in pairs:
            if first not in by:
                continue

            def of(key: str, mode: str, by: dict[str, list[dict[str, Any]]] = by) -> float:
                return median(r.get(key) for r in by[mode])

            j0 = of("J", first)
            for mode in plan["modes"][1:]:
                if mode not in by:
                    continue
                j = of("J", mode)
                body.append(
                    [
                        p["label"],
                        mode,
                        _fmt(j0),
                        _fmt(j),
                        _fmt(j / j0 if j0 else math.nan, digits=3),
                        _fmt(of("t_track_all_s_0.05", first), digits=3),
                        _fmt(of("t_track_all_s_0.05", mode), digits=3),
                        _fixed(of("latency_worst_p99_s", first), 1e6),
                        _fixed(of("latency_worst_p99_s", mode), 1e6),
                        _fixed(of("loop_lateness_p99_s", mode), 1e6),
                    ]
                )
        lines += _table(
            [
                "point",
                "mode",
                f"J {first}",
                "J",
                "J ratio",
                f"t all 0.05 {first} (s)",
                "t all 0.05 (s)",
                f"latency p99 {first} (us)",
                "latency p99 (us)",
                "loop lateness p99 (us)",
            ],
            body,
        )
    if plots:
        lines += ["", "## Plots", ""]
        for title, path in plots:
            lines += [f"### {title}", "", f"![{title}]({path.relative_to(out).as_posix()})", ""]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [
            f"- {r['row'].get('label', r['point'])} ({r['mode']}, repetition {r['rep']}): "
            f"{r.get('error', '')}"
            for r in failed
        ]
    if skipped:
        lines += ["", "## Points not run", ""]
        lines += [f"- {p['label']}: {p['skipped']}" for p in skipped]
    lines += [
        "",
        "## Files",
        "",
        f"- `results.csv`, `results.json`: one row per run; `{RESULTS}`: every run as it "
        f"finished; `{PLAN}`: the points; `plots/`",
        "",
    ]
    return "\n".join(lines)


def write_report(out: Path) -> list[Path]:
    """Tables, plots and report.md of the folder ``out``; the files written."""
    plan, records = load(out)
    files = write_tables(out, plan, records)
    plots = write_plots(out, plan, records)
    (out / "report.md").write_text(markdown(out, plan, records, plots))
    return [*files, *(p for _, p in plots), out / "report.md"]
