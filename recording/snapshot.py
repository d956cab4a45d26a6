"""``canflock snapshot``: a PNG of an .rrd file, rendered by a headless rerun viewer.

The viewer binary of rerun-sdk (``canflock.recording.viewer.rerun_binary``) runs headless,
listening on 127.0.0.1 only, and reads the recording from its standard input; once it has
ingested everything (its newest time stops moving) the PNG is requested over its control API
(``rerun.experimental.ViewerClient``). Why not ``rerun FILE --screenshot-to``: rerun 0.41 opens
files through its "Viewer catalog", which fetches chunks on demand, and the screenshot is taken
ten frames after start, so plots came out empty about one time in three here. On a machine
without a GPU the viewer renders on the CPU (Mesa's Vulkan: mesa-vulkan-drivers on Debian),
about a second per picture. The PNG is written next to its final name and renamed, so a failed
or timed-out run leaves no partial file.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

from canflock.recording.viewer import free_port, rerun_binary

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SIZE = re.compile(r"^(\d{2,5})x(\d{2,5})$")
NO_GPU_HINT = (
    " (no graphics adapter: on Debian, apt-get install mesa-vulkan-drivers gives a CPU one)"
)
POLL_S = 0.2


class SnapshotError(Exception):
    """The viewer failed or took too long: one sentence, exit code 1."""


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


def render(exe: str, rrd: Path, window_size: str, timeout_s: float) -> bytes:
    """The PNG of ``rrd`` once the headless viewer has ingested all of it."""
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
        feeder = threading.Thread(target=_feed, args=(rrd, proc.stdin, fed), daemon=True)
        feeder.start()
        try:
            return _screenshot(ViewerClient, proc, port, fed, deadline, timeout_s)
        except SnapshotError as exc:
            err.seek(0)
            why = _last_error(err.read().decode(errors="replace"))
            hint = NO_GPU_HINT if "render context" in why or "adapter" in why.lower() else ""
            raise SnapshotError(f"{exc}: {why}{hint}") from None
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def _feed(rrd: Path, stdin: IO[bytes], fed: threading.Event) -> None:
    with contextlib.suppress(OSError), rrd.open("rb") as f:  # the viewer may die meanwhile
        shutil.copyfileobj(f, stdin, 1 << 20)
    with contextlib.suppress(OSError):
        stdin.close()
    fed.set()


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
        state = client.get_state()
        ends = [(t.name, t.end) for r in state.recordings for t in r.timelines]
        if fed.is_set() and state.active_recording is not None and ends == last:
            break
        last = ends
        time.sleep(POLL_S)
    png: bytes = client.take_screenshot()
    if png[:8] != PNG_MAGIC:
        raise SnapshotError("the headless viewer answered something that is not a PNG")
    return png


def snapshot(rrd: Path, png: Path, window_size: str = "1280x720", timeout_s: float = 60.0) -> None:
    """Write the PNG of ``rrd`` (atomically); SnapshotError if the viewer failed or is missing."""
    exe = rerun_binary()
    if exe is None:
        raise SnapshotError("the rerun viewer binary is missing: pip install rerun-sdk==0.41.0")
    partial = png.with_name(f".{png.name}.partial")
    try:
        partial.write_bytes(render(exe, rrd, window_size, timeout_s))
        partial.replace(png)
    finally:
        partial.unlink(missing_ok=True)
