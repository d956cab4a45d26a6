"""An old recording part thinned in place: 1 row in ``stride`` of every sampled entity kept.

The retention of a long run keeps its newest parts at full rate and thins the older ones
(``canflock.recording.parts``: each part a recording of its own). ``thin_part(path, stride)``
rewrites a FINISHED part (one that holds the recorder's closing document,
``layout.CLOSING``) so that every entity keeps, on the ``bus_time`` timeline, its first row
and then every ``stride``-th (counted per entity in the order the part holds its rows: chunk
by chunk, each chunk's rows by bus time), while these stay whole:

- static data: the recording's name and start time, the SeriesLines names, D's depth range
  and colormap, the TextDocuments (the recorder's statistics, its closing document);
- the blueprint (sent as the recorder sends it: active and the default);
- the entities under ``layout.KEPT_WHOLE`` (the recorder's counters: events, not samples);
- rows on any other timeline (none in the recorder's parts).

It works chunk by chunk with rerun's own machinery, never holding a part in memory: rerun's
``RrdReader(path).stream()`` (as ``canflock.recording.read``) gives each chunk, the kept
rows of a chunk are taken out of its arrow record batch, and ``rerun.chunk.Chunk`` makes the
chunk again with its chunk id, row ids, timelines and component descriptors, so every kept
value is the original's, bit for bit. The thinned rows of an entity are gathered into
chunks as large as its largest chunk in the part (the id of the first one, the rows of
several), as a chunk carries about 0.7 kB of arrow schema and framing
(``canflock.recording.writer``): 10 thinned 5 s chunks of 50 rows would cost that 10 times.
What is held at once is one chunk per entity, and at most ``FLUSH_EVERY`` chunks wait to be
written. The chunks go to a ``rerun.RecordingStream`` of the part's application and
recording id (so that rerun still merges the thinned part with its neighbours into one
recording) writing the part's temporary, ``<part>.thin.tmp`` in the same folder, which then
replaces the part (``os.replace``, after an fsync; the part's permissions and modification
time are kept). Like the recorder's parts, a thinned part has no rerun footer: its manifest
costs about 1 kB per chunk (measured: 71 kB of a 264 kB thinned 20 s part of the demo), and
rerun and ``canflock.recording.read`` read a part without one by scanning it.

Measured (2 shared cores): a 15 min part of 46.5 MB (the rig's keys at 100 Hz, 5 s chunks)
thins at stride 10 to 5.1 MB in 0.9 s (1.6 s for the whole subprocess, 148 MB of RSS, of
which 102 MB is importing rerun); at stride 3 to 16.4 MB in 1.3 s. A 20 s part of the demo
(1.1 MB) thins at stride 10 to 193 kB (its blueprint and static data are most of that) in a
subprocess of 1.0 s and 140 MB.

A kill at any moment leaves the whole old part or the whole new one; a temporary left
behind matches neither the parts' names nor ``*.rrd`` (``parts.find`` and ``read`` ignore
it) and is overwritten by the next thinning of that part. A part that is not finished (the
recorder's newest part, or one cut by a SIGKILL) is refused with ``UnfinishedRecording`` (a
``RecordingError``) and left as it is, byte for byte; stride 1 changes nothing (the part is
read and counted, not written). A part thinned again is thinned again: the caller keeps
track of what it thinned.

rerun 0.41 leaks threads per blueprint sent and per recording stream dropped; this module
works around both as the recorder does (``canflock.recording.writer``: measured, no thread
is left per part), but a process that thins parts all day should still not hold what rerun
keeps of each (its RSS grew about 0.5 MB per part, measured). A long-lived caller therefore
runs the command-line entry in a subprocess::

    python -m canflock.recording.thin PART [PART ...] --stride N

which prints one JSON line per part thinned (``part`` and the fields of ``ThinResult``) and
exits 0, or writes one line per part it could not thin on stderr and exits 1 (2: usage).
This module imports rerun (and pyarrow) only inside its functions.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from canflock.recording.layout import CLOSING, KEPT_WHOLE, TIMELINE

if TYPE_CHECKING:
    import pyarrow as pa
    import rerun as rr
    from rerun.chunk import Chunk

DEFAULT_STRIDE = 10
#: the temporary a part is written to before it replaces the part: ``<part>.rrd.thin.tmp``
TMP_SUFFIX = ".thin.tmp"
FLUSH_EVERY = 256  # chunks sent to the file between waits for it to write them
FLUSH_TIMEOUT_S = 60.0
PROG = "python -m canflock.recording.thin"


@dataclass(frozen=True)
class ThinResult:
    """What ``thin_part`` did: the rows on ``bus_time`` before and after (summed over the
    entities) and the part's size before and after (bytes)."""

    rows_in: int
    rows_kept: int
    bytes_in: int
    bytes_out: int


