"""``canflock zenoh-router``: a zenoh router session (zenohd is not on the registries)."""

from __future__ import annotations

import argparse
import signal
import sys
import time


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
    from canflock.cli.common import UsageError, fail_usage
    from canflock.nodes.zsession import ZenohSetupError, open_session

    listen = args.listen or ["tcp/127.0.0.1:7447"]
    try:
        session = open_session("router", args.connect, listen, args.zenoh_config)
    except ZenohSetupError as exc:
        return fail_usage(UsageError(str(exc)))
    config = args.zenoh_config
    where = f"the endpoints of {config}" if config and not args.listen else ", ".join(listen)
    stopping = {"flag": False}

    def on_signal(signum: int, _frame: object) -> None:
        stopping["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(
        f"canflock zenoh-router: listening on {where} (zid {session.zid()})",
        file=sys.stderr,
        flush=True,
    )
    try:
        while not stopping["flag"]:
            time.sleep(0.1)
    finally:
        session.close()
    return 0
