"""``canflock record``: a rig's zenoh stream into an .rrd file (rerun), headless.

Also runnable without the ``canflock`` entry point: ``python -m canflock.cli.record``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

READINGS = ("stop", "wrap", "lead", "track")  # canflock.control.metrics.SYNC_READINGS


def add_recorder_args(p: argparse.ArgumentParser, *, live: bool) -> None:
    """The options ``canflock record`` and ``canflock view`` share (see run_recorder)."""
    from canflock.cli.common import add_optional_scenario_arg

    add_optional_scenario_arg(
        p, "a scenario TOML file or preset: the followers and the sync reading (default: "
        "--followers, else asked of the bridge on canflock/<rig>/config)",
    )  # fmt: skip
    p.add_argument("--rig", default="canflock", help="rig name: keys canflock/<rig>/...")
    p.add_argument(
        "--followers",
        type=int,
        metavar="N",
        help="followers of the rig (default: from SCENARIO, else asked of the "
        "bridge on canflock/<rig>/config)",
    )
    p.add_argument(
        "--reading",
        choices=READINGS,
        default="stop",
        help="sync reading of sync/errors with --followers (default stop)",
    )
    _add_zenoh_args(p)
    _add_output_args(p, live=live)


def _add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (default tcp/127.0.0.1:7447; repeatable)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a zenoh JSON5 configuration file (or $ZENOH_CONFIG); replaces the safe defaults",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="give up (exit 2) if zenoh or the bridge's config do not answer "
        "within S seconds (default 10)",
    )


def _add_output_args(p: argparse.ArgumentParser, *, live: bool) -> None:
    if live:
        p.add_argument(
            "--connect-viewer",
            dest="viewer",
            default="spawn",
            metavar="URL",
            help="a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy "
            "(default: spawn one, listening on 127.0.0.1)",
        )
        p.add_argument("--out", type=Path, metavar="FILE.rrd", help="also write an .rrd file")
    else:
        p.add_argument(
            "--out",
            type=Path,
            required=True,
            metavar="FILE.rrd",
            help="the .rrd file to write (complete even when stopped by a signal)",
        )
        p.set_defaults(viewer=None)
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: at SIGINT or SIGTERM)",
    )
    flush = 0.25 if live else 0.5  # a live view wants fresh data; a file, fewer chunks
    p.add_argument(
        "--flush",
        dest="flush_s",
        type=float,
        default=flush,
        metavar="S",
        help=f"send the buffered samples to rerun every S seconds (default {flush:g}; each "
        "flush adds a chunk per entity, about 1 kB of the file)",
    )
    p.add_argument(
        "--matrix-range",
        type=float,
        default=0.5,
        metavar="RAD",
        help="fixed colour range of the D heatmap, +-RAD (default 0.5 rad)",
    )


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "record",
        help="record a rig's zenoh stream to an .rrd file (rerun)",
        description="Subscribe to canflock/<rig>/** (the bridge's output) and log angles, "
        "tracking and sync errors, control efforts, the matrix D, J and bus statistics to an "
        "rrd file on the bus_time timeline, with a blueprint. Sequence gaps, duplicates and "
        "malformed payloads are counted (final counters: one JSON line on stdout). Stops on "
        "SIGINT, SIGTERM or --duration and always leaves a complete file.",
    )
    add_recorder_args(p, live=False)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from canflock.nodes.recorder import run_recorder

    return run_recorder(args)


def main(argv: Sequence[str] | None = None) -> int:
    """``canflock record`` as a program of its own."""
    from canflock.cli.main import standalone

    return standalone("canflock record", lambda p: add_recorder_args(p, live=False), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
