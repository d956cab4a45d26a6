"""What a node's process imports on its way to running: each of the motor, the leader and the
broker runs as ``canflock <command>`` does (``canflock.cli.main.main``) in a fresh interpreter
until it is up (the ready file of ``$CANFLOCK_READY_DIR``, the broker's socket), and then its
``sys.modules`` holds none of the heavy libraries it does not need (bench/bench_rss.py measures
what they cost). tests/test_layering.py reads the sources; this runs the imports, those of the
libraries included.

An importable stand-in for asammdf is on the path (asammdf is an optional extra): python-can
imports asammdf as it loads, and with it pandas, wherever it finds it, so the stand-in shows
that the nodes load python-can without it (``canflock.sim_bus.mf4``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

#: not needed by any node of the rig (recording, plotting, dataframes, the DBC parser, the
#: terminal UI; zenoh only with --connect, which these runs do not give): libraries by their
#: top-level name, canflock's modules by their full name
NEVER = (
    "zenoh", "rerun", "rerun_bindings", "pyarrow", "pandas", "matplotlib", "scipy",
    "asammdf", "cantools", "rich", "jinja2",
    # canflock's own: the file-format pages and the sweep files' schemas, the studies
    "canflock.rig.reference", "canflock.rig.sweep", "canflock.rig.sweep_schema",
    "canflock.studies",
)  # fmt: skip
#: the compiler: only a node that runs a compiled law or plant (a motor; a motor leader)
COMPILER = ("numba", "llvmlite")

CHILD = r"""
import json, os, signal, sys, threading, time
from pathlib import Path

up, out, argv = Path(sys.argv[1]), Path(sys.argv[2]), json.loads(sys.argv[3])


def when_up():
    deadline = time.monotonic() + 300  # a hang, not a timing check
    while not up.exists():
        if time.monotonic() > deadline:
            os._exit(3)
        time.sleep(0.02)
    out.write_text(json.dumps(sorted(sys.modules)))
    os.kill(os.getpid(), signal.SIGTERM)  # the node stops as it does at the end of a run


threading.Thread(target=when_up, daemon=True).start()
from canflock.cli.main import main

sys.exit(main(argv))
"""


def stand_in_asammdf(folder: Path) -> None:
    """A package ``asammdf`` with the names python-can's ``can.io.mf4`` imports."""
    pkg = folder / "asammdf"
    (pkg / "blocks").mkdir(parents=True)
    (pkg / "__init__.py").write_text("Signal = Source = object\n")
    (pkg / "mdf.py").write_text("MDF = object\n")
    (pkg / "blocks" / "__init__.py").write_text("")
    (pkg / "blocks" / "mdf_v4.py").write_text("MDF4 = object\n")
    (pkg / "blocks" / "v4_blocks.py").write_text("ChannelGroup = SourceInformation = object\n")
    (pkg / "blocks" / "v4_constants.py").write_text(
        "BUS_TYPE_CAN = FLAG_CG_BUS_EVENT = SOURCE_BUS = 0\n"
    )


def modules_of(argv: list[str], up: Path, tmp_path: Path) -> set[str]:
    """``sys.modules`` of ``canflock <argv>`` once ``up`` exists (it then stops, exit 0)."""
    stand_in_asammdf(tmp_path / "lib")
    env = dict(os.environ, CANFLOCK_READY_DIR=str(tmp_path / "ready"))
    env["PYTHONPATH"] = os.pathsep.join(
        [str(tmp_path / "lib"), *filter(None, [os.environ.get("PYTHONPATH")])]
    )
    out = tmp_path / "modules.json"
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(up), str(out), json.dumps(argv)],
        env=env, cwd=tmp_path, capture_output=True, text=True, check=False, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return set(json.loads(out.read_text()))


def loaded(modules: set[str], names: tuple[str, ...]) -> list[str]:
    """Which of ``names`` (libraries by top-level name, or modules by full name) are loaded."""
    return sorted(({m.split(".")[0] for m in modules} | modules) & set(names))


@pytest.mark.parametrize(
    ("argv", "name", "needs", "not_needed"),
    [
        (["motor", "--id", "1", "set-a", "--bus", "virtual:imports"], "motor-1",
         ("canflock.nodes.motor", "numba", "canopen", "can", "numpy"), ()),
        (["leader", "set-a", "--bus", "virtual:imports"], "leader",
         ("canflock.nodes.leader", "can", "numpy"), (*COMPILER, "canopen")),
    ],
    ids=["motor", "leader"],
)  # fmt: skip
def test_a_node_imports_none_of_the_heavy_libraries_it_does_not_need(
    argv: list[str], name: str, needs: tuple[str, ...], not_needed: tuple[str, ...], tmp_path: Path
) -> None:
    modules = modules_of(argv, tmp_path / "ready" / name, tmp_path)
    assert loaded(modules, (*NEVER, *not_needed)) == []
    assert set(needs) <= modules  # it did run: the node and what it does need are there


def test_the_broker_imports_none_of_the_heavy_libraries_it_does_not_need(
    tmp_path: Path,
) -> None:
    sock = tmp_path / "seg.sock"
    modules = modules_of(
        ["bus", "serve", str(sock), "set-a", "--log", str(tmp_path / "bus.log")], sock, tmp_path
    )
    assert loaded(modules, (*NEVER, *COMPILER, "canopen")) == []
    assert {"canflock.nodes.broker", "canflock.sim_bus.broker", "can"} <= modules
