"""A recording split into parts: their names, the split period, and finding them again.

A recorder told to split every P seconds of bus time (``canflock record --split-every P``)
writes, for ``--out DIR/<stem>.rrd``, the parts ``DIR/<stem>-0000.rrd``, ``<stem>-0001.rrd``,
... (``part_path``): part k holds the samples of one period, and each part is a recording of
its own (its blueprint, its static data, the recorder's closing statistics), readable alone.
The parts of one stem, in index order, are one run (``of_stem``); ``find`` says which files a
path given to a reader stands for: a folder, the first part, the ``--out`` name itself, or a
single file. No I/O here but listing folders.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

SUFFIX = ".rrd"
PART = re.compile(r"^(?P<stem>.+)-(?P<index>\d{4,})\.rrd$")
#: the units of a split period (``parse_period``), in seconds
UNITS = {"s": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "d": 86400.0}
SPEC = re.compile(r"^\s*(?P<value>\d+(?:\.\d*)?|\.\d+)\s*(?P<unit>[a-z]*)\s*$")


class PartsError(ValueError):
    """A path that names no recording, or several: one sentence."""


def parse_period(spec: str) -> float:
    """A split period such as ``1h``, ``10min``, ``90s``, ``90`` (seconds) or ``0`` (no split),
    in seconds; ValueError for anything else."""
    m = SPEC.match(spec.lower())
    unit = m.group("unit") if m else ""
    if m is None or unit not in ("", *UNITS):
        raise ValueError(
            f"{spec!r}: expected a period such as 1h, 10min, 90s or 0 (one file); "
            f"units {', '.join(UNITS)}"
        )
    seconds = float(m.group("value")) * UNITS.get(unit, 1.0)
    if not math.isfinite(seconds):
        raise ValueError(f"{spec!r}: not a finite period")
    return seconds


def format_period(seconds: float) -> str:
    """``3600.0`` -> ``1h``, ``600`` -> ``10min``, ``90`` -> ``90s``."""
    for unit, size in (("d", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size and (seconds / size).is_integer():
            return f"{int(seconds / size)}{unit}"
    return f"{seconds:g}s"


def part_path(out: Path, index: int) -> Path:
    """Part ``index`` of the recording named ``out`` (``DIR/<stem>.rrd``)."""
    return out.with_name(f"{out.stem}-{index:04d}{SUFFIX}")


def index_of(path: Path) -> int | None:
    """The part index in a part's name, None if the name is no part's."""
    m = PART.match(path.name)
    return int(m.group("index")) if m else None


def of_stem(out: Path) -> list[Path]:
    """The parts of ``out`` (``DIR/<stem>.rrd``) that exist, in index order."""
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = PART.match(p.name)
        if m and m.group("stem") == out.stem and p.is_file():
            found.append((int(m.group("index")), p))
    return [p for _, p in sorted(found)]


def recorded(out: Path) -> bool:
    """Whether the recording a recorder was told to write as ``out`` is there: the file
    itself, or parts of it (``--split-every``)."""
    return out.is_file() or bool(of_stem(out))


def stem_of(part: Path) -> Path:
    """``DIR/<stem>.rrd`` of a part ``DIR/<stem>-NNNN.rrd`` (``part`` itself if no part)."""
    m = PART.match(part.name)
    return part.with_name(m.group("stem") + SUFFIX) if m else part


def in_folder(folder: Path) -> list[Path]:
    """The one recording in ``folder``: its parts in order, or its single .rrd file.
    PartsError if it holds none, or more than one (hidden files are left out)."""
    files = sorted(
        p for p in folder.iterdir() if p.suffix == SUFFIX and p.is_file() and p.name[0] != "."
    )
    stems = sorted({str(stem_of(p)) for p in files})
    if not stems:
        raise PartsError(f"{folder}: no recording (.rrd) in the folder")
    if len(stems) > 1:
        names = ", ".join(Path(s).name for s in stems[:4]) + (", ..." if len(stems) > 4 else "")
        raise PartsError(f"{folder}: {len(stems)} recordings in the folder ({names}): name one")
    stem = Path(stems[0])
    parts = of_stem(stem)
    if parts and stem.is_file():
        raise PartsError(f"{folder}: both {stem.name} and its parts {stem.stem}-NNNN.rrd: name one")
    return parts or [stem]


def find(path: Path) -> list[Path]:
    """The files a recording given as ``path`` stands for, in order:

    - a folder: its one recording (``in_folder``);
    - the first part of a split recording (``<stem>-0000.rrd``) or the name the recorder was
      given (``<stem>.rrd``, when no such file exists but its parts do): every part;
    - any other file (another part, an unsplit recording): that file alone;
    - nothing there: ``[path]`` (the reader says there is no such recording).
    """
    if path.is_dir():
        return in_folder(path)
    if path.is_file():
        if index_of(path) == 0:
            return of_stem(stem_of(path)) or [path]
        return [path]
    return of_stem(path) or [path]
