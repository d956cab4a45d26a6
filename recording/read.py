"""A recording (.rrd) read back into numpy: per entity, its ``bus_time`` index and its values.

``read(path)`` gives a ``Recording``: for every entity path its rows on ``layout.TIMELINE``
(int64 nanoseconds, sorted) with the ``Scalars`` as a (k, m) float64 array and the
``DepthImage`` frames (the matrix D) as a (k, h, w) float64 array, and its static data: the
``SeriesLines`` names, the ``TextDocument`` (the recorder's stats), the depth range. It reads
with rerun's own reader (``rerun.chunk.RrdReader(path).stream()``, chunk by chunk; the
dataframe API of rerun 0.41 needs datafusion, which rerun-sdk does not install).

A recording cut short (its recorder killed with SIGKILL, the disk full, a copy interrupted)
has no footer. What rerun 0.41 does with one, as seen here:

- ``RrdReader(path)`` warns ("RRD file has no footer/manifest") and scans the whole file;
  ``.store()`` refuses it ("Legacy RRD without footer"), ``.stream()`` reads every chunk. A
  recorder killed by SIGKILL left whole messages (its writer thread writes one at a time), so
  such a file reads in full: ``Recording.complete`` is False.
- A file cut inside a message is refused as a whole by ``RrdReader(path)`` ("Message payload
  (start S, length L) exceeds file size"). ``read`` then walks the file's frames itself (a
  12-byte file header, then messages of a 16-byte header: kind u64, length u64, little
  endian) and reads a copy of the whole messages before the cut; ``Recording.dropped_bytes``
  says how much was left out.

Complete: a file with rerun's footer, or one the recorder closed (it ends with the recorder's
closing document, ``layout.CLOSING``: the recorder writes no footer, see
``canflock.recording.writer``). A file without either was cut short.

A recording split into parts (``canflock.recording.parts``) reads as one: ``read`` of a folder
or of a list of parts (``read_parts``) merges every entity's rows across the parts in bus time
order; the static data are the newest part's (the recorder's statistics of the last part hold
the whole run's). Each part also reads alone.

Anything else (no such file, not an .rrd, no recording in it) is a ``RecordingError``; a
recording asked for whole (``read_rrd``, ``canflock.recording.thin``) that was not closed is
an ``UnfinishedRecording``, one of them.
``read_rrd`` is the raw form the tests compare values with: entity -> column -> Python values.
"""

from __future__ import annotations

import contextlib
import math
import struct
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from canflock.recording import parts as parts_mod
from canflock.recording.layout import CLOSING, TIMELINE

RRD_MAGIC = b"RRF2"
FILE_HEADER_SIZE = 12  # magic, format version, encoding options
MESSAGE_HEADER = struct.Struct("<QQ")  # kind, payload length (bytes)
END_KIND = 0  # the message that holds the footer (manifest): the last of a complete file
ROW_ID = "rerun.controls.RowId"
PROPERTIES = "/__properties"
SCALARS = "Scalars:scalars"
DEPTH_BUFFER = "DepthImage:buffer"
DEPTH_FORMAT = "DepthImage:format"
DEPTH_RANGE = "DepthImage:depth_range"
NAMES = "SeriesLines:names"
TEXT = "TextDocument:text"
NAME = "RecordingInfo:name"
#: rerun's ChannelDatatype (rerun.datatypes) -> numpy dtype of an image buffer
CHANNEL_DTYPES = {
    6: "u1",
    7: "i1",
    8: "<u2",
    9: "<i2",
    10: "<u4",
    11: "<i4",
    12: "<u8",
    13: "<i8",
    33: "<f2",
    34: "<f4",
    35: "<f8",
}


class RecordingError(Exception):
    """A recording that cannot be read (missing, not an .rrd, nothing in it): one sentence."""


class UnfinishedRecording(RecordingError):
    """A recording asked for whole that was not closed: neither rerun's footer nor the
    recorder's closing document in it (cut short, or still being written)."""


