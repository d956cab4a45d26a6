"""``canflock bus``: serve a simulated CAN segment, read its statistics, analyze a frame set."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "bus",
        help="the simulated CAN segment: serve, stats, analyze",
        description="Serve a simulated CAN segment (simbus) that nodes in other "
        "processes join, query it, or bound every frame's response time.",
    )
    from canflock.cli.common import add_optional_scenario_arg, add_scenario_args

    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    serve = verbs.add_parser(
        "serve",
        help="run a simulated CAN segment (the broker) until Ctrl-C",
        description="Run the broker of a simulated CAN segment: nodes join it as "
        "simbus:<name> (python-can interface 'simbus'). Bit timing, arbitration and faults come "
        "from a scenario's [bus] table (SCENARIO) and the options below, which override it. "
        "Stops cleanly on SIGINT/SIGTERM, after writing the log and the statistics.",
    )
    serve.add_argument(
        "name",
        nargs="?",
        default="canflock",
        metavar="NAME",
        help="segment name (socket in the run directory) or an absolute socket path",
    )
    add_optional_scenario_arg(serve, "take the [bus] table of this scenario file or preset")
    serve.add_argument("--bitrate", type=int, help="nominal bit rate in bit/s (default 1000000)")
    serve.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit rate in bit/s")
    serve.add_argument("--stuffing", choices=("worst", "exact", "none"), help="bit stuffing model")
    serve.add_argument("--loss", type=float, help="probability a frame is lost")
    serve.add_argument("--error-rate", type=float, help="probability of an error frame per attempt")
    serve.add_argument("--delay-us", type=float, help="fixed added delivery delay in microseconds")
    serve.add_argument("--seed", type=int, help="seed of the fault model")
    from canflock.nodes.buslog import ROTATE_HELP, SUFFIX_HELP

    serve.add_argument("--log", type=Path, help=f"write every frame to this bus log; {SUFFIX_HELP}")
    serve.add_argument("--log-rotate", default="off", metavar="SPEC", help=f"--log: {ROTATE_HELP}")
    serve.add_argument("--stats-out", type=Path, help="write the final statistics (JSON) here")
    serve.add_argument("--duration", type=float, help="stop after this many seconds")
    serve.set_defaults(func=_serve)

    stats = verbs.add_parser("stats", help="print the statistics of a running segment")
    stats.add_argument(
        "name", nargs="?", default="canflock", metavar="NAME", help="segment name or socket path"
    )
    stats.add_argument("--json", action="store_true", help="print JSON")
    stats.set_defaults(func=_stats)

    analyze = verbs.add_parser(
        "analyze",
        help="worst-case response time of every frame of a scenario",
        description="Build the scenario's frame set (reference, states, heartbeats at their "
        "rates) and bound each frame's worst-case response time (Davis, Burns, Bril, Lukkien "
        "2007) at the scenario's bit rate.",
    )
    add_scenario_args(analyze)
    analyze.add_argument("--bitrate", type=int, help="override the bus bit rate (bit/s)")
    analyze.add_argument("--json", action="store_true", help="print JSON")
    analyze.set_defaults(func=_analyze)


#: the option of ``bus serve`` behind each key a BusConfigError names
OPTION_OF = {"data_bitrate": "data-bitrate", "error_rate": "error-rate"}


def _bus_config(args: argparse.Namespace) -> Any:
    """The scenario's (or the default) bus with the options applied, or UsageError."""
    from canflock.cli.common import UsageError
    from canflock.sim_bus.config import BusConfigError

    try:
        return _apply_options(args)
    except BusConfigError as exc:
        raise UsageError(f"--{OPTION_OF.get(exc.key, exc.key)}: {exc.reason}") from None