def temporary(part: Path) -> Path:
    """The file ``part`` is thinned into before it replaces the part."""
    return part.with_name(part.name + TMP_SUFFIX)


def kept_whole(entity: str) -> bool:
    """Whether ``entity`` is under ``layout.KEPT_WHOLE`` (never thinned)."""
    return any(entity == p or entity.startswith(p.rstrip("/") + "/") for p in KEPT_WHOLE)


def thin_part(path: Path, stride: int) -> ThinResult:
    """Thin the finished part ``path`` in place to 1 row in ``stride`` per entity on
    ``bus_time`` (see the module docstring). ValueError for a stride below 1;
    ``UnfinishedRecording`` for a part without the recorder's closing document (or cut in a
    message); ``RecordingError`` for anything that is no readable recording. The part is
    unchanged unless the thinned one replaced it whole."""
    from canflock.recording.read import UnfinishedRecording, _open_reader

    if stride < 1:
        raise ValueError(f"stride must be at least 1, not {stride}")
    path = Path(path)
    tmp = temporary(path)
    with _open_reader(path) as (reader, entry, _, dropped):
        bytes_in = path.stat().st_size
        if dropped:
            raise UnfinishedRecording(
                f"{path}: not finished (cut {dropped} bytes before its end): left as it is"
            )
        thinner = _Thinner(stride)
        try:
            if stride == 1:
                for chunk in _stream(reader, entry, path):
                    thinner.feed(chunk)
            else:
                _write(reader, entry, path, tmp, thinner)
            if not thinner.closed:
                raise UnfinishedRecording(
                    f"{path}: not finished (no closing document {CLOSING}: the recorder's "
                    "newest part, or cut short): left as it is"
                )
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
    if stride == 1:
        return ThinResult(thinner.rows_in, thinner.rows_kept, bytes_in, bytes_in)
    bytes_out = _replace(tmp, path)
    return ThinResult(thinner.rows_in, thinner.rows_kept, bytes_in, bytes_out)


def _stream(reader: Any, entry: Any, path: Path) -> Iterator[Chunk]:
    """The chunks of the recording ``entry``, read errors as RecordingError."""
    from canflock.recording.read import RecordingError

    try:
        yield from reader.stream(store=entry)
    except (RuntimeError, ValueError) as exc:
        raise RecordingError(f"{path}: unreadable recording: {exc}") from None


def _write(reader: Any, entry: Any, path: Path, tmp: Path, thinner: _Thinner) -> None:
    """The blueprint, then every chunk as ``thinner`` gives it back, into ``tmp``."""
    import rerun as rr

    from canflock.recording.writer import WriterError, release, send_blueprint_chunks

    stream = rr.RecordingStream(
        entry.application_id, recording_id=entry.recording_id, send_properties=False
    )  # its properties (name, start time) are the part's own, among its chunks
    try:
        try:
            stream.set_sinks(rr.FileSink(str(tmp), write_footer=False))
        except (RuntimeError, ValueError, OSError) as exc:
            raise WriterError(f"cannot write {tmp}: {exc}") from None
        for blueprint in reader.blueprints():
            send_blueprint_chunks(stream, reader.stream(store=blueprint), blueprint.application_id)
        sent = 0
        for chunk in _stream(reader, entry, path):
            for out in thinner.feed(chunk):
                sent = _send(stream, out, sent)
        for out in thinner.drain():
            sent = _send(stream, out, sent)
        stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
    finally:
        stream.disconnect()
        del stream
        release()


def _send(stream: rr.RecordingStream, chunk: Chunk, sent: int) -> int:
    import rerun as rr

    rr.send_chunks(chunk, recording=stream)
    sent += 1
    if sent % FLUSH_EVERY == 0:  # the file sink's queue has no bound of its own
        stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
    return sent


def _replace(tmp: Path, path: Path) -> int:
    """``tmp`` (fsynced, with the part's mode and times) over ``path``; its size."""
    st = path.stat()
    with tmp.open("rb+") as f:
        os.fsync(f.fileno())
    os.chmod(tmp, st.st_mode & 0o7777)
    os.utime(tmp, ns=(st.st_atime_ns, st.st_mtime_ns))
    size = tmp.stat().st_size
    os.replace(tmp, path)
    with contextlib.suppress(OSError):  # the rename itself on disk (not on every platform)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return size