@dataclass(frozen=True)
class Entity:
    """One entity path: ``bus_time_ns`` (k,) int64, sorted; per row its ``scalars`` (k, m)
    and ``frames`` (k, h, w), float64, NaN where a row has none (None: the entity has no such
    component); static ``names`` (SeriesLines), ``text`` (TextDocument), ``depth_range``."""

    path: str
    bus_time_ns: np.ndarray
    scalars: np.ndarray | None = None
    frames: np.ndarray | None = None
    names: tuple[str, ...] = ()
    text: str | None = None
    depth_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class Recording:
    """What ``read`` found in one .rrd file.

    complete: the file has its footer or the recorder's closing document (False: cut short,
    e.g. by SIGKILL; of parts: every part complete); dropped_bytes: the bytes of a message cut
    in the middle that were not read (0 if the file ends on a whole message); parts: the files
    read, in order (one for a single file); window_ns: the bus time span to show (first,
    last), None for the whole data (set by ``canflock.recording.overview``)."""

    path: Path
    application_id: str
    recording_id: str
    name: str | None
    entities: dict[str, Entity]
    complete: bool = True
    dropped_bytes: int = 0
    parts: tuple[Path, ...] = ()
    window_ns: tuple[int, int] | None = None

    @property
    def label(self) -> str:
        """The file's name, or of parts: ``demo-0000..0003.rrd (4 parts)``."""
        if len(self.parts) <= 1:
            return (self.parts[0] if self.parts else self.path).name
        first, last = self.parts[0], self.parts[-1]
        a, b = parts_mod.index_of(first), parts_mod.index_of(last)
        if a is not None and b is not None:
            name = f"{parts_mod.stem_of(first).stem}-{a:04d}..{b:04d}.rrd"
        else:
            name = f"{first.name} .. {last.name}"
        return f"{name} ({len(self.parts)} parts)"

    def under(self, origin: str) -> list[Entity]:
        """The entities at or below ``origin`` (an entity path such as ``/angles``), by path."""
        base = origin.rstrip("/")
        return [
            e for p, e in sorted(self.entities.items()) if p == base or p.startswith(base + "/")
        ]

    @property
    def first_ns(self) -> int | None:
        """The bus time of the first row of any entity (ns), None if there is none."""
        firsts = [int(e.bus_time_ns[0]) for e in self.entities.values() if e.bus_time_ns.size]
        return min(firsts) if firsts else None

    @property
    def last_ns(self) -> int | None:
        """The bus time of the last row of any entity (ns), None if there is none."""
        lasts = [int(e.bus_time_ns[-1]) for e in self.entities.values() if e.bus_time_ns.size]
        return max(lasts) if lasts else None


def read(path: Path | Sequence[Path]) -> Recording:
    """The recording in ``path`` as numpy arrays (see the module docstring): one .rrd file, a
    folder holding one recording (a file or its parts), or a list of parts."""
    if not isinstance(path, str | Path):
        return read_parts(path)
    path = Path(path)
    if path.is_dir():
        return read_parts(files_in(path), path)
    with _open_reader(path) as (reader, entry, has_footer, dropped):
        static: dict[str, dict[str, Any]] = {}
        rows: dict[str, list[_Rows]] = {}
        for entity, is_static, rb in _chunks(reader, entry, path):
            if is_static:
                static.setdefault(entity, {}).update(_statics(rb))
            elif TIMELINE in rb.schema.names:
                rows.setdefault(entity, []).append(_temporal(rb))
    return _recording(path, entry, static, rows, _complete(has_footer, dropped, static), dropped)


def read_parts(paths: Sequence[Path], path: Path | None = None) -> Recording:
    """The parts of one recording (in order) read as one: each entity's rows of every part,
    merged in bus time order; the static data of the newest part that has them. ``path``
    names the whole (default: the first part)."""
    if not paths:
        raise RecordingError(f"{path}: no parts to read")
    recs = [read(Path(p)) for p in paths]
    if len(recs) == 1 and path is None:
        return recs[0]
    merged = {}
    for name in sorted({p for r in recs for p in r.entities}):
        merged[name] = _merge([r.entities[name] for r in recs if name in r.entities])
    last = recs[-1]
    return replace(
        last,
        path=Path(path) if path is not None else recs[0].path,
        entities=merged,
        complete=all(r.complete for r in recs),
        dropped_bytes=sum(r.dropped_bytes for r in recs),
        parts=tuple(p for r in recs for p in r.parts),
        name=next((r.name for r in reversed(recs) if r.name), None),
    )


