"""The figures of a sweep's report (``canflock.studies.experiments.report``), matplotlib.

J and convergence time against each axis (median over repetitions, bars from min to max; for
numeric axes also relative to the first value), reference latency histograms per mode with
each point's bound, bus load against the follower count beside the modelled utilization,
and J of one mode against another per point. Every function reads the rows of
``results.json`` and the plan, draws into ``path`` and returns it (None: nothing to draw).
Each draws on a ``matplotlib.figure.Figure`` of its own (no pyplot, no backend chosen here:
saving a figure to a .png renders it with Agg).
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from canflock.rig.sweep import shown
from canflock.studies.experiments.results import LATENCY_EDGES_S

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MAX_LINES = 8  # lines per plot; with more groups, some axes are merged into each line
MAX_HIST = 10  # points per latency histogram


# --- statistics --------------------------------------------------------------------------------


def num(v: Any) -> float:
    """A table value as a float (None: nan)."""
    if isinstance(v, bool) or v is None:
        return math.nan if v is None else float(v)
    return float(v) if isinstance(v, (int, float)) else math.nan


def median(values: Iterable[Any]) -> float:
    """The median of the finite values (nan if none)."""
    x = np.array([num(v) for v in values], dtype=float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def spread(values: Iterable[Any]) -> tuple[float, float, float]:
    """(median, min, max) of the finite values."""
    x = np.array([num(v) for v in values], dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return math.nan, math.nan, math.nan
    return float(np.median(x)), float(np.min(x)), float(np.max(x))


def mode_pairs(
    plan: dict[str, Any], records: Sequence[dict[str, Any]]
) -> list[tuple[dict[str, Any], dict[str, list[dict[str, Any]]]]]:
    """(point, mode -> ok rows) of the points run in more than one mode."""
    by: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for rec in records:
        if rec.get("status") == "ok":
            by[rec["point"]][rec["mode"]].append(rec["row"])
    return [(p, dict(by[p["id"]])) for p in plan["points"] if len(by.get(p["id"], {})) > 1]


# --- plots -------------------------------------------------------------------------------------


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "axis"


def _is_numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _color(k: int) -> str:
    from canflock.studies.figures import COLORS

    palette = (*COLORS, "#7f7f7f", "#bcbd22", "#17becf")  # matplotlib's tab10 completed
    return palette[k % len(palette)]


def _figure(width: float = 7.0, height: float = 4.2) -> tuple[Figure, Axes]:
    """A figure of its own and its axes (no pyplot: no global figure state, no backend)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    return fig, fig.subplots()


def _save(fig: Figure, path: Path) -> Path:
    from canflock.studies.figures import DPI

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _groups(
    plan: dict[str, Any], rows: Sequence[dict[str, Any]], label: str
) -> tuple[dict[str, list[dict[str, Any]]], list[str]]:
    """Rows by the values of the other axes (and the mode), one group a line; (groups, the
    axes merged into each line): every other axis if that makes at most MAX_LINES lines, else
    the first single axis that does, else none (one line per mode)."""
    others = [a["label"] for a in plan["axes"] if a["label"] != label]
    several = len(plan["modes"]) > 1
    for by in [others, *([o] for o in others), []]:
        groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in rows:
            parts = [f"{o}={r.get(o)}" for o in by] + ([str(r["mode"])] if several else [])
            groups[" ".join(parts) or str(r["mode"])].append(r)
        if len(groups) <= MAX_LINES or not by:
            return dict(groups), [o for o in others if o not in by]
    raise AssertionError("unreachable")


