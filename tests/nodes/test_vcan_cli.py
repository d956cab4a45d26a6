"""``canflock vcan`` on this machine (its help as a real process, the rest in-process), and its
exit codes with a faked host."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import pytest

from canflock.cli.main import main
from canflock.sim_bus import vcan
from canflock.sim_bus.vcan import VcanError, VcanResult, socketcan_available

CANFLOCK = [sys.executable, "-m", "canflock.cli"]
NO_CAN = not socketcan_available()
REAL_VCAN_UP = vcan.vcan_up
TEST_IF = "cfltest0"  # never vcan0: a developer's own interface stays untouched


def run(*args: str) -> subprocess.CompletedProcess[str]:
    """``canflock ARGS`` in this process (as its own process: ``run_process``), its exit code
    and output; argparse's own usage errors included."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(["canflock", *args], code, out.getvalue(), err.getvalue())


def run_process(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CANFLOCK, *args], check=False, capture_output=True, text=True, timeout=60
    )


def assert_one_clean_line(out: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("canflock: ")
    return lines[0]


def test_status_says_whether_socketcan_is_here() -> None:
    out = run("vcan", "status")
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.splitlines()[:2]
    if NO_CAN:
        assert first.startswith("SocketCAN: not available in this kernel (")
        assert "Errno 97" in first
        assert "simbus:<name>" in out.stdout
    else:
        assert first == "SocketCAN: available in this kernel"
    assert second.startswith("vcan0: ")
    assert out.stderr == ""


def test_status_json_of_a_missing_interface() -> None:
    out = run("vcan", "status", TEST_IF, "--json")
    assert out.returncode == 0, out.stderr
    status = json.loads(out.stdout)
    assert status["interface"] == TEST_IF
    assert status["exists"] is False and status["up"] is False
    assert status["socketcan"] is not NO_CAN


@pytest.mark.skipif(not NO_CAN or os.geteuid() != 0, reason="needs root on a kernel without CAN")
def test_up_as_root_without_kernel_support_exits_2_with_the_reason() -> None:
    out = run("vcan", "up", TEST_IF)
    if out.returncode == 0:  # the kernel had vcan after all: leave the machine as it was
        run("vcan", "down", TEST_IF)
    assert out.returncode == 2
    line = assert_one_clean_line(out)
    assert line.startswith("canflock: this kernel has no vcan support (")
    assert line.endswith("): use simbus:<name>, or `canflock vcan-vm`")
    assert out.stdout == ""


def test_down_of_a_missing_interface_exits_2() -> None:
    out = run("vcan", "down", TEST_IF)
    assert out.returncode == 2
    assert assert_one_clean_line(out).startswith(f"canflock: {TEST_IF} does not exist")


def test_bad_name_exits_2() -> None:
    for verb in ("up", "down", "status"):
        out = run("vcan", verb, "no/slash")
        assert out.returncode == 2
        assert "invalid interface name 'no/slash'" in assert_one_clean_line(out)


def test_help_and_usage() -> None:
    out = run_process("vcan", "--help")  # the command as users run it
    assert out.returncode == 0
    for word in ("up", "down", "status", "root", "simbus:", "vcan-vm"):
        assert word in out.stdout
    assert "vcan" in run("--help").stdout
    missing_verb = run("vcan")
    assert missing_verb.returncode == 2 and "VERB" in missing_verb.stderr


# --- exit codes with a faked host (in-process) ---------------------------------------------


def _fake_up(root: bool, rc: int, tmp_path: Path, name: str) -> VcanResult:
    def fake_run(argv: Sequence[str]) -> subprocess.CompletedProcess[str]:
        return subprocess.CompletedProcess(
            list(argv), rc, "", "RTNETLINK answers: No buffer space available"
        )

    return REAL_VCAN_UP(
        name, run=fake_run, is_root=lambda: root, which=lambda _t: "/x", sys_net=tmp_path
    )


def test_not_root_exits_2(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(vcan, "vcan_up", partial(_fake_up, False, 0, tmp_path))
    assert main(["vcan", "up"]) == 2
    assert (
        capsys.readouterr().err
        == "canflock: creating vcan0 needs root: run `sudo canflock vcan up vcan0`\n"
    )


def test_failed_command_exits_1(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(vcan, "vcan_up", partial(_fake_up, True, 2, tmp_path))
    assert main(["vcan", "up", "vcan7"]) == 1
    assert capsys.readouterr().err == (
        "canflock: `ip link add dev vcan7 type vcan` failed: "
        "RTNETLINK answers: No buffer space available\n"
    )


def test_success_prints_what_was_done(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(vcan, "vcan_up", partial(_fake_up, True, 0, tmp_path))
    assert main(["vcan", "up", "vcan7"]) == 0
    assert capsys.readouterr().out == "vcan7 is up\n"


def test_vcan_error_kinds() -> None:
    assert issubclass(vcan.VcanPrerequisiteError, VcanError)