def head(path: Path) -> tuple[str, float | None]:
    """(recording id, D's colour range: the upper end of a DepthImage's depth range, None if
    none) of ``path``, from the static data the recorder logs before any row."""
    with _open_reader(Path(path)) as (reader, entry, _, _):
        for _, is_static, rb in _chunks(reader, entry, Path(path)):
            if not is_static:
                break
            depth = _statics(rb).get(DEPTH_RANGE)
            if depth:
                return entry.recording_id, float(depth[0][1])
        return entry.recording_id, None


def files_in(path: Path) -> list[Path]:
    """The files of the one recording in a folder (``parts.in_folder``); RecordingError."""
    try:
        return parts_mod.in_folder(path)
    except parts_mod.PartsError as exc:
        raise RecordingError(str(exc)) from None
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror or exc}") from None


def _complete(has_footer: bool, dropped: int, static: dict[str, dict[str, Any]]) -> bool:
    """Footer, or the recorder's closing document (and nothing cut off)."""
    return not dropped and (has_footer or TEXT in static.get(CLOSING, {}))


def _recording(
    path: Path,
    entry: Any,
    static: dict[str, dict[str, Any]],
    rows: dict[str, list[_Rows]],
    complete: bool,
    dropped: int,
) -> Recording:
    entities = {
        p: _entity(p, rows.get(p, []), static.get(p, {}))
        for p in sorted(set(rows) | set(static))
        if p != PROPERTIES
    }
    name = static.get(PROPERTIES, {}).get(NAME)
    return Recording(
        path,
        entry.application_id,
        entry.recording_id,
        str(name[0]) if name else None,
        entities,
        complete,
        dropped,
        (path,),
    )


def _merge(es: list[Entity]) -> Entity:
    """One entity's rows of several parts, in bus time order; the newest static data."""
    if len(es) == 1:
        return es[0]
    t = np.concatenate([e.bus_time_ns for e in es])
    order = np.argsort(t, kind="stable")
    scalars = frames = None
    with_scalars = [e.scalars for e in es if e.scalars is not None]
    if with_scalars:
        m = max(x.shape[1] for x in with_scalars)
        scalars = np.concatenate([_pad(e.scalars, e.bus_time_ns.size, m) for e in es])[order]
    with_frames = [e.frames for e in es if e.frames is not None]
    if with_frames:
        shape = with_frames[-1].shape[1:]
        frames = np.concatenate(
            [
                e.frames if e.frames is not None and e.frames.shape[1:] == shape
                else np.full((e.bus_time_ns.size, *shape), np.nan)
                for e in es
            ]
        )[order]  # fmt: skip
    newest = es[-1]
    return Entity(
        newest.path,
        t[order],
        scalars,
        frames,
        next((e.names for e in reversed(es) if e.names), ()),
        next((e.text for e in reversed(es) if e.text is not None), None),
        next((e.depth_range for e in reversed(es) if e.depth_range is not None), None),
    )


def read_rrd(
    path: Path | Sequence[Path], *, complete: bool = True
) -> dict[str, dict[str, list[Any]]]:
    """Entity -> column -> values, as rerun's arrow columns hold them (``to_pylist``); temporal
    rows sorted by bus_time (int ns), statics under ``"static:<column>"`` (of a folder or a
    list of parts: every part's rows, the statics of each part in order). ``complete``:
    RecordingError unless each file has its footer or the recorder's closing document (a
    recorder that finished properly)."""
    if not isinstance(path, str | Path):
        files = [Path(p) for p in path]
    else:
        files = files_in(Path(path)) if Path(path).is_dir() else [Path(path)]
    data: dict[str, dict[str, list[Any]]] = {}
    for file in files:
        _read_raw(file, complete, data)
    for d in data.values():
        if TIMELINE in d:
            order = np.argsort(d[TIMELINE], kind="stable")
            for name in [c for c in d if not c.startswith("static:")]:
                d[name] = [d[name][i] for i in order]
    return data


def _read_raw(path: Path, complete: bool, data: dict[str, dict[str, list[Any]]]) -> None:
    with _open_reader(path) as (reader, entry, has_footer, dropped):
        statics: dict[str, dict[str, Any]] = {}
        for entity, is_static, rb in _chunks(reader, entry, path):
            d = data.setdefault(entity, {})
            if is_static:
                statics.setdefault(entity, {}).update(_statics(rb))
            for name in rb.schema.names:
                if name == ROW_ID:
                    continue
                col = rb.column(name)
                values = col.cast(pa.int64()).to_pylist() if name == TIMELINE else col.to_pylist()
                d.setdefault(f"static:{name}" if is_static else name, []).extend(values)
    if complete and not _complete(has_footer, dropped, statics):
        raise UnfinishedRecording(f"{path}: the recording was not closed (no footer, cut short?)")


