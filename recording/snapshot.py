"""``canflock snapshot``: a PNG of an .rrd file, by rerun's headless viewer or by matplotlib.

Two renderers (``renderer``: "auto", "viewer" or "plot"):

- the rerun viewer (``VIEWER``): its binary (``canflock.recording.viewer.rerun_binary``) runs
  headless, listening on 127.0.0.1 only, and reads the recording from its standard input;
  once it has ingested everything (its newest time stops moving) the PNG is requested over
  its control API (``rerun.experimental.ViewerClient``). Why not ``rerun FILE
  --screenshot-to``: rerun 0.41 opens files through its "Viewer catalog", which fetches
  chunks on demand, and the screenshot is taken ten frames after start, so plots came out
  empty about one time in three here. It needs a Vulkan adapter: on a machine without a GPU,
  Mesa's CPU one (mesa-vulkan-drivers on Debian), about a second per picture.
- matplotlib (``PLOT``, ``canflock.recording.plot``): the same panels drawn from the
  recording's own data (``canflock.recording.read``), on any machine.

"auto" takes the viewer where a Vulkan adapter exists (``canflock.recording.vulkan``) and
matplotlib where none does, or where the viewer fails all the same (no binary, no render
context, a timeout); ``Snapshot`` says which one made the picture and why. The PNG is written
next to its final name and renamed, so a failed or timed-out run leaves no partial file.

The recording: one .rrd file, or a split one (``canflock.recording.parts.find``: its folder,
its first part, or the name the recorder was given), all of whose parts make one picture.
The window: the whole run, or with ``last_s`` its last seconds of bus time. The viewer gets
after the recording a blueprint of its own (``layout.blueprint(shown_s=...)``) whose time
axes span exactly that (the recording's own one leaves the viewer's default: beyond 60 s of
data, the cursor +-30 s, which showed the last 30 s and an empty 30 s after them); matplotlib
draws ``canflock.recording.overview``'s window.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from canflock.recording import vulkan
from canflock.recording.viewer import free_port, rerun_binary

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SIZE = re.compile(r"^(\d{2,5})x(\d{2,5})$")
NO_GPU_HINT = (
    " (no graphics adapter: on Debian, apt-get install mesa-vulkan-drivers gives a CPU one)"
)
POLL_S = 0.2
VIEWER = "rerun viewer"  # the renderers, as snapshot() names the one it used
PLOT = "matplotlib"
RENDERERS = ("auto", "viewer", "plot")  # what snapshot(renderer=...) takes
MAX_PLOT_PIXELS = 50_000_000  # a larger picture would take gigabytes of memory to draw


class SnapshotError(Exception):
    """No picture: the recording is unreadable, the renderer asked for failed or took too
    long, or both renderers failed. One sentence, exit code 1."""


class NoRenderContextError(SnapshotError):
    """The viewer started but found no graphics adapter to render with."""


@dataclass(frozen=True)
class Snapshot:
    """The picture written: by which renderer (``VIEWER`` or ``PLOT``) and why that one."""

    renderer: str
    reason: str = ""

    def describe(self) -> str:
        """``rerun headless viewer`` or ``rendered by matplotlib: <why>``."""
        if self.renderer == VIEWER:
            return "rerun headless viewer"
        return f"rendered by {self.renderer}" + (f": {self.reason}" if self.reason else "")


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def _last_error(stderr: str) -> str:
    """The viewer's most telling line: its panic or error message, else its last line."""
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", x).strip() for x in stderr.splitlines()]
    lines = [x for x in lines if x and not re.match(r"^\d+: |^at ", x)]
    for i, line in enumerate(lines):
        if "panicked" in line or " ERROR " in line or line.startswith("Error"):
            return " ".join(lines[i : i + 2])[:300]
    return lines[-1][:300] if lines else "no output"


