"""``canflock demo``: the multi-process demo (the README's main command)."""

from __future__ import annotations

import argparse
import datetime
import math
import sys
from pathlib import Path
from typing import Any


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import BUS_HELP
    from canflock.cli.options import deprecated_alias

    p = sub.add_parser(
        "demo", help="run the whole rig: bus, leader and every motor as separate processes",
        description="Start the simulated CAN bus (or use --bus socketcan:vcan0), the leader and "
        "one process per motor, and a zenoh router, the bridge (synchronization state over "
        "zenoh) and the rerun recorder; wait for every heartbeat, start the reference, run for the "
        "scenario's duration (or --duration, or until Ctrl-C), stop everything cleanly and "
        "leave in the run folder: the candump log of the whole bus, each node's statistics and "
        "samples, and a summary (J and convergence against the lockstep simulator, reference "
        "latency per follower, loop lateness, frames lost or rejected, bus load), demo.rrd and "
        "its screenshot demo.png. Exits "
        "non-zero if a node died or missed the start.",
    )  # fmt: skip
    p.add_argument(
        "scenario",
        nargs="?",
        default="set-a",
        metavar="SCENARIO",
        help="scenario file or preset (default: set-a, Experiment 2 with set A)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key (repeatable), e.g. --set controller.k2=30",
    )
    p.add_argument(
        "--bus", help=f"use this bus instead of a simulated one (e.g. socketcan:vcan0): {BUS_HELP}"
    )
    p.add_argument(
        "--duration",
        type=duration_arg,
        metavar="S|forever",
        help="run this many seconds, or forever: until Ctrl-C or SIGTERM, which stop it as "
        "cleanly as the end of a duration (default: the scenario's duration_s)",
    )
    p.add_argument("--followers", type=int, metavar="N", help="scale the rig to N followers")
    deprecated_alias(p, "--motors", "followers")
    _add_run_folder_args(p)
    p.add_argument(
        "--view",
        nargs="?",
        const="spawn",
        metavar="URL",
        help="show the run live in rerun: a viewer started on 127.0.0.1 (needs a display), or "
        "the running viewer at URL, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    p.add_argument(
        "--no-zenoh",
        action="store_true",
        help="no bridge and no recorder (no demo.rrd): only the CAN rig",
    )
    p.add_argument(
        "--no-screenshot",
        action="store_true",
        help="keep demo.rrd but draw no demo.png (a few seconds of CPU after the run)",
    )
    p.add_argument(
        "--launch",
        choices=("fork", "exec"),
        default="fork",
        help="how the processes start: fork (default) from a fork server that imported the "
        "nodes' modules and kernels once (a node starts in ~0.1 s of CPU), or exec, each a new "
        "interpreter (1-2 s of CPU each); the same processes, logs and signals either way",
    )
    p.set_defaults(func=_run)


def _add_run_folder_args(p: argparse.ArgumentParser) -> None:
    """--out and how the run folder's files are written: the bus log, the samples' parts."""
    from canflock.cli.common import positive_int
    from canflock.nodes.buslog import DEFAULT_BUS_LOG, ROTATE_HELP, SUFFIX_HELP
    from canflock.nodes.retention import STRIDE
    from canflock.nodes.samples import PART_ROWS

    p.add_argument("--out", type=Path, help="run folder (default: runs/demo-<timestamp>)")
    p.add_argument(
        "--bus-log-format",
        default=DEFAULT_BUS_LOG.lstrip("."),
        metavar="SUFFIX",
        help="write the run folder's bus log as bus.SUFFIX (default log.gz, candump "
        f"gzip-compressed: can.LogReader and zcat read it): {SUFFIX_HELP}",
    )
    p.add_argument(
        "--bus-log-rotate",
        default="auto",
        metavar="SPEC",
        help="the bus log in segments bus-NNNN.SUFFIX, and the recording in parts "
        "demo-NNNN.rrd as often by time (default auto: every 5 min of bus time for a run "
        "longer than --keep-full or --duration forever; with --keep-full all, every hour for "
        f"a run longer than an hour; else one file; 'off': one file): {ROTATE_HELP}",
    )
    p.add_argument(
        "--keep-full",
        default="15min",
        metavar="SPAN",
        help="keep the newest SPAN of the run whole (every tick, frame and recorded sample) "
        "and thin what is older to one in --thin: the nodes' sample parts, the bus log's "
        "closed segments (periodic frames only; NMT, EMCY, SDO and heartbeats stay whole) "
        "and the recording's finished parts, so that a day fills under 4 GB, not 26; the "
        "summary still reads every tick as the run goes on. A run no longer than SPAN is "
        "never thinned. SPAN: 15min (default), 1h, 900s; 'all': keep everything whole. A "
        "thinned run rotates its bus log and recording every 5 min; retention.json says "
        "what was thinned",
    )
    p.add_argument(
        "--thin",
        type=positive_int,
        default=STRIDE,
        metavar="N",
        help=f"keep one row or frame in N of what is older than --keep-full (default {STRIDE}: "
        "100 Hz of a 1 kHz rig; 1: keep everything)",
    )
    p.add_argument(
        "--part-rows",
        type=positive_int,
        default=PART_ROWS,
        metavar="N",
        help="each node streams its samples to nodes/<name>/part-NNNNNN.npz every N rows, so "
        f"its memory stays bounded for any duration (default {PART_ROWS}: 16 s at 1 kHz)",
    )


