"""``canflock view``: a rig's zenoh stream in a live rerun viewer.

Also runnable without the ``canflock`` entry point: ``python -m canflock.cli.view``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.record import add_recorder_args

    p = sub.add_parser(
        "view",
        help="watch a rig live in the rerun viewer",
        description="Like canflock record, into a live rerun viewer: spawns one (listening on "
        "127.0.0.1 only; it stays open afterwards) or streams to a running one with "
        "--connect-viewer URL, and with --out also writes the .rrd file.",
    )
    add_recorder_args(p, live=True)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.record import quiet_footer_warning

    quiet_footer_warning()
    from canflock.nodes.recorder import run_recorder

    return run_recorder(args)


def main(argv: Sequence[str] | None = None) -> int:
    """``canflock view`` as a program of its own."""
    from canflock.cli.main import standalone
    from canflock.cli.record import add_recorder_args

    return standalone("canflock view", lambda p: add_recorder_args(p, live=True), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
