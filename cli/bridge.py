"""``canflock bridge``: the bus as synchronization state over zenoh."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import BUS_HELP, add_scenario_args, add_zenoh_args

    p = sub.add_parser(
        "bridge", help="stream D, E, sync errors and bus statistics over zenoh",
        description="Listen to every frame of the bus, and at --rate compute the position "
        "matrix D (eq. 4), E = (A o D) 1 (eq. 5) for the scenario's topology, the sync and "
        "tracking errors, the running J and bus statistics, and publish them under "
        "canflock/<rig>/ (layouts in canflock.protocol.telemetry). Answers canflock/<rig>/config "
        "with the scenario. Stops on SIGINT or SIGTERM.",
    )  # fmt: skip
    add_scenario_args(p)
    p.add_argument("--bus", help=f"{BUS_HELP} (default: the scenario's bus.url)")
    p.add_argument("--rate", type=float, default=100.0, help="output rate in Hz (default 100)")
    p.add_argument("--out", type=Path, help="write the bridge's statistics to this folder")
    add_zenoh_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import run_node
    from canflock.nodes.bridge import main

    return run_node(main, args)
