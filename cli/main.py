"""The ``canflock`` command: one module per subcommand under ``canflock.cli``.

Each module has ``add_subparser(subparsers)`` that registers its parser and sets ``func``
(called with the parsed arguments, returns the exit code). Modules are imported one by one,
so a broken subcommand reports itself and does not take the others down.

Exit codes: 0 success, 1 the job ran and failed, 2 wrong usage or configuration (nothing ran),
130 interrupted, 141 its output was closed early (``canflock ... | head``: the SIGPIPE
convention, without a traceback).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from canflock.cli.options import Parser, verbosity

COMMANDS = (
    "demo", "reproduce", "simulate", "scenario", "leader", "motor", "bridge", "record", "view",
    "snapshot", "zenoh-router", "bus", "vcan", "vcan-vm", "supervise", "experiment", "gateway",
    "faults", "eds", "nmt",
)  # fmt: skip
#: the rig's processes (what the demo starts): python-can loads in them without asammdf, which
#: only an .mf4 bus log needs, and the broker loads when its log is one (canflock.sim_bus.mf4)
WITHOUT_MF4 = ("leader", "motor", "bridge", "gateway", "record", "view", "zenoh-router", "bus")
#: what ``--version`` names beside canflock (distribution names; the extras may be missing)
VERSIONS_OF = ("python-can", "cantools", "numpy", "numba", "eclipse-zenoh", "rerun-sdk")
EXIT_PIPE = 128 + 13  # a shell's code for a process ended by SIGPIPE


class _Version(argparse.Action):
    """``--version``: looked up only when asked (reading the metadata costs a few ms)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kw: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser: Any, ns: argparse.Namespace, values: Any, opt: Any = None) -> None:
        print(version_line())
        parser.exit()


def version_line() -> str:
    """``canflock X.Y.Z (python 3.11.2, python-can 4.5.0, ..., rerun-sdk not installed)``."""
    from importlib.metadata import PackageNotFoundError, version

    def of(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    py = ".".join(map(str, sys.version_info[:3]))
    return (
        f"canflock {of('canflock')} (python {py}, "
        + ", ".join(f"{d} {of(d)}" for d in VERSIONS_OF)
        + ")"
    )


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every subcommand that imports (``only``: with that one
    alone, which is all a command line naming it needs: each process imports just its own
    subcommand's module)."""
    parser = Parser(
        prog="canflock",
        description="Robust synchronous control of several motors over a CAN bus "
        "(APF + sliding mode, leader-follower).",
        verbosity_dest="verbosity_main",  # the subcommand's -v/-q count apart (verbosity())
    )
    parser.add_argument("--version", action=_Version, help="print the versions and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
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


def _command(argv: list[str]) -> str | None:
    """The subcommand named by ``argv``: its first word that is not a top-level option (they
    take no value); None if it names none of COMMANDS."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``canflock`` console script."""
    from canflock.cli import logs

    argv = list(sys.argv[1:] if argv is None else argv)
    command = _command(argv)
    if command in WITHOUT_MF4:
        from canflock.sim_bus import mf4

        mf4.defer()
    parser = build_parser(command)
    try:
        try:
            args = parser.parse_args(argv)
            if not getattr(args, "func", None):
                parser.print_help()
                return 2
            logs.configure(verbosity(args), logs.process_name(args, command))
            code: int = args.func(args)
        finally:
            sys.stdout.flush()  # here, where a closed pipe can still be answered (--help too)
    except KeyboardInterrupt:
        print("canflock: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return _closed_pipe()
    except ModuleNotFoundError as exc:  # an optional library (an extra) is not installed
        from canflock.cli.extras import message, missing_extra

        extra = missing_extra(exc)
        if extra is None:
            raise
        print(f"canflock: {message(command or 'this command', extra)}", file=sys.stderr)
        return 2
    return code


def standalone(
    prog: str,
    add_args: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None,
) -> int:
    """A subcommand as a program of its own (``python -m canflock.cli.record``): its parser
    (with -v/-q) and the same logging as under ``canflock``."""
    from canflock.cli import logs

    parser = Parser(prog=prog)
    add_args(parser)
    args = parser.parse_args(argv)
    logs.configure(verbosity(args), prog)
    return run(args)


def _closed_pipe() -> int:
    """The reader of stdout went away (``| head``): what was not written is dropped, the rest
    of the output goes nowhere (so that the interpreter's last flush does not fail again), and
    the exit code is SIGPIPE's (the Python documentation's recipe, signal module)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no real file behind stdout (a test's capture)
        pass
    return EXIT_PIPE


if __name__ == "__main__":
    sys.exit(main())
