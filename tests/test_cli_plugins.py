"""A controller plugin on the command line: named with --set controller.kind=module:attribute,
it runs; a bad one is one line on stderr and exit code 2 before anything starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.plugin_source import MODULE, SOURCE

CANFLOCK = [sys.executable, "-m", "canflock.cli"]


#: one worker runs every test of the test plugins: one cold compile of their kernels, then the cache
pytestmark = pytest.mark.xdist_group("plugin-kernels")


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    folder = tmp_path_factory.mktemp("cli-plugins")
    (folder / f"{MODULE}.py").write_text(SOURCE)
    out = os.environ.copy()
    out["PYTHONPATH"] = os.pathsep.join(p for p in (str(folder), out.get("PYTHONPATH")) if p)
    return out


def run(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CANFLOCK, *args], check=False, capture_output=True, text=True, timeout=300, env=env
    )


def test_simulate_runs_plugins_named_on_the_command_line(env: dict[str, str]) -> None:
    """A plugin law on a plugin plant (the kernel the other plugin tests load first)."""
    out = run(
        env, "simulate", "set-a", "--json",
        "--set", "controller.kind=canflock_test_plugins:PD",
        "--set", "plant.kind=canflock_test_plugins:FRICTION",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["metrics"]["diverged_at_s"] is None
    assert max(data["metrics"]["steady_state_error_rad"]) < 0.01


@pytest.mark.parametrize(
    ("kind", "says"),
    [
        ("no_such_module_abc:PD", "cannot import 'no_such_module_abc'"),
        ("canflock_test_plugins:NOPE", "module 'canflock_test_plugins' has no 'NOPE'"),
        (
            "canflock_test_plugins:WRONG_SIGNATURE",
            "the step must take (p, i, theta, omega, w, mem, dt)",
        ),
        ("canflock_test_plugins:NO_COMPILE", "its step does not compile: Unknown attribute"),
        (
            "plant.kind=canflock_test_plugins:PLANT_NO_COMPILE",
            "plant 'untyped': its derivative does not compile: Unknown attribute",
        ),
        (
            "plant.kind=canflock_test_plugins:PLANT_WRONG_SIGNATURE",
            "the deriv must take (p, x, u, c) -> dx",
        ),
        ("plant.kind=canflock_test_plugins:CHIRP", "is not a canflock PlantPlugin"),
        ("reference.kind=canflock_test_plugins:WRONG_SHAPE", "must give (3, len(t))"),
        (
            "reference.nan_after_s=2.5 reference.kind=canflock_test_plugins:CHIRP",
            "reference 'chirp': evaluate gives a value that is not finite at t = 2.5 s",
        ),
    ],
)
def test_a_bad_plugin_is_one_line_and_exit_2_before_anything_starts(
    env: dict[str, str], tmp_path: Path, kind: str, says: str
) -> None:
    commands = [("simulate", "set-a"), ("demo", "set-a", "--no-zenoh", "--out", str(tmp_path))]
    if "does not compile" in says:  # the same check: numba's failure once is enough
        commands = commands[1:]
    for cmd in commands:
        sets = kind.split() if "=" in kind else [f"controller.kind={kind}"]
        out = run(env, *cmd, *(x for k in sets for x in ("--set", k)))
        assert out.returncode == 2, (cmd, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("canflock: ") and says in lines[0], lines
        assert not (tmp_path / "started").exists() and not (tmp_path / "pids.json").exists()