# -- opening the file ---------------------------------------------------------------------------


@contextlib.contextmanager
def _open_reader(path: Path) -> Iterator[tuple[Any, Any, bool, int]]:
    """(RrdReader, its first recording, has its footer, bytes dropped) of ``path``, through a
    copy of its whole messages if it was cut inside one (the copy lives as long as the
    context)."""
    size = check_header(path)
    with tempfile.TemporaryDirectory(prefix="canflock-rrd-") as tmp:
        dropped = 0
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                reader, entry = _open(path)
            except (RuntimeError, ValueError) as exc:
                end = last_whole_message(path)
                if end is None or end == size:
                    raise RecordingError(f"{path}: unreadable recording: {exc}") from None
                cut = Path(tmp) / path.name
                _copy_prefix(path, cut, end)
                dropped = size - end
                try:
                    reader, entry = _open(cut)
                except (RuntimeError, ValueError) as again:
                    raise RecordingError(f"{path}: unreadable recording: {again}") from None
        if entry is None:
            raise RecordingError(f"{path}: no recording in it (only a blueprint, or cut early)")
        footer = not dropped and not any("no footer" in str(w.message) for w in caught)
        if not footer and not dropped:  # rerun read past a torn message header itself
            dropped = size - (last_whole_message(path) or size)
        yield reader, entry, footer, dropped


