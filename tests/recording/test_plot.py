"""The matplotlib picture of a recording (canflock.recording.plot): the blueprint's panels in
its grid, a PNG of exactly the asked size that is not blank, no pyplot."""

from __future__ import annotations

import io
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from canflock.recording import layout, plot
from canflock.recording.read import Recording, read
from tests.recording import rig

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_plot")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Recording:
    path = tmp_path_factory.mktemp("rrd") / "rig.rrd"
    rig.record(path, 150)
    return read(path)


def png_of(rec: Recording, w: int, h: int) -> bytes:
    out = io.BytesIO()
    plot.save(plot.draw(rec, w, h), out)
    return out.getvalue()


def pixels(png: bytes) -> np.ndarray:
    from matplotlib.image import imread

    return np.asarray(imread(io.BytesIO(png), format="png"))


def test_cells_lay_the_visible_panels_out_like_the_blueprint() -> None:
    w, h, em = 1280, 720, 12.5
    cells = plot.cells(w, h, em)
    shown = [p for p in layout.PANELS if p.tab == 0]
    assert sorted(p.origin for p, _ in cells) == sorted(p.origin for p in shown)
    rects = {p.origin: r for p, r in cells}
    for x, y, cw, ch in rects.values():
        assert x >= 0 and y >= 0 and x + cw <= w and y + ch <= h - 2 * em
    split = w * layout.COLUMN_SHARES[0] / sum(layout.COLUMN_SHARES)
    for p, (x, _, cw, _) in cells:  # each in its column
        assert (x + cw <= split) if p.column == 0 else (x >= split)
    boxes = list(rects.values())
    for i, a in enumerate(boxes):  # no two overlap
        for b in boxes[i + 1 :]:
            assert (
                a[0] + a[2] <= b[0]
                or b[0] + b[2] <= a[0]
                or a[1] + a[3] <= b[1]
                or b[1] + b[3] <= a[1]
            )
    load, age = rects["/bus/load"], rects["/bus/reference_age"]  # a pair: side by side
    assert load[1] == age[1] and load[0] + load[2] < age[0]
    assert rects["/angles"][1] > rects["/tracking"][1] > rects["/sync"][1] > rects["/effort"][1]
    matrix = rects["/matrix"]
    assert matrix[2] == matrix[3]  # square cells
    assert rects["/matrix"][3] > rects["/cost"][3]  # ROW_SHARES: 3 to 2


@pytest.mark.parametrize(("w", "h"), [(1280, 720), (801, 599), (320, 200)])
def test_the_png_has_the_asked_size_and_is_not_blank(rec: Recording, w: int, h: int) -> None:
    png = png_of(rec, w, h)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", png[16:24]) == (w, h)
    px = pixels(png)
    assert px.shape[:2] == (h, w)
    assert px[..., :3].std() > 0.05  # a white page has none


def test_the_panels_show_the_data(rec: Recording) -> None:
    fig = plot.draw(rec, 1280, 720)
    axes = {a.get_title(loc="left"): a for a in fig.axes}
    angles = axes[layout.title(layout.PANELS[0], 0.5)]
    legend = angles.get_legend()
    assert legend is not None
    assert [t.get_text() for t in legend.get_texts()] == [
        "theta_0 (leader)",
        *(f"theta_{i}" for i in range(1, rig.N + 1)),
    ]
    line = angles.get_lines()[2]
    x, y = (np.asarray(v, dtype=float) for v in line.get_data())
    assert x[0] == 0.0 and x[-1] == pytest.approx(149 * rig.DT)  # s from the first sample
    np.testing.assert_array_equal(y, [rig.angles(k)[2] for k in range(150)])
    sync = axes["sync errors E_i (rad)"]
    assert len(sync.get_lines()) == len(layout.reading_names(rig.READING, rig.N))
    assert "graph error E = (A o D) 1 (rad)" not in axes  # tab 1: behind the sync errors
    assert "recorder stats" not in axes
    matrix = axes["D = theta_i - theta_j (+-0.5 rad)"]
    image = matrix.get_images()[0]
    assert image.get_clim() == (-0.5, 0.5)  # the fixed range, whatever the data
    th = rig.angles(149)
    np.testing.assert_array_equal(image.get_array(), th[:, None] - th[None, :])
    assert any("theta_i - theta_j (rad)" in a.get_ylabel() for a in fig.axes)  # colour bar
    texts = " ".join(t.get_text() for t in fig.texts)
    assert f"canflock rig {rig.RIG}" in texts and plot.NOTE in texts


def test_the_heatmap_is_coloured(rec: Recording) -> None:
    """D = 0 on the diagonal is dark grey; theta_4 - theta_0 < 0 at the end is blue-ish."""
    w, h = 960, 540
    px = pixels(png_of(rec, w, h))
    em = plot.font_pt(w, h) * plot.DPI / 72
    x, y, side, _ = next(r for p, r in plot.cells(w, h, em) if p.kind == "matrix")
    cell = side / (rig.N + 1)

    def colour(i: int, j: int) -> np.ndarray:  # near the top left corner of cell (i, j)
        return px[int(h - (y + side) + (i + 0.15) * cell), int(x + (j + 0.15) * cell), :3]

    assert colour(0, 0).max() < 0.35 and np.ptp(colour(0, 0)) < 0.05  # dark grey
    th = rig.angles(149)
    assert th[4] - th[0] < -0.1
    r, _, b = colour(4, 0)
    assert b > r + 0.2  # the cyan-blue side


def test_an_empty_recording_draws_empty_panels(rec: Recording) -> None:
    empty = Recording(rec.path, "canflock", "x", None, {}, complete=False)
    fig = plot.draw(empty, 640, 360)
    texts = [t.get_text() for a in fig.axes for t in a.texts]
    assert texts.count("no data") == len([p for p in layout.PANELS if p.tab == 0])
    assert any("cut short" in t.get_text() for t in fig.texts)
    assert struct.unpack(">II", png_of(empty, 640, 360)[16:24]) == (640, 360)


def test_a_bad_size_is_refused(rec: Recording) -> None:
    with pytest.raises(ValueError, match="0x10"):
        plot.draw(rec, 0, 10)


@pytest.mark.slow
def test_no_pyplot_and_no_backend_is_chosen(tmp_path: Path) -> None:
    code = (
        "import sys, matplotlib\n"
        "from pathlib import Path\n"
        "from tests.recording import rig\n"
        "from canflock.recording import plot, read\n"
        "backend = matplotlib.rcParams._get_backend_or_none()\n"
        f"p = Path({str(tmp_path / 'r.rrd')!r})\n"
        "rig.record(p, 20)\n"
        "plot.save(plot.draw(read.read(p), 300, 200), p.with_suffix('.png'))\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "assert matplotlib.rcParams._get_backend_or_none() == backend\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
