"""``canflock motor --id N``: one follower motor process (normally started by the demo)."""

from __future__ import annotations

import argparse


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import add_node_args

    p = sub.add_parser(
        "motor", help="run one follower motor node",
        description="Run follower N of a rig as a process of its own: its plant (with the "
        "scenario's parameter variation) advances in real time, its controller runs at the "
        "control rate on the latest valid reference, and it publishes its state every period. "
        "Without references it extrapolates for network.extrapolate_s, then brings its motor "
        "to a safe stop and sends an emergency frame; it resumes when references return.",
    )  # fmt: skip
    p.add_argument("--id", type=int, required=True, help="follower number, 1..n")
    add_node_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import run_node
    from canflock.nodes.motor import main

    return run_node(main, args)
