"""``canflock scenario``: list the presets, check or show a scenario."""

from __future__ import annotations

import argparse
import json


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import add_scenario_args

    p = sub.add_parser(
        "scenario",
        help="list presets, check or show a scenario file",
        description="Work with scenario files (TOML) and the shipped presets.",
    )
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    verbs.add_parser("list", help="list the shipped presets").set_defaults(func=_list)
    check = verbs.add_parser("check", help="validate a scenario; exit 2 with the reason if wrong")
    add_scenario_args(check)
    check.set_defaults(func=_check)
    show = verbs.add_parser("show", help="print the fully resolved scenario as JSON")
    add_scenario_args(show)
    show.set_defaults(func=_show)


def _list(_args: argparse.Namespace) -> int:
    from canflock.rig import scenario_file

    for name in scenario_file.preset_names():
        s = scenario_file.load(name)
        print(f"{name:12s} {s.description}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, fail_usage, load_scenario

    try:
        s = load_scenario(args)
    except UsageError as exc:
        return fail_usage(exc)
    print(
        f"{args.scenario}: ok ({s.name}: {s.n} followers, {s.controller.kind}, "
        f"reading {s.variation.reading}, {s.duration_s:g} s at {s.rates.control_hz:g} Hz)"
    )
    return 0


def _show(args: argparse.Namespace) -> int:
    import dataclasses

    from canflock.cli.common import UsageError, fail_usage, load_scenario

    try:
        s = load_scenario(args)
    except UsageError as exc:
        return fail_usage(exc)
    print(json.dumps(dataclasses.asdict(s), indent=1, default=str))
    return 0
