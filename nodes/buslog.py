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
  record boundary and a kill -9 costs at most the last ``flush_s`` of the log. A compressed
  log is one gzip stream, sync-flushed at each write: after a kill -9 it reads back up to the
  last write, without its trailer (``zcat`` says "unexpected end of file"; canflock's readers
  take the frames before it). .asc lacks its closing "End TriggerBlock" line then.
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

The channel column is the segment's name (``channel``): every frame is written with it (the
frame itself is left as it was). .log and .txt keep the name; .csv has no channel column; the
formats with a numbered channel (.asc, .blf, .trc, .mf4) get the number python-can derives
from it (its trailing digits, +1 for .asc and .blf; 1 when there are none).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import time
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, Final

import can
from can.util import channel2int, len2dlc

from canflock.nodes import runfolder

BUFFER_BYTES = 1 << 20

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


class BusLogError(ValueError):
    """A bus log file name whose format canflock cannot write (one sentence, with the fix)."""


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
    suffix (see the module docstring). ``who`` prefixes the one message printed when logging
    stops. ``BusLogError`` for a name whose format cannot be written."""

    def __init__(
        self,
        path: Path,
        channel: str,
        who: str = "canflock",
        flush_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = path
        self.kind = log_format(path)
        self.channel = channel
        self.who = who
        self.flush_s = flush_s
        self.clock = clock
        self._zip: Any = None
        self._pending: _Pending | _PendingBytes | None = None
        self._fd = -1
        self._writer: can.io.generic.MessageWriter | None = self._open()
        self._good = 0  # bytes known to be on disk (a record boundary)
        self._good_frames = 0  # the frames in them
        self._next_flush = clock() + flush_s
        self.logged = 0
        self.not_logged = 0
        self.error: str | None = None
        self.flush()  # a header, if the format has one

    def _open(self) -> can.io.generic.MessageWriter:
        if self.kind == ".mf4":  # asammdf keeps the frames in a file of its own until the end
            return can.io.logger.MESSAGE_WRITERS[".mf4"](self.path)
        base = self.kind.removesuffix(".gz")
        if self.kind.endswith(".gz"):
            self._zip = zlib.compressobj(6, zlib.DEFLATED, 31)  # wbits 31: a gzip stream
        self._pending = (
            _PendingBytes(str(self.path)) if base == ".blf" else _Pending(str(self.path))
        )
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        cls = TRCWriter if base == ".trc" else can.io.logger.MESSAGE_WRITERS[base]
        extra = {"channel": self.channel} if base == ".log" else {}
        try:
            return cls(self._pending, **extra)  # type: ignore[arg-type]
        except BaseException:
            os.close(self._fd)
            raise

    def on_message_received(self, msg: can.Message) -> None:
        if self._writer is None:
            self.not_logged += 1
            return
        frame_channel = msg.channel
        try:
            msg.channel = self.channel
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

    def flush(self) -> None:
        """Write what is pending now (OSError: logging stops, see the module docstring)."""
        if self._writer is None:
            return
        try:
            if self._pending is not None:
                self._write(self._pending.take(), zlib.Z_SYNC_FLUSH)
            self._good_frames = self.logged
        except OSError as exc:
            self._fail(exc)
        self._next_flush = self.clock() + self.flush_s

    def _write(self, data: bytes, mode: int) -> None:
        """``data`` (compressed, for a .gz) to the file, whole or OSError."""
        if self._zip is not None:
            data = self._zip.compress(data) + self._zip.flush(mode)
        _write_all(self._fd, data)
        self._good += len(data)

    def _fail(self, exc: OSError) -> None:
        self.error = f"{exc.strerror or exc}"
        self.not_logged += self.logged - self._good_frames
        self.logged = self._good_frames
        writer, self._writer = self._writer, None
        if self._pending is None and writer is not None:  # mf4: its writer's own file
            with contextlib.suppress(Exception):
                writer.file.close()  # type: ignore[attr-defined]
            with contextlib.suppress(OSError):
                os.truncate(self.path, 0)
        else:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._good)  # back to the last complete write
            with contextlib.suppress(OSError):
                os.close(self._fd)
        runfolder.say(
            f"{self.who}: bus log {self.path} stopped after {self.logged} frames: "
            f"{self.error}; the bus runs on, frames from here are counted, not logged"
        )

    def stop(self) -> None:
        """The format's end (for .blf its last container and header, for .mf4 the whole
        file) and close; a failing write is counted as in ``on_message_received``."""
        self.flush()
        writer = self._writer
        if writer is None:
            return
        try:
            if isinstance(self._pending, _PendingBytes):
                self._pending.direct(self._fd)
            writer.stop()
            if self._pending is not None:
                self._write(self._pending.take(), zlib.Z_FINISH)
                os.close(self._fd)
            self._writer = None
        except OSError as exc:
            self._fail(exc)

    def stats(self) -> dict[str, Any]:
        return {"frames": self.logged, "not_logged": self.not_logged, "error": self.error}


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def read_frames(path: Path) -> Iterator[can.Message]:
    """The frames of a bus log of any readable format (``can.LogReader`` by suffix); a log cut
    by a kill -9 (a compressed stream without its end, a last BLF container not whole) gives
    the frames before the cut. ``BusLogError`` for a .txt (python-can cannot read it)."""
    if log_format(path) not in READABLE:
        raise BusLogError(f"python-can cannot read the printout {str(path)!r} back: log to .log")
    if path.stat().st_size == 0:  # an .mf4 killed before its end, or nothing logged yet
        return
    try:
        yield from can.LogReader(path)
    except (EOFError, zlib.error):
        return


def find_bus_log(folder: Path, stem: str = "bus") -> Path:
    """The bus log ``<stem>.<suffix>`` in a run folder, whatever its format (``<stem>.log``
    when there is none)."""
    for kind in FORMATS:
        if (folder / f"{stem}{kind}").exists():
            return folder / f"{stem}{kind}"
    return folder / f"{stem}.log"
