"""``python -m canflock.rig.warm [SCENARIO] [--part batch|others]``: compile every numba kernel
of the project for a scenario (a preset name or a scenario file; default set-a) into numba's
cache and exit.

The first run of a kernel on a machine compiles it (about 30 s for all of them on one core
here, two thirds of it the batch simulator); later runs load it from the cache in well under a
second. ``./dev test`` runs the two parts (``--part``) in two processes at once, beside the
lint, so the suite's workers and the processes they start load the kernels instead of
compiling the same ones at once; the VM runner runs it for the guest's CPU.
"""

from __future__ import annotations

import argparse
import sys

from canflock.control.warmup import PARTS, compile_kernels
from canflock.rig.scenario_file import ScenarioFileError, load_rig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m canflock.rig.warm",
        description="Compile every numba kernel of canflock into numba's cache.",
    )
    parser.add_argument("scenario", nargs="?", default="set-a", help="preset or scenario file")
    parser.add_argument(
        "--part",
        action="append",
        choices=PARTS,
        help="only this part (repeatable; default: all): the batch simulator, or the others",
    )
    try:
        args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:  # -h: 0, wrong usage: 2 (argparse printed why)
        return int(exc.code or 0)
    try:
        rig = load_rig(args.scenario)
    except ScenarioFileError as exc:
        print(f"{parser.prog}: {exc}", file=sys.stderr)
        return 2
    compile_kernels(rig.scenario, tuple(args.part or PARTS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
