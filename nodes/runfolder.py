"""The run folder a node writes into: whole files or none, and each node's outputs.

Files of a run folder are written whole or not at all: to a temporary name in the same
folder, then renamed over the target. A full disk leaves the old file (or none), never half
of one; the caller gets the OSError and says so. Every node leaves ``nodes/<name>.json``
(statistics) when it stops (``save_outputs``); its samples are in parts beside it
(``nodes/<name>/``, ``canflock.nodes.samples``), or ``nodes/<name>.npz`` for a node that keeps
them in memory.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np


def write_with(path: Path, write: Callable[[IO[bytes]], Any], sync: bool = True) -> None:
    """Write ``path`` atomically through ``write(file)``; OSError (nothing left behind).

    sync: fsync before the rename (whole after a power cut too; a kill -9 needs no fsync)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as fh:
            write(fh)
            fh.flush()
            if sync:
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


def save_npz(path: Path, arrays: dict[str, np.ndarray], sync: bool = True) -> None:
    """``np.savez_compressed`` of ``arrays`` to ``path``, atomically."""
    write_with(path, lambda fh: np.savez_compressed(fh, **arrays), sync)  # type: ignore[arg-type]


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


def write_outputs(
    out_dir: Path | None, name: str, stats: dict[str, Any], arrays: dict[str, np.ndarray]
) -> None:
    """nodes/<name>.json (statistics) and nodes/<name>.npz (samples, unless none: a node that
    streamed them in parts, ``canflock.nodes.samples``) in a run folder."""
    if out_dir is None:
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    # samples first: a statistics file means the node's outputs are complete
    if arrays:
        save_npz(out_dir / f"{name}.npz", arrays)
    write_text(out_dir / f"{name}.json", json.dumps(stats, indent=1, default=_plain))


def save_outputs(
    out_dir: Path | None, name: str, stats: dict[str, Any], arrays: dict[str, np.ndarray]
) -> bool:
    """``write_outputs``, or one clear line on stderr when the disk refuses (False)."""
    try:
        write_outputs(out_dir, name, stats, arrays)
    except OSError as exc:
        say(f"{name}: cannot write its statistics and samples to {out_dir}: "
                   f"{exc.strerror or exc}")  # fmt: skip
        return False
    return True


def _plain(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return str(obj)
