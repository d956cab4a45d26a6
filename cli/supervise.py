"""``canflock supervise``: the supervisor of ``canflock demo`` as a node of its own
(``canflock.nodes.supervise``: the loop; here: its options and what it prints)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from canflock.nodes.supervise import SILENT_PERIODS

if TYPE_CHECKING:
    from canflock.nodes.supervise import Outcome, SuperviseConfig, SuperviseProcess
    from canflock.rig.rig import Rig


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import BUS_HELP, add_presence_args, add_scenario_args

    p = sub.add_parser(
        "supervise", help="start, watch and stop a rig whose nodes run elsewhere",
        description="Join the bus, wait for the heartbeat of the leader and of every follower "
        "of the scenario, send the start command, heartbeat and watch every node while the rig "
        "runs (a status line every few seconds), and send the stop command after --duration or "
        "on SIGINT/SIGTERM. Exits 0 when every node started and kept its heartbeat, 1 when a "
        "node missed the start or went silent during the run, 2 on a bad scenario.",
    )  # fmt: skip
    add_scenario_args(p)
    p.add_argument("--bus", help=f"{BUS_HELP} (default: the scenario's bus.url)")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop the rig after S seconds (default, or 0: run until SIGINT/SIGTERM)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        metavar="S",
        help="wait at most S seconds for every node (default: the scenario's "
        "network.start_timeout_s)",
    )
    p.add_argument(
        "--silent-after",
        type=float,
        metavar="S",
        help=f"a node without a heartbeat for S seconds is reported silent (default: "
        f"{SILENT_PERIODS} heartbeat periods)",
    )
    p.add_argument(
        "--status-every",
        type=float,
        default=2.0,
        metavar="S",
        help="print a status line every S seconds (default 2)",
    )
    from canflock.nodes.buslog import ROTATE_HELP, SUFFIX_HELP

    p.add_argument(
        "--log", type=Path, help=f"write every frame of the bus to this bus log; {SUFFIX_HELP}"
    )
    p.add_argument("--log-rotate", default="off", metavar="SPEC", help=f"--log: {ROTATE_HELP}")
    add_presence_args(p)
    p.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="NAME",
        help="also wait for this node's zenoh presence before the start, e.g. bridge or "
        "recorder (repeatable; needs --connect)",
    )
    p.set_defaults(func=_run)


def _options(args: argparse.Namespace) -> tuple[Rig, SuperviseConfig, SuperviseProcess]:
    """The rig, the loop's configuration and the process's bus and zenoh, or UsageError."""
    from canflock.cli.common import (
        UsageError,
        bus_log_rotation,
        check_bus_log,
        check_bus_url,
        load_rig,
    )
    from canflock.nodes.supervise import SuperviseConfig, SuperviseProcess
    from canflock.protocol import ids

    rig = load_rig(args)
    url = args.bus or rig.bus.url
    check_bus_url(url)
    if args.log is not None:
        check_bus_log(args.log)
    rotate = bus_log_rotation(args.log_rotate)
    for key in ("duration", "start_timeout", "silent_after", "status_every"):
        value = getattr(args, key)
        if value is not None and not (value >= 0 if key == "duration" else value > 0):
            flag = "--" + key.replace("_", "-")
            raise UsageError(f"{flag}: must be {'>= 0' if key == 'duration' else '> 0'}")
    if args.wait_for and not (args.connect or args.zenoh_config):
        raise UsageError("--wait-for needs --connect ENDPOINT (or --zenoh-config)")
    nodes = {ids.LEADER_NODE: "leader"} | {i: f"motor-{i}" for i in range(1, rig.scenario.n + 1)}
    heartbeat_s = rig.network.heartbeat_ms / 1000
    config = SuperviseConfig(
        nodes=nodes,
        start_timeout_s=args.start_timeout or rig.network.start_timeout_s,
        duration_s=args.duration or None,
        silent_s=args.silent_after or SILENT_PERIODS * heartbeat_s,
        status_every_s=args.status_every,
    )
    where = SuperviseProcess(
        url, args.log, args.rig, tuple(args.connect), args.zenoh_config, tuple(args.wait_for),
        rotate,
    )  # fmt: skip
    return rig, config, where


def _say(line: str) -> None:
    """A progress or status line of the supervisor (the log: ``canflock supervise: ...``)."""
    logging.getLogger("canflock.cli.supervise").info("%s", line)


def _warn(line: str) -> None:
    logging.getLogger("canflock.cli.supervise").warning("%s", line)


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, fail_usage
    from canflock.nodes.supervise import run_supervise

    try:
        rig, config, where = _options(args)
        names = ", ".join(config.nodes.values())
        _say(f"{rig.scenario.name} on {where.url}: waiting for {names}")
        out = run_supervise(rig, config, where, _say)
    except UsageError as exc:
        return fail_usage(exc)
    if out is None:  # interrupted while joining
        return 1
    _report(out, config.start_timeout_s)
    return out.exit_code


def _report(out: Outcome, start_timeout_s: float) -> None:
    missing = ", ".join(out.missed_start) or "-"
    if out.interrupted:
        _warn(f"interrupted before the start (not up yet: {missing}); STOP sent")
        return
    if not out.started:
        _warn(f"missed the start (no heartbeat within {start_timeout_s:g} s): {missing}; STOP sent")
        return
    if out.gaps:
        gaps = ", ".join(f"{name} {age:.2f} s" for name, age in out.gaps.items())
        _say(f"longest heartbeat gap: {gaps}")
    for name, age in out.silent.items():
        _warn(f"{name} went silent during the run (longest gap {age:.1f} s without a heartbeat)")
    if out.not_stopped:
        _warn(f"still beating after STOP: {', '.join(out.not_stopped)}")
    verdict = "FAILED: a node went silent" if out.silent else "ok"
    (_warn if out.silent else _say)(f"ran {out.ran_s:.1f} s, STOP sent: {verdict}")
