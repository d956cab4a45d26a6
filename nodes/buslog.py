"""The bus log (candump format) as a broker or supervisor writes it: python-can's
``CanutilsLogWriter`` on a file we manage, so that neither a full disk nor a kill -9 leaves a
broken file and neither stops the bus.

- Lines go to a large buffer that is flushed every ``flush_s`` (and at the end): the file always
  ends at a line boundary, and a kill -9 costs at most the last ``flush_s`` of the log.
- A write that fails (ENOSPC, EIO, ...) truncates the file back to the last complete flush,
  stops logging and says so once; the frames not logged from then on are counted
  (``stats()``), never raised into the bus.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from canflock.nodes import runfolder

BUFFER_BYTES = 1 << 20


class BusLog(can.Listener):
    """A candump log of every frame given to ``on_message_received`` (see the module
    docstring). ``who`` prefixes the one message printed when logging stops."""

    def __init__(
        self,
        path: Path,
        channel: str,
        who: str = "canflock",
        flush_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = path
        self.who = who
        self.flush_s = flush_s
        self.clock = clock
        self._fh: Any = path.open("w", buffering=BUFFER_BYTES, encoding="ascii", newline="\n")
        self._writer: can.CanutilsLogWriter | None = can.CanutilsLogWriter(
            self._fh, channel=channel
        )
        self._good = 0  # bytes known to be on disk (a line boundary)
        self._good_lines = 0  # the frames in them
        self._next_flush = clock() + flush_s
        self.logged = 0
        self.not_logged = 0
        self.error: str | None = None

    def on_message_received(self, msg: can.Message) -> None:
        if self._writer is None:
            self.not_logged += 1
            return
        try:
            self._writer.on_message_received(msg)
            self.logged += 1
            if self.clock() >= self._next_flush:
                self.flush()
        except OSError as exc:
            self._fail(exc)
            self.not_logged += 1

    def flush(self) -> None:
        """Write the buffered lines now (OSError: logging stops, see the module docstring)."""
        if self._writer is None:
            return
        try:
            self._fh.flush()
            self._good = os.lseek(self._fh.fileno(), 0, os.SEEK_CUR)
            self._good_lines = self.logged
        except OSError as exc:
            self._fail(exc)
        self._next_flush = self.clock() + self.flush_s

    def _fail(self, exc: OSError) -> None:
        self.error = f"{exc.strerror or exc}"
        self.not_logged += self.logged - self._good_lines
        self.logged = self._good_lines
        fd = self._fh.fileno()
        with contextlib.suppress(OSError):
            os.ftruncate(fd, self._good)  # back to the last complete line on disk
        with contextlib.suppress(OSError):
            os.close(fd)
        with contextlib.suppress(Exception):
            self._fh.close()
        self._writer = None
        runfolder.say(
            f"{self.who}: bus log {self.path} stopped after {self.logged} frames: "
            f"{self.error}; the bus runs on, frames from here are counted, not logged"
        )

    def stop(self) -> None:
        if self._writer is None:
            return
        self.flush()
        if self._writer is not None:
            with contextlib.suppress(OSError):
                self._writer.stop()
            self._writer = None

    def stats(self) -> dict[str, Any]:
        return {"frames": self.logged, "not_logged": self.not_logged, "error": self.error}
