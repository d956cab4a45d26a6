"""``canflock record``: a rig's zenoh stream into an .rrd file (rerun), headless.

Also runnable without the ``canflock`` entry point: ``python -m canflock.cli.record``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

READINGS = ("stop", "wrap", "lead", "track")  # canflock.control.metrics.SYNC_READINGS
CHUNK_S = 5.0  # bus time per chunk of the file
SPLIT_EVERY = "0"  # one file: every --out FILE.rrd reader (demo, fault campaign) reads FILE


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
            help="the .rrd file to write (complete even when stopped by a signal), or with "
            "--split-every the name of its parts",
        )
        p.set_defaults(viewer=None)
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: at SIGINT or SIGTERM)",
    )
    flush = 0.25 if live else 0.5  # a live view wants fresh data
    p.add_argument(
        "--flush",
        dest="flush_s",
        type=float,
        default=flush,
        metavar="S",
        help=f"decode the buffered samples and send them to rerun every S seconds (default "
        f"{flush:g}){': the viewer is this fresh' if live else ''}",
    )
    p.add_argument(
        "--chunk",
        dest="chunk_s",
        type=float,
        default=CHUNK_S,
        metavar="S",
        help=f"the file gets a chunk per entity every S seconds of bus time (default "
        f"{CHUNK_S:g}; 0: one per flush). Each chunk carries about 0.7 kB of schema: 0.5 s "
        "chunks make the file about 1.6 times as large. A recorder killed by SIGKILL loses "
        "at most the last S s; SIGINT and SIGTERM lose nothing",
    )
    p.add_argument(
        "--split-every",
        dest="split_every",
        default=SPLIT_EVERY,
        metavar="SPEC",
        help="write the recording in parts, one per period of bus time (the samples' own "
        "time, not the wall clock): 1h, 10min, 90s; 0 (default): one file. --out DIR/NAME.rrd "
        "then names the parts DIR/NAME-0000.rrd, NAME-0001.rrd, ...: each a complete "
        "recording (its blueprint, static data and the recorder's statistics) that rerun and "
        "canflock snapshot read alone; the folder (or the first part) reads as the whole run. "
        "A restarted recorder numbers on after the parts already there; after a SIGKILL only "
        "the newest part is cut short, and it reads up to its last whole message",
    )
    p.add_argument(
        "--keep",
        type=int,
        metavar="N",
        help="with --split-every: keep only the newest N parts of NAME on disk; when a part "
        "begins, the oldest are deleted (counted in the statistics, logged). Default: all",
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
        "malformed payloads are counted (final counters, with each file's name, bytes and "
        "bus time span: one JSON line on stdout). Stops on SIGINT, SIGTERM or --duration and "
        "always leaves a complete file. For a long run, --split-every 1h writes a part per "
        "hour and --keep N bounds them; memory stays flat either way (the file has no rerun "
        "footer, whose chunk index would grow in memory until the file closes).",
    )
    add_recorder_args(p, live=False)
    p.set_defaults(func=_run)


def quiet_footer_warning() -> None:
    """rerun warns, for every file written without footer, that random access will suffer:
    the recorder writes none on purpose (``canflock.recording.writer``), so that one warning
    is turned off, unless RUST_LOG says otherwise. rerun reads RUST_LOG as it loads: call this
    before anything imports it."""
    os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")


def _run(args: argparse.Namespace) -> int:
    quiet_footer_warning()
    from canflock.nodes.recorder import run_recorder

    return run_recorder(args)


def main(argv: Sequence[str] | None = None) -> int:
    """``canflock record`` as a program of its own."""
    from canflock.cli.main import standalone

    return standalone("canflock record", lambda p: add_recorder_args(p, live=False), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
