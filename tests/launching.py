"""The rig's own way to start processes, for the tests that start a rig themselves: one fork
server per test worker (``canflock.nodes.launch``), so each node starts in a fraction of the
CPU of a new interpreter. tests/nodes/test_launch.py shows that both ways give the same
process; the command-line tests still start theirs as a shell would."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Mapping
from functools import cache

from canflock.nodes.launch import Launcher, NodeProcess


@cache
def launcher() -> Launcher:
    """This worker's fork-server launcher (started on first use, ends with the worker)."""
    return Launcher("fork")


def exit_codes(procs: Mapping[str, NodeProcess], timeout: float) -> dict[str, int | None]:
    """Each process's exit code once it has ended by itself within ``timeout`` s (None: it
    did not)."""
    deadline = time.monotonic() + timeout
    codes: dict[str, int | None] = {}
    for name, proc in procs.items():
        try:
            codes[name] = proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            codes[name] = None
    return codes
