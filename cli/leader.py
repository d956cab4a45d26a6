"""``canflock leader``: the leader process (normally started by ``canflock demo``)."""

from __future__ import annotations

import argparse


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import add_node_args

    p = sub.add_parser(
        "leader", help="run the leader node (broadcasts the reference)",
        description="Run the leader of a rig as a process of its own: from the supervisor's "
        "start command it broadcasts the reference (E2E counter and CRC) at the reference rate, "
        "sends its heartbeat and stops on the stop command, SIGINT or SIGTERM.",
    )  # fmt: skip
    add_node_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import run_node
    from canflock.nodes.leader import main

    return run_node(main, args)
