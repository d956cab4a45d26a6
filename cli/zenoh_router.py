"""``canflock zenoh-router``: a zenoh router session (zenohd is not on the registries)."""

from __future__ import annotations

import argparse


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "zenoh-router", help="run a zenoh router for a rig (local or spread over machines)",
        description="Open a zenoh session in router mode and keep it until SIGINT/SIGTERM. "
        "Without a configuration file it listens on --listen (default tcp/127.0.0.1:7447) "
        "only and never scouts by multicast; --zenoh-config (or $ZENOH_CONFIG) takes over for "
        "multi-host rigs, TLS included.",
    )  # fmt: skip
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to (repeatable)",
    )
    p.add_argument("--zenoh-config", help="a zenoh JSON5 configuration file")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import fail_usage
    from canflock.nodes.router import run_router
    from canflock.nodes.zsession import ZenohSetupError

    listen = args.listen or ["tcp/127.0.0.1:7447"]
    config = args.zenoh_config
    where = f"the endpoints of {config}" if config and not args.listen else ", ".join(listen)
    try:
        return run_router(listen, args.connect, config, where)
    except ZenohSetupError as exc:
        return fail_usage(exc)
