"""The bus log as a broker or supervisor writes it: python-can's writer for the file's suffix
(as ``can.Logger`` picks it) on a file we manage, so that neither a full disk nor a kill -9
stops the bus, and the text formats never leave a broken record.

Formats by suffix (``FORMATS``): ``.log`` candump (can-utils), ``.asc`` Vector ASCII,
``.trc`` PEAK trace (2.1), ``.csv`` python-can CSV, ``.txt`` python-can's printout (for people:
python-can reads it not back), ``.blf`` Vector binary logging, ``.mf4`` ASAM MDF 4 (needs
asammdf, ``pip install 'python-can[mf4]'``); each text format also gzip-compressed,
``.log.gz`` and so on (python-can reads those back too). ``.db`` (SQLite) is refused: its
writer runs a thread of its own that cannot report a full disk.

- Text formats: the records go to memory and are written to the file every ``flush_s`` (and
  when a megabyte is pending, and at the end) in one piece, so the file always ends at a
  record boundary and a kill -9 costs at most the last ``flush_s`` of the log. .asc lacks its
  closing "End TriggerBlock" line then.
- A compressed log (``.log.gz``, ...) writes each of those pieces as one complete gzip member
  (RFC 1952 allows a file of many; ``gzip.open``, ``zcat`` and ``can.LogReader`` read them as
  one stream), in one write, so the file always ends at a member boundary and reads back whole
  after a kill -9. The cost against one stream: the demo's 60 s bus log (11.0 MB candump,
  3000 frames/s, 36 kB per flush of 0.2 s) written so at level 6 is 2.387 MB, one stream of
  it 2.374 MB (+0.54 %; ``gzip -6``: 2.37 MB), and the compression takes about 1 % of a core
  (0.5 s of CPU per minute of bus). The cost grows on a quieter bus (members of 8 kB: +2 %,
  of 2 kB: +13 %). Per hour of that bus: .log 643 MB, .log.gz 140 MB, .blf 132 MB, .asc 715
  MB, .asc.gz 154 MB.
- ``.blf``: python-can packs records into compressed containers of 128 KiB; the containers
  filled so far go to the file as the text formats' records do, the last one and the
  header's counts at the end. A kill -9 leaves the whole containers written so far
  (python-can's reader reads them; the frames not yet in a full container, up to about
  3000, are lost) and a header without counts.
- ``.mf4``: asammdf keeps the frames in a temporary file and writes the MF4 file at the end
  only: a kill -9 leaves an empty file.
- A write that fails (ENOSPC, EIO, ...) truncates the file back to the last complete write,
  stops logging and says so once; the frames not logged from then on are counted
  (``stats()``), never raised into the bus.

Rotation (``Rotation``, ``parse_rotation``: ``--log-rotate 1h``, ``256MB``, ``1h,1GiB``): the
log is a sequence of files, its segments ``<stem>-0000<suffix>``, ``<stem>-0001<suffix>``, ...
(bus.log rotated: bus-0000.log, bus-0001.log; python-can picks the format from the suffix as
ever), each a whole file of its format: at a rollover the segment gets its end (the .asc end
line, the .blf last container and counts, the .mf4 file) and is closed, and the next one
opened (a failing write there stops logging as any other). A segment ends before the first
frame whose bus timestamp is ``every_s`` or more after the segment's first frame (the frames'
time, not the wall clock's), or once ``max_bytes`` of it are on the disk (checked at each
write, so a segment may exceed it by one write), whichever comes first; as python-can's
``SizedRotatingLogger`` does, the checks run as each frame arrives (``should_rollover``,
``do_rollover``). Without rotation the log is the one file of the given name. A log starts by
removing the segments (and, rotating, the one file) an earlier log of the same name left.
``bus_log_files`` finds a run's segments in order (or its one file), and ``read_frames`` reads
them as one log.

Thinning (``thin_segment``): a long run's retention keeps its newest segments at full rate
and thins the older, closed ones in place: of each periodic identifier's data frames (the
process data at the tick, ``canflock.protocol.ids.is_periodic``: Reference, State, StateAux,
StateFD; counted per channel and id) the first and every ``stride``-th after it, and every
other frame (NMT, EMCY, SDO, heartbeats, error and remote frames, extended and unknown ids).
The segment is read frame by frame as python-can reads it and written in its format as BusLog
writes it (each frame with its own channel; a write, and a gzip member, per megabyte), to
``.thin-<name>`` beside it (hidden, no segment's name: ``bus_log_files`` passes it by; the
next thinning of the segment removes what a kill -9 left of it), synced and renamed over the
segment (with its mode and times): a kill -9 or a power cut leaves the old segment or the
thinned one, each whole. A segment that does not read to its end cleanly (a gzip member or
text line cut, a BLF object cut: the newest segment of a killed run may be one; a killed
.blf's last container ends inside a frame) or that changes meanwhile is left byte for byte
(``ThinError``). The demo's 60 s bus log (.log.gz, 255 k frames, 3.37 MB) thins with stride
10 to 0.39 MB (28.7 k frames) in 2.5 s of CPU, most of it in python-can's candump reader:
about 2.5 min of CPU per hour of bus.

The channel column is the bus segment's name (``channel``; the CAN segment, not a file of a
rotated log): every frame is written with it (the frame itself is left as it was). .log and
.txt keep the name; .csv has no channel column; the formats with a numbered channel (.asc,
.blf, .trc, .mf4) get the number python-can derives from it (its trailing digits, +1 for .asc
and .blf; 1 when there are none).
"""

