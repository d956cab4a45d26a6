"""``canflock nmt COMMAND``: send one CiA 301 NMT command on a bus, as the rig's NMT master does.

The supervisor (``canflock demo``, ``canflock supervise``) starts and stops the rig itself;
this is the same frame by hand, for a rig whose nodes a user starts, or to put one motor in
pre-operational (its PDOs stop: it extrapolates, then stops safely) and start it again.
"""

from __future__ import annotations

import argparse

WORDS = {
    "start": "START",
    "stop": "STOP",
    "pre-operational": "ENTER_PRE_OPERATIONAL",
    "reset-node": "RESET_NODE",
    "reset-communication": "RESET_COMMUNICATION",
}


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import BUS_HELP

    p = sub.add_parser(
        "nmt",
        help="send an NMT command (start, stop, pre-operational, reset) on a bus",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("nmt_command", metavar="COMMAND", choices=list(WORDS), help=", ".join(WORDS))
    p.add_argument("--bus", required=True, help=BUS_HELP)
    p.add_argument(
        "--node",
        type=int,
        default=0,
        metavar="N",
        help="the node's id 1..127 (default 0: every node)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, fail_usage
    from canflock.nodes.supervisor import send_nmt
    from canflock.protocol.ids import NmtCommand
    from canflock.sim_bus.url import BusUnavailableError, BusUrlError

    if not 0 <= args.node <= 127:
        return fail_usage(UsageError(f"--node {args.node}: a node id is 0 (every node) .. 127"))
    try:
        send_nmt(args.bus, NmtCommand[WORDS[args.nmt_command]], args.node)
    except (BusUrlError, BusUnavailableError) as exc:
        return fail_usage(exc)
    return 0
