"""A recording summed up for its picture: the window it shows, and per entity few rows.

``overview(files, last_s, points)`` reads the files of one recording (a file, or its parts
in order: ``canflock.recording.parts.find``) for ``canflock.recording.plot``, in memory
bounded by the entities and ``points``, whatever the recording's length:

- the window (``Recording.window_ns``): the whole recording, from its first row to its last
  (of any entity), or its last ``last_s`` seconds of bus time, ending at its last row (all of
  it if it is shorter);
- per entity with scalars, its rows in the window as they are while there are at most
  ``EXACT * points``; beyond that, for each of ``points`` equal spans of the window, two rows:
  the span's first bus time with each series' minimum in the span and its last bus time with
  each series' maximum. A line through them reaches every sample's value, so at a picture's
  resolution (``points`` is about the width in pixels) it looks like the line through all of
  them; the values are the samples' own, nothing is averaged;
- per entity with frames (the matrix D), the newest frame in the window;
- the static data of the newest file that has them.

What it reads: the newest file (to find where the recording ends), the first chunks of each
older file (where each begins), then the files that hold rows in the window. The whole
recording reads every file once more; the last minutes of a day split in hours, one or two.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from canflock.recording.layout import TIMELINE
from canflock.recording.read import (
    DEPTH_BUFFER,
    NAME,
    PROPERTIES,
    SCALARS,
    Entity,
    Recording,
    RecordingError,
    _chunks,
    _complete,
    _entity,
    _list_rows,
    _open_reader,
    _Rows,
    _statics,
)

POINTS = 2000  # spans of the window: a little more than a picture is wide
EXACT = 4  # rows kept as they are: up to EXACT * points per entity
MARGIN_NS = 10 * 10**9  # a part may hold rows this much newer than the next one's first (late)


def overview(files: Sequence[Path], last_s: float | None = None, points: int = POINTS) -> Recording:
    """The recording in ``files`` (one file or its parts, in order) as ``plot.draw`` needs it
    (see the module docstring). RecordingError if a file cannot be read or none has rows."""
    files = [Path(f) for f in files]
    if not files:
        raise RecordingError("no files to read")
    if last_s is not None and not last_s > 0:
        raise ValueError(f"last_s must be positive (got {last_s})")
    if points < 1:
        raise ValueError(f"points: at least 1 (got {points})")
    end = _end(files)
    starts = [_first_ns(f) for f in files]  # the newest one's too: a single file's beginning
    known = [s for s in starts if s is not None]
    first = min(known) if known else None
    if last_s is not None and end is not None:
        begin = end - round(last_s * 1e9)
        keep = [
            i for i in range(len(files))
            if i == len(files) - 1 or (nxt := starts[i + 1]) is None or nxt + MARGIN_NS >= begin
        ]  # fmt: skip
    else:
        begin = first if first is not None else (end or 0)
        keep = list(range(len(files)))
    acc = _Accumulator(begin, end if end is not None else begin, points, last_s is not None)
    static: dict[str, dict[str, Any]] = {}
    complete, dropped, entries = True, 0, []
    for i in keep:
        with _open_reader(files[i]) as (reader, entry, footer, cut):
            entries.append(entry)
            file_static: dict[str, dict[str, Any]] = {}
            for entity, is_static, rb in _chunks(reader, entry, files[i]):
                if is_static:
                    file_static.setdefault(entity, {}).update(_statics(rb))
                elif TIMELINE in rb.schema.names:
                    acc.add(entity, rb)
        complete = complete and _complete(footer, cut, file_static)
        dropped += cut
        for entity, values in file_static.items():
            static.setdefault(entity, {}).update(values)
    entry = entries[-1]
    entities = {
        p: acc.entity(p, static.get(p, {}))
        for p in sorted(set(acc.entities) | set(static))
        if p != PROPERTIES
    }
    name = static.get(PROPERTIES, {}).get(NAME)
    lo, hi = acc.extent()
    window = None if lo is None or hi is None else (max(lo, begin) if last_s else lo, hi)
    return Recording(
        files[0] if len(files) == 1 else files[0].parent,
        entry.application_id,
        entry.recording_id,
        str(name[0]) if name else None,
        entities,
        complete,
        dropped,
        tuple(files[i] for i in keep),
        window,
    )


def _times(rb: pa.RecordBatch) -> np.ndarray:
    return np.asarray(
        rb.column(TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64
    )


def _end(files: list[Path]) -> int | None:
    """The bus time of the last row of the newest file that has rows (ns)."""
    for path in reversed(files):
        last: int | None = None
        with _open_reader(path) as (reader, entry, _, _):
            for _, is_static, rb in _chunks(reader, entry, path):
                if not is_static and TIMELINE in rb.schema.names and rb.num_rows:
                    t = int(_times(rb).max())
                    last = t if last is None else max(last, t)
        if last is not None:
            return last
    return None


def _first_ns(path: Path) -> int | None:
    """The bus time of a file's first row, from its first chunk of each entity (the rows a
    recorder writes first are its oldest); None if it has none."""
    seen: set[str] = set()
    first: int | None = None
    with _open_reader(path) as (reader, entry, _, _):
        for entity, is_static, rb in _chunks(reader, entry, path):
            if is_static or TIMELINE not in rb.schema.names or not rb.num_rows:
                continue
            if entity in seen:
                break
            seen.add(entity)
            t = int(_times(rb).min())
            first = t if first is None else min(first, t)
    return first


@dataclass
class _Series:
    """One entity's rows in the window: as they are, or min/max per span of the window."""

    exact_t: list[np.ndarray] = field(default_factory=list)
    exact_v: list[np.ndarray] = field(default_factory=list)
    count: int = 0
    m: int = 0
    spans: dict[str, np.ndarray] | None = None  # t_first, t_last, lo, hi, n per span
    frame_t: int | None = None
    frame: bytes | None = None
    lo: int | None = None
    hi: int | None = None