def plot_metric(
    plan: dict[str, Any],
    rows: Sequence[dict[str, Any]],
    axis: dict[str, Any],
    metric: str,
    ylabel: str,
    path: Path,
    relative: bool = False,
) -> Path | None:
    """``metric`` against one axis: the median over repetitions, bars from min to max;
    ``relative``: each line divided by its median at the axis's first value."""
    values = axis["values"]
    if len(values) < 2:
        return None
    numeric = _is_numeric(values)
    ok = [r for r in rows if r.get("status") == "ok"]
    groups, aggregated = _groups(plan, ok, axis["label"])
    fig, ax = _figure()
    drawn: list[float] = []
    positive = True
    for k, (name, members) in enumerate(groups.items()):
        xs, med, lo, hi = [], [], [], []
        for j, v in enumerate(values):
            m, a, b = spread(r.get(metric) for r in members if r.get(axis["label"]) == v)
            if math.isfinite(m):
                xs.append(float(v) if numeric else float(j))
                med.append(m)
                lo.append(m - a)
                hi.append(b - m)
                positive = positive and a > 0
        if not xs:
            continue
        if relative:
            ref = med[0]
            if not (xs[0] == (float(values[0]) if numeric else 0.0) and ref > 0):
                continue
            med, lo, hi = [m / ref for m in med], [x / ref for x in lo], [x / ref for x in hi]
        drawn += med
        color = _color(k)
        ax.errorbar(xs, med, yerr=[lo, hi], marker="o", ms=4, capsize=3, color=color, label=name)
    if not drawn:
        return None
    if not numeric:
        ax.set_xticks(range(len(values)), [str(v) for v in values])
    if positive and not relative and max(drawn) > 5 * min(drawn) > 0:
        ax.set_yscale("log")
    if relative:
        ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlabel(axis["label"])
    ax.set_ylabel(ylabel)
    merged = "over repetitions" + "".join(f", {a}" for a in aggregated)
    ax.set_title(
        f"{plan['name']}: {ylabel} against {axis['label']} (median, min..max {merged})", fontsize=9
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_latency(
    plan: dict[str, Any], records: Sequence[dict[str, Any]], mode: str, path: Path
) -> Path | None:
    """Reference latency histograms of up to MAX_HIST points of one mode (every repetition),
    each with its analysis bound + the added delay's p99 (dashed)."""
    counts: dict[str, np.ndarray] = {}
    limit: dict[str, float] = {}
    labels = {p["id"]: p["label"] for p in plan["points"]}
    for rec in records:
        h = (rec.get("hist") or {}).get("latency")
        if rec["mode"] != mode or rec.get("status") != "ok" or not h:
            continue
        counts[rec["point"]] = counts.get(rec["point"], np.zeros(len(h))) + np.asarray(h)
        limit[rec["point"]] = num(rec["row"].get("bound_limit_s"))
    if not counts:
        return None
    ids = list(counts)
    if len(ids) > MAX_HIST:
        ids = [ids[round(k)] for k in np.linspace(0, len(ids) - 1, MAX_HIST)]
    fig, ax = _figure()
    for k, pid in enumerate(ids):
        color = _color(k)
        c = counts[pid]
        ax.stairs(c / max(c.sum(), 1), LATENCY_EDGES_S, color=color, label=labels.get(pid, pid))
        if math.isfinite(limit[pid]):
            ax.axvline(limit[pid], color=color, ls="--", lw=0.8)
    ax.set_xscale("log")
    used = np.flatnonzero(np.sum([counts[pid] for pid in ids], axis=0))
    finite = [v for v in (limit[pid] for pid in ids) if math.isfinite(v) and v > 0]
    lo = min([LATENCY_EDGES_S[used[0]], *finite])
    hi = max([LATENCY_EDGES_S[used[-1] + 1], *finite])
    ax.set_xlim(lo / 2, hi * 2)
    ax.set_xlabel("reference latency, leader send to follower receipt (s)")
    ax.set_ylabel("share of frames")
    ax.set_title(
        f"{plan['name']} ({mode}): reference latency; dashed: bound + delay p99", fontsize=9
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_bus_load(plan: dict[str, Any], rows: Sequence[dict[str, Any]], path: Path) -> Path | None:
    """Bus load (measured by the bus, solid) and the frame set's modelled utilization (dashed)
    against the follower count."""
    axis = next((a for a in plan["axes"] if a["kind"] == "followers"), None)
    if axis is None or len(axis["values"]) < 2:
        return None
    ok = [r for r in rows if r.get("status") == "ok"]
    groups, _ = _groups(plan, ok, axis["label"])
    fig, ax = _figure()
    for k, (name, members) in enumerate(groups.items()):
        color = _color(k)
        xs = [v for v in axis["values"] if any(r.get(axis["label"]) == v for r in members)]
        load = [median(r.get("bus_load") for r in members if r.get(axis["label"]) == v) for v in xs]
        util = [
            median(r.get("bound_utilization") for r in members if r.get(axis["label"]) == v)
            for v in xs
        ]
        ax.plot(xs, load, marker="o", ms=4, color=color, label=name)
        ax.plot(xs, util, ls="--", color=color, lw=0.9)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlabel(axis["label"])
    ax.set_ylabel("bus load (fraction of the bit rate)")
    ax.set_title(f"{plan['name']}: bus load (solid) and modelled utilization (dashed)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_modes(plan: dict[str, Any], records: Sequence[dict[str, Any]], path: Path) -> Path | None:
    """J of every other mode against J of the first, per point (median, min..max)."""
    pairs = mode_pairs(plan, records)
    first = plan["modes"][0]
    if not pairs or len(plan["modes"]) < 2:
        return None
    fig, ax = _figure(5.5, 5.0)
    lim = []
    for k, mode in enumerate(plan["modes"][1:]):
        for p, by in pairs:
            if first not in by or mode not in by:
                continue
            x = spread(r.get("J") for r in by[first])
            y = spread(r.get("J") for r in by[mode])
            ax.errorbar(
                x[0],
                y[0],
                xerr=[[x[0] - x[1]], [x[2] - x[0]]],
                yerr=[[y[0] - y[1]], [y[2] - y[0]]],
                marker="o",
                ms=4,
                capsize=2,
                color=_color(k),
            )
            ax.annotate(
                p["label"], (x[0], y[0]), fontsize=6, xytext=(3, 3), textcoords="offset points"
            )
            lim += [x[1], x[2], y[1], y[2]]
        ax.plot([], [], "o", color=_color(k), label=f"{mode} against {first}")
    good = [v for v in lim if math.isfinite(v)]
    if good:
        lo, hi = min(good), max(good)
        ax.plot([lo, hi], [lo, hi], color="k", lw=0.8)
    ax.set_xlabel(f"J ({first})")
    ax.set_ylabel("J (other mode)")
    ax.set_title(f"{plan['name']}: J per point, mode against mode", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def write_plots(
    out: Path, plan: dict[str, Any], records: Sequence[dict[str, Any]]
) -> list[tuple[str, Path]]:
    """Every plot of the sweep: (title, file)."""
    rows = [r["row"] for r in records]
    root = out / "plots"
    made: list[tuple[str, Path | None]] = []
    bands = sorted({k for r in rows for k in r if k.startswith("t_track_all_s_")})
    band = "t_track_all_s_0.05" if "t_track_all_s_0.05" in bands else (bands or [None])[-1]
    for axis in plan["axes"]:
        slug = _slug(axis["label"])
        made.append(
            (
                f"J against {axis['label']}",
                plot_metric(plan, rows, axis, "J", "J", root / f"J-vs-{slug}.png"),
            )
        )
        if _is_numeric(axis["values"]):
            first = shown(axis["values"][0])
            made.append(
                (
                    f"J against {axis['label']}, relative to {axis['label']} = {first}",
                    plot_metric(
                        plan,
                        rows,
                        axis,
                        "J",
                        f"J / J at {axis['label']} = {first}",
                        root / f"J-rel-vs-{slug}.png",
                        relative=True,
                    ),
                )
            )
        if band is not None:
            name = f"convergence time ({band.removeprefix('t_track_all_s_')} rad, all followers, s)"
            made.append(
                (
                    f"convergence time against {axis['label']}",
                    plot_metric(plan, rows, axis, band, name, root / f"t_track-vs-{slug}.png"),
                )
            )
    for mode in plan["modes"]:
        made.append(
            (
                f"reference latency ({mode})",
                plot_latency(plan, records, mode, root / f"latency-{mode}.png"),
            )
        )
    made.append(("bus load against followers", plot_bus_load(plan, rows, root / "bus-load.png")))
    made.append(("J, mode against mode", plot_modes(plan, records, root / "modes-J.png")))
    return [(title, p) for title, p in made if p is not None]