def _open(path: Path) -> tuple[Any, Any]:
    """An RrdReader of ``path`` and its first recording (None if none): listing the stores
    scans a file without footer, so a torn message shows here."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    recordings = reader.recordings()
    return reader, recordings[0] if recordings else None


def check_header(path: Path) -> int:
    """The size of ``path``; RecordingError if it is no file or does not start as an .rrd."""
    try:
        with path.open("rb") as f:
            head = f.read(FILE_HEADER_SIZE)
            size = f.seek(0, 2)
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a folder, not a recording (.rrd)") from None
    except FileNotFoundError:
        raise RecordingError(f"no such recording: {path}") from None
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not head:
        raise RecordingError(f"{path}: the file is empty, not a recording (.rrd)")
    if head[:4] != RRD_MAGIC and not (len(head) < 4 and RRD_MAGIC.startswith(head)):
        raise RecordingError(f"{path}: not a rerun recording (.rrd): no RRF2 header")
    if len(head) < FILE_HEADER_SIZE:
        raise RecordingError(f"{path}: the recording was cut inside its file header")
    return size


def last_whole_message(path: Path) -> int | None:
    """The offset just after the last whole message of ``path`` before a cut or its footer
    (None: not even the file header is whole). A file of several streams back to back is
    walked only through its first (enough to cut off a torn end of a single recording)."""
    with path.open("rb") as f:
        size = f.seek(0, 2)
        if size < FILE_HEADER_SIZE:
            return None
        end = offset = FILE_HEADER_SIZE
        while offset + MESSAGE_HEADER.size <= size:
            f.seek(offset)
            kind, length = MESSAGE_HEADER.unpack(f.read(MESSAGE_HEADER.size))
            after = offset + MESSAGE_HEADER.size + length
            if kind == END_KIND or after > size:
                break
            end = offset = after
        return end


def _copy_prefix(src: Path, dst: Path, n: int) -> None:
    with src.open("rb") as fin, dst.open("wb") as fout:
        left = n
        while left > 0:
            block = fin.read(min(left, 1 << 20))
            if not block:
                break
            fout.write(block)
            left -= len(block)


def _chunks(reader: Any, entry: Any, path: Path) -> Iterator[tuple[str, bool, pa.RecordBatch]]:
    """(entity path, is static, record batch) of every chunk of the recording ``entry``."""
    try:
        for chunk in reader.stream(store=entry):
            yield chunk.entity_path, chunk.is_static, chunk.to_record_batch()
    except (RuntimeError, ValueError) as exc:
        raise RecordingError(f"{path}: unreadable recording: {exc}") from None


# -- columns to numpy ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rows:
    """The temporal rows of one chunk: times, scalars (k, m) and raw image buffers."""

    t_ns: np.ndarray
    scalars: np.ndarray | None = None
    buffers: list[bytes | None] | None = None


def _temporal(rb: pa.RecordBatch) -> _Rows:
    t = rb.column(TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False)
    names = rb.schema.names
    scalars = _list_rows(rb.column(SCALARS)) if SCALARS in names else None
    buffers = _buffer_rows(rb.column(DEPTH_BUFFER)) if DEPTH_BUFFER in names else None
    return _Rows(np.asarray(t, dtype=np.int64), scalars, buffers)


def _lengths(col: pa.Array) -> np.ndarray:
    return np.asarray(pc.fill_null(col.value_lengths(), 0).to_numpy(), dtype=np.int64)


def _list_rows(col: pa.Array) -> np.ndarray:
    """A list<double> column as (k, m) float64, NaN-padded (m: its longest row)."""
    lengths = _lengths(col)
    k, m = len(col), int(lengths.max()) if len(col) else 0
    values = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    if np.all(lengths == m):
        return values.reshape(k, m)
    out = np.full((k, m), np.nan)
    starts = np.cumsum(lengths) - lengths
    rows = np.repeat(np.arange(k), lengths)
    out[rows, np.arange(values.size) - np.repeat(starts, lengths)] = values
    return out


def _buffer_rows(col: pa.Array) -> list[bytes | None]:
    """A list<list<uint8>> column (one image buffer per row) as bytes per row (None: none)."""
    per_row = _lengths(col)
    inner = col.flatten()
    sizes = _lengths(inner)
    data = np.asarray(inner.flatten().to_numpy(zero_copy_only=False), dtype=np.uint8)
    ends = np.cumsum(sizes)
    out: list[bytes | None] = []
    image = 0
    for n in per_row:
        if n == 0:
            out.append(None)
            continue
        out.append(data[ends[image] - sizes[image] : ends[image]].tobytes())
        image += int(n)
    return out


def _statics(rb: pa.RecordBatch) -> dict[str, Any]:
    """The newest value of every component of a static chunk."""
    out: dict[str, Any] = {}
    for name in rb.schema.names:
        if name != ROW_ID and rb.num_rows:
            value = rb.column(name)[rb.num_rows - 1].as_py()
            if value is not None:
                out[name] = value
    return out


def _entity(path: str, chunks: list[_Rows], static: dict[str, Any]) -> Entity:
    t = np.concatenate([c.t_ns for c in chunks]) if chunks else np.zeros(0, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    scalars = frames = None
    if any(c.scalars is not None for c in chunks):
        m = max(c.scalars.shape[1] for c in chunks if c.scalars is not None)
        parts = [_pad(c.scalars, len(c.t_ns), m) for c in chunks]
        scalars = np.concatenate(parts)[order]
    if any(c.buffers is not None for c in chunks):
        buffers = [b for c in chunks for b in (c.buffers or [None] * len(c.t_ns))]
        frames = _frames([buffers[i] for i in order], static.get(DEPTH_FORMAT))
    names = static.get(NAMES) or []
    text = static.get(TEXT)
    depth = static.get(DEPTH_RANGE)
    return Entity(
        path,
        t[order],
        scalars,
        frames,
        tuple(str(n) for n in names),
        str(text[0]) if text else None,
        (float(depth[0][0]), float(depth[0][1])) if depth else None,
    )


def _pad(values: np.ndarray | None, k: int, m: int) -> np.ndarray:
    out = np.full((k, m), np.nan)
    if values is not None:
        out[:, : values.shape[1]] = values
    return out


def _frames(buffers: list[bytes | None], fmt: Any) -> np.ndarray:
    """Image buffers as (k, h, w) float64 by the static ImageFormat (width, height,
    channel_datatype); without one, square float64 frames (the recorder's matrix D)."""
    if fmt:
        f = fmt[0]
        h, w = int(f["height"]), int(f["width"])
        dtype = np.dtype(CHANNEL_DTYPES.get(int(f.get("channel_datatype") or 35), "<f8"))
    else:
        size = max((len(b) for b in buffers if b is not None), default=8)
        h = w = math.isqrt(size // 8)
        dtype = np.dtype("<f8")
    out = np.full((len(buffers), h, w), np.nan)
    for i, b in enumerate(buffers):
        if b is not None and len(b) == h * w * dtype.itemsize:
            out[i] = np.frombuffer(b, dtype=dtype).reshape(h, w)
    return out
