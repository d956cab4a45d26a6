"""Files of a run folder are written whole or not at all: to a temporary name in the same
folder, then renamed over the target. A full disk leaves the old file (or none), never half
of one; the caller gets the OSError and says so."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np


def write_with(path: Path, write: Callable[[IO[bytes]], Any]) -> None:
    """Write ``path`` atomically through ``write(file)``; OSError (nothing left behind)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes(path: Path, data: bytes) -> None:
    write_with(path, lambda fh: fh.write(data))


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` of ``arrays`` to ``path``, atomically."""
    write_with(path, lambda fh: np.savez_compressed(fh, **arrays))  # type: ignore[arg-type]


def say(text: str) -> None:
    """One line on stderr, which may itself be a log on the same full disk: never raises."""
    with contextlib.suppress(OSError):
        print(text, file=sys.stderr, flush=True)


def disk_full(path: Path, reserve_bytes: int = 64 * 1024) -> bool:
    """True when the file system of ``path`` has less than ``reserve_bytes`` free."""
    try:
        st = os.statvfs(path)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < reserve_bytes
