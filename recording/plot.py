"""A recording's picture drawn from its own data with matplotlib, laid out like the viewer.

The panels are those of the rerun blueprint (``canflock.recording.layout.PANELS``), in the
same grid: two columns (``COLUMN_SHARES``), rows by ``ROW_SHARES``, a pair side by side, and
of a row with tabs only the visible one (tab 0). A time series panel plots every entity under
its origin against bus time in seconds from the first sample shown, labelled with the
entity's ``SeriesLines`` names (a legend when there are few); every time axis spans exactly
the data shown, the recording's ``window_ns`` (``canflock.recording.overview``: the whole run
or its last seconds) or else its first row to its last, with no empty span. The matrix
panel shows the newest D as a heatmap over the FIXED colour range +-``matrix_range_rad``
(the recording's own depth range, else the recorder's default 0.5 rad) with a cyan-dark
grey-yellow colormap like the viewer's CyanToYellow. A text panel shows the start of its document.

``draw`` builds a ``matplotlib.figure.Figure`` of exactly W x H pixels (at ``DPI``; no
pyplot, no backend chosen) and ``save`` writes it as PNG. This is the snapshot of a machine
without a Vulkan adapter (``canflock.recording.snapshot``), where the viewer cannot render.
"""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path
from typing import IO, TYPE_CHECKING, Literal

import numpy as np

from canflock.recording.layout import COLUMN_SHARES, PANELS, ROW_SHARES, Panel, rows, title
from canflock.recording.read import Entity, Recording

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DPI = 100
NOTE = "rendered from the recording's data (matplotlib)"
MATRIX_RANGE_RAD = 0.5  # the recorder's default colour range of D
MAX_LEGEND = 8  # more series than this in a panel: no legend
BASE_SIZE_PX = (1280, 720)  # the window the font sizes are made for
FONT_PT = 9.0
EPOCH_2000_NS = 946_684_800 * 10**9  # a bus time after this is a wall clock's
#: the viewer's CyanToYellow, approximately: cyan, blue, dark grey (0), brass, yellow
CYAN_TO_YELLOW = ("#a6f5ff", "#2f7fd9", "#333333", "#a88a3a", "#fff26b")


def draw(
    rec: Recording, width_px: int, height_px: int, matrix_range_rad: float | None = None
) -> Figure:
    """The panels of ``rec`` on a figure of exactly width_px x height_px pixels."""
    from matplotlib.figure import Figure

    if width_px < 1 or height_px < 1:
        raise ValueError(f"a picture of {width_px}x{height_px} pixels")
    r = matrix_range_rad if matrix_range_rad is not None else _matrix_range(rec)
    fs = font_pt(width_px, height_px)
    em = fs * DPI / 72  # the font size in pixels: the unit of every margin
    fig = Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI)
    name = rec.name or f"{rec.application_id} {rec.recording_id}"
    top = 1 - 0.35 * em / height_px
    fig.text(0.004, top, f"{name}  [{rec.label}]", ha="left", va="top", fontsize=fs * 1.15)
    note = NOTE if rec.complete else f"{NOTE}; the file was cut short (no footer)"
    fig.text(0.996, top, note, ha="right", va="top", fontsize=fs * 0.8, color="0.35")
    t0 = rec.window_ns[0] if rec.window_ns is not None else rec.first_ns
    fig.text(0.5, 0.3 * em / height_px, _time_label(t0, rec), ha="center", va="bottom",
             fontsize=fs * 0.85)  # fmt: skip
    series: list[Axes] = []
    for panel, (x, y, w, h) in cells(width_px, height_px, em):
        ax = fig.add_axes((x / width_px, y / height_px, w / width_px, h / height_px))
        ax.set_title(title(panel, r), fontsize=fs, loc="left", pad=0.4 * fs)
        ax.tick_params(labelsize=fs * 0.8, length=2, pad=1)
        if panel.kind == "matrix":
            _matrix(fig, ax, panel, rec, t0, r, fs)
        elif panel.kind == "text":
            _text(ax, panel, rec, fs)
        else:
            _series(ax, panel, rec, t0, fs)
            series.append(ax)
    _share_time(series, rec, t0)
    return fig


def font_pt(width_px: int, height_px: int) -> float:
    """The text size (points) for a picture of this size: FONT_PT at BASE_SIZE_PX, growing
    with the square root of the smaller ratio, within 4..16 pt."""
    ratio = min(width_px / BASE_SIZE_PX[0], height_px / BASE_SIZE_PX[1])
    return min(max(FONT_PT * math.sqrt(ratio), 4.0), 16.0)


