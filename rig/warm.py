"""``python -m canflock.rig.warm [SCENARIO]``: compile every numba kernel of the project for a
scenario (a preset name or a scenario file; default set-a) into numba's cache and exit.

The first run of a kernel on a machine compiles it (about 37 s for all of them on one core
here); later runs load it from the cache in well under a second. ``./dev test`` runs this
beside the lint, so the suite's workers and the processes they start load the kernels instead
of compiling the same ones at once; the VM runner runs it for the guest's CPU.
"""

from __future__ import annotations

import sys

from canflock.control.warmup import compile_kernels
from canflock.rig.scenario_file import ScenarioFileError, load_rig


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1 or any(a.startswith("-") for a in args):
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        return 2
    try:
        rig = load_rig(args[0] if args else "set-a")
    except ScenarioFileError as exc:
        print(f"canflock.rig.warm: {exc}", file=sys.stderr)
        return 2
    compile_kernels(rig.scenario)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