from __future__ import annotations

import contextlib
import gzip
import importlib.util
import io
import math
import os
import re
import stat
import time
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final, cast

import can
from can.util import channel2int, len2dlc

from canflock.nodes import runfolder
from canflock.protocol.ids import is_periodic

BUFFER_BYTES = 1 << 20
GZIP_LEVEL = 6  # as gzip's default: level 9 is 6 % smaller and takes 1.7 times the CPU

#: every suffix a bus log may have and what it is (the --log help lists them from here)
TEXT_FORMATS: Final[Mapping[str, str]] = {
    ".log": "candump (can-utils)",
    ".asc": "Vector ASCII",
    ".trc": "PEAK trace 2.1",
    ".csv": "python-can CSV",
    ".txt": "python-can printout (not read back)",
}
BINARY_FORMATS: Final[Mapping[str, str]] = {
    ".blf": "Vector binary logging",
    ".mf4": "ASAM MDF 4 (needs asammdf)",
}
FORMATS: Final[Mapping[str, str]] = {
    **TEXT_FORMATS,
    **BINARY_FORMATS,
    **{f"{s}.gz": f"{d}, gzip-compressed" for s, d in TEXT_FORMATS.items()},
}
#: the formats python-can reads back (can.LogReader)
READABLE: Final = frozenset(s for s in FORMATS if not s.startswith(".txt"))
#: the --log help of every command that writes a bus log
SUFFIX_HELP: Final = (
    "the suffix picks the format as python-can's can.Logger does: "
    + ", ".join(f"{s} {d}" for s, d in {**TEXT_FORMATS, **BINARY_FORMATS}.items())
    + "; a text format may end in .gz too (e.g. bus.log.gz)"
)


#: the demo's bus log: candump, gzip-compressed (4.6 times smaller; whole after a kill -9)
DEFAULT_BUS_LOG: Final = ".log.gz"
#: a run longer than this (or endless) rotates its bus log every LONG_RUN_S of bus time
LONG_RUN_S: Final = 3600.0


class BusLogError(ValueError):
    """A bus log canflock cannot write as asked: a file name whose format it does not write,
    a rotation it does not understand (one sentence, with the fix)."""


#: the --log-rotate help of every command that writes a bus log
ROTATE_HELP: Final = (
    "start the next segment <stem>-NNNN<suffix> (bus-0000.log, bus-0001.log, ...) after SPEC: "
    "a span of bus time (600s, 30min, 1h, 1d), a size on disk (256MB, 1GiB; kB, MB, GB are "
    "powers of 1000, KiB, MiB, GiB of 1024), or both, whichever comes first (1h,1GiB); "
    "0 or off: never, one file (default off)"
)
_TIME_UNITS: Final = {"s": 1.0, "min": 60.0, "h": 3600.0, "d": 86400.0}
_SIZE_UNITS: Final = {
    "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
    "kib": 1 << 10, "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40,
}  # fmt: skip


@dataclass(frozen=True)
class Rotation:
    """When a bus log starts its next segment (see the module docstring): once ``max_bytes``
    of the segment are on the disk, or before a frame ``every_s`` seconds of bus time after
    the segment's first; None: not by that. ``Rotation()`` never rotates."""

    max_bytes: int | None = None
    every_s: float | None = None

    def __post_init__(self) -> None:
        if self.max_bytes is not None and not self.max_bytes > 0:
            raise BusLogError(f"log rotation: max_bytes must be > 0 (got {self.max_bytes})")
        if self.every_s is not None and not (self.every_s > 0 and math.isfinite(self.every_s)):
            raise BusLogError(f"log rotation: every_s must be > 0 (got {self.every_s})")

    @property
    def on(self) -> bool:
        return self.max_bytes is not None or self.every_s is not None

    def spec(self) -> str:
        """The spec ``parse_rotation`` reads back as this rotation ("3600s,268435456B")."""
        parts = [] if self.every_s is None else [f"{self.every_s:.17g}s"]
        parts += [] if self.max_bytes is None else [f"{self.max_bytes}B"]
        return ",".join(parts) or "off"


NEVER: Final = Rotation()


