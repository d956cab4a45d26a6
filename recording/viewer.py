"""The rerun viewer beside a recording: find its binary, start one, check one that runs.

Everything listens on 127.0.0.1 only: ``rr.spawn`` would bind 0.0.0.0, so ``spawn_viewer``
starts the viewer binary itself with ``--bind 127.0.0.1``. A viewer window needs a display
(``check_display``); without one, record to a file or connect to a viewer elsewhere.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

VIEWER_URL = re.compile(r"^rerun(\+https?)?://[^/\s]+/proxy$")


class ViewerError(Exception):
    """A viewer that cannot be used (missing, no display, bad URL, not listening): one
    sentence."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def check_viewer_url(url: str) -> str:
    """The URL of a running viewer, ViewerError if malformed or (on this host) closed."""
    if not VIEWER_URL.match(url):
        raise ViewerError(
            f"viewer URL {url!r}: expected rerun+http://HOST:PORT/proxy (or rerun://, "
            "rerun+https://)"
        )
    host_port = url.split("://", 1)[1].rsplit("/", 1)[0]
    host, _, port = host_port.rpartition(":")
    if host in ("127.0.0.1", "localhost") and port.isdigit() and not accepts(host, int(port)):
        raise ViewerError(f"no rerun viewer is listening at {url}")
    return url


def accepts(host: str, port: int, timeout_s: float = 1.0) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def rerun_binary() -> str | None:
    """The viewer binary of the installed rerun-sdk (its ``rerun_cli`` folder: the ``rerun``
    script next to the interpreter is a Python wrapper whose child outlives a terminate()),
    else ``rerun`` next to the interpreter or on PATH; None if there is none."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    for folder in (spec.submodule_search_locations or []) if spec else []:
        exe = Path(folder) / "rerun"
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    local = Path(sys.executable).with_name("rerun")
    if local.is_file() and os.access(local, os.X_OK):
        return str(local)
    return shutil.which("rerun")


def check_display() -> None:
    """ViewerError on Linux without a display for a viewer window."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ViewerError(
            "no display for a viewer window (DISPLAY and WAYLAND_DISPLAY unset): connect to a "
            "running viewer with --connect-viewer URL, or record to a file"
        )


def spawn_viewer(timeout_s: float = 20.0) -> tuple[subprocess.Popen[bytes], str]:
    """Start a rerun viewer listening on 127.0.0.1 only (rr.spawn would bind 0.0.0.0) in a
    session of its own, so it stays open after the recorder; (process, its URL)."""
    exe = rerun_binary()
    if exe is None:
        raise ViewerError("no rerun binary found (pip install 'canflock[rerun]')")
    check_display()
    port = free_port()
    cmd = [
        exe,
        "--hide-welcome-screen",
        "--bind",
        "127.0.0.1",
        "--port",
        str(port),
        "--expect-data-soon",
        "--memory-limit",
        "25%",
    ]
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + timeout_s
    while not accepts("127.0.0.1", port, 0.2):
        if proc.poll() is not None:
            raise ViewerError(f"the rerun viewer exited at start (code {proc.returncode})")
        if time.monotonic() > deadline:
            proc.terminate()
            raise ViewerError(f"the rerun viewer did not listen within {timeout_s:g} s")
        time.sleep(0.1)
    return proc, f"rerun+http://127.0.0.1:{port}/proxy"
