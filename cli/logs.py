"""The logging of a ``canflock`` process, set up once by ``main()`` (never at import).

Diagnostics (progress, warnings, notices) go through the ``logging`` module to stderr, one line
each, prefixed with the process's name (``canflock demo``, ``canflock motor-2``), so that the
lines of the processes of a rig can be told apart in a shared terminal or log. What a command
was asked for (tables, JSON, file paths) stays on stdout, outside logging.

Levels, from ``-v``/``-q`` (``canflock.cli.options.verbosity``): 0 (default) INFO, 1 DEBUG,
2 DEBUG for python-can, zenoh and every other library too; -1 WARNING, -2 ERROR, -3 CRITICAL.
The processes a rig starts get the same level on their command lines
(``canflock.nodes.launch.verbosity_flags``).
"""

from __future__ import annotations

import argparse
import logging
import sys

LEVELS = {-3: logging.CRITICAL, -2: logging.ERROR, -1: logging.WARNING, 0: logging.INFO}


def level_of(verbosity: int) -> int:
    """The canflock loggers' level for a verbosity (-v counted +1, -q -1)."""
    return logging.DEBUG if verbosity > 0 else LEVELS[max(verbosity, -3)]


class _Formatter(logging.Formatter):
    """``<name>: <message>``; a warning or an error says so (``<name>: warning: ...``)."""

    def __init__(self, name: str, detailed: bool) -> None:
        fmt = (
            f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s"
            if detailed
            else f"{name}: %(message)s"
        )
        super().__init__(fmt)
        self.detailed = detailed

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if self.detailed or record.levelno < logging.WARNING:
            return text
        head, _, rest = text.partition(": ")
        return f"{head}: {record.levelname.lower()}: {rest}"


class _Stderr(logging.StreamHandler):  # type: ignore[type-arg]
    """To whatever ``sys.stderr`` is when a line is written (a test's capture, a forked
    node's log file), as the logging module's own last-resort handler does."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, _value: object) -> None:
        pass


def process_name(args: argparse.Namespace, command: str | None) -> str:
    """The name a process's log lines carry: ``canflock <command>``, a motor with its id
    (``command`` from the command line: a subcommand may use the name ``command`` itself)."""
    if command == "motor" and getattr(args, "id", None) is not None:
        return f"canflock motor-{args.id}"
    verb = getattr(args, "verb", None)  # bus serve, scenario check, ...
    verb = verb if isinstance(verb, str) else None
    return " ".join(["canflock", *(w for w in (command, verb) if w)])


def configure(verbosity: int, name: str) -> None:
    """Send the log to stderr at the level of ``verbosity`` (see the module docstring); a
    second call replaces the first's handler (tests call main() more than once)."""
    handler = _Stderr()
    handler.setFormatter(_Formatter(name, detailed=verbosity > 0))
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "canflock", False)]:
        root.removeHandler(old)
    handler.canflock = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbosity > 1 else max(level_of(verbosity), logging.WARNING))
    logging.getLogger("canflock").setLevel(level_of(verbosity))
