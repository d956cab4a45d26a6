"""A core install (no extras): the simulator, the scenarios and the simulated bus work without
zenoh, rerun, pyarrow and matplotlib, and a command that needs one says in one line which
extra to install (exit code 2, no traceback). One process whose imports of those fail, as in
a venv without them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from canflock.cli.extras import EXTRA_OF

CHILD = """
import contextlib, importlib.abc, io, json, sys

BLOCKED = set(sys.argv[1].split(","))


class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


sys.meta_path.insert(0, NotInstalled())
import canflock.sim_bus.client  # the simbus plugin of python-can
from canflock.cli.main import main

out = {}
for argv in json.loads(sys.argv[2]):
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(argv)
    out[" ".join(argv[:2])] = [code, err.getvalue()]
out["loaded"] = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps(out))
"""


def test_a_core_install_runs_the_core_and_names_the_missing_extra(tmp_path: Path) -> None:
    commands = [
        ["simulate", "set-a", "--set", "scenario.duration_s=0.2", "--json"],
        ["scenario", "show", "set-a"],
        ["bus", "analyze", "set-a"],
        ["record", "--followers", "2", "--out", str(tmp_path / "x.rrd")],
        ["view", "--followers", "2"],
        ["bridge", "set-a", "--bus", "virtual:x"],
        ["leader", "set-a", "--bus", "virtual:x", "--connect", "tcp/127.0.0.1:1"],
        ["demo", "--out", str(tmp_path / "run")],
    ]
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, ",".join(EXTRA_OF), json.dumps(commands)],
        capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for core in ("simulate set-a", "scenario show", "bus analyze"):
        assert out[core] == [0, ""], core
    needs = {
        "record --followers": "rerun",
        "view --followers": "rerun",
        "bridge set-a": "zenoh",
        "leader set-a": "zenoh",
        "demo --out": "zenoh",
    }
    for command, extra in needs.items():
        code, err = out[command]
        assert code == 2, (command, err)
        assert err.count("\n") == 1 and f"pip install 'canflock[{extra}]'" in err, (command, err)
    assert "--no-zenoh" in out["demo --out"][1]
    assert not (tmp_path / "run").exists() and not (tmp_path / "x.rrd").exists()
    assert out["loaded"] == []
