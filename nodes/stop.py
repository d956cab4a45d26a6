"""The one stop-on-signals of a canflock process (``Stop``).

Every process (node, service, command) ends the same way: SIGINT or SIGTERM set a flag that
its loop looks at, so it finishes its work (outputs written, files closed) instead of dying
half way. A process that must leave a blocking call at once turns ``interruptible()`` on around
it; a command that wants Ctrl-C twice to mean "now" sets ``escalate``.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from types import FrameType


class Stop:
    """The one stop-on-signals of a process: a signal of ``signals`` (SIGINT and SIGTERM) sets
    it. ``stop()`` says whether it is set, ``wait(timeout)`` sleeps until it is (or the time is
    up). Install it with ``installed()``, which puts the previous handlers back at its end.

    interrupt: while true, a signal also raises KeyboardInterrupt in the main thread, to leave
    a blocking call at once (``interruptible()`` turns it on for a block). escalate: from the
    second signal on, raise KeyboardInterrupt (the first asked for a clean stop). notice: called
    on the first signal (e.g. to say what stopping will do)."""

    def __init__(
        self,
        signals: Sequence[signal.Signals] = (signal.SIGINT, signal.SIGTERM),
        *,
        escalate: bool = False,
        notice: Callable[[], None] | None = None,
    ) -> None:
        self.signals = tuple(signals)
        self.escalate = escalate
        self.notice = notice
        self.interrupt = False
        self.count = 0
        self._event = threading.Event()

    def __call__(self) -> bool:
        return self._event.is_set()

    def set(self) -> None:
        """Stop (as a signal would, without its side effects)."""
        self._event.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until stopped or ``timeout`` s passed; whether it is stopped."""
        return self._event.wait(timeout)

    def handle(self, _signum: int, _frame: FrameType | None) -> None:
        """The signal handler."""
        self.count += 1
        first = not self._event.is_set()
        self._event.set()
        if first and self.notice is not None:
            self.notice()
        if self.interrupt or (self.escalate and not first):
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def installed(self) -> Iterator[Stop]:
        """Handle the signals in this block; the previous handlers afterwards."""
        old = {s: signal.signal(s, self.handle) for s in self.signals}
        try:
            yield self
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)

    def install(self) -> Stop:
        """Handle the signals from now on, for the rest of the process."""
        for s in self.signals:
            signal.signal(s, self.handle)
        return self

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        """In this block a signal raises KeyboardInterrupt (a blocking call ends at once)."""
        was, self.interrupt = self.interrupt, True
        try:
            if self():
                raise KeyboardInterrupt
            yield
        finally:
            self.interrupt = was
