"""``canflock snapshot``: a PNG of an .rrd file (``canflock.recording.snapshot``).

Also runnable without the ``canflock`` entry point: ``python -m canflock.cli.snapshot``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from canflock.recording.snapshot import RENDERERS, SIZE, SnapshotError, take_snapshot


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "snapshot",
        help="render an .rrd file to a PNG (headless rerun viewer, or matplotlib without "
        "a Vulkan adapter)",
        description="Save a PNG of a recording laid out like the rig's rerun view: a "
        "screenshot by a headless rerun viewer (listening on 127.0.0.1 only, with the "
        "recording's blueprint) where a Vulkan adapter exists, else the same panels drawn with "
        "matplotlib from the recording's own data. Says which one made it. The time axes span "
        "the whole run, or with --last S its last S seconds, and nothing more. A recording "
        "split with canflock record --split-every is given as its folder, its first part "
        "(NAME-0000.rrd) or the --out name (NAME.rrd): all its parts make one picture.",
    )
    add_snapshot_args(p)
    p.set_defaults(func=run_snapshot)


def add_snapshot_args(p: argparse.ArgumentParser) -> None:
    """Positional rrd and png, --window-size, --timeout, --renderer, --last."""
    p.add_argument(
        "rrd",
        type=Path,
        help="the recording: an .rrd file, or a split one (its folder, first part or --out name)",
    )
    p.add_argument("png", type=Path, help="the PNG to write")
    p.add_argument(
        "--window-size",
        default="1280x720",
        metavar="WxH",
        help="viewer window (and picture) size in pixels (default 1280x720)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="the viewer gives up after S s (default 60)",
    )
    p.add_argument(
        "--last",
        dest="last_s",
        type=float,
        metavar="S",
        help="show only the last S seconds of bus time (default: the whole run)",
    )
    p.add_argument(
        "--renderer",
        choices=RENDERERS,
        default="auto",
        help="auto (default): the headless rerun viewer where a Vulkan adapter exists, else "
        "(or if the viewer fails) matplotlib; viewer: only the viewer; plot: only matplotlib",
    )


def run_snapshot(args: argparse.Namespace) -> int:
    """Exit 0 with the PNG written, 1 if rendering failed or timed out, 2 on bad input."""
    from canflock.cli.extras import message

    rrd, png = args.rrd, args.png
    problem = _problem(args)
    if problem is None and args.renderer == "viewer":
        from canflock.recording.viewer import rerun_binary

        if rerun_binary() is None:
            problem = (
                "the rerun viewer binary is missing (not next to this Python, not on PATH): "
                "pip install 'canflock[rerun]'"
            )
    if problem is not None:
        print(f"canflock: {problem}", file=sys.stderr)
        return 2
    try:
        shot = take_snapshot(rrd, png, args.window_size, args.timeout, args.renderer, args.last_s)
    except SnapshotError as exc:
        print(f"canflock snapshot: {exc}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as exc:
        print(f"canflock: {message('snapshot', _extra(exc))}", file=sys.stderr)
        return 2
    logging.getLogger("canflock.cli.snapshot").info("%s (%s)", png, shot.describe())
    return 0


def _problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the arguments (one phrase), None if nothing."""
    rrd, png = args.rrd, args.png
    if not SIZE.match(args.window_size):
        return f"--window-size {args.window_size!r}: expected WIDTHxHEIGHT, e.g. 1280x720"
    if not args.timeout > 0:
        return f"--timeout: must be positive (got {args.timeout})"
    if args.last_s is not None and not args.last_s > 0:
        return f"--last: must be positive (got {args.last_s})"
    if png.is_dir():
        return f"cannot write {png}: it is a folder"
    if not png.parent.is_dir():
        return f"cannot write {png}: no folder {png.parent}"
    try:
        from canflock.recording.snapshot import recording_files
    except ModuleNotFoundError as exc:
        from canflock.cli.extras import message

        return message("snapshot", _extra(exc))
    try:
        recording_files(rrd)
    except SnapshotError as exc:
        return str(exc)
    return None


def _extra(exc: ModuleNotFoundError) -> str:
    """The extra of a missing library (rerun's, unless it is another one's)."""
    from canflock.cli.extras import missing_extra

    return missing_extra(exc) or "rerun"


def main(argv: Sequence[str] | None = None) -> int:
    """``canflock snapshot`` as a program of its own."""
    from canflock.cli.main import standalone

    return standalone("canflock snapshot", add_snapshot_args, run_snapshot, argv)


if __name__ == "__main__":
    sys.exit(main())
