"""Helpers shared by subcommands: loading a scenario with clear errors, progress bars."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from canflock.nodes.errors import SetupError, fail
from canflock.nodes.samples import PART_ROWS

if TYPE_CHECKING:
    from canflock.control.scenario import Scenario
    from canflock.nodes.buslog import Rotation
    from canflock.rig.rig import Rig


#: wrong input from the user: printed as one line, exit code 2 (the processes' SetupError)
UsageError = SetupError

#: the --bus help of every command: the grammar of canflock.sim_bus.url
BUS_HELP = (
    "bus URL <interface>:<channel>[?key=value&...]: socketcan:<ifname>, simbus:<name>, "
    "virtual:<name> or any python-can interface with its channel and keyword arguments, e.g. "
    "slcan:/dev/ttyACM0?bitrate=500000, pcan:PCAN_USBBUS1?bitrate=1000000, serial:loop://, "
    "socketcand:can0?host=127.0.0.1&port=29536; write ? # %% in a channel as %%3F %%23 %%25; "
    "config=1 also reads python-can's config files and CAN_* variables (off by default)"
)


def add_scenario_args(parser: argparse.ArgumentParser) -> None:
    """The scenario positional argument and --set overrides."""
    from canflock.rig import presets

    names = ", ".join(presets.names())
    parser.add_argument(
        "scenario", metavar="SCENARIO", help=f"a scenario TOML file or a preset name ({names})"
    )
    add_overrides(parser)


def add_overrides(parser: argparse.ArgumentParser) -> None:
    """--set KEY=VALUE overrides of the scenario (repeatable)."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one scenario key, TOML syntax (repeatable), e.g. --set controller.k2=30",
    )


def add_optional_scenario_arg(p: argparse.ArgumentParser, help: str) -> None:
    """An optional SCENARIO positional (its old spelling --scenario kept as an alias)."""
    from canflock.cli.options import KeepGiven, deprecated_alias

    p.add_argument("scenario", nargs="?", action=KeepGiven, metavar="SCENARIO", help=help)
    deprecated_alias(p, "--scenario", "scenario")


def add_presence_args(p: argparse.ArgumentParser) -> None:
    """--rig, --connect and --zenoh-config of a node process (presence is off without
    --connect or --zenoh-config)."""
    from canflock.cli.options import deprecated_alias

    p.add_argument("--rig", default="canflock", help="rig name (zenoh keys canflock/<rig>/...)")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="announce this node on zenoh through this router, e.g. tcp/127.0.0.1:7447 "
        "(repeatable)",
    )
    deprecated_alias(p, "--zenoh", "connect")
    p.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 configuration file")


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    """--rig, --connect, --listen, --zenoh-config (shared by the zenoh commands)."""
    p.add_argument("--rig", default="canflock", help="rig name: keys live under canflock/<rig>/")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (tcp/127.0.0.1:<port> only, unless a "
        "configuration file says otherwise)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a zenoh JSON5 configuration file (or $ZENOH_CONFIG); "
        "it replaces canflock's safe defaults",
    )


def add_node_args(p: argparse.ArgumentParser) -> None:
    """Arguments every CAN node process takes (leader, motor)."""
    add_scenario_args(p)
    p.add_argument("--bus", help=f"{BUS_HELP} (default: the scenario's bus.url)")
    p.add_argument("--out", type=Path, help="write statistics and samples to this folder")
    p.add_argument(
        "--part-rows",
        type=positive_int,
        default=PART_ROWS,
        metavar="N",
        help="with --out: the samples go to <out>/<name>/part-NNNNNN.npz every N rows, so the "
        f"node's memory stays bounded (default {PART_ROWS}, 16 s at 1 kHz)",
    )
    add_presence_args(p)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (got {value})")
    return value