def parse_rotation(spec: str) -> Rotation:
    """The rotation of a --log-rotate SPEC (``ROTATE_HELP``): "1h", "30min", "600s", "256MB",
    "1GiB", both as "1h,1GiB", "0" or "off" for never; BusLogError saying what is wrong."""
    text = spec.strip()
    if text.lower() in ("0", "off", "never", "no", "none"):
        return NEVER
    every_s: float | None = None
    max_bytes: int | None = None
    for item in text.split(","):
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([A-Za-z]*)\s*", item)
        unit = m.group(2).lower() if m else ""
        why = None
        if m is None:
            why = f"{item.strip()!r} is not a number with a unit"
        elif not unit:
            why = f"{item.strip()!r} has no unit"
        elif unit not in _TIME_UNITS and unit not in _SIZE_UNITS:
            why = f"{item.strip()!r} has an unknown unit {m.group(2)!r}"
        elif float(m.group(1)) <= 0:
            why = f"{item.strip()!r} is not > 0 (0 or off alone: never)"
        elif unit in _TIME_UNITS and every_s is not None:
            why = "two spans of time"
        elif unit in _SIZE_UNITS and max_bytes is not None:
            why = "two sizes"
        if why is not None:
            raise BusLogError(
                f"log rotation {spec!r}: {why}; give a span of bus time (600s, 30min, 1h, 1d), "
                "a size on disk (256MB, 1GiB), both (1h,1GiB), or off"
            )
        assert m is not None
        if unit in _TIME_UNITS:
            every_s = float(m.group(1)) * _TIME_UNITS[unit]
        else:
            max_bytes = max(1, round(float(m.group(1)) * _SIZE_UNITS[unit]))
    return Rotation(max_bytes, every_s)


def segment_path(path: Path, number: int) -> Path:
    """Segment ``number`` of the rotated log ``path``: bus.log.gz, 3 -> bus-0003.log.gz."""
    kind = log_format(path)
    name = path.name
    stem, suffix = name[: len(name) - len(kind)], name[len(name) - len(kind) :]
    return path.with_name(f"{stem}-{number:04d}{suffix}")


def _segments_of(path: Path) -> list[Path]:
    """The segments of the rotated log ``path`` that are there, in their order."""
    kind = log_format(path)
    name = path.name
    stem, suffix = name[: len(name) - len(kind)], name[len(name) - len(kind) :]
    pattern = re.compile(re.escape(stem) + r"-([0-9]{4,})" + re.escape(suffix))
    try:
        found = [(m, p) for p in path.parent.iterdir() if (m := pattern.fullmatch(p.name))]
    except FileNotFoundError:
        return []
    return [p for m, p in sorted(found, key=lambda mp: int(mp[0].group(1)))]


def log_format(path: Path | str) -> str:
    """The format key of ``path`` (a key of ``FORMATS``: ".log", ".asc.gz", ...), or
    ``BusLogError`` naming the suffixes there are. An .mf4 needs asammdf importable."""
    name = Path(path).name.lower()
    kind = next((s for s in sorted(FORMATS, key=len, reverse=True) if name.endswith(s)), None)
    if kind is None or name == kind:
        suffix = "".join(Path(path).suffixes[-2:]) or "no suffix"
        raise BusLogError(
            f"the bus log {str(path)!r} has {suffix}: name it with one of "
            f"{', '.join(FORMATS)} (the suffix picks the format)"
        )
    if kind == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise BusLogError(
            f"the bus log {str(path)!r} is .mf4, which needs asammdf: "
            "pip install 'python-can[mf4]' (or canflock[mf4]), or name it .blf or .log"
        )
    return kind


def written_channel(kind: str, channel: str) -> str:
    """The channel a frame is written with: the segment's name, but for .mf4 (whose channel
    is one byte) the name with its trailing number taken modulo 256 (python-can derives the
    number from it; ``demo-22105-58164`` would overflow)."""
    number = channel2int(channel)
    if kind != ".mf4" or number is None or number < 256:
        return channel
    return str(number % 256)


class TRCWriter(can.TRCWriter):
    """python-can's TRC 2.1 writer with the record types it leaves out (it drops them with a
    warning each): RR remote frames, FD and FB CAN FD frames (the L column their DLC code),
    ER error frames (their first five data bytes; python-can's reader skips ER lines)."""

    def on_message_received(self, msg: can.Message) -> None:
        if not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd):
            super().on_message_received(msg)
            return
        if self.first_timestamp is None:
            self.first_timestamp = msg.timestamp
        number = channel2int(msg.channel)
        channel = self.channel if number is None else number + 1
        width = 7 if msg.is_extended_id else 4  # as python-can writes a data frame's id
        arb = "-" if msg.is_error_frame else f"{msg.arbitration_id:0{width}X}"
        if msg.is_error_frame:
            kind, data, dlc = "ER", bytes(msg.data[:5]), min(5, len(msg.data))
        elif msg.is_remote_frame:
            kind, data, dlc = "RR", b"", msg.dlc
        else:
            kind, data, dlc = ("FB" if msg.bitrate_switch else "FD"), bytes(msg.data), 0
            dlc = len2dlc(len(data))
        line = (
            f"{self.msgnr:>7} {(msg.timestamp - self.first_timestamp) * 1000:13.3f} {kind} "
            f"{channel:>2} {arb:>8} {'Rx' if msg.is_rx else 'Tx':>2} -  {dlc:<4} "
            + " ".join(f"{b:02X}" for b in data)
        )
        self.msgnr += 1
        self.log_event(line, msg.timestamp)


