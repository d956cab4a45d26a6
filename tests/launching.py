"""The rig's own way to start processes, for the tests that start a rig themselves: one fork
server per test worker (``canflock.nodes.launch``), so each node starts in a fraction of the
CPU of a new interpreter. tests/nodes/test_launch.py shows that both ways give the same
process; the command-line tests still start theirs as a shell would."""

from __future__ import annotations

from functools import cache

from canflock.nodes.launch import Launcher


@cache
def launcher() -> Launcher:
    """This worker's fork-server launcher (started on first use, ends with the worker)."""
    return Launcher("fork")
