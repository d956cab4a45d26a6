"""``canflock eds``: the EDS (CiA 306) of a scenario's motors, for any CANopen tool."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = """\
Write the electronic data sheet of the motors of a scenario: their object dictionary (CiA 301
communication objects, the PDOs of the predefined connection set, a CiA 402 subset, the
controller's gains at 0x2200 and the drive limits at 0x2300), the same one their SDO server
serves. Without --node the COB-IDs stay relative to $NODEID (one file for every motor, as
protocol/canflock_motor.eds ships for set-a); with --node N they are written for motor N.
Exit codes: 0 written, 2 a wrong scenario, node or output path."""


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import add_optional_scenario_arg, add_overrides
    from canflock.rig.device import DEFAULT_SCENARIO

    p = sub.add_parser(
        "eds",
        help="write the EDS (CANopen object dictionary) of a scenario's motors",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_optional_scenario_arg(
        p, f"a scenario TOML file or a preset name (default: {DEFAULT_SCENARIO})"
    )
    p.set_defaults(scenario=DEFAULT_SCENARIO)
    add_overrides(p)
    p.add_argument("--node", type=int, metavar="N", help="write the COB-IDs of motor N")
    p.add_argument("--out", type=Path, metavar="FILE", help="write here (default: stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, check_output_file, fail_usage
    from canflock.rig import device, scenario_file

    try:
        rig = scenario_file.load_rig(args.scenario, args.overrides)
        n = rig.scenario.n
        if args.node is not None and not 1 <= args.node <= n:
            raise UsageError(f"--node {args.node}: the scenario has motors 1..{n}")
        if args.out is not None:
            check_output_file(args.out, "--out")
    except scenario_file.ScenarioFileError as exc:
        return fail_usage(UsageError(str(exc)))
    except UsageError as exc:
        return fail_usage(exc)
    text = device.eds_text(rig, args.node)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