class _Pending(io.StringIO):
    """What a text writer wrote since the last write to disk; its ``close()`` (python-can's
    ``stop()`` closes its file) keeps the text, and it has the file's name and ``reconfigure``
    (TRC writes the name, with CR LF line ends)."""

    def __init__(self, name: str) -> None:
        super().__init__(newline="\n")
        self.name = name
        self.ended = False
        self.line_end = "\n"

    def reconfigure(self, *, newline: str | None = None, **_: Any) -> None:
        self.line_end = newline or "\n"

    def close(self) -> None:
        self.ended = True

    @property
    def closed(self) -> bool:
        return self.ended

    def pending(self) -> int:
        return self.tell()

    def take(self) -> bytes:
        text = self.getvalue()
        self.seek(0)
        self.truncate()
        if self.line_end != "\n":
            text = text.replace("\n", self.line_end)
        return text.encode("utf-8")


class _PendingBytes:
    """The binary file a BLF writer writes to: its bytes wait in memory for ``take()``, until
    ``direct(fd)`` at the end, where the writer's last container and its header (a seek back
    to 0) go straight to the file."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.ended = False
        self._buf = bytearray()
        self._taken = 0
        self._fd: int | None = None

    @property
    def closed(self) -> bool:
        return self.ended

    def close(self) -> None:
        self.ended = True

    def write(self, data: bytes) -> int:
        if self._fd is None:
            self._buf += data
        else:
            _write_all(self._fd, data)
        return len(data)

    def pending(self) -> int:
        return len(self._buf)

    def take(self) -> bytes:
        data, self._buf = bytes(self._buf), bytearray()
        self._taken += len(data)
        return data

    def direct(self, fd: int) -> None:
        self._fd = fd

    def seekable(self) -> bool:
        return self._fd is not None

    def tell(self) -> int:
        if self._fd is None:
            return self._taken + len(self._buf)
        return os.lseek(self._fd, 0, os.SEEK_CUR)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        assert self._fd is not None, "only at the end (the header)"
        return os.lseek(self._fd, offset, whence)

    def flush(self) -> None:
        pass


class BusLog(can.Listener):
    """A log of every frame given to ``on_message_received`` in the format of ``path``'s
    suffix, one file or, with ``rotate``, segments of it (see the module docstring). ``who``
    prefixes the one message printed when logging stops. ``BusLogError`` for a name whose
    format cannot be written."""

    def __init__(
        self,
        path: Path,
        channel: str,
        who: str = "canflock",
        flush_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
        rotate: Rotation = NEVER,
    ) -> None:
        self.path = path
        self.kind = log_format(path)
        self.channel = channel
        self._written_channel = written_channel(log_format(path), channel)
        self.who = who
        self.flush_s = flush_s
        self.clock = clock
        self.rotate = rotate
        #: the segments started after the first (python-can's rotating loggers' name)
        self.rollover_count = 0
        self.segment_path = segment_path(path, 0) if rotate.on else path
        self._compress = self.kind.endswith(".gz")
        self._pending: _Pending | _PendingBytes | None = None
        self._fd = -1
        self._finished: list[dict[str, Any]] = []  # the segments before this one
        self._first = 0  # the frames logged before this segment
        self._t0 = 0.0  # the bus time of its first frame
        self._good = 0  # bytes of this segment known to be on disk (a record boundary)
        self._good_frames = 0  # the frames in them and in the segments before
        self.logged = 0
        self.not_logged = 0
        self.error: str | None = None
        _remove_earlier(path, rotate.on)
        self._writer: can.io.generic.MessageWriter | None = self._open()
        self._next_flush = clock() + flush_s
        self.flush()  # a header, if the format has one

    def _open(self) -> can.io.generic.MessageWriter:
        path = self.segment_path
        if self.kind == ".mf4":  # asammdf keeps the frames in a file of its own until the end
            return can.io.logger.MESSAGE_WRITERS[".mf4"](path)
        base = self.kind.removesuffix(".gz")
        self._pending = _PendingBytes(str(path)) if base == ".blf" else _Pending(str(path))
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        cls = TRCWriter if base == ".trc" else can.io.logger.MESSAGE_WRITERS[base]
        extra = {"channel": self.channel} if base == ".log" else {}
        try:
            return cls(self._pending, **extra)  # type: ignore[arg-type]
        except BaseException:
            os.close(self._fd)
            self._fd = -1
            raise

    def on_message_received(self, msg: can.Message) -> None:
        if self._writer is not None and self.should_rollover(msg):
            self.do_rollover()
        if self._writer is None:
            self.not_logged += 1
            return
        frame_channel = msg.channel
        try:
            if self.logged == self._first:
                self._t0 = msg.timestamp
            msg.channel = self._written_channel
            self._writer.on_message_received(msg)
            self.logged += 1
            if self.clock() >= self._next_flush or (
                self._pending is not None and self._pending.pending() >= BUFFER_BYTES
            ):
                self.flush()
        except OSError as exc:
            self._fail(exc)
            self.not_logged += 1
        finally:
            msg.channel = frame_channel

    def should_rollover(self, msg: can.Message) -> bool:
        """Whether ``msg`` starts the next segment: this one has a frame, and ``msg`` is
        ``every_s`` of bus time after its first or ``max_bytes`` of it are on the disk."""
        r = self.rotate
        if not r.on or self.logged == self._first:
            return False
        if r.every_s is not None and msg.timestamp - self._t0 >= r.every_s:
            return True
        return r.max_bytes is not None and self._size() >= r.max_bytes

    def do_rollover(self) -> None:
        """End this segment (the format's end, closed) and open the next; a failing write
        stops logging as in ``on_message_received``."""
        self.flush()
        if self._writer is None:
            return
        try:
            self._finish()
        except OSError as exc:
            self._fail(exc)
            return
        self._finished.append(self._segment())
        self.rollover_count += 1
        self.segment_path = segment_path(self.path, self.rollover_count)
        self._first, self._good, self._writer = self.logged, 0, None
        try:
            self._writer = self._open()
        except OSError as exc:
            self._fail(exc)
            return
        self.flush()  # its header

    def flush(self) -> None:
        """Write what is pending now (OSError: logging stops, see the module docstring)."""
        if self._writer is None:
            return
        try:
            if self._pending is not None:
                self._write(self._pending.take())
            self._good_frames = self.logged
        except OSError as exc:
            self._fail(exc)
        self._next_flush = self.clock() + self.flush_s

    def _write(self, data: bytes) -> None:
        """``data`` to the file in one write (a .gz: as one gzip member), whole or OSError."""
        if not data:
            return
        if self._compress:
            gz = zlib.compressobj(GZIP_LEVEL, zlib.DEFLATED, 31)  # wbits 31: gzip
            data = gz.compress(data) + gz.flush()
        _write_all(self._fd, data)
        self._good += len(data)

    def _size(self) -> int:
        """The segment's bytes on the disk (an .mf4's, in asammdf's file)."""
        if self._pending is None and self._writer is not None:
            with contextlib.suppress(Exception):
                return int(self._writer.file_size())  # type: ignore[attr-defined]
        return self._good

    def _finish(self) -> None:
        """The format's end of this segment (for .blf its last container and header, for .mf4
        the whole file), written after ``flush()``, and the segment closed; OSError."""
        writer = self._writer
        assert writer is not None
        if isinstance(self._pending, _PendingBytes):
            self._pending.direct(self._fd)
        writer.stop()
        if self._pending is None:  # mf4: its writer wrote the file
            self._good = self.segment_path.stat().st_size
        else:
            self._write(self._pending.take())
            self._good = os.fstat(self._fd).st_size  # .blf: the end went straight to it
            fd, self._fd = self._fd, -1
            os.close(fd)
        self._good_frames = self.logged

    def _segment(self) -> dict[str, Any]:
        return {
            "name": self.segment_path.name,
            "frames": self.logged - self._first,
            "bytes": self._good,
        }

    def _fail(self, exc: OSError) -> None:
        self.error = f"{exc.strerror or exc}"
        self.not_logged += self.logged - self._good_frames
        self.logged = self._good_frames
        writer, self._writer = self._writer, None
        if self._pending is None:  # mf4: its writer's own file
            if writer is not None:
                with contextlib.suppress(Exception):
                    writer.file.close()  # type: ignore[attr-defined]
            with contextlib.suppress(OSError):
                os.truncate(self.segment_path, 0)
        elif self._fd >= 0:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._good)  # back to the last complete write
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = -1
        runfolder.say(
            f"{self.who}: bus log {self.segment_path} stopped after {self.logged} frames: "
            f"{self.error}; the bus runs on, frames from here are counted, not logged"
        )

    def stop(self) -> None:
        """The format's end (for .blf its last container and header, for .mf4 the whole
        file) and close; a failing write is counted as in ``on_message_received``."""
        self.flush()
        if self._writer is None:
            return
        try:
            self._finish()
            self._writer = None
        except OSError as exc:
            self._fail(exc)

    def stats(self) -> dict[str, Any]:
        """Frames logged and not, the error that stopped logging, and every segment (one
        without rotation): its file name, its frames and its bytes on the disk."""
        here = [self._segment()] if self._fd >= 0 or self.segment_path.exists() else []
        return {
            "frames": self.logged,
            "not_logged": self.not_logged,
            "error": self.error,
            "segments": self._finished + here,
        }