#: margins around a panel's axes, in font sizes: left (y tick labels), bottom (x tick
#: labels), right, top (its title); a matrix panel's right margin holds its colour bar
MARGINS = {"series": (3.9, 1.5, 0.8, 1.7), "text": (0.5, 0.3, 0.5, 1.7)}
MATRIX_MARGINS = (2.0, 2.5, 5.6, 1.7)


def cells(width_px: int, height_px: int, em: float) -> list[tuple[Panel, tuple[float, ...]]]:
    """The axes rectangle (x, y, w, h in pixels, from the bottom left) of every visible
    panel (tab 0): the columns by COLUMN_SHARES, their rows by ROW_SHARES (else equal), a
    row's pairs side by side; below a title band of 2 em, above an axis label band of 1.8 em.
    A matrix panel's axes are square (its cells are), in the middle of its room."""
    bottom, top = 1.8 * em, height_px - 2.0 * em
    out: list[tuple[Panel, tuple[float, ...]]] = []
    x = 0.0
    for c, share in enumerate(COLUMN_SHARES):
        cw = width_px * share / sum(COLUMN_SHARES)
        column_rows = rows(c)
        shares = ROW_SHARES.get(c) or (1,) * len(column_rows)
        y = top
        for row, rs in zip(column_rows, shares, strict=True):
            rh = (top - bottom) * rs / sum(shares)
            y -= rh
            shown = sorted((p for p in row if p.tab == 0), key=lambda p: p.pair)
            for j, panel in enumerate(shown):
                pw = cw / len(shown)
                left, low, right, high = (
                    MATRIX_MARGINS if panel.kind == "matrix" else MARGINS[panel.kind]
                )
                w = max(pw - (left + right) * em, 1.0)
                h = max(rh - (low + high) * em, 1.0)
                x0 = x + j * pw + left * em
                if panel.kind == "matrix":
                    side = min(w, h)
                    x0, w, h = x0 + (w - side) / 2, side, side
                out.append((panel, (x0, y + low * em, w, h)))
        x += cw
    return out


def save(fig: Figure, png: Path | IO[bytes]) -> None:
    """Write ``fig`` as PNG, pixel for pixel its size."""
    fig.savefig(png, format="png", dpi=fig.dpi)


def _matrix_range(rec: Recording) -> float:
    """The colour range of D as recorded (its DepthImage depth_range), else the default."""
    for p in PANELS:
        if p.kind == "matrix":
            for e in rec.under(p.origin):
                if e.depth_range is not None and e.depth_range[1] > 0:
                    return e.depth_range[1]
    return MATRIX_RANGE_RAD