class _Accumulator:
    """Every entity's ``_Series`` over the window [begin, end] (ns) of ``points`` spans."""

    def __init__(self, begin: int, end: int, points: int, clip: bool) -> None:
        self.begin, self.end, self.points, self.clip = begin, max(end, begin), points, clip
        self.entities: dict[str, _Series] = {}

    def extent(self) -> tuple[int | None, int | None]:
        los = [s.lo for s in self.entities.values() if s.lo is not None]
        his = [s.hi for s in self.entities.values() if s.hi is not None]
        return (min(los) if los else None, max(his) if his else None)

    def add(self, entity: str, rb: pa.RecordBatch) -> None:
        t = _times(rb)
        keep = t >= self.begin if self.clip else np.ones(t.size, dtype=bool)
        if not keep.any():
            return
        s = self.entities.setdefault(entity, _Series())
        tk = t[keep]
        lo, hi = int(tk.min()), int(tk.max())
        s.lo = lo if s.lo is None else min(s.lo, lo)
        s.hi = hi if s.hi is None else max(s.hi, hi)
        names = rb.schema.names
        if DEPTH_BUFFER in names:
            i = int(np.flatnonzero(keep)[np.argmax(tk)])
            if s.frame_t is None or int(t[i]) >= s.frame_t:
                image = rb.column(DEPTH_BUFFER)[i]
                if image.is_valid and len(image.values):
                    data = image.values[len(image.values) - 1].values
                    s.frame = np.asarray(data.to_numpy(zero_copy_only=False), np.uint8).tobytes()
                    s.frame_t = int(t[i])
        if SCALARS in names:
            v = _list_rows(rb.column(SCALARS))[keep]
            self._scalars(s, tk, v)

    def _scalars(self, s: _Series, t: np.ndarray, v: np.ndarray) -> None:
        if v.shape[1] != s.m:
            m = max(s.m, v.shape[1])
            v = _widen(v, m)
            s.exact_v = [_widen(x, m) for x in s.exact_v]
            if s.spans is not None:
                s.spans["lo"] = _widen(s.spans["lo"], m, np.inf)
                s.spans["hi"] = _widen(s.spans["hi"], m, -np.inf)
            s.m = m
        if s.spans is None:
            s.exact_t.append(t)
            s.exact_v.append(v)
            s.count += t.size
            if s.count <= EXACT * self.points:
                return
            t, v = np.concatenate(s.exact_t), np.concatenate(s.exact_v)
            s.exact_t, s.exact_v = [], []
            p, m = self.points, s.m
            s.spans = {
                "t_first": np.full(p, np.iinfo(np.int64).max),
                "t_last": np.full(p, np.iinfo(np.int64).min),
                "lo": np.full((p, m), np.inf),
                "hi": np.full((p, m), -np.inf),
                "n": np.zeros(p, dtype=np.int64),
            }
        sp = s.spans
        span = max(self.end - self.begin, 1)
        x = np.clip((t.astype(np.float64) - self.begin) / span * self.points, 0, self.points - 1)
        b: np.ndarray[Any, np.dtype[np.int64]] = x.astype(np.int64)
        np.minimum.at(sp["t_first"], b, t)
        np.maximum.at(sp["t_last"], b, t)
        np.fmin.at(sp["lo"], b, v)
        np.fmax.at(sp["hi"], b, v)
        np.add.at(sp["n"], b, 1)

    def entity(self, path: str, static: dict[str, Any]) -> Entity:
        """The entity's rows as an ``Entity`` (its static data added)."""
        s = self.entities.get(path)
        if s is None:
            return _entity(path, [], static)
        t: np.ndarray
        v: np.ndarray | None = None
        if s.spans is not None:
            sp = s.spans
            used = sp["n"] > 0
            t = np.column_stack([sp["t_first"][used], sp["t_last"][used]]).reshape(-1)
            lo, hi = sp["lo"][used], sp["hi"][used]
            v = np.stack([lo, hi], axis=1).reshape(-1, s.m)
            v[~np.isfinite(v)] = np.nan
        elif s.exact_t:
            t = np.concatenate(s.exact_t)
            order = np.argsort(t, kind="stable")
            t, v = t[order], np.concatenate(s.exact_v)[order]
        else:
            t = np.zeros(0, dtype=np.int64)
        rows = [_Rows(t, v)] if v is not None else []
        if s.frame is not None and s.frame_t is not None:
            rows.append(_Rows(np.array([s.frame_t], dtype=np.int64), None, [s.frame]))
        if not rows:
            rows = [_Rows(t)]
        return _entity(path, rows, static)


def _widen(v: np.ndarray, m: int, fill: float = np.nan) -> np.ndarray:
    if v.shape[1] == m:
        return v
    out = np.full((v.shape[0], m), fill)
    out[:, : v.shape[1]] = v
    return out
