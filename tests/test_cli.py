"""The canflock command as a real process: help, exit codes, one clear line on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

CANFLOCK = [sys.executable, "-m", "canflock.cli"]


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CANFLOCK, *args], check=False, capture_output=True, text=True, timeout=120, cwd=cwd
    )


def test_help_lists_subcommands() -> None:
    out = run("--help")
    assert out.returncode == 0
    for name in ("reproduce", "simulate", "scenario"):
        assert name in out.stdout
    assert run().returncode == 2


def test_scenario_list_and_check() -> None:
    out = run("scenario", "list")
    assert out.returncode == 0 and "set-a" in out.stdout
    ok = run("scenario", "check", "set-b")
    assert ok.returncode == 0 and "ok" in ok.stdout


def test_bad_scenario_exits_2_with_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[rates]\ncontrol_hz = -1.0\n")
    for cmd in (("scenario", "check"), ("simulate",)):
        out = run(*cmd, str(path))
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1
        assert f"{path}: rates.control_hz: must be > 0" in lines[0]
        assert out.stdout == ""


def test_simulate_json_and_out(tmp_path: Path) -> None:
    out = run(
        "simulate",
        "set-a",
        "--set",
        "scenario.duration_s=2.0",
        "--json",
        "--out",
        str(tmp_path / "sim"),
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["scenario"] == "set-a"
    assert 0 < data["metrics"]["J"] < 0.02
    assert (tmp_path / "sim" / "trajectory.npz").exists()
    assert json.loads((tmp_path / "sim" / "metrics.json").read_text())["metrics"] == data["metrics"]
