"""The snapshot's renderer choice (canflock.recording.snapshot, .vulkan) and its command line:
the viewer where a Vulkan adapter exists, else or if the viewer fails matplotlib; said which.

The viewer itself is never started here but in one test that runs only where it must fail
(no Vulkan adapter): that its failure is recognised as one of the render context."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import pytest

from canflock.cli import snapshot as cli
from canflock.recording import snapshot as snap
from canflock.recording import vulkan
from tests.recording import rig

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_snapshot")


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "rig.rrd"
    rig.record(path, 60)
    return path


def size_of(png: Path) -> tuple[int, int]:
    head = png.read_bytes()[:24]
    assert head[:8] == snap.PNG_MAGIC
    return struct.unpack(">II", head[16:24])


def no_partial(folder: Path) -> bool:
    return not list(folder.glob(".*partial*"))


@pytest.fixture
def no_adapter(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vulkan, "missing", lambda env=None: "no Vulkan adapter, said the test")


@pytest.fixture
def adapter(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vulkan, "missing", lambda env=None: None)
    monkeypatch.setattr(snap, "rerun_binary", lambda: "/nonexistent/rerun")


def never_render(*_: Any) -> bytes:
    raise AssertionError("the viewer must not be started")


# -- which renderer ------------------------------------------------------------------------------


def test_auto_without_an_adapter_draws_with_matplotlib(
    rrd: Path, tmp_path: Path, no_adapter: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(snap, "render", never_render)
    png = tmp_path / "out.png"
    shot = snap.take_snapshot(rrd, png, "640x480")
    assert shot == snap.Snapshot(snap.PLOT, "no Vulkan adapter, said the test")
    assert shot.describe() == "rendered by matplotlib: no Vulkan adapter, said the test"
    assert size_of(png) == (640, 480) and no_partial(tmp_path)


def test_auto_without_a_driver_follows_the_detection(
    rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # no Vulkan driver on any machine: the loader is pointed at a manifest that is not there
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "no-driver.json"))
    assert not vulkan.available()
    shot = snap.take_snapshot(rrd, tmp_path / "out.png", "400x300")
    assert shot.renderer == snap.PLOT and shot.reason.startswith("no Vulkan adapter")
    assert size_of(tmp_path / "out.png") == (400, 300)


def test_plot_is_taken_when_asked_for(
    rrd: Path, tmp_path: Path, adapter: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(snap, "render", never_render)
    png = tmp_path / "out.png"
    assert snap.snapshot(rrd, png, "320x240", renderer="plot") == snap.PLOT
    assert size_of(png) == (320, 240)


def test_auto_with_an_adapter_takes_the_viewer(
    rrd: Path, tmp_path: Path, adapter: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = []

    def render(
        exe: str, files: list[Path], window_size: str, timeout_s: float, last_s: float | None
    ) -> bytes:
        calls.append((exe, files, window_size, timeout_s, last_s))
        return snap.PNG_MAGIC + b"from the viewer"

    monkeypatch.setattr(snap, "render", render)
    png = tmp_path / "out.png"
    assert snap.snapshot(rrd, png, "800x600", 5.0) == snap.VIEWER
    assert snap.snapshot(rrd, png, "800x600", 5.0, last_s=30.0) == snap.VIEWER
    assert calls == [
        ("/nonexistent/rerun", [rrd], "800x600", 5.0, None),
        ("/nonexistent/rerun", [rrd], "800x600", 5.0, 30.0),
    ]
    assert png.read_bytes() == snap.PNG_MAGIC + b"from the viewer"
    assert snap.Snapshot(snap.VIEWER).describe() == "rerun headless viewer"


@pytest.mark.parametrize(
    ("error", "reason"),
    [
        (snap.NoRenderContextError("Failed to get render context"), "no Vulkan adapter, the rerun"),
        (snap.SnapshotError("the headless viewer took more than 5 s"), "the rerun viewer failed"),
    ],
    ids=["no-render-context", "timeout"],
)
def test_auto_falls_back_when_the_viewer_fails(
    rrd: Path,
    tmp_path: Path,
    adapter: None,
    monkeypatch: pytest.MonkeyPatch,
    error: Exception,
    reason: str,
) -> None:
    def render(*_: Any) -> bytes:
        raise error

    monkeypatch.setattr(snap, "render", render)
    png = tmp_path / "out.png"
    shot = snap.take_snapshot(rrd, png, "500x400")
    assert shot.renderer == snap.PLOT and shot.reason.startswith(reason), shot
    assert size_of(png) == (500, 400) and no_partial(tmp_path)


def test_auto_without_a_viewer_binary_draws_with_matplotlib(
    rrd: Path, tmp_path: Path, adapter: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(snap, "rerun_binary", lambda: None)
    monkeypatch.setattr(snap, "render", never_render)
    shot = snap.take_snapshot(rrd, tmp_path / "out.png", "300x200")
    assert shot == snap.Snapshot(snap.PLOT, "no rerun viewer binary")


def test_viewer_only_fails_without_its_binary(
    rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(snap, "rerun_binary", lambda: None)
    with pytest.raises(snap.SnapshotError, match="binary is missing"):
        snap.snapshot(rrd, tmp_path / "out.png", renderer="viewer")
    assert not (tmp_path / "out.png").exists()


@pytest.mark.slow
def test_the_real_viewer_without_an_adapter_says_no_render_context(
    rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the real viewer, with the Vulkan loader pointed at no driver (any machine; the manifest
    # named is never written)
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "no-driver.json"))
    with pytest.raises(snap.NoRenderContextError, match="render context"):
        snap.snapshot(rrd, tmp_path / "out.png", "400x300", 60.0, renderer="viewer")
    assert not list(tmp_path.iterdir())  # no picture, no partial one


# -- failures ------------------------------------------------------------------------------------


def test_both_renderers_failing_is_one_error(
    tmp_path: Path, adapter: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    def render(*_: Any) -> bytes:
        raise snap.SnapshotError("the headless viewer exited (code 1)")

    monkeypatch.setattr(snap, "render", render)
    bad = tmp_path / "header-only.rrd"  # an .rrd's file header, then nothing
    bad.write_bytes(b"RRF2\x00)\x00\x00\x01\x02\x00\x00")
    png = tmp_path / "out.png"
    png.write_bytes(b"an older picture")
    with pytest.raises(snap.SnapshotError, match=r"viewer failed: .*exited.*; and matplotlib: "):
        snap.snapshot(bad, png)
    assert png.read_bytes() == b"an older picture" and no_partial(tmp_path)


@pytest.mark.parametrize(
    ("content", "message"),
    [(None, "no such recording"), (b"", "empty"), (b"<html>", "not a rerun recording")],
    ids=["missing", "empty", "other"],
)
def test_an_unreadable_recording_is_a_snapshot_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, content: bytes | None, message: str
) -> None:
    monkeypatch.setattr(snap, "render", never_render)
    path = tmp_path / "in.rrd"
    if content is not None:
        path.write_bytes(content)
    for renderer in snap.RENDERERS:
        with pytest.raises(snap.SnapshotError, match=message):
            snap.snapshot(path, tmp_path / "out.png", renderer=renderer)
    assert not (tmp_path / "out.png").exists()


def test_bad_arguments(rrd: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="renderer 'gpu'"):
        snap.snapshot(rrd, tmp_path / "out.png", renderer="gpu")
    with pytest.raises(snap.SnapshotError, match="WIDTHxHEIGHT"):
        snap.snapshot(rrd, tmp_path / "out.png", "big", renderer="plot")
    with pytest.raises(snap.SnapshotError, match="too large"):
        snap.snapshot(rrd, tmp_path / "out.png", "99999x99999", renderer="plot")


# -- the Vulkan look -----------------------------------------------------------------------------


def manifest(path: Path, library: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"file_format_version": "1.0.0", "ICD": {"library_path": library}}))
    return path


def test_driver_manifests_are_found_where_the_vulkan_loader_looks(tmp_path: Path) -> None:
    lib = tmp_path / "libvulkan_fake.so"
    lib.write_bytes(b"")
    data = tmp_path / "share"
    env = {"HOME": str(tmp_path / "home"), "XDG_DATA_DIRS": str(data), "XDG_CONFIG_DIRS": ""}
    good = manifest(data / "vulkan" / "icd.d" / "fake.json", str(lib))
    manifest(data / "vulkan" / "icd.d" / "gone.json", str(tmp_path / "libgone.so"))
    (data / "vulkan" / "icd.d" / "broken.json").write_text("{not json")
    bare = manifest(tmp_path / "home" / ".config" / "vulkan" / "icd.d" / "bare.json", "libx.so.1")
    found = [m for m in vulkan.manifests(env) if str(m).startswith(str(tmp_path))]
    assert found == [bare, good]  # the loader's order; a missing library or bad JSON: none


def test_vk_driver_files_replaces_the_search(tmp_path: Path) -> None:
    lib = tmp_path / "lib.so"
    lib.write_bytes(b"")
    only = manifest(tmp_path / "only" / "a.json", str(lib))
    manifest(tmp_path / "share" / "vulkan" / "icd.d" / "b.json", str(lib))
    env = {"XDG_DATA_DIRS": str(tmp_path / "share"), "VK_DRIVER_FILES": str(tmp_path / "only")}
    assert vulkan.manifests(env) == [only]
    assert vulkan.manifests({"VK_ICD_FILENAMES": str(only)}) == [only]
    extra = manifest(tmp_path / "extra.json", "relative/lib.so")  # relative to the manifest
    env = {"VK_DRIVER_FILES": str(only), "VK_ADD_DRIVER_FILES": str(extra)}
    assert vulkan.manifests(env) == [only]
    (tmp_path / "relative").mkdir()
    (tmp_path / "relative" / "lib.so").write_bytes(b"")
    assert vulkan.manifests(env) == [only, extra]


def test_missing_names_what_is_missing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vulkan.sys, "platform", "linux")
    monkeypatch.setattr(vulkan, "loader_found", lambda: False)
    assert vulkan.missing({}) == "no Vulkan adapter, no libvulkan.so.1"
    monkeypatch.setattr(vulkan, "loader_found", lambda: True)
    empty: dict[str, str] = {}
    monkeypatch.setattr(vulkan, "icd_folders", lambda env: [tmp_path / "vulkan" / "icd.d"])
    assert vulkan.missing(empty) == "no Vulkan adapter, no driver in vulkan/icd.d"
    manifest(tmp_path / "vulkan" / "icd.d" / "lvp.json", "libvulkan_lvp.so")
    assert vulkan.missing(empty) is None and vulkan.available(empty)
    monkeypatch.setattr(vulkan.sys, "platform", "darwin")
    monkeypatch.setattr(vulkan, "loader_found", lambda: False)
    assert vulkan.available({})  # Metal: not this module's business


# -- the command line ----------------------------------------------------------------------------


def test_cli_says_which_renderer_made_the_png(
    rrd: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], no_adapter: None
) -> None:
    png = tmp_path / "out.png"
    assert cli.main([str(rrd), str(png), "--window-size", "640x360"]) == 0
    err = capsys.readouterr().err
    assert (
        err
        == f"canflock snapshot: {png} (rendered by matplotlib: no Vulkan adapter, said the test)\n"
    )
    assert size_of(png) == (640, 360)
    assert cli.main([str(rrd), str(png), "--renderer", "plot", "--window-size", "320x200"]) == 0
    assert capsys.readouterr().err == f"canflock snapshot: {png} (rendered by matplotlib)\n"


def test_cli_exit_codes(
    rrd: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    png = str(tmp_path / "out.png")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"not a recording")
    assert cli.main([str(garbage), png]) == 2
    assert "not a rerun recording" in capsys.readouterr().err
    header_only = tmp_path / "header.rrd"
    header_only.write_bytes(b"RRF2\x00)\x00\x00\x01\x02\x00\x00")
    assert cli.main([str(header_only), png, "--renderer", "plot"]) == 1
    assert "no recording in it" in capsys.readouterr().err
    monkeypatch.setattr("canflock.recording.viewer.rerun_binary", lambda: None)
    assert cli.main([str(rrd), png, "--renderer", "viewer"]) == 2
    assert "viewer binary is missing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        cli.main([str(rrd), png, "--renderer", "gpu"])
    assert exit_.value.code == 2
    assert not (tmp_path / "out.png").exists()
