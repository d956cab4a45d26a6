"""``canflock snapshot``: a PNG of an .rrd file (``canflock.recording.snapshot``).

Also runnable without the ``canflock`` entry point: ``python -m canflock.cli.snapshot``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from canflock.recording.snapshot import SIZE, SnapshotError, snapshot


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "snapshot",
        help="render an .rrd file to a PNG (headless rerun viewer)",
        description="Load an .rrd file into a headless rerun viewer (listening on 127.0.0.1 "
        "only) with its blueprint, and save a screenshot of the newest data as PNG.",
    )
    add_snapshot_args(p)
    p.set_defaults(func=run_snapshot)


def add_snapshot_args(p: argparse.ArgumentParser) -> None:
    """Positional rrd and png, --window-size, --timeout."""
    p.add_argument("rrd", type=Path, help="the recording (.rrd)")
    p.add_argument("png", type=Path, help="the PNG to write")
    p.add_argument(
        "--window-size",
        default="1280x720",
        metavar="WxH",
        help="viewer window (and picture) size in pixels (default 1280x720)",
    )
    p.add_argument(
        "--timeout", type=float, default=60.0, metavar="S", help="give up after S s (default 60)"
    )


def run_snapshot(args: argparse.Namespace) -> int:
    """Exit 0 with the PNG written, 1 if the viewer failed or timed out, 2 on bad input."""
    rrd, png = args.rrd, args.png
    problem = None
    if rrd.is_dir():
        problem = f"{rrd}: is a folder, not a recording (.rrd)"
    elif not rrd.is_file():
        problem = f"no such recording: {rrd}"
    elif not SIZE.match(args.window_size):
        problem = f"--window-size {args.window_size!r}: expected WIDTHxHEIGHT, e.g. 1280x720"
    elif not args.timeout > 0:
        problem = f"--timeout: must be positive (got {args.timeout})"
    elif png.is_dir():
        problem = f"cannot write {png}: it is a folder"
    elif not png.parent.is_dir():
        problem = f"cannot write {png}: no folder {png.parent}"
    try:
        from canflock.recording.viewer import rerun_binary
    except ImportError as exc:
        print(
            f"canflock: the rerun SDK is missing ({exc}): pip install rerun-sdk==0.41.0",
            file=sys.stderr,
        )
        return 2
    exe = rerun_binary()
    if problem is None and exe is None:
        problem = (
            "the rerun viewer binary is missing (not next to this Python, not on PATH): "
            "pip install rerun-sdk==0.41.0"
        )
    if problem is not None or exe is None:
        print(f"canflock: {problem}", file=sys.stderr)
        return 2
    try:
        snapshot(rrd, png, args.window_size, args.timeout)
    except SnapshotError as exc:
        print(f"canflock snapshot: {exc}", file=sys.stderr)
        return 1
    except ImportError as exc:
        print(
            f"canflock: the rerun SDK is missing ({exc}): pip install rerun-sdk==0.41.0",
            file=sys.stderr,
        )
        return 2
    print(f"canflock snapshot: {png}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``canflock snapshot`` as a program of its own."""
    parser = argparse.ArgumentParser(prog="canflock snapshot")
    add_snapshot_args(parser)
    return run_snapshot(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
