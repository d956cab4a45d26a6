"""A broker serving in a thread of the test process, for tests that look inside it."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import can

from canflock.sim_bus.broker import Broker
from canflock.sim_bus.config import BusConfig

DEADLINE_S = 20.0  # generous: a loaded 2-core machine; a hang fails, slowness does not


class ThreadBroker:
    """A Broker serving in a thread; an exception in its loop is kept, not lost."""

    def __init__(
        self,
        path: Path,
        config: BusConfig | None = None,
        on_frame: Callable[[can.Message], None] | None = None,
    ) -> None:
        self.path = path
        self.broker = Broker(path, config or BusConfig(), on_frame=on_frame)
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            self.broker.serve(self._stop.is_set, 0.01)
        except BaseException as exc:
            self.errors.append(exc)

    def alive(self) -> bool:
        return self.thread.is_alive() and not self.errors

    def close(self) -> None:
        self._stop.set()
        self.thread.join(DEADLINE_S)
        self.broker.close()
