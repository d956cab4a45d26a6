"""The one error of a process that cannot start, and how it is reported.

``SetupError``: input or surroundings that keep a process (a node, a command) from starting: a
bad option or scenario, a bus or zenoh that cannot be opened. It is printed as one line
``canflock: <reason>`` on stderr and the process exits with code 2 (``fail``). Kept apart from
``canflock.nodes.shell`` so that the command line can raise it without importing a node.
"""

from __future__ import annotations

import sys


class SetupError(Exception):
    """Input or surroundings that keep a process from starting: one line, exit code 2."""


def fail(exc: BaseException) -> int:
    """Print ``canflock: <exc>`` on stderr (each line so, when it holds several errors); exit
    code 2."""
    for line in str(exc).splitlines() or [""]:
        print(f"canflock: {line}", file=sys.stderr)
    return 2