@dataclass
class _Thinner:
    """The chunks of one recording in, its thinned chunks out (``feed``, then ``drain``);
    the rows on the timeline in and kept, and whether the closing document was seen."""

    stride: int
    rows_in: int = 0
    rows_kept: int = 0
    closed: bool = False
    _seen: dict[str, int] = field(default_factory=dict)  # rows of each entity so far
    _held: dict[str, list[pa.RecordBatch]] = field(default_factory=dict)
    _held_rows: dict[str, int] = field(default_factory=dict)
    _largest: dict[str, int] = field(default_factory=dict)  # rows of its largest chunk

    def feed(self, chunk: Chunk) -> list[Chunk]:
        """The chunks to write for ``chunk`` (held thinned rows go out before any static
        chunk, so the part's static data stay after its rows, as the recorder wrote them)."""
        if chunk.is_static:
            if chunk.entity_path == CLOSING:
                self.closed = self.closed or _has_text(chunk)
            return [*self.drain(), chunk]
        if TIMELINE not in chunk.timeline_names:
            return [chunk]
        entity, k = chunk.entity_path, chunk.num_rows
        self.rows_in += k
        if self.stride == 1 or kept_whole(entity):
            self.rows_kept += k
            return [chunk]
        rb = chunk.to_record_batch()
        keep = self._keep(entity, _times(rb))
        self.rows_kept += keep.size
        self._largest[entity] = max(self._largest.get(entity, 0), k)
        if keep.size:
            import pyarrow as pa

            self._held.setdefault(entity, []).append(rb.take(pa.array(keep)))
            self._held_rows[entity] = self._held_rows.get(entity, 0) + keep.size
        if entity in self._held and self._held_rows[entity] >= self._largest[entity]:
            return [self._emit(entity)]
        return []

    def _keep(self, entity: str, t: np.ndarray) -> np.ndarray:
        """The rows of a chunk (bus times ``t``) that are kept, in the chunk's order."""
        k = t.size
        rank = np.empty(k, dtype=np.int64)
        rank[np.argsort(t, kind="stable")] = np.arange(k)
        first = self._seen.get(entity, 0)
        self._seen[entity] = first + k
        return np.flatnonzero((first + rank) % self.stride == 0)

    def drain(self) -> list[Chunk]:
        """Every entity's held rows, a chunk each."""
        return [self._emit(e) for e in list(self._held)]

    def _emit(self, entity: str) -> Chunk:
        """The held rows of ``entity`` as one chunk: the id of the first chunk they came
        from, their own row ids (rerun keeps both for a batch that carries them)."""
        import pyarrow as pa
        from rerun.chunk import Chunk

        batches = self._held.pop(entity)
        self._held_rows.pop(entity, None)
        meta = batches[0].schema.metadata
        rb = pa.concat_batches([b.replace_schema_metadata(meta) for b in batches])
        (chunk,) = Chunk.from_record_batch(rb)
        return chunk


def _times(rb: pa.RecordBatch) -> np.ndarray:
    import pyarrow as pa

    t = rb.column(TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False)
    return np.asarray(t, dtype=np.int64)


def _has_text(chunk: Chunk) -> bool:
    from canflock.recording.read import TEXT, _statics

    return TEXT in _statics(chunk.to_record_batch())


# -- command line -------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Thin finished recording parts in place: every entity on the bus_time timeline "
            "keeps its first row and then every STRIDE-th; static data, the blueprint and the "
            f"recorder's own entities ({', '.join(KEPT_WHOLE)}) stay whole, and so do the "
            "application and recording id, so the part still merges with its neighbours. "
            "Each part is written to PART.thin.tmp and then replaces PART (a kill leaves the "
            "old part or the new one). A part without the recorder's closing document (its "
            "newest part, or one cut short) is refused and left as it is. Prints one JSON "
            "line per part thinned (part, rows_in, rows_kept, bytes_in, bytes_out); exits 0 "
            "if every part was thinned, 1 if one could not be (a line on stderr each)."
        ),
    )
    p.add_argument("parts", nargs="+", type=Path, metavar="PART", help="a finished part (.rrd)")
    p.add_argument(
        "--stride",
        type=int,
        default=DEFAULT_STRIDE,
        metavar="N",
        help=f"keep 1 row in N per entity (default {DEFAULT_STRIDE}; 1: no change)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """The command-line entry (see the module docstring): the exit status."""
    args = parser().parse_args(argv)
    # rerun warns for every file written without a footer; that is on purpose here, as in
    # canflock.cli.record (unless RUST_LOG says otherwise; rerun reads it as it loads)
    os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
    from canflock.recording.read import RecordingError
    from canflock.recording.writer import WriterError

    if args.stride < 1:
        parser().error(f"--stride must be at least 1, not {args.stride}")
    failed = 0
    for part in args.parts:
        try:
            result = thin_part(part, args.stride)
        except (RecordingError, WriterError, OSError) as exc:
            print(f"{PROG}: {_one_line(exc)}", file=sys.stderr, flush=True)
            failed += 1
            continue
        print(json.dumps({"part": str(part), **asdict(result)}), flush=True)
    return 1 if failed else 0


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