def _check_view(args: argparse.Namespace) -> None:
    """UsageError for a --view that cannot work, before anything starts."""
    from canflock.cli.common import UsageError
    from canflock.recording.viewer import ViewerError, check_display, check_viewer_url

    if args.no_zenoh:
        raise UsageError("--view needs the bridge and the recorder: drop --no-zenoh")
    try:
        check_display() if args.view == "spawn" else check_viewer_url(args.view)
    except ViewerError as exc:
        why = str(exc).replace("--connect-viewer URL", "--view URL")
        raise UsageError(f"--view: {why}") from None


def _run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from canflock.cli.common import (
        UsageError,
        check_bus_url,
        check_output_dir,
        check_plugins,
        fail_usage,
    )
    from canflock.cli.extras import require
    from canflock.rig import scenario_file

    console = Console(stderr=True)
    try:
        label, data = scenario_file.load_raw(args.scenario)
        if args.overrides:
            data = scenario_file.apply_overrides(data, args.overrides)
        if args.followers is not None:
            data = scenario_file.scale_followers(data, args.followers)
        forever = args.duration == math.inf
        if args.duration is not None and not forever:
            data.setdefault("scenario", {})["duration_s"] = float(args.duration)
        rig = scenario_file.rig_from_dict(data, label)
        check_plugins(rig)
        if rig.network.gateway_hop and (args.no_zenoh or args.bus is not None):
            raise UsageError(
                "network.gateway_hop: the followers' segment is joined over zenoh by gateways "
                "on the simulated bus: drop --no-zenoh and --bus"
            )
        if not args.no_zenoh:  # the bridge and the recorder
            require("demo", "zenoh", "rerun", instead="or only the CAN rig: --no-zenoh")
        if args.view is not None:
            _check_view(args)
        if args.bus is not None:
            check_bus_url(args.bus)
        bus_log, bus_log_rotate, retention = _outputs(args)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        run = args.out or Path("runs") / f"demo-{stamp}"
        check_output_dir(run, "--out")
    except scenario_file.ScenarioFileError as exc:
        return fail_usage(UsageError(str(exc)))
    except (UsageError, ValueError) as exc:
        return fail_usage(UsageError(str(exc)))
    # the rig's modules only now: a wrong option is answered without loading them (~1 s)
    from canflock.nodes.demo import run_demo
    from canflock.nodes.stop import Stop

    try:
        run.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return fail_usage(UsageError(f"--out {run}: cannot be created: {exc.strerror or exc}"))
    stop = Stop().install()
    length = "until Ctrl-C or SIGTERM" if forever else f"{rig.scenario.duration_s:g} s"
    console.print(
        f"canflock demo: {rig.scenario.name}, {rig.scenario.n} followers, {length}, "
        f"run folder {run}"
    )
    with console.status("starting") as live:
        result = run_demo(
            rig, data, run, args.bus, math.inf if forever else None, status=live.update,
            stop_flag=stop, zenoh=not args.no_zenoh, view=args.view,
            screenshot=not args.no_screenshot, launch=args.launch, bus_log=bus_log,
            part_rows=args.part_rows, bus_log_rotate=bus_log_rotate, retention=retention,
        )  # fmt: skip
    _print_summary(console, result)
    return result.exit_code


def _outputs(args: argparse.Namespace) -> tuple[str, Any, Any]:
    """The bus log's suffix and rotation (None: auto), and the retention; UsageError."""
    from canflock.cli.common import UsageError, bus_log_rotation
    from canflock.nodes.buslog import BusLogError, log_format
    from canflock.nodes.retention import Retention, parse_keep_full

    bus_log = "." + args.bus_log_format.lstrip(".")
    try:
        log_format(f"bus{bus_log}")
    except BusLogError as exc:
        raise UsageError(f"--bus-log-format: {exc}") from None
    rotate = (
        None
        if args.bus_log_rotate == "auto"
        else bus_log_rotation(args.bus_log_rotate, "--bus-log-rotate")
    )
    try:
        retention = Retention(parse_keep_full(args.keep_full), args.thin)
    except ValueError as exc:
        raise UsageError(f"--keep-full: {exc}") from None
    return bus_log, rotate, retention


def duration_arg(text: str) -> float:
    """--duration: seconds > 0, or ``forever`` (inf)."""
    if text.strip().lower() in ("forever", "inf", "infinity"):
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a number of seconds or 'forever': {text!r}"
        ) from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be > 0 s or 'forever' (got {text})")
    return value


