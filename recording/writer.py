"""The rerun side of a recorder: its rows to a live viewer and to an .rrd file, or its parts.

Rows arrive as ``Rows`` (one entity, its ``bus_time`` index in ns, its values: scalars or
depth images) from the recorder's flush. A viewer gets them at once, on a stream of its own.
The file gets them in chunks of at least ``chunk_s`` seconds of bus time (0: one chunk per
flush): each chunk of each entity carries about 0.7 kB of arrow schema and framing, so
0.5 s chunks make a file about 1.6 times the size of 5 s ones for the same rows. What is held
for the file is written when a part ends and at close; a recorder killed by SIGKILL loses it
(at most ``chunk_s`` of bus time plus a flush).

Parts (``split_s`` > 0): the file named ``out`` is written as ``parts.part_path(out, k)``,
k = 0, 1, ... (after the highest index already there: a restarted recorder never overwrites
a part, and with ``continues`` it takes the recording id of the newest part there, so that
rerun shows the parts of both as one recording, with a gap). A part holds the rows of one
period of bus time: the periods are ``split_s`` long from the first row's bus time; a row
older than the newest part's period (a late sample) goes into the newest part, so every row
is in exactly one part. Each part is a recording of its own: the same application and
recording id, its own blueprint and static data, and the recorder's closing document.
``keep`` bounds the parts on disk: after a new part is opened the oldest parts of the stem
(by index, those of an earlier recorder too) are deleted until ``keep`` are left; they are
counted and logged.

Footer: rerun's FileSink can end a file with a footer, a manifest of every chunk, which it
builds in memory as it writes: about 0.4 kB per chunk until the file closes (70 MB per hour
at the demo's rates with 0.5 s chunks). Without it (``write_footer`` False) the recorder's
memory stays flat; rerun and ``canflock.recording.read`` then read the file by scanning it,
which rerun documents as semantically equivalent (``rerun rrd verify`` insists on a footer
unless given ``--check-footers false``). Either way the last thing the writer puts in a file
is its closing document (``layout.CLOSING``, the recorder's statistics as markdown): a file
that ends with it was closed, one without it was cut short (``Recording.complete``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from canflock.recording import parts as parts_mod
from canflock.recording.layout import APPLICATION_ID, CLOSING, TIMELINE

log = logging.getLogger(__name__)
FLUSH_TIMEOUT_S = 30.0
Setup = Callable[[rr.RecordingStream], None]  # logs a stream's name, blueprint, static data
Closing = Callable[[], str]  # the closing document (markdown), asked for as a file closes


class WriterError(Exception):
    """The rerun sinks cannot be opened: one sentence."""


@dataclass(frozen=True)
class Rows:
    """k rows of one entity: ``t_ns`` (k,) int64 bus time; ``values`` (k, m) float64 scalars,
    or (k, h, w) float64 frames of a depth image (``image``)."""

    entity: str
    t_ns: np.ndarray
    values: np.ndarray
    image: bool = False

    def take(self, mask: np.ndarray) -> Rows:
        return Rows(self.entity, self.t_ns[mask], self.values[mask], self.image)


def release() -> None:
    """Free the native side of the streams no longer referenced. rerun 0.41 keeps a dropped
    RecordingStream (its batcher and sink threads, about 0.3-1 MB) until a sweep that its
    ``__del__`` runs too early to find it orphaned; ``rr.init`` runs the same sweep for the
    same reason. Without it every part leaked that much (measured: +2 threads a part)."""
    import gc

    import rerun_bindings

    gc.collect()
    rerun_bindings.flush_and_cleanup_orphaned_recordings()


def send_blueprint(stream: rr.RecordingStream, blueprint: Any) -> None:
    """``stream.send_blueprint(blueprint, make_active=True)`` without its leak: rerun 0.41
    logs the blueprint into an in-memory blueprint stream of its own on every call and never
    disconnects it (2 threads and about 0.6 MB each, measured; ``release`` does not find it).
    This makes the same stream, sends it the same way, and disconnects it."""
    if not _staged(stream, lambda staging: blueprint.to_blueprint()._log_to_stream(staging)):
        stream.send_blueprint(blueprint, make_active=True)  # another rerun: its way, leak or not


def send_blueprint_chunks(
    stream: rr.RecordingStream, chunks: Any, application_id: str = APPLICATION_ID
) -> None:
    """A blueprint read back (``rerun.chunk`` chunks of a blueprint store, e.g. a
    ``LazyChunkStream``) sent on ``stream`` as ``send_blueprint`` sends one: active and the
    default. RuntimeError if this rerun has no such way."""
    if not _staged(
        stream, lambda staging: rr.send_chunks(chunks, recording=staging), application_id
    ):
        raise RuntimeError("this rerun cannot send a blueprint read back from a file")


def _staged(
    stream: rr.RecordingStream,
    fill: Callable[[rr.RecordingStream], None],
    application_id: str = APPLICATION_ID,
) -> bool:
    """A blueprint stream in memory, filled by ``fill``, sent on ``stream`` (active, default)
    and disconnected; False if this rerun has none of the bindings used."""
    try:
        import rerun_bindings as bindings
        from rerun.recording_stream import RecordingStream

        inner = bindings.new_blueprint(
            application_id=application_id,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
        staging = RecordingStream._from_native(inner)
    except (ImportError, AttributeError, TypeError):
        return False
    try:
        staging.set_time("blueprint", sequence=0)
        fill(staging)
        memory = staging.memory_recording()
        assert memory is not None
        bindings.send_blueprint(memory.storage, True, True, recording=stream.to_native())
    finally:
        staging.disconnect()
    return True


def send(stream: rr.RecordingStream, rows: Rows) -> None:
    """One ``send_columns`` of ``rows`` on ``stream``."""
    index = [rr.TimeColumn(TIMELINE, timestamp=rows.t_ns.astype("datetime64[ns]"))]
    if rows.image:
        k = len(rows.values)
        frames = np.ascontiguousarray(rows.values.reshape(k, -1), dtype="<f8")
        columns: Any = rr.DepthImage.columns(buffer=frames.view(np.uint8))
    else:
        columns = rr.Scalars.columns(scalars=np.ascontiguousarray(rows.values, dtype=np.float64))
    stream.send_columns(rows.entity, indexes=index, columns=columns)


@dataclass
class Part:
    """One file being written (or written): its index, path, and the rows it holds."""

    index: int
    path: Path
    period: int = 0  # which split_s period of bus time (from the first row) it holds
    stream: rr.RecordingStream | None = None
    rows: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    closed: bool = False
    size: int = 0  # bytes when closed

    def add(self, t_ns: np.ndarray) -> None:
        if t_ns.size:
            lo, hi = int(t_ns.min()), int(t_ns.max())
            self.first_ns = lo if self.first_ns is None else min(self.first_ns, lo)
            self.last_ns = hi if self.last_ns is None else max(self.last_ns, hi)

    def info(self) -> dict[str, Any]:
        """name, bytes, rows, first/last bus time (epoch s), complete (closed)."""
        size = self.size
        if not self.closed:
            with contextlib.suppress(OSError):
                size = self.path.stat().st_size
        return {
            "name": self.path.name,
            "bytes": size,
            "rows": self.rows,
            "first_bus_time": None if self.first_ns is None else self.first_ns / 1e9,
            "last_bus_time": None if self.last_ns is None else self.last_ns / 1e9,
            "complete": self.closed,
        }


@dataclass
class Writer:
    """The viewer stream and the file (or parts) of one recording (see the module docstring).

    recording_id: shared by every stream and part; setup: logs a new stream's name, blueprint
    and static data; closing: the closing document; out: the file (or the parts' name), None
    for none; viewer_url: a running viewer, None for none; split_s: the parts' period of bus
    time (0: one file); keep: parts kept on disk (None: all); chunk_s: bus time the file's
    rows are held to make a chunk; write_footer: end each file with rerun's footer;
    continues: take the recording id of the parts already there.
    """

    recording_id: str
    setup: Setup
    closing: Closing
    out: Path | None
    viewer_url: str | None = None
    split_s: float = 0.0
    keep: int | None = None
    chunk_s: float = 0.0
    write_footer: bool = False
    continues: bool = True
    live: rr.RecordingStream | None = field(default=None, init=False)
    parts: list[Part] = field(default_factory=list, init=False)
    deleted: int = field(default=0, init=False)
    _held: list[Rows] = field(default_factory=list, init=False)
    _held_span: tuple[int, int] | None = field(default=None, init=False)
    _grid0_ns: int | None = field(default=None, init=False)
    _closed: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if self.keep is not None and (self.keep < 1 or not self.split_s > 0):
            raise ValueError("keep: at least 1 part, and only with a split period")
        if not self.split_s >= 0 or not self.chunk_s >= 0:
            raise ValueError("split_s and chunk_s must be >= 0")
        first = self._first_index() if self.out is not None else 0
        if self.viewer_url is not None:
            self.live = self._stream(rr.GrpcSink(self.viewer_url))
        if self.out is not None:
            self._open(first, 0)

    @property
    def split(self) -> bool:
        return self.split_s > 0

    @property
    def current(self) -> Part | None:
        """The part being written (None: no file, or closed)."""
        return self.parts[-1] if self.parts and not self.parts[-1].closed else None

    # -- streams and parts ----------------------------------------------------------------

    def _stream(self, sink: Any) -> rr.RecordingStream:
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        try:
            stream.set_sinks(sink)
        except (RuntimeError, ValueError, OSError) as exc:
            raise WriterError(f"cannot open the rerun sinks: {exc}") from None
        self.setup(stream)
        return stream

    def _first_index(self) -> int:
        assert self.out is not None
        if not self.split:
            return 0
        there = parts_mod.of_stem(self.out)
        if not there:
            return 0
        first = max(parts_mod.index_of(p) or 0 for p in there) + 1
        if self.continues:
            from canflock.recording.read import RecordingError, head

            with contextlib.suppress(RecordingError, OSError):
                self.recording_id = head(there[-1])[0]
        log.info(
            "%d parts of %s are there already: this recording goes on at part %04d%s",
            len(there), self.out.name, first,
            f" (recording {self.recording_id})" if self.continues else "",
        )  # fmt: skip
        return first

    def _open(self, index: int, period: int) -> None:
        assert self.out is not None
        path = parts_mod.part_path(self.out, index) if self.split else self.out
        part = Part(index, path, period)
        part.stream = self._stream(rr.FileSink(str(path), write_footer=self.write_footer))
        self.parts.append(part)
        if self.split:
            log.info("part %s opened", path.name)
            self._prune()

    def _prune(self) -> None:
        """Delete the oldest parts of the stem beyond ``keep`` (never the current one)."""
        if self.keep is None or self.out is None:
            return
        on_disk = parts_mod.of_stem(self.out)
        current = self.current
        for p in on_disk[: max(0, len(on_disk) - self.keep)]:
            if current is not None and p == current.path:
                continue
            try:
                size = p.stat().st_size
                p.unlink()
            except OSError as exc:
                log.warning("cannot delete the old part %s: %s", p.name, exc.strerror or exc)
                continue
            self.deleted += 1
            self.parts = [x for x in self.parts if x.path != p]
            log.info("part %s deleted (%d bytes; --keep %d)", p.name, size, self.keep)

    def _close_part(self) -> None:
        part = self.current
        if part is None or part.stream is None:
            return
        self._write()
        stream = part.stream
        stream.log(
            CLOSING, rr.TextDocument(self.closing(), media_type=rr.MediaType.MARKDOWN), static=True
        )
        stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
        stream.disconnect()
        part.stream = None
        del stream
        release()
        part.closed = True
        with contextlib.suppress(OSError):
            part.size = part.path.stat().st_size
        if self.split:
            log.info("part %s closed: %d rows, %d bytes", part.path.name, part.rows, part.size)

    # -- rows -------------------------------------------------------------------------------

    def send(self, batch: list[Rows]) -> None:
        """Rows to the viewer now, and to the file (held up to chunk_s, split by period)."""
        if self._closed:
            raise RuntimeError("the writer is closed")
        batch = [r for r in batch if len(r.t_ns)]
        if self.live is not None:
            for rows in batch:
                send(self.live, rows)
        part = self.current
        if part is None or not batch:
            return
        if not self.split:
            self._hold(batch)
            return
        if self._grid0_ns is None:
            self._grid0_ns = min(int(r.t_ns.min()) for r in batch)
            part.period = 0
        periods = [np.maximum(self._period(r.t_ns), part.period) for r in batch]
        for period in np.unique(np.concatenate(periods)):
            current = self.current
            assert current is not None
            if period > current.period:
                self._close_part()
                self._open(current.index + 1, int(period))
            self._hold([r.take(p == period) for r, p in zip(batch, periods, strict=True)])

    def _period(self, t_ns: np.ndarray) -> np.ndarray:
        """The split period of each bus time (ns), exact: the difference to the grid's origin
        is taken in int64 after clipping to +-2**62 ns (146 years), so it cannot overflow."""
        g = self._grid0_ns
        assert g is not None
        lo, hi = max(g - 2**62, -(2**63)), min(g + 2**62, 2**63 - 1)
        d = np.clip(t_ns.astype(np.int64), lo, hi) - np.int64(g)
        return d // np.int64(round(self.split_s * 1e9))

    def _hold(self, batch: list[Rows]) -> None:
        batch = [r for r in batch if len(r.t_ns)]
        if not batch:
            return
        lo = min(int(r.t_ns.min()) for r in batch)
        hi = max(int(r.t_ns.max()) for r in batch)
        span = self._held_span
        self._held_span = (lo, hi) if span is None else (min(span[0], lo), max(span[1], hi))
        self._held.extend(batch)
        a, b = self._held_span
        if b - a >= self.chunk_s * 1e9:
            self._write()

    def _write(self) -> None:
        """What is held to the current part: one send_columns per entity."""
        held, self._held, self._held_span = self._held, [], None
        part = self.current
        if part is None or part.stream is None or not held:
            return
        by_entity: dict[str, list[Rows]] = {}
        for rows in held:
            by_entity.setdefault(rows.entity, []).append(rows)
        for entity, group in by_entity.items():
            t = np.concatenate([r.t_ns for r in group])
            values = np.concatenate([r.values for r in group])
            send(part.stream, Rows(entity, t, values, group[0].image))
            part.rows += len(t)
            part.add(t)

    # -- closing ----------------------------------------------------------------------------

    def drain(self) -> None:
        """Write what is held now (the stream stopped: no point holding rows for a chunk)."""
        self._write()

    def sync(self, timeout_s: float = FLUSH_TIMEOUT_S) -> None:
        """Write what is held and wait until every stream has handed its data to its sink."""
        self._write()
        for stream in (self.live, self.current.stream if self.current else None):
            if stream is not None:
                stream.flush(timeout_sec=timeout_s)

    def close(self) -> None:
        """Write what is held, close the file (its closing document last) and the viewer's
        stream (which gets the closing document too)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close_part()
        finally:
            if self.live is not None:
                live, self.live = self.live, None
                live.log(
                    CLOSING,
                    rr.TextDocument(self.closing(), media_type=rr.MediaType.MARKDOWN),
                    static=True,
                )
                live.flush(timeout_sec=FLUSH_TIMEOUT_S)
                live.disconnect()
                del live
                release()

    def info(self) -> list[dict[str, Any]]:
        """Each part still on disk (or the file): name, bytes, rows, bus time span, complete."""
        return [p.info() for p in self.parts]
