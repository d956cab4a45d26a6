"""One spelling per meaning across every subcommand's options, the old spellings kept as
hidden aliases that say they are deprecated, and "did you mean" for a misspelt choice."""

from __future__ import annotations

import argparse
from collections import defaultdict

import pytest

from canflock.cli.main import build_parser
from canflock.cli.options import DEPRECATED
from canflock.cli.reference import _walk

#: the options a meaning is spelt with, by the destination it fills (a positional: its
#: metavar); a subcommand that takes one of these meanings must spell it so
CANONICAL = {
    "scenario": "SCENARIO",  # a scenario TOML file or preset
    "overrides": "--set",
    "bus": "--bus",  # a bus URL
    "connect": "--connect",  # a zenoh endpoint to connect to
    "listen": "--listen",  # a zenoh endpoint to listen on
    "zenoh_config": "--zenoh-config",
    "rig": "--rig",
    "out": "--out",  # the run folder or output file
    "duration": "--duration",
    "followers": "--followers",  # how many followers
    "log": "--log",  # a candump file of every frame
    "json": "--json",
    "verbosity": "-q/--quiet -v/--verbose",
}
#: other destinations that would mean one of the above: a subcommand using one of these names
#: spells an existing meaning anew
SYNONYMS = {
    "zenoh": "connect", "router": "connect", "endpoint": "connect", "motors": "followers",
    "n": "followers", "scenario_file": "scenario", "preset": "scenario", "run": "out",
    "output": "out", "seconds": "duration", "url": "bus", "bus_url": "bus",
    "quiet": "verbosity", "verbose": "verbosity",
}  # fmt: skip


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    return _walk("canflock", build_parser())


def _visible(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in p._actions
        if a.help != argparse.SUPPRESS and not isinstance(a, argparse._SubParsersAction)
    ]


def _spelling(a: argparse.Action) -> str:
    return "/".join(a.option_strings) or str(a.metavar or a.dest)


def _by_dest(p: argparse.ArgumentParser) -> dict[str, str]:
    """Destination -> how the parser spells it (an on/off pair such as -v and -q: both)."""
    out: dict[str, list[str]] = defaultdict(list)
    for a in _visible(p):
        out[a.dest].append(_spelling(a))
    return {d: " ".join(sorted(s)) for d, s in out.items()}


def test_every_meaning_has_one_spelling_across_subcommands() -> None:
    spellings: dict[str, set[str]] = defaultdict(set)
    problems = []
    for prog, p in _parsers()[1:]:  # the top-level parser's -v/-q count apart
        for dest, spelt in _by_dest(p).items():
            if dest in SYNONYMS:
                problems.append(f"{prog}: {spelt} means {SYNONYMS[dest]}")
            if dest in CANONICAL and spelt != CANONICAL[dest]:
                problems.append(f"{prog}: {spelt} for {dest}: {CANONICAL[dest]}")
            if any(o in DEPRECATED for o in spelt.replace("/", " ").split()):
                problems.append(f"{prog}: {spelt} is a deprecated spelling")
            spellings[dest].add(spelt)
    problems += [f"{d}: {sorted(s)}" for d, s in spellings.items() if len(s) > 1]
    assert problems == []


def test_the_table_names_what_the_subcommands_take() -> None:
    """A meaning no subcommand takes any more would hold nothing: keep the table true."""
    dests = {a.dest for _, p in _parsers()[1:] for a in _visible(p)}
    assert set(CANONICAL) <= dests


def test_every_subcommand_takes_v_and_q() -> None:
    for prog, p in _parsers():
        strings = {o for a in p._actions for o in a.option_strings}
        assert {"-v", "--verbose", "-q", "--quiet"} <= strings, prog


@pytest.mark.parametrize(
    ("argv", "dest", "value"),
    [
        (["leader", "set-a", "--zenoh", "tcp/127.0.0.1:7447"], "connect", ["tcp/127.0.0.1:7447"]),
        (["demo", "--motors", "3"], "followers", 3),
        (["faults", "--motors", "1"], "followers", 1),
        (["record", "--out", "x.rrd", "--scenario", "set-b"], "scenario", "set-b"),
        (["gateway", "--bus", "virtual:x", "--scenario", "set-b"], "scenario", "set-b"),
        (["bus", "serve", "seg", "--scenario", "set-b"], "scenario", "set-b"),
    ],
)
def test_an_old_spelling_still_works_and_says_it_is_deprecated(
    argv: list[str], dest: str, value: object, capsys: pytest.CaptureFixture[str]
) -> None:
    args = build_parser(argv[0]).parse_args(argv)
    assert getattr(args, dest) == value
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is deprecated, use" in err[0], err


def test_the_new_scenario_positional_of_record_and_the_bus() -> None:
    assert build_parser("record").parse_args(["record", "set-b", "--out", "x"]).scenario == "set-b"
    serve = build_parser("bus").parse_args(["bus", "serve", "seg", "set-b"])
    assert (serve.name, serve.scenario) == ("seg", "set-b")
    assert build_parser("gateway").parse_args(["gateway", "--bus", "virtual:x"]).scenario is None


@pytest.mark.parametrize(
    ("argv", "suggestion"),
    [
        (["simulte", "set-a"], "'simulate'"),
        (["snapshot", "a", "b", "--renderer", "vewer"], "'viewer'"),
    ],
)
def test_a_misspelt_choice_gets_a_did_you_mean(
    argv: list[str], suggestion: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from canflock.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert f"did you mean {suggestion}?" in capsys.readouterr().err