def _not_finite_lines(nodes: dict[str, Any]) -> list[str]:
    """One line per node whose law or plant gave NaN or inf (it stopped for the run)."""
    out = []
    for name, st in nodes.items():
        if st and st.get("law_not_finite"):
            out.append(
                f"{name}: its control law gave NaN or inf ({st['law_not_finite']} time(s)); "
                "it went to its safe stop and stayed there (EMCY 0x6200)"
            )
        if st and st.get("plant_not_finite"):
            out.append(
                f"{name}: its plant's state turned NaN or inf; it went to its safe stop and "
                "stayed there, at the plant's last finite state (EMCY 0x6200)"
            )
    return out


def _print_summary(console: object, result: object) -> None:
    from rich.console import Console
    from rich.table import Table

    from canflock.nodes.demo import DemoResult

    assert isinstance(console, Console) and isinstance(result, DemoResult)
    if result.missed_start:
        console.print(
            f"[red]missed the start: {', '.join(result.missed_start)}[/red] "
            f"(see {result.run / 'logs'})"
        )
    for name, why in result.dead.items():
        console.print(f"[red]{name} died: {why}[/red]")
    for warning in result.warnings:
        console.print(f"[yellow]warning: {warning}[/yellow]")
    s = result.summary
    if not s:
        return
    m = s.get("metrics")
    if m:
        d, lk = m["demo"], m["lockstep"]
        console.print(
            f"J ({d['sync_reading']}, {d['horizon_s']:.2f} s): demo {_num(d['J'], '.5f')}, "
            f"lockstep {_num(lk['J'], '.5f')}, ratio {_num(m['J_ratio'], '.3f')}"
        )
    table = Table(title="per node")
    for col in (
        "node",
        "status",
        "loop p99 (us)",
        "overruns",
        "ref latency p50/p99/max (us)",
        "frames rx",
        "rejected",
        "lost",
    ):
        table.add_column(col)
    for name, st in s["nodes"].items():
        if not st:
            table.add_row(name, "no statistics (died?)", "", "", "", "", "", "")
            continue
        loop = st.get("loop") or {}
        lat = s["latency_s"].get(name, {}).get("reference", {})
        lat_txt = (
            f"{lat['p50'] * 1e6:.0f}/{lat['p99'] * 1e6:.0f}/{lat['max'] * 1e6:.0f}"
            if lat.get("p50") is not None
            else "-"
        )
        fr = st["frames"]
        p99 = loop.get("lateness_p99_s")
        table.add_row(
            name,
            str(st.get("final_status", "")),
            f"{p99 * 1e6:.0f}" if p99 is not None else "-",
            str(loop.get("overruns", "-")),
            lat_txt,
            str(fr["received"]),
            str(sum(fr["rejected"].values())),
            str(fr["lost"]),
        )
    console.print(table)
    for line in _not_finite_lines(s["nodes"]):
        console.print(f"[red]{line}[/red]")
    bus = s.get("bus")
    if bus:
        console.print(
            f"bus: {bus['frames']} frames, load {100 * bus['load']:.1f} %, "
            f"{bus['error_frames']} error frames, {bus['lost_frames']} lost"
        )
    kept = s.get("retention")
    if kept:
        console.print(_retention_line(kept))
    console.print(f"run folder: {result.run} ({_run_files(result)})")
    print("", file=sys.stderr)


def _retention_line(kept: dict[str, Any]) -> str:
    """What the retention thinned, in one line."""
    done = []
    for kind in ("samples", "bus_log", "recording"):
        k = kept[kind]
        if k["files"]:
            mb = f"{k['bytes_before'] / 1e6:.0f} -> {k['bytes_after'] / 1e6:.0f} MB"
            done.append(f"{kind.replace('_', ' ')} {k['files']} files {mb}")
        if k["failed"]:
            done.append(f"{kind.replace('_', ' ')} {k['failed']} not thinned")
    return f"retention: {kept['kept']}: " + ("; ".join(done) or "nothing old enough yet")


def _run_files(result: Any) -> str:
    """What the run folder holds, for the last line: the bus log (its segments), nodes/,
    summary.json, the recording (its parts) and its picture."""
    from canflock.nodes.buslog import bus_log_files
    from canflock.recording.parts import of_stem

    def span(names: list[str]) -> str:
        return names[0] if len(names) == 1 else f"{names[0]} .. {names[-1]}"

    run = result.run
    out = [span([p.name for p in bus_log_files(run)] or ["bus.log"]), "nodes/", "summary.json"]
    rrd = [p.name for p in of_stem(run / "demo.rrd")] or ["demo.rrd"]
    if (run / rrd[0]).exists():
        out.append(span(rrd))
    if (run / "demo.png").exists():
        picture = result.picture and "matplotlib" in result.picture  # no viewer could render
        out.append(f"demo.png {result.picture}" if picture else "demo.png")
    return ", ".join(out)


def _num(x: float | None, spec: str) -> str:
    """x formatted, or n/a (J has no sync error to sum for a single follower in reading stop)."""
    return "n/a" if x is None else format(x, spec)
