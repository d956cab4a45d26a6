"""The window a snapshot shows (canflock.recording.overview, plot, snapshot): the whole run or
its last seconds, on a long synthetic recording split into parts; every time axis spans the
data shown exactly, with no empty span (the bug: a 120 s run showed its last 25 s and an empty
span after them, the viewer's default range of the cursor +-30 s beyond 60 s of data)."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from canflock.recording import layout, parts, plot
from canflock.recording import snapshot as snap
from canflock.recording.overview import overview
from canflock.recording.read import Recording, read
from tests.recording import rig

pytestmark = pytest.mark.xdist_group("test_window")

DT = 0.05  # s of bus time per tick
TICKS = 3000  # 150 s, in parts of 60 s
SPAN_S = (TICKS - 1) * DT


@pytest.fixture(scope="module")
def long_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("long")
    rig.record(folder / "run.rrd", TICKS, write_footer=False, dt=DT, every=50, split_s=60.0)
    assert len(parts.of_stem(folder / "run.rrd")) == 3
    return folder


def first_last(rec: Recording, entity: str) -> tuple[int, int]:
    t = rec.entities[entity].bus_time_ns
    return int(t[0]), int(t[-1])


def series_axes(rec: Recording) -> dict[str, object]:
    fig = plot.draw(rec, 1280, 720)
    titles = {layout.title(p, 0.5): p for p in layout.PANELS if p.kind == "series"}
    return {titles[ax.get_title(loc="left")].origin: ax for ax in fig.axes
            if ax.get_title(loc="left") in titles}  # fmt: skip


def test_the_whole_run_by_default_with_no_empty_span(long_run: Path) -> None:
    files = parts.find(long_run)
    exact = read(long_run)
    rec = overview(files)
    lo, hi = exact.first_ns, exact.last_ns
    assert lo is not None and hi is not None
    assert rec.window_ns == (lo, hi)
    assert (hi - lo) / 1e9 == pytest.approx(SPAN_S)
    assert rec.parts == tuple(files)
    axes = series_axes(rec)
    assert set(axes) == {p.origin for p in layout.PANELS if p.kind == "series" and p.tab == 0}
    for origin, ax in axes.items():
        assert ax.get_xlim() == pytest.approx((0.0, SPAN_S)), origin  # type: ignore[attr-defined]
    ax = axes["/angles"]
    x = np.concatenate([line.get_xdata() for line in ax.get_lines()])  # type: ignore[attr-defined]
    assert x.min() == pytest.approx(0.0) and x.max() == pytest.approx(SPAN_S)  # data end to end


def test_the_last_seconds(long_run: Path) -> None:
    rec = overview(parts.find(long_run), last_s=30.0)
    exact = read(long_run)
    hi = exact.last_ns
    assert hi is not None and rec.window_ns is not None
    assert rec.window_ns[1] == hi
    assert (rec.window_ns[1] - rec.window_ns[0]) / 1e9 == pytest.approx(30.0, abs=1e-6)
    assert rec.parts == tuple(parts.find(long_run)[-2:])  # 119.95-149.95 s: 119.95 in part 1
    for origin, ax in series_axes(rec).items():
        assert ax.get_xlim() == pytest.approx((0.0, 30.0)), origin  # type: ignore[attr-defined]
    theta = rec.entities["/angles/theta_1"]
    assert first_last(rec, "/angles/theta_1") == rec.window_ns
    k = np.arange(TICKS - 601, TICKS)  # the last 30 s: 601 ticks of 0.05 s
    assert theta.scalars is not None
    np.testing.assert_array_equal(theta.scalars[:, 0], [rig.angles(int(i))[1] for i in k])
    D = rec.entities["/matrix/D"]  # the newest frame only
    assert D.frames is not None and D.frames.shape == (1, rig.N + 1, rig.N + 1)
    th = rig.angles(TICKS - 1)
    np.testing.assert_array_equal(D.frames[0], th[:, None] - th[None, :])
    across = overview(parts.find(long_run), last_s=100.0)  # 50-150 s: two parts and a bit
    assert len(across.parts) == 3
    assert across.window_ns is not None
    assert (across.window_ns[1] - across.window_ns[0]) / 1e9 == pytest.approx(100.0, abs=1e-6)
    longer = overview(parts.find(long_run), last_s=1e6)  # longer than the run: all of it
    assert longer.window_ns == (read(long_run).first_ns, hi)


def test_a_long_window_keeps_each_span_min_and_max(long_run: Path) -> None:
    """Beyond EXACT * points rows, two rows per span: the extremes are the samples' own."""
    rec = overview(parts.find(long_run), points=100)
    exact = read(long_run)
    for path in ("/angles/theta_2", "/tracking/e", "/cost/J"):
        a, b = rec.entities[path], exact.entities[path]
        assert a.scalars is not None and b.scalars is not None
        assert a.bus_time_ns.size <= 200 < b.bus_time_ns.size
        np.testing.assert_array_equal(np.nanmax(a.scalars, 0), np.nanmax(b.scalars, 0))
        np.testing.assert_array_equal(np.nanmin(a.scalars, 0), np.nanmin(b.scalars, 0))
        assert np.all(np.diff(a.bus_time_ns) >= 0)
        assert (int(a.bus_time_ns[0]), int(a.bus_time_ns[-1])) == (
            int(b.bus_time_ns[0]),
            int(b.bus_time_ns[-1]),
        )
        assert np.isin(a.scalars[:, 0], b.scalars[:, 0]).all()  # nothing averaged


