"""A node's samples in the run folder: streamed in parts while it runs, read back as one.

A node appends its rows (a motor: one per tick and one per received reference; the leader: one
per reference frame) to ``SampleLog`` tables in memory. In a run folder they do not stay
there: every ``rows`` rows of the node's first table (16384 by default, 16 s at 1 kHz) the
rows of all its tables since the previous part go to ``nodes/<name>/part-<NNNNNN>.npz``, and
the memory is reused. So a node's memory is bounded for any duration, and its samples rotate:
each part is a file of its own covering a span of the run, whole or absent.

- A part is ``np.savez_compressed`` of the same keys the node's samples always had (motor:
  ``sample_*``, ``rx_*``, ``t0``; leader: ``ref_*``, ``t0``), written to a temporary name and
  renamed, by a thread of the node's process (the control loop only hands the rows over), so
  a kill -9 leaves whole parts only and costs at most the rows not yet handed over.
- The keys with an underscore are rows, appended part after part; the others (``t0``) are
  the node's constants, the same in every part.
- A part that cannot be written (a full disk) is counted and said once; the node runs on
  (``SampleSink.stats``).
- Readers (``read_samples``, ``iter_parts``) take the parts in order as one table, and a run
  folder from before the parts (``nodes/<name>.npz``) too; ``PartReader`` takes them as they
  land, while the node runs.
- A long run's older parts are thinned (``thin_part``, by ``canflock.nodes.retention``): every
  table keeps one row in ``stride``, and the part gains the constant ``stride``.
"""

from __future__ import annotations

import math
import queue
import re
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Final

import numpy as np

from canflock.nodes import runfolder

#: rows of the node's first table per part (16 s at 1 kHz)
PART_ROWS: Final = 16384
#: parts handed over but not yet written before the node drops the next (a stalled disk)
QUEUE_PARTS: Final = 8
_PART = re.compile(r"part-(\d{6})\.npz")


def part_name(index: int) -> str:
    return f"part-{index:06d}.npz"


def part_files(nodes_dir: Path, name: str) -> list[Path]:
    """The parts of node ``name`` in order (none: [])."""
    folder = nodes_dir / name
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _PART.fullmatch(p.name))]
    return [p for _, p in sorted(found)]


def is_rows(key: str) -> bool:
    """A key of the node's rows (``sample_t``), not one of its constants (``t0``)."""
    return "_" in key


def iter_parts(nodes_dir: Path, name: str) -> Iterator[dict[str, np.ndarray]]:
    """Node ``name``'s samples part by part (a run folder from before the parts: its .npz as
    one part). An unreadable part (not a whole npz) raises ``SamplesError``."""
    parts = part_files(nodes_dir, name)
    single = nodes_dir / f"{name}.npz"
    if not parts and single.exists():
        parts = [single]
    for p in parts:
        yield _load(p)


class SamplesError(Exception):
    """A sample part that cannot be read."""


def has_samples(nodes_dir: Path, name: str) -> bool:
    return bool(part_files(nodes_dir, name)) or (nodes_dir / f"{name}.npz").exists()


