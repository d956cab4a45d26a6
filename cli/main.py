"""The ``canflock`` command: one module per subcommand under ``canflock.cli``.

Each module has ``add_subparser(subparsers)`` that registers its parser and sets ``func``
(called with the parsed arguments, returns the exit code). Modules are imported one by one,
so a broken subcommand reports itself and does not take the others down.

Exit codes: 0 success, 1 the job ran and failed, 2 wrong usage or configuration (nothing ran).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

COMMANDS = (
    "demo", "reproduce", "simulate", "scenario", "leader", "motor", "bridge", "record", "view",
    "snapshot", "zenoh-router", "bus", "vcan", "vcan-vm", "supervise", "experiment", "gateway",
    "faults", "eds",
)  # fmt: skip


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every subcommand that imports (``only``: with that one
    alone, which is all a command line naming it needs: each process imports just its own
    subcommand's module)."""
    parser = argparse.ArgumentParser(
        prog="canflock",
        description="Robust synchronous control of several motors over a CAN bus "
        "(APF + sliding mode, leader-follower).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS if only is None else (only,):
        try:
            module = importlib.import_module(f"canflock.cli.{name.replace('-', '_')}")
            module.add_subparser(sub)
        except Exception as exc:  # one broken subcommand must not hide the others
            broken = sub.choices.get(name) or sub.add_parser(name, help=f"(unavailable: {exc})")
            broken.set_defaults(func=lambda _args, exc=exc: _broken(exc))
    return parser


def _broken(exc: Exception) -> int:
    print(f"canflock: this subcommand cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``canflock`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        code: int = args.func(args)
    except KeyboardInterrupt:
        print("canflock: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