def _remove_earlier(path: Path, rotated: bool) -> None:
    """Remove what an earlier log of this name left that this one does not overwrite: its
    segments, and rotating, its one file (so that ``bus_log_files`` finds this log only)."""
    for p in _segments_of(path) + ([path] if rotated else []):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def read_frames(source: Path | Sequence[Path], stem: str = "bus") -> Iterator[can.Message]:
    """The frames of a bus log of any readable format (``can.LogReader`` by suffix): of one
    file, of a run folder (its log ``<stem>``, every segment in order: ``bus_log_files``) or
    of a list of files, one after another. A file cut by a kill -9 (a text format's last line
    not whole, a gzip member without its end, a last BLF container not whole) gives the
    frames before the cut. ``BusLogError`` for a .txt (python-can cannot read it)."""
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        files = bus_log_files(path, stem) if path.is_dir() else [path]
    else:
        files = [Path(p) for p in source]
    for path in files:
        if log_format(path) not in READABLE:
            raise BusLogError(
                f"python-can cannot read the printout {str(path)!r} back: log to .log"
            )
    for path in files:
        yield from _read_file(path)


def _read_file(path: Path) -> Iterator[can.Message]:
    size = path.stat().st_size
    if size == 0:  # an .mf4 killed before its end, or nothing logged yet
        return
    kind = log_format(path)
    reader: can.io.generic.MessageReader
    end = _last_line_end(path, size) if kind in TEXT_FORMATS else size
    if end < size:  # a text format's last line cut (a kill -9 in a write): the lines before
        raw = _Head(path.open("rb"), end)
        text = io.TextIOWrapper(io.BufferedReader(raw), encoding="utf-8", errors="replace")
        reader = can.io.player.MESSAGE_READERS[kind](text)  # type: ignore[arg-type]
    else:
        reader = can.LogReader(path)
    try:
        yield from reader
    except (EOFError, zlib.error):
        return
    finally:
        reader.stop()


