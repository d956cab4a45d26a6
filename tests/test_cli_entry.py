"""The command's entry point: --version, ``python -m canflock``, a closed pipe, -v/-q."""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from importlib.metadata import version

import pytest

from canflock.cli import logs
from canflock.cli.main import EXIT_PIPE, main
from canflock.nodes.launch import verbosity_flags


@pytest.fixture(autouse=True)
def _logging_restored() -> Iterator[None]:
    """main() sets the levels and a handler up: put them back for the other tests."""
    root, ours = logging.getLogger(), logging.getLogger("canflock")
    saved = root.level, ours.level, list(root.handlers)
    yield
    root.setLevel(saved[0])
    ours.setLevel(saved[1])
    root.handlers[:] = saved[2]


def test_version_names_canflock_and_its_libraries(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert re.match(rf"canflock {re.escape(version('canflock'))} \(python 3\.\d+\.\d+, ", out)
    assert f"python-can {version('python-can')}" in out and "rerun-sdk " in out


def test_python_m_canflock_with_its_output_closed_early() -> None:
    """``python -m canflock scenario show set-a | head -1``: the reader is gone before the
    command writes (its end closed first); no traceback, the SIGPIPE exit code."""
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "canflock", "scenario", "show", "set-a"],
            stdout=write, stderr=subprocess.PIPE, text=True, check=False, timeout=120,
        )  # fmt: skip
    finally:
        os.close(write)
    assert (proc.returncode, proc.stderr) == (EXIT_PIPE, "")


@pytest.mark.parametrize(
    ("flags", "ours", "root"),
    [
        ([], logging.INFO, logging.WARNING),
        (["-v"], logging.DEBUG, logging.WARNING),
        (["-v", "-v"], logging.DEBUG, logging.DEBUG),
        (["-q"], logging.WARNING, logging.WARNING),
        (["-qq"], logging.ERROR, logging.ERROR),
    ],
)
def test_v_and_q_set_the_log_level_and_children_inherit_it(
    flags: list[str], ours: int, root: int, capsys: pytest.CaptureFixture[str]
) -> None:
    half = len(flags) // 2  # before and after the subcommand: they add up
    assert main([*flags[:half], "scenario", "check", "set-b", *flags[half:]]) == 0
    assert logging.getLogger("canflock").level == ours
    assert logging.getLogger().level == root
    again = verbosity_flags()
    assert again == ([] if not flags else ["-vv"] if root == logging.DEBUG else [max(flags)])
    logging.getLogger("canflock.test").warning("a note")
    err = capsys.readouterr().err
    assert ("a note" in err) is (ours <= logging.WARNING)
    if ours in (logging.INFO, logging.WARNING):  # the short form: process name and level
        assert err == "canflock scenario check: warning: a note\n"


def test_a_motor_logs_under_its_id() -> None:
    import argparse

    assert logs.process_name(argparse.Namespace(id=3), "motor") == "canflock motor-3"
    assert logs.process_name(argparse.Namespace(verb="serve"), "bus") == "canflock bus serve"
    assert logs.process_name(argparse.Namespace(command=["--", "true"]), "vcan-vm") == (
        "canflock vcan-vm"
    )