def load_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario named by the arguments, or UsageError with the file, key and reason.

    The whole file is checked ([bus], [network] and [leader] too), as every command does."""
    return load_rig(args).scenario


def fail_usage(exc: BaseException) -> int:
    """Print a usage error and return exit code 2."""
    return fail(exc)


def check_output_dir(path: Path, option: str) -> None:
    """UsageError unless ``path`` is a folder or can be created as one; creates nothing.

    Commands check their output paths with this (or ``check_output_file``) before they start
    anything, so a bad path costs no run."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {path}: is a file, not a folder")
    _check_parents(path, option)


def check_output_file(path: Path, option: str) -> None:
    """UsageError unless ``path`` can be written as a file (missing folders may be created)."""
    if path.is_dir():
        raise UsageError(f"{option} {path}: is a folder, not a file")
    _check_parents(path, option)


def _check_parents(path: Path, option: str) -> None:
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{option} {path}: cannot be created: {parent} is a file, not a folder")


def check_bus_log(path: Path, option: str = "--log") -> None:
    """UsageError unless ``path`` can be written as a bus log: a file whose suffix names a
    format canflock writes (``canflock.nodes.buslog``)."""
    from canflock.nodes.buslog import BusLogError, log_format

    check_output_file(path, option)
    try:
        log_format(path)
    except BusLogError as exc:
        raise UsageError(f"{option}: {exc}") from None


def bus_log_rotation(spec: str, option: str = "--log-rotate") -> Rotation:
    """The ``canflock.nodes.buslog.Rotation`` of a --log-rotate SPEC, or UsageError."""
    from canflock.nodes.buslog import BusLogError, parse_rotation

    try:
        return parse_rotation(spec)
    except BusLogError as exc:
        raise UsageError(f"{option}: {exc}") from None


def check_bus_url(url: str, option: str = "--bus") -> None:
    """UsageError unless ``url`` is a well-formed bus URL of an interface python-can knows
    (``canflock.sim_bus.url``); nothing is opened."""
    from canflock.sim_bus.url import BusUnavailableError, BusUrlError, check_interface

    try:
        check_interface(url)
    except (BusUrlError, BusUnavailableError) as exc:
        raise UsageError(f"{option}: {exc}") from None


def run_node(main: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """``main(args)`` of a node process (leader, motor, bridge, gateway) after the checks they
    share: --bus well-formed and --out a folder that can be created; else exit code 2 before
    the node joins a bus or zenoh."""
    try:
        if args.bus is not None:
            check_bus_url(args.bus)
        if args.out is not None:
            check_output_dir(args.out, "--out")
    except UsageError as exc:
        return fail_usage(exc)
    return main(args)


@contextmanager
def progress_bar(total: int, description: str) -> Iterator[object]:
    """A rich progress bar on stderr; yields ``advance(label, n)``."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
        disable=not console.is_terminal,
    ) as bar:
        task = bar.add_task(description, total=total)

        def advance(label: str, n: int) -> None:
            bar.update(task, advance=n, description=label)

        yield advance


def load_rig(args: argparse.Namespace) -> Rig:
    """The whole rig (scenario, bus, network) named by the arguments, or UsageError."""
    from canflock.rig import scenario_file

    try:
        rig = scenario_file.load_rig(args.scenario, args.overrides)
    except scenario_file.ScenarioFileError as exc:
        raise UsageError(str(exc)) from None
    check_plugins(rig)
    return rig


def check_plugins(rig: Rig) -> None:
    """UsageError (exit 2) when a plugin of the rig (controller, plant, reference) does not
    compile, raises or gives values that are not finite, before anything starts
    (``canflock.rig.plugin_check``); the built-ins are not run here."""
    from canflock.control.plugins import PluginError
    from canflock.rig.plugin_check import check_plugins as check

    try:
        check(rig)
    except PluginError as exc:
        raise UsageError(str(exc)) from None


def load_rig_or_default(source: str | None) -> Rig:
    """The rig of a scenario file or preset; the default rig (set A) when source is None."""
    from canflock.rig import scenario_file

    try:
        return scenario_file.load_rig(source or "set-a")
    except scenario_file.ScenarioFileError as exc:
        raise UsageError(str(exc)) from None