def _last_line_end(path: Path, size: int) -> int:
    """The offset after the last line end of the text file ``path`` (its size: it ends with
    one)."""
    with path.open("rb") as f:
        pos = size
        while pos > 0:
            start = max(0, pos - 65536)
            f.seek(start)
            at = f.read(pos - start).rfind(b"\n")
            if at >= 0:
                return start + at + 1
            pos = start
    return 0


class _Head(io.RawIOBase):
    """The first ``end`` bytes of the file ``f``."""

    def __init__(self, f: io.BufferedReader, end: int) -> None:
        self.f, self.left = f, end

    def readable(self) -> bool:
        return True

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf)[: self.left]
        n = self.f.readinto(view)
        self.left -= n
        return n

    def close(self) -> None:
        self.f.close()
        super().close()


def bus_log_files(folder: Path, stem: str = "bus") -> list[Path]:
    """The files of the bus log ``<stem>`` in a run folder, whatever its format: its
    segments ``<stem>-NNNN.<suffix>`` in order when it was rotated, else its one file
    ``<stem>.<suffix>``; none when there is no log."""
    for kind in FORMATS:
        one = folder / f"{stem}{kind}"
        if kind == ".mf4" and importlib.util.find_spec("asammdf") is None:
            continue
        if segments := _segments_of(one):
            return segments
        if one.exists():
            return [one]
    return []


def find_bus_log(folder: Path, stem: str = "bus") -> Path:
    """The bus log ``<stem>.<suffix>`` in a run folder, whatever its format (``<stem>.log``
    when there is none); of a rotated log its first segment (``bus_log_files``: all)."""
    files = bus_log_files(folder, stem)
    return files[0] if files else folder / f"{stem}.log"


def long_run_rotation(duration_s: float) -> Rotation:
    """The demo's default rotation of its bus log: hourly segments for a run longer than an
    hour (or one until stopped), one file otherwise."""
    return Rotation(every_s=LONG_RUN_S) if duration_s > LONG_RUN_S else NEVER


#: the name a segment is thinned to before it replaces the segment (.thin-bus-0003.log.gz):
#: hidden, and no segment's name, so that ``bus_log_files`` passes by what a kill -9 leaves
THIN_PREFIX: Final = ".thin-"