def render(
    exe: str,
    rrd: Path | list[Path],
    window_size: str,
    timeout_s: float,
    last_s: float | None = None,
) -> bytes:
    """The PNG of ``rrd`` (a file, or the parts of one recording in order) once the headless
    viewer has ingested all of it, its time axes on the whole run or its last ``last_s`` s."""
    files = [rrd] if isinstance(rrd, Path) else list(rrd)
    feed: list[Path | bytes] = [*files]
    shown = snapshot_blueprint(files[-1], math.inf if last_s is None else last_s)
    if shown is not None:
        feed.append(shown)
    from rerun.experimental import ViewerClient

    deadline = time.monotonic() + timeout_s
    port = free_port()
    cmd = [
        exe,
        "-",
        "--headless",
        "--hide-welcome-screen",
        "--bind",
        "127.0.0.1",
        "--port",
        str(port),
        "--window-size",
        window_size,
    ]
    env = dict(os.environ, RUST_LOG="error")  # no notification toasts over the views
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
            start_new_session=True,
        )
        assert proc.stdin is not None
        fed = threading.Event()
        feeder = threading.Thread(target=_feed, args=(feed, proc.stdin, fed), daemon=True)
        feeder.start()
        try:
            return _screenshot(ViewerClient, proc, port, fed, deadline, timeout_s)
        except SnapshotError as exc:
            err.seek(0)
            why = _last_error(err.read().decode(errors="replace"))
            if "render context" in why or "adapter" in why.lower():
                raise NoRenderContextError(f"{exc}: {why}{NO_GPU_HINT}") from None
            raise SnapshotError(f"{exc}: {why}") from None
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def _feed(sources: list[Path | bytes], stdin: IO[bytes], fed: threading.Event) -> None:
    """Each file, then each stream of bytes, one after the other (rrd streams back to back)."""
    with contextlib.suppress(OSError):  # the viewer may die meanwhile
        for source in sources:
            if isinstance(source, bytes):
                stdin.write(source)
                continue
            with source.open("rb") as f:
                shutil.copyfileobj(f, stdin, 1 << 20)
    with contextlib.suppress(OSError):
        stdin.close()
    fed.set()


def snapshot_blueprint(newest: Path, shown_s: float) -> bytes | None:
    """An rrd stream of the blueprint a snapshot shows (``layout.blueprint(range, shown_s)``,
    D's colour range as ``newest`` has it), made active for the application: a blueprint
    store alone (no recording properties, so no empty recording of its own). None if that
    file cannot be looked at (the recording's own blueprint then applies)."""
    import rerun as rr

    from canflock.recording.layout import APPLICATION_ID, blueprint
    from canflock.recording.plot import MATRIX_RANGE_RAD
    from canflock.recording.read import RecordingError, head

    try:
        recording_id, matrix_range = head(newest)
    except RecordingError:
        return None
    if matrix_range is None or not matrix_range > 0:
        matrix_range = MATRIX_RANGE_RAD
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
    stream = rr.binary_stream(recording=rec)
    rec.send_blueprint(blueprint(matrix_range, shown_s), make_active=True)
    data = stream.read(flush=True)
    rec.disconnect()
    return data


def _screenshot(
    client_cls: Any,
    proc: subprocess.Popen[bytes],
    port: int,
    fed: threading.Event,
    deadline: float,
    timeout_s: float,
) -> bytes:
    """Wait for the viewer, then for the end of ingestion, then take the picture."""

    def check(what: str) -> None:
        if proc.poll() is not None:
            raise SnapshotError(f"the headless viewer exited (code {proc.returncode}) {what}")
        if time.monotonic() > deadline:
            raise SnapshotError(f"the headless viewer took more than {timeout_s:g} s {what}")

    while not _listening(port):
        check("before listening")
        time.sleep(0.05)
    client = client_cls(f"rerun+http://127.0.0.1:{port}/proxy")
    last: list[tuple[str, int | None]] | None = None
    while True:
        check("while loading the recording")
        try:
            state = client.get_state()
        except (ConnectionError, OSError, RuntimeError):  # it may be dying: check() says
            time.sleep(POLL_S)
            continue
        ends = [(t.name, t.end) for r in state.recordings for t in r.timelines]
        if fed.is_set() and state.active_recording is not None and ends == last:
            break
        last = ends
        time.sleep(POLL_S)
    try:
        png: bytes = client.take_screenshot()
    except (ConnectionError, OSError, RuntimeError) as exc:
        time.sleep(POLL_S)
        check("while taking the screenshot")
        raise SnapshotError(f"the headless viewer took no screenshot ({exc})") from None
    if png[:8] != PNG_MAGIC:
        raise SnapshotError("the headless viewer answered something that is not a PNG")
    return png


def snapshot(
    rrd: Path,
    png: Path,
    window_size: str = "1280x720",
    timeout_s: float = 60.0,
    renderer: str = "auto",
    last_s: float | None = None,
) -> str:
    """Write the PNG of ``rrd`` (atomically); the renderer that made it (``VIEWER`` or
    ``PLOT``). SnapshotError if no renderer could (see ``take_snapshot``)."""
    return take_snapshot(rrd, png, window_size, timeout_s, renderer, last_s).renderer


