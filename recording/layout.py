"""What a canflock recording holds and how it is laid out: one fact for the recorder, the
rerun blueprint and the picture drawn without a viewer.

Every recording (``canflock record``, the demo's ``demo.rrd``, the reproduction's
``recording.rrd``) logs on ONE timeline, ``bus_time`` (a rerun timestamp timeline: the
payload's bus time, epoch seconds, as nanoseconds). ``PANELS`` lists the views: where each
sits (column, row, tab), its entity subtree and its title. ``blueprint`` turns them into the
rerun viewer's layout; ``canflock.recording.plot`` draws the same panels with matplotlib.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    import rerun.blueprint as rrb

APPLICATION_ID = "canflock"
TIMELINE = "bus_time"
#: the recorder's statistics (markdown), logged static as it closes a file or part: the last
#: thing in a file it closed, so a file without it was cut short
CLOSING = "/recorder/stats"
#: the entity subtrees ``canflock.recording.thin`` keeps whole when it thins an old part: the
#: recorder's own, whose rows are events, not samples (its running counters, one row per flush:
#: 2 a second against the rig's 100; thinned, a gap or a drop would show up to a stride late)
KEPT_WHOLE = ("/recorder",)

PanelKind = Literal["series", "matrix", "text"]


@dataclass(frozen=True)
class Panel:
    """One view: ``origin`` (entity subtree), ``title``; ``column`` 0 (left) or 1 (right),
    ``row`` within it, ``tab`` (0: shown; others behind it) and ``pair`` (side by side in
    one row)."""

    origin: str
    title: str
    column: int
    row: int
    kind: PanelKind = "series"
    tab: int = 0
    pair: int = 0


PANELS: tuple[Panel, ...] = (
    Panel("/angles", "angles theta_i (rad)", 0, 0),
    Panel("/tracking", "tracking errors e_i = theta_0 - theta_i (rad)", 0, 1),
    Panel("/sync", "sync errors E_i (rad)", 0, 2),
    Panel("/graph", "graph error E = (A o D) 1 (rad)", 0, 2, tab=1),
    Panel("/effort", "control effort u_i", 0, 3),
    Panel("/matrix", "D = theta_i - theta_j (+-{range:g} rad)", 1, 0, kind="matrix"),
    Panel("/cost", "J", 1, 1),
    Panel("/bus/load", "bus load", 1, 2),
    Panel("/bus/reference_age", "reference age p50 (s)", 1, 2, pair=1),
    Panel("/recorder/counters", "recorder counters", 1, 3),
    Panel("/recorder/stats", "recorder stats", 1, 3, kind="text", tab=1),
)
COLUMN_SHARES = (3, 2)
ROW_SHARES = {1: (3, 2, 2, 2)}  # the right column's rows


def title(panel: Panel, matrix_range_rad: float) -> str:
    """The panel's title (the matrix's names its colour range)."""
    return panel.title.format(range=matrix_range_rad)


def reading_names(reading: str, n: int) -> list[str]:
    """Names of the sync errors E_i in a reading of ``canflock.control.metrics`` (n followers)."""
    adjacent = [f"E_{i} = theta_{i} - theta_{i + 1}" for i in range(1, n)]
    if reading == "stop":
        return adjacent
    if reading == "wrap":
        return [*adjacent, f"E_{n} = theta_{n} - theta_1"]
    if reading == "lead":
        return [*adjacent, f"E_{n} = theta_{n} - theta_0"]
    if reading == "track":
        return [f"E_{i} = theta_{i} - theta_0" for i in range(1, n + 1)]
    raise ValueError(f"unknown sync reading {reading!r} (stop, wrap, lead, track)")


def bus_time_ns(t: np.ndarray) -> np.ndarray:
    """Epoch seconds (float64) as datetime64[ns], rounded to the nanosecond (whole seconds and
    the fraction apart, so no precision is lost in the product)."""
    whole = np.floor(t)
    ns = whole.astype(np.int64) * 1_000_000_000 + np.round((t - whole) * 1e9).astype(np.int64)
    return ns.astype("datetime64[ns]")


def rows(column: int) -> list[list[Panel]]:
    """The panels of a column, row by row (each row: its tabs and pairs in order)."""
    out: dict[int, list[Panel]] = {}
    for p in PANELS:
        if p.column == column:
            out.setdefault(p.row, []).append(p)
    return [out[r] for r in sorted(out)]


def blueprint(matrix_range_rad: float, shown_s: float | None = None) -> rrb.Blueprint:
    """The rerun viewer's layout of ``PANELS``: time series on the left, D, J, the bus and the
    recorder's counters on the right, following the newest data on ``TIMELINE``.

    ``shown_s`` (a snapshot's): every time series shows the last shown_s seconds up to the
    time cursor, which follows the newest data; ``math.inf``: the whole recording. None: the
    viewer's own default, which for a timestamp timeline with more than 60 s of data is the
    cursor +-30 s, so following the newest data it shows the last 30 s and an empty 30 s
    after them (fine while watching live, not for a picture of a run).
    """
    import rerun as rr
    import rerun.blueprint as rrb

    axis = None
    if shown_s is not None:
        end = rrb.TimeRangeBoundary.cursor_relative()
        start = (
            rrb.TimeRangeBoundary.infinite()
            if math.isinf(shown_s)
            else rrb.TimeRangeBoundary.cursor_relative(seconds=-float(shown_s))
        )
        if math.isinf(shown_s):
            end = rrb.TimeRangeBoundary.infinite()
        axis = rrb.TimeAxis(view_range=rr.TimeRange(start=start, end=end), zoom_lock=True)

    def view(p: Panel) -> rrb.View:
        name = title(p, matrix_range_rad)
        if p.kind == "matrix":
            return rrb.Spatial2DView(origin=p.origin, name=name)
        if p.kind == "text":
            return rrb.TextDocumentView(origin=p.origin, name=name)
        return rrb.TimeSeriesView(origin=p.origin, name=name, axis_x=axis)

    def row(panels: list[Panel]) -> rrb.View | rrb.Container:
        if len(panels) == 1:
            return view(panels[0])
        if any(p.tab for p in panels):
            return rrb.Tabs(*(view(p) for p in sorted(panels, key=lambda p: p.tab)))
        return rrb.Horizontal(*(view(p) for p in sorted(panels, key=lambda p: p.pair)))

    columns = [
        rrb.Vertical(*(row(r) for r in rows(c)), row_shares=_shares(ROW_SHARES.get(c)))
        for c in range(len(COLUMN_SHARES))
    ]
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=list(COLUMN_SHARES)),
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _shares(shares: tuple[int, ...] | None) -> list[float] | None:
    return None if shares is None else [float(s) for s in shares]
