"""``canflock gateway``: a local CAN bus joined to zenoh, both directions."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import BUS_HELP, add_optional_scenario_arg, add_zenoh_args

    p = sub.add_parser(
        "gateway", help="join a CAN bus to zenoh (frames both ways, between segments)",
        description="Publish the frames of --bus on canflock/<rig>/can/<segment>/frames and send "
        "to the bus every frame published by another segment (never its own: no echo). "
        "Guarantee by default: zenoh reliable with congestion control BLOCK, so on a live link "
        "no frame is lost and one gateway's frames arrive in order (the gateway waits when "
        "zenoh's queue is full); on link loss the frames in flight are lost, and the receiver "
        "counts the gap in the payload's sequence (the motors' E2E counters detect it too). "
        "Statistics every second on canflock/<rig>/gateway/<segment>/stats; liveliness token "
        "canflock/<rig>/nodes/gateway-<segment>. Payload layout: canflock.nodes.gateway. "
        "Stops on SIGINT or SIGTERM.",
    )  # fmt: skip
    add_optional_scenario_arg(p, "scenario or preset whose bus settings apply (default set-a)")
    p.add_argument("--bus", required=True, help=f"the segment's {BUS_HELP}")
    p.add_argument("--segment", help="segment name in the keys (default: the bus's channel)")
    p.add_argument(
        "--to-zenoh", metavar="FILTER",
        help="identifiers forwarded bus -> zenoh: ID, LO-HI or ID/MASK in hex, comma separated "
        "(e.g. 0x1C0,0x180-0x18F,0x700/0x780; default all); also the bus's acceptance filter",
    )  # fmt: skip
    p.add_argument(
        "--from-zenoh", metavar="FILTER",
        help="identifiers forwarded zenoh -> bus (same syntax; default all)",
    )  # fmt: skip
    p.add_argument(
        "--batch-us", type=float, default=0.0,
        help="collect frames up to this many microseconds per put (default 0: one put a frame)",
    )  # fmt: skip
    p.add_argument("--batch-max", type=int, default=64, help="frames per put at most (default 64)")
    p.add_argument(
        "--reliable", dest="best_effort", action="store_false",
        help="zenoh reliable (the default): no loss on a live link, in order per gateway",
    )  # fmt: skip
    p.add_argument(
        "--best-effort", action="store_true",
        help="zenoh best-effort instead of reliable (loss possible even on a live link)",
    )  # fmt: skip
    p.add_argument(
        "--drop", action="store_true",
        help="congestion control DROP instead of BLOCK: never wait, drop when zenoh's "
        "queue is full",
    )  # fmt: skip
    p.add_argument(
        "--express", action="store_true",
        help="zenoh express (no batching in the transport) and real-time priority",
    )  # fmt: skip
    p.add_argument("--out", type=Path, help="write the gateway's statistics to this folder")
    add_zenoh_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import run_node
    from canflock.nodes.gateway import main

    return run_node(main, args)