def test_a_short_recording_is_drawn_from_every_row(tmp_path: Path) -> None:
    path = tmp_path / "short.rrd"
    rig.record(path, 120)
    rec, exact = overview([path]), read(path)
    for p, e in exact.entities.items():
        np.testing.assert_array_equal(rec.entities[p].bus_time_ns, e.bus_time_ns[-1:]
                                      if e.frames is not None else e.bus_time_ns)  # fmt: skip
    assert rec.window_ns == (exact.first_ns, exact.last_ns)
    assert rec.complete and rec.label == "short.rrd"


def size_of(png: Path) -> tuple[int, int]:
    head = png.read_bytes()[:24]
    assert head[:8] == snap.PNG_MAGIC
    return struct.unpack(">II", head[16:24])


def test_snapshot_of_a_split_recording_and_its_last_seconds(long_run: Path, tmp_path: Path) -> None:
    first = parts.find(long_run)[0]
    for given in (long_run, first, long_run / "run.rrd"):  # folder, first part, --out name
        png = tmp_path / "whole.png"
        assert snap.take_snapshot(given, png, "640x360", renderer="plot").renderer == snap.PLOT
        assert size_of(png) == (640, 360)
    done = subprocess.run(
        [sys.executable, "-m", "canflock.cli.snapshot", str(long_run), str(tmp_path / "l.png"),
         "--renderer", "plot", "--last", "20", "--window-size", "800x450"],
        capture_output=True, text=True, check=False, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert size_of(tmp_path / "l.png") == (800, 450)
    bad = subprocess.run(
        [sys.executable, "-m", "canflock.cli.snapshot", str(long_run), str(tmp_path / "x.png"),
         "--last", "0"],
        capture_output=True, text=True, check=False, timeout=120,
    )  # fmt: skip
    assert bad.returncode == 2 and "--last" in bad.stderr and not (tmp_path / "x.png").exists()


def test_the_viewer_gets_a_blueprint_of_the_window(long_run: Path) -> None:
    """The headless viewer (not run here: no Vulkan adapter) is fed the parts, then a
    blueprint of the recording's application whose time axes span the window, made active."""
    from rerun.chunk import RrdReader

    newest = parts.find(long_run)[-1]
    for shown in (math.inf, 30.0):
        data = snap.snapshot_blueprint(newest, shown)
        assert data is not None and data[:4] == b"RRF2"
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "bp.rrd"
            path.write_bytes(data)
            reader = RrdReader(path)
            assert reader.recordings() == []  # no recording of its own to show instead
            (bp,) = reader.blueprints()
            assert bp.application_id == layout.APPLICATION_ID
            columns = {
                name for c in reader.stream(store=bp) for name in c.to_record_batch().schema.names
            }
        assert any("TimeAxis:view_range" in c for c in columns), columns


@pytest.mark.parametrize("split", [False, True])
def test_a_long_recording_is_spread_over_every_span(
    long_run: Path, tmp_path: Path, split: bool
) -> None:
    """Each of the points spans gets its own rows, one file or parts (a single file's window
    once began at its end: every row fell in the first span, a straight line end to end)."""
    if split:
        files = parts.find(long_run)
    else:
        files = [tmp_path / "one.rrd"]
        rig.record(files[0], TICKS, write_footer=False, dt=DT, every=50)
    rec = overview(files, points=100)
    t = rec.entities["/angles/theta_2"].bus_time_ns
    assert t.size >= 190  # two rows in (nearly) every one of the 100 spans
    assert rec.window_ns is not None and rec.window_ns[1] - rec.window_ns[0] == t[-1] - t[0]