def _time_label(t0_ns: int | None, rec: Recording | None = None) -> str:
    """The time axes' label: seconds from the first sample shown, which is named (as a UTC
    date if the bus clock is a wall clock, as the rig's is; a lockstep run's starts at 0 s),
    and the span shown."""
    if t0_ns is None:
        return "bus time (no samples in the recording)"
    shown = ""
    if rec is not None and rec.window_ns is not None:
        shown = f"; {_duration((rec.window_ns[1] - rec.window_ns[0]) / 1e9)} shown"
    if t0_ns < EPOCH_2000_NS:
        start = f"bus time {t0_ns / 1e9:.3f} s"
    else:
        at = dt.datetime.fromtimestamp(t0_ns // 1_000_000 / 1e3, dt.UTC)
        start = at.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"
    return f"bus time, s from the first sample (t = 0: {start}{shown})"


def _duration(s: float) -> str:
    """``7325.0`` -> ``2 h 02 min 05 s``, ``59.5`` -> ``59.5 s``."""
    if s < 60:
        return f"{s:.1f} s"
    h, rest = divmod(round(s), 3600)
    m, sec = divmod(rest, 60)
    return f"{h} h {m:02d} min {sec:02d} s" if h else f"{m} min {sec:02d} s"


def _no_data(ax: Axes, fs: float) -> None:
    ax.text(
        0.5,
        0.5,
        "no data",
        transform=ax.transAxes,
        ha="center",
        va="center",
        fontsize=fs,
        color="0.5",
    )


def _labels(e: Entity, m: int) -> list[str]:
    leaf = e.path.rsplit("/", 1)[-1]
    return [
        e.names[j] if j < len(e.names) else (leaf if m == 1 else f"{leaf}[{j}]") for j in range(m)
    ]


def _series(ax: Axes, panel: Panel, rec: Recording, t0: int | None, fs: float) -> None:
    """Every entity under the panel's origin against bus time (s from t0)."""
    lines = points = 0
    for e in rec.under(panel.origin):
        if e.scalars is None or not e.bus_time_ns.size or t0 is None:
            continue
        t = (e.bus_time_ns - t0) / 1e9
        m = e.scalars.shape[1]
        for j, label in enumerate(_labels(e, m)):
            ax.plot(t, e.scalars[:, j], lw=0.9, label=label)
        lines += m
        points += m * t.size
    ax.grid(True, lw=0.4, color="0.88")
    ax.yaxis.get_offset_text().set_fontsize(fs * 0.7)
    ax.xaxis.get_offset_text().set_fontsize(fs * 0.7)
    if not lines:
        _no_data(ax, fs)
    elif lines <= MAX_LEGEND:
        loc: Literal["best", "upper right"] = "best" if points <= 50_000 else "upper right"
        ax.legend(
            fontsize=fs * 0.7,
            loc=loc,
            framealpha=0.7,
            handlelength=1.2,
            borderpad=0.3,
            labelspacing=0.2,
        )


def _share_time(axes: list[Axes], rec: Recording, t0: int | None) -> None:
    """One time range on every time series panel, exactly the data's: the window shown
    (``Recording.window_ns``), else the whole recording, from its first row to its last."""
    end = rec.window_ns[1] if rec.window_ns is not None else rec.last_ns
    if t0 is None or end is None or end <= t0:
        return
    for ax in axes:
        ax.set_xlim(0.0, (end - t0) / 1e9)


def _matrix(
    fig: Figure, ax: Axes, panel: Panel, rec: Recording, t0: int | None, r: float, fs: float
) -> None:
    """The newest frame of the panel's image entity as a heatmap over +-r, colour bar beside."""
    from matplotlib.colors import LinearSegmentedColormap

    frames = [e for e in rec.under(panel.origin) if e.frames is not None and len(e.frames)]
    if not frames:
        ax.set_xticks([])
        ax.set_yticks([])
        _no_data(ax, fs)
        return
    e = frames[0]
    assert e.frames is not None
    D = e.frames[-1]
    cmap = LinearSegmentedColormap.from_list("cyan_to_yellow", CYAN_TO_YELLOW)
    image = ax.imshow(D, cmap=cmap, vmin=-r, vmax=r, interpolation="nearest")
    n_rows, n_cols = D.shape
    ax.set_xticks(range(n_cols))
    ax.set_yticks(range(n_rows))
    cell_px = ax.get_position().width * fig.get_figwidth() * DPI / n_cols
    if cell_px > 1.2 * 5 * 0.62 * fs * 0.65 * DPI / 72:  # room for "+0.12" in each cell
        _annotate(ax, D, r, fs)
    at = "" if t0 is None else f"; newest: t = {(int(e.bus_time_ns[-1]) - t0) / 1e9:.2f} s"
    ax.set_xlabel(f"row i, column j{at}", fontsize=fs * 0.8, labelpad=1)
    x0, y0, w, h = ax.get_position().bounds
    em_w = fs * DPI / 72 / (fig.get_figwidth() * DPI)  # a font size, as a figure fraction
    bar = fig.colorbar(image, cax=fig.add_axes((x0 + w + 0.6 * em_w, y0, 0.8 * em_w, h)))
    bar.set_label("theta_i - theta_j (rad)", fontsize=fs * 0.8)
    bar.ax.tick_params(labelsize=fs * 0.75)


def _annotate(ax: Axes, D: np.ndarray, r: float, fs: float) -> None:
    """Each cell's value, dark on the bright ends of the colormap, light on its dark middle."""
    for (i, j), v in np.ndenumerate(D):
        if np.isfinite(v):
            colour = "black" if abs(v) > 0.45 * r else "white"
            ax.text(
                j,
                i,
                f"{round(float(v), 2) + 0.0:+.2f}",
                ha="center",
                va="center",
                fontsize=fs * 0.65,
                color=colour,
            )


def _text(ax: Axes, panel: Panel, rec: Recording, fs: float, max_lines: int = 40) -> None:
    """The start of the panel's text document (markdown shown as it is)."""
    ax.set_axis_off()
    docs = [e.text for e in rec.under(panel.origin) if e.text]
    if not docs:
        _no_data(ax, fs)
        return
    lines = docs[0].splitlines()[:max_lines]
    ax.text(
        0.0,
        1.0,
        "\n".join(lines),
        transform=ax.transAxes,
        ha="left",
        va="top",
        family="monospace",
        fontsize=fs * 0.7,
        clip_on=True,
    )


def render_png(rec: Recording, width_px: int, height_px: int, out: Path | IO[bytes]) -> None:
    """Draw ``rec`` and write the PNG (to a path or a binary file)."""
    save(draw(rec, width_px, height_px), out)
