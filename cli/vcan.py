"""``canflock vcan``: create, remove or inspect a virtual SocketCAN interface (vcan)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from canflock.sim_bus.vcan import VcanResult

DESCRIPTION = """\
Manage a virtual SocketCAN interface, so that nodes can use the bus URL socketcan:NAME.
`up` loads the vcan module, creates NAME and sets it up (already up: nothing to do);
`down` removes it (vcan interfaces only); `status` says whether this kernel has SocketCAN
and whether NAME exists. up and down need root and a kernel with CAN and vcan support;
without them use the simulated bus (simbus:<name>) or the VM runner (`canflock vcan-vm`).
Exit codes: 0 done, 1 a command failed, 2 missing privileges, tools or kernel support."""


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "vcan",
        help="create, remove or inspect a virtual SocketCAN interface",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb, text, func in (
        ("up", "create NAME as a vcan and set it up (needs root; idempotent)", _up),
        ("down", "remove the vcan NAME (needs root)", _down),
        ("status", "say whether SocketCAN is available and whether NAME exists", _status),
    ):
        v = verbs.add_parser(verb, help=text, description=text[0].upper() + text[1:] + ".")
        v.add_argument("name", nargs="?", default="vcan0", metavar="NAME", help="default: vcan0")
        v.set_defaults(func=func)
        if verb == "status":
            v.add_argument("--json", action="store_true", help="print the status as JSON")


def _up(args: argparse.Namespace) -> int:
    from canflock.sim_bus.vcan import vcan_up

    return _change(vcan_up, args.name)


def _down(args: argparse.Namespace) -> int:
    from canflock.sim_bus.vcan import vcan_down

    return _change(vcan_down, args.name)


def _change(action: Callable[[str], VcanResult], name: str) -> int:
    from canflock.sim_bus.vcan import VcanError, VcanPrerequisiteError

    try:
        result = action(name)
    except VcanPrerequisiteError as exc:
        print(f"canflock: {exc}", file=sys.stderr)
        return 2
    except VcanError as exc:
        print(f"canflock: {exc}", file=sys.stderr)
        return 1
    print(result.message)
    return 0


def _status(args: argparse.Namespace) -> int:
    from canflock.sim_bus.vcan import (
        VcanPrerequisiteError,
        check_ifname,
        interface_exists,
        interface_is_up,
        socketcan_problem,
    )

    try:
        name = check_ifname(args.name)
    except VcanPrerequisiteError as exc:
        print(f"canflock: {exc}", file=sys.stderr)
        return 2
    problem = socketcan_problem()
    exists = interface_exists(name)
    up = interface_is_up(name)
    if args.json:
        status = {
            "socketcan": problem is None,
            "socketcan_problem": problem,
            "interface": name,
            "exists": exists,
            "up": up,
        }
        print(json.dumps(status))
        return 0
    if problem is None:
        print("SocketCAN: available in this kernel")
    else:
        print(f"SocketCAN: not available in this kernel ({problem})")
    if not exists:
        print(f"{name}: does not exist")
    else:
        print(f"{name}: exists, {'up' if up else 'down'}")
    if problem is not None:
        print("hint: use simbus:<name> (the simulated bus), or `canflock vcan-vm` (a VM with vcan)")
    elif not up:
        print(f"hint: run `sudo canflock vcan up {name}`, then use socketcan:{name}")
    return 0