def _apply_options(args: argparse.Namespace) -> Any:
    import dataclasses

    from canflock.cli.common import load_rig_or_default
    from canflock.sim_bus.config import BusConfig, Delay

    cfg = load_rig_or_default(args.scenario).bus if args.scenario else BusConfig()
    changes: dict[str, Any] = {}
    for key in ("bitrate", "data_bitrate", "stuffing"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    faults: dict[str, Any] = {}
    if args.loss is not None:
        faults["loss"] = args.loss
    if args.error_rate is not None:
        faults["error_rate"] = args.error_rate
    if args.seed is not None:
        faults["seed"] = args.seed
    if args.delay_us is not None:
        faults["delay"] = Delay(kind="fixed", value_s=args.delay_us * 1e-6)
    if faults:
        changes["faults"] = dataclasses.replace(cfg.faults, **faults)
    return dataclasses.replace(cfg, **changes) if changes else cfg


def _serve(args: argparse.Namespace) -> int:
    from canflock.cli.common import (
        UsageError,
        bus_log_rotation,
        check_bus_log,
        check_output_file,
        fail_usage,
    )
    from canflock.nodes.broker import BrokerConfig, serve
    from canflock.sim_bus.url import BusUrlError, simbus_socket_path

    try:
        if args.duration is not None and not args.duration > 0:
            raise UsageError(f"--duration: must be > 0 (got {args.duration})")
        if args.delay_us is not None and not args.delay_us >= 0:
            raise UsageError(f"--delay-us: must be >= 0 (got {args.delay_us})")
        if args.log is not None:
            check_bus_log(args.log)
        rotate = bus_log_rotation(args.log_rotate)
        if args.stats_out is not None:
            check_output_file(args.stats_out, "--stats-out")
        cfg = BrokerConfig(
            args.name, simbus_socket_path(args.name), _bus_config(args), args.log,
            args.stats_out, args.duration, rotate,
        )  # fmt: skip
        return serve(cfg)
    except (UsageError, BusUrlError) as exc:
        return fail_usage(exc)


def _stats(args: argparse.Namespace) -> int:
    import can

    from canflock.sim_bus.client import SimBus
    from canflock.sim_bus.url import BusUrlError, simbus_socket_path

    try:
        simbus_socket_path(args.name)  # a bad name before SimBus half-opens
        bus = SimBus(channel=args.name, name="canflock-bus-stats", connect_timeout=0.5)
    except (can.CanInitializationError, BusUrlError) as exc:
        print(f"canflock: {exc}", file=sys.stderr)
        return 2
    try:
        reply = bus.control({"op": "stats"})
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps(reply, indent=1, default=str))
        return 0
    b = reply["bus"]
    print(
        f"simbus:{args.name}: {b['frames']} frames in {b['elapsed_s']:.1f} s, load "
        f"{100 * b['load']:.1f} % of {b['bitrate']} bit/s, {b['error_frames']} error frames, "
        f"{b['lost_frames']} lost, queueing p99 {_us(b['queueing_s']['p99'])}"
    )
    for name, n in b["nodes"].items():
        print(
            f"  {name:28s} {n['state']:14s} tx {n['tx_frames']:8d} rx {n['rx_frames']:8d} "
            f"TEC {n['tec']:3d} REC {n['rec']:3d} overflow {n['tx_overflow']}"
        )
    return 0


def _us(x: float | None) -> str:
    return "-" if x is None else f"{x * 1e6:.0f} us"


def _analyze(args: argparse.Namespace) -> int:
    import dataclasses

    from canflock.cli.common import UsageError, fail_usage, load_rig
    from canflock.sim_bus.analysis import analyze
    from canflock.sim_bus.config import BusConfigError

    try:
        rig = load_rig(args)
        bus = (
            rig.bus if args.bitrate is None else dataclasses.replace(rig.bus, bitrate=args.bitrate)
        )
    except UsageError as exc:
        return fail_usage(exc)
    except BusConfigError as exc:
        return fail_usage(UsageError(f"--bitrate: {exc.reason}"))
    result = analyze(
        rig.frame_set(),
        bus.bitrate,
        data_bitrate=bus.data_bitrate,
        stuffing="worst" if bus.stuffing == "exact" else bus.stuffing,
    )
    if args.json:
        print(
            json.dumps(
                {
                    "bitrate": bus.bitrate,
                    "utilization": result.utilization,
                    "schedulable": result.schedulable,
                    "frames": [
                        {
                            "name": f.spec.name,
                            "id": f.spec.arbitration_id,
                            "period_s": f.spec.period_s,
                            "C_s": f.C_s,
                            "R_s": f.R_s if math.isfinite(f.R_s) else None,
                            "schedulable": f.schedulable,
                        }
                        for f in result.frames
                    ],
                },
                indent=1,
            )
        )
        return 0
    print(
        f"{rig.scenario.name}: {len(result.frames)} frames at {bus.bitrate} bit/s, "
        f"utilization {100 * result.utilization:.1f} %"
        f"{'' if result.schedulable else '  NOT SCHEDULABLE'}"
    )
    print(f"  {'frame':22s} {'id':>6s} {'period':>10s} {'C':>9s} {'bound R':>10s}")
    for f in result.frames:
        r = f"{f.R_s * 1e6:8.0f}us" if math.isfinite(f.R_s) else "     inf"
        print(
            f"  {f.spec.name:22s} 0x{f.spec.arbitration_id:03X} {f.spec.period_s * 1e3:8.2f}ms "
            f"{f.C_s * 1e6:7.0f}us {r}{'' if f.schedulable else '  misses deadline'}"
        )
    return 0
