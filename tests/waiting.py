"""Waiting on a condition in tests of real processes: the timeout only guards against a hang
(never a timing check)."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(
    predicate: Callable[[], object], timeout: float = 60.0, what: str = "", every: float = 0.01
) -> None:
    """Until ``predicate()`` holds, asked every ``every`` seconds; TimeoutError after
    ``timeout`` seconds (a hang)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met: {what}" if what else "condition not met")
        time.sleep(every)