class ThinError(Exception):
    """A segment ``thin_segment`` left as it was (``path``), and why (``reason``): it does not
    read to its end cleanly (cut by a kill -9 in a write, a gzip member without its end, ...),
    it changed meanwhile, or its thinned copy could not be written."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"bus log segment {path} not thinned, left as it was: {reason}")
        self.path = path
        self.reason = reason


@dataclass(frozen=True)
class ThinResult:
    """What ``thin_segment`` did: the frames it read and kept, the segment's bytes before and
    after."""

    frames_in: int
    frames_kept: int
    bytes_in: int
    bytes_out: int


def thin_segment(
    path: Path, stride: int, *, periodic: Callable[[int], bool] = is_periodic
) -> ThinResult:
    """Thin the closed bus log segment ``path`` in place (see the module docstring): of the
    data frames of each periodic identifier (``periodic(arbitration_id)`` of an 11-bit id;
    counted per channel and id) the first and every ``stride``-th after it, and every other
    frame; ``periodic`` is asked once an id. It thins what it is given (twice: twice; the
    caller records what it thinned). stride 1 keeps everything: the segment is read (and
    checked) only, as is one that would not shrink. ValueError for a stride < 1, BusLogError
    for a name python-can cannot read, ThinError for a segment left as it was."""
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"thin_segment: stride must be an integer >= 1 (got {stride!r})")
    kind = log_format(path)
    if kind not in READABLE:
        raise BusLogError(f"python-can cannot read the printout {str(path)!r} back: not thinned")
    tmp = path.with_name(THIN_PREFIX + path.name)
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()  # what a kill -9 left of an earlier thinning
    before = path.stat()
    if before.st_size == 0:  # an .mf4 killed before its end, or nothing logged
        return ThinResult(0, 0, 0, 0)
    try:
        if stride == 1:
            frames = sum(1 for _ in _strict_frames(path))
            return ThinResult(frames, frames, before.st_size, before.st_size)
        frames, kept = _thin_into(path, tmp, stride, periodic)
        if kept == frames:
            tmp.unlink()
            return ThinResult(frames, kept, before.st_size, before.st_size)
        size = _replace(tmp, path, before)
    except OSError as exc:
        raise ThinError(path, f"writing {tmp.name}: {exc.strerror or exc}") from exc
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return ThinResult(frames, kept, before.st_size, size)


def _thin_into(
    path: Path, tmp: Path, stride: int, periodic: Callable[[int], bool]
) -> tuple[int, int]:
    """Write the thinned frames of ``path`` to ``tmp``: (frames read, frames kept)."""
    seen: dict[tuple[Any, int], int] = {}
    of_id: dict[int, bool] = {}  # periodic(id), asked once an id
    frames = kept = 0
    log = _Rewrite(tmp, path)
    try:
        for msg in _strict_frames(path):
            frames += 1
            i = msg.arbitration_id
            data = not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)
            if data and (of_id[i] if i in of_id else of_id.setdefault(i, bool(periodic(i)))):
                key = (msg.channel, i)
                n = seen.get(key, 0)
                seen[key] = n + 1
                if n % stride:
                    continue
            log.on_message_received(msg)
            kept += 1
        log.stop()
    finally:
        log.abandon()
    return frames, kept


def _replace(tmp: Path, path: Path, before: os.stat_result) -> int:
    """Put the whole file ``tmp`` (synced: whole after a power cut too) in place of the segment
    ``path``, with its mode and times, unless the segment changed since ``before``: its size
    now."""
    os.chmod(tmp, stat.S_IMODE(before.st_mode))
    os.utime(tmp, ns=(before.st_atime_ns, before.st_mtime_ns))
    fd = os.open(tmp, os.O_RDONLY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
        size = os.fstat(fd).st_size
    finally:
        os.close(fd)
    now = path.stat()
    if (now.st_size, now.st_mtime_ns, now.st_ino) != (
        before.st_size,
        before.st_mtime_ns,
        before.st_ino,
    ):
        raise ThinError(path, "it changed while it was thinned (is it still written?)")
    os.replace(tmp, path)
    with contextlib.suppress(OSError):  # the rename on the disk too
        dir_fd = os.open(path.parent, os.O_RDONLY | os.O_CLOEXEC)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return size


class _Rewrite(BusLog):
    """The thinned copy ``path`` of the segment ``of`` as BusLog writes its format, each frame
    as the segment's reader gives it (its own channel), a write whenever a megabyte is
    pending, and a failing write raised (OSError)."""

    def __init__(self, path: Path, of: Path) -> None:
        self.of = of
        super().__init__(path, "vcan0", "thin_segment", math.inf, lambda: 0.0)

    def _open(self) -> can.io.generic.MessageWriter:
        writer = super()._open()
        if isinstance(writer, can.TRCWriter):  # its header names the file: the segment's
            writer.filepath = os.path.abspath(self.of)
        if isinstance(writer, can.ASCWriter) and isinstance(self._pending, _Pending):
            date = _first_line(self.of)  # when the segment was written, not thinned
            text = self._pending.getvalue()
            if date.startswith("date ") and text.startswith("date "):
                self._pending.seek(0)
                self._pending.truncate()
                self._pending.write(date + text[text.index("\n") + 1 :])
        return writer

    def on_message_received(self, msg: can.Message) -> None:
        assert self._writer is not None
        if self.kind.startswith(".log") and isinstance(msg.channel, int):
            msg.channel = str(msg.channel)  # candump's reader makes a number of a channel "7"
        self._writer.on_message_received(msg)
        self.logged += 1
        if self._pending is not None and self._pending.pending() >= BUFFER_BYTES:
            self.flush()

    def _fail(self, exc: OSError) -> None:
        self.abandon()
        raise exc

    def abandon(self) -> None:
        """Close the file, finished or not (a file not finished is the caller's to remove)."""
        writer, self._writer = self._writer, None
        if self._fd >= 0:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = -1
        elif writer is not None and self._pending is None:  # .mf4: asammdf's own file
            with contextlib.suppress(Exception):
                writer.stop()


def _first_line(path: Path) -> str:
    """The first line of the text file ``path`` (gzip-compressed or not), "" if none."""
    with contextlib.suppress(OSError, EOFError, ValueError), path.open("rb") as f:
        head = (gzip.GzipFile(fileobj=f) if path.name.endswith(".gz") else f).readline()
        return head.decode("utf-8") if head.endswith(b"\n") else ""
    return ""


def _strict_frames(path: Path) -> Iterator[can.Message]:
    """Every frame of the segment ``path`` as python-can reads it (.asc at its absolute times,
    .trc with its error frames: ``_TRCReader``), or ThinError once it does not read to its end
    cleanly: a text format's last line without its end, a gzip member cut or corrupt, a BLF
    object cut, anything a reader raises."""
    kind = log_format(path)
    base = kind.removesuffix(".gz")
    try:
        with contextlib.ExitStack() as stack:
            if base == ".mf4":
                yield from stack.enter_context(can.LogReader(path))
                return
            raw: IO[bytes] = stack.enter_context(path.open("rb"))
            if kind != base:
                raw = stack.enter_context(cast(IO[bytes], gzip.GzipFile(fileobj=raw, mode="rb")))
            if base == ".blf":
                exact = _Exact(raw)
                reader = stack.enter_context(can.BLFReader(exact))  # type: ignore[arg-type]
                yield from reader
                tail: bytes = getattr(reader, "_tail", b"")  # an object not whole at the end
                if exact.cut or tail:
                    raise ThinError(path, "its last object is cut (a kill -9 in a write?)")
                return
            text = stack.enter_context(io.TextIOWrapper(raw, encoding="utf-8"))
            lines = _Lines(text)
            yield from _text_reader(base, lines)
            if not lines.whole or text.read():
                raise ThinError(path, "its last line is cut (a kill -9 in a write?)")
    except ThinError:
        raise
    except Exception as exc:  # a cut gzip member (EOFError), a bad record, ...: not whole
        raise ThinError(path, f"it does not read to its end: {type(exc).__name__}: {exc}") from exc


def _text_reader(base: str, lines: _Lines) -> can.io.generic.MessageReader:
    if base == ".trc":
        return _TRCReader(lines)  # type: ignore[arg-type]
    if base == ".asc":
        return can.ASCReader(lines, relative_timestamp=False)  # type: ignore[arg-type]
    return can.io.player.MESSAGE_READERS[base](lines)  # type: ignore[arg-type]


class _Lines:
    """The lines of a text file as a reader iterates them: ``whole`` while the last one read
    ends with its line end (a file cut in a write does not). A reader's ``close()`` leaves
    the file open."""

    def __init__(self, f: IO[str]) -> None:
        self.f = f
        self.whole = True

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = next(self.f)
        self.whole = line.endswith("\n")
        return line

    def readline(self) -> str:
        line = self.f.readline()
        self.whole = self.whole if not line else line.endswith("\n")
        return line

    def close(self) -> None:
        pass


class _Exact:
    """A binary file whose reads note a cut (``cut``): a read that gives a part of what it
    asks for, or any read after one that gave nothing; the one read that may give nothing is
    the last (a BLF reader's next object header at the file's end)."""

    def __init__(self, f: IO[bytes]) -> None:
        self.f = f
        self.cut = False
        self._end = False

    def read(self, size: int = -1) -> bytes:
        data = self.f.read(size)
        if self._end and size != 0:
            self.cut = True
        if size > 0 and len(data) < size:
            self.cut = self.cut or bool(data)
            self._end = True
        return data

    def close(self) -> None:
        pass


class _TRCReader(can.TRCReader):
    """python-can's TRC reader with what our TRCWriter writes and it skips, the ER error
    frames (their channel, direction and data bytes), and channels counted from 0 as the .asc
    and .blf readers give them (the writers add 1): a frame read is written back as it was."""

    def _parse_cols_v2_x(self, cols: tuple[str, ...]) -> can.Message | None:
        if cols[self.columns["T"]] != "ER":
            msg = super()._parse_cols_v2_x(cols)
        else:
            at = self.columns.get("D", len(cols))
            msg = can.Message(
                timestamp=float(cols[self.columns["O"]]) / 1000 + self._start_time,
                is_error_frame=True,
                channel=int(cols[self.columns["B"]]),
                dlc=int(cols[self.columns["L"]]),
                data=bytes.fromhex(cols[at]) if at < len(cols) else b"",
                is_rx=cols[self.columns["d"]] == "Rx",
            )
        if msg is not None and isinstance(msg.channel, int):
            msg.channel -= 1
        return msg