def concat_parts(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Parts as one table: the rows appended in order, the constants of the last part."""
    if not parts:
        return {}
    out: dict[str, np.ndarray] = {}
    for key in parts[-1]:
        if is_rows(key):
            out[key] = np.concatenate([p[key] for p in parts if key in p])
        else:
            out[key] = parts[-1][key]
    return out


def read_samples(nodes_dir: Path, name: str) -> dict[str, np.ndarray] | None:
    """Node ``name``'s samples as one table (key -> array), or None when it left none."""
    if not has_samples(nodes_dir, name):
        return None
    return concat_parts(list(iter_parts(nodes_dir, name)))


def sample_names(nodes_dir: Path) -> list[str]:
    """The nodes that left samples in ``nodes_dir``, sorted."""
    names = {p.stem for p in nodes_dir.glob("*.npz")}
    names |= {p.name for p in nodes_dir.iterdir() if p.is_dir() and part_files(nodes_dir, p.name)}
    return sorted(names)


class PartReader:
    """Node ``name``'s parts one at a time, in order, as they land while it runs (a part is
    renamed into place whole, so one that exists can be read) or as a finished run left them.

    ``next()`` gives the next part, or None when it is not there (yet): a part missing while a
    later one exists could not be written (a full disk) and is passed over. A run folder from
    before the parts gives its ``nodes/<name>.npz`` once. ``loaded`` counts the parts read,
    ``paths`` their files, ``ends`` the time of each one's last row (``sample_t``/``ref_t``;
    NaN: none)."""

    def __init__(self, nodes_dir: Path, name: str) -> None:
        self.nodes_dir, self.name = nodes_dir, name
        self.folder = nodes_dir / name
        self.index = 0  # the next part's number
        self.loaded = 0
        self.paths: list[Path] = []
        self.ends: list[float] = []
        self._single = False

    def next(self) -> dict[str, np.ndarray] | None:
        path = self.folder / part_name(self.index)
        if not path.exists():
            found = self._after_a_gap()
            if found is None:
                return None
            path = found
        part = _load(path)
        self.index = _index(path) + 1
        self.loaded += 1
        self.paths.append(path)
        t = part.get("sample_t", part.get("ref_t", np.empty(0)))
        self.ends.append(float(t[-1]) if t.size else math.nan)
        return part

    def _after_a_gap(self) -> Path | None:
        """The first part after the missing one, or the old single .npz, or None."""
        later = [p for p in part_files(self.nodes_dir, self.name) if _index(p) > self.index]
        if later:
            return later[0]
        single = self.nodes_dir / f"{self.name}.npz"
        if self.index == 0 and not self._single and single.exists():
            self._single = True
            return single
        return None


def _index(path: Path) -> int:
    """A part's number (the old single .npz: a number after every part's)."""
    m = _PART.fullmatch(path.name)
    return int(m.group(1)) if m else 1 << 62


def _load(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise SamplesError(f"{path}: not a whole sample part ({exc})") from exc


def thin_part(path: Path, stride: int) -> tuple[int, int]:
    """Thin the part at ``path`` in place, atomically: every table keeps its rows 0, stride,
    2 stride, ...; the constants stay and ``stride`` is added (a part thinned already is
    thinned again only by what its stride does not cover). (rows before, rows after), summed
    over the tables; SamplesError for a part that does not read whole."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1 (got {stride})")
    part = _load(path)
    done = int(part["stride"]) if "stride" in part else 1
    step = max(1, stride // done)
    rows = [k for k in part if is_rows(k)]
    before = sum(part[k].size for k in rows)
    if step == 1:
        return before, before
    out = dict(part)  # every column of every table (sample_*, rx_*, ...) on its own rows
    out |= {k: part[k][::step] for k in rows}
    out["stride"] = np.array(done * step)
    runfolder.save_npz(path, out, sync=False)
    return before, sum(out[k].size for k in rows)


class SampleSink:
    """Where a node's parts go: ``nodes/<name>/`` through a writer thread (module docstring).

    ``submit(arrays)`` hands a part over without waiting; ``close()`` writes what is pending
    and stops the thread. Failures are counted, never raised into the node."""

    def __init__(self, nodes_dir: Path, name: str, rows: int = PART_ROWS) -> None:
        if rows < 1:
            raise ValueError(f"rows per part must be >= 1 (got {rows})")
        self.folder = nodes_dir / name
        self.name = name
        self.rows = rows
        self.parts = 0  # handed over
        self.written = 0
        self.bytes = 0
        self.failed = 0
        self.dropped = 0  # parts dropped because the writer was QUEUE_PARTS behind
        self.dropped_rows = 0
        self._said = False
        self._queue: queue.Queue[tuple[int, dict[str, np.ndarray]] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._work, name=f"{name}-parts", daemon=True)
        self._thread.start()

    def submit(self, arrays: dict[str, np.ndarray]) -> None:
        """Hand one part over (its arrays are the sink's from now on)."""
        if self._queue.qsize() >= QUEUE_PARTS:
            self.dropped += 1
            self.dropped_rows += max((v.size for k, v in arrays.items() if is_rows(k)), default=0)
            self._say(f"the disk is {QUEUE_PARTS} parts behind; a part was dropped")
            return
        self._queue.put((self.parts, arrays))
        self.parts += 1

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            index, arrays = item
            path = self.folder / part_name(index)
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                runfolder.save_npz(path, arrays, sync=False)
                self.written += 1
                self.bytes += path.stat().st_size
            except OSError as exc:
                self.failed += 1
                self._say(f"cannot write {path}: {exc.strerror or exc}")

    def _say(self, text: str) -> None:
        if not self._said:
            self._said = True
            runfolder.say(f"{self.name}: {text} (counted; later ones are not said)")

    def close(self) -> None:
        """Write what is pending and stop the writer."""
        self._queue.put(None)
        self._thread.join()

    def stats(self) -> dict[str, Any]:
        return {
            "folder": self.folder.name,
            "rows_per_part": self.rows,
            "parts": self.written,
            "bytes": self.bytes,
            "failed": self.failed,
            "dropped": self.dropped,
            "dropped_rows": self.dropped_rows,
        }


def constants(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The constants of a node's arrays (``t0``)."""
    return {k: v for k, v in arrays.items() if not is_rows(k)}