def recording_files(rrd: Path) -> list[Path]:
    """The files of the recording ``rrd`` names (``parts.find``), each checked to be an .rrd;
    SnapshotError if one is not (or there is none)."""
    from canflock.recording import parts
    from canflock.recording.read import RecordingError, check_header

    try:
        files = parts.find(rrd)
        for f in files:
            check_header(f)
    except (parts.PartsError, RecordingError) as exc:
        raise SnapshotError(str(exc)) from None
    except OSError as exc:
        raise SnapshotError(f"cannot read {rrd}: {exc.strerror or exc}") from None
    return files


def take_snapshot(
    rrd: Path,
    png: Path,
    window_size: str = "1280x720",
    timeout_s: float = 60.0,
    renderer: str = "auto",
    last_s: float | None = None,
) -> Snapshot:
    """Write the PNG of ``rrd`` (atomically), window_size "WxH" pixels; which renderer made
    it and why. ``rrd``: an .rrd file, or a split recording (its folder, its first part or the
    name the recorder was given: every part, one picture). ``last_s``: only the last seconds
    of bus time (default: the whole run). renderer: "viewer" (rerun's headless viewer, which
    gives up after timeout_s), "plot" (matplotlib) or "auto" (the viewer where a Vulkan
    adapter exists, else or if it fails matplotlib). SnapshotError: unreadable recording, or
    no renderer made a picture."""
    if renderer not in RENDERERS:
        raise ValueError(f"renderer {renderer!r}: one of {', '.join(RENDERERS)}")
    size = SIZE.match(window_size)
    if size is None:
        raise SnapshotError(f"window size {window_size!r}: expected WIDTHxHEIGHT, e.g. 1280x720")
    if last_s is not None and not last_s > 0:
        raise SnapshotError(f"last {last_s} s: must be positive")
    files = recording_files(rrd)
    if renderer == "plot":
        _write(png, plot_png(files, window_size, last_s))
        return Snapshot(PLOT)
    exe = rerun_binary()
    if renderer == "viewer":
        if exe is None:
            raise SnapshotError(MISSING_VIEWER)
        _write(png, render(exe, files, window_size, timeout_s, last_s))
        return Snapshot(VIEWER)
    why = vulkan.missing()
    failed = False
    if why is None and exe is None:
        why = "no rerun viewer binary"
    elif why is None:
        assert exe is not None
        try:
            _write(png, render(exe, files, window_size, timeout_s, last_s))
            return Snapshot(VIEWER)
        except NoRenderContextError:
            why = "no Vulkan adapter, the rerun viewer found no render context"
        except SnapshotError as exc:
            why, failed = f"the rerun viewer failed: {exc}", True
    try:
        _write(png, plot_png(files, window_size, last_s))
    except SnapshotError as exc:
        raise SnapshotError(f"{why}; and matplotlib: {exc}" if failed else str(exc)) from None
    return Snapshot(PLOT, why)


MISSING_VIEWER = "the rerun viewer binary is missing: pip install 'canflock[rerun]'"


def plot_png(rrd: Path | list[Path], window_size: str, last_s: float | None = None) -> bytes:
    """The PNG of ``rrd`` (a file, or the parts of one recording in order) drawn by matplotlib
    from its data (``canflock.recording.plot``), the whole run or its last ``last_s`` s
    (``canflock.recording.overview``)."""
    from canflock.recording import plot
    from canflock.recording.overview import overview
    from canflock.recording.read import RecordingError

    size = SIZE.match(window_size)
    if size is None:
        raise SnapshotError(f"window size {window_size!r}: expected WIDTHxHEIGHT")
    w, h = int(size.group(1)), int(size.group(2))
    if w * h > MAX_PLOT_PIXELS:
        raise SnapshotError(f"{window_size} is too large a picture for matplotlib here")
    try:
        rec = overview([rrd] if isinstance(rrd, Path) else rrd, last_s)
    except RecordingError as exc:
        raise SnapshotError(str(exc)) from None
    out = io.BytesIO()
    plot.save(plot.draw(rec, w, h), out)
    return out.getvalue()


def _write(png: Path, data: bytes) -> None:
    """Write next to the final name, then rename (no partial file under that name)."""
    partial = png.with_name(f".{png.name}.partial")
    try:
        partial.write_bytes(data)
        partial.replace(png)
    finally:
        partial.unlink(missing_ok=True)
