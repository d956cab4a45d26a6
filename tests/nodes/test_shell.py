"""The process shell (nodes.shell.run_node) around a node: the same start, run and end for
every node, with its errors as one line and exit code 2. A toy node on python-can's virtual
bus, driven in this process."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from canflock.nodes.errors import SetupError
from canflock.nodes.scheduler import LoopStats, loop_line
from canflock.nodes.shell import Process, run_node, ticks
from canflock.rig.rig import Rig
from canflock.rig.scenario_file import ScenarioFileError, load_rig


class Toy:
    """Ticks five times at 1 kHz, sending a frame each tick, then is done."""

    def __init__(self, proc: Process) -> None:
        self.name, self.bus = proc.name, proc.bus
        self.period_s, self.origin_s, self.done = 1e-3, proc.clock.now(), False
        self.ticks: list[float] = []
        self.closed = False
        proc.on_close = self.close

    def step(self, now: float) -> None:
        import can

        self.ticks.append(now)
        self.bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        self.done = len(self.ticks) >= 5

    def close(self) -> None:
        self.closed = True

    def statistics(self, loop: dict[str, Any] | None) -> dict[str, Any]:
        return {"name": self.name, "ticks": len(self.ticks), "loop": loop}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"t": np.array(self.ticks)}

    def report(self, loop: LoopStats | None) -> str:
        return f"{self.name}: {len(self.ticks)} ticks; {loop_line(loop)}"


def args(out: Path | None) -> argparse.Namespace:
    return argparse.Namespace(out=out, rig="canflock", connect=[], zenoh_config=None)


def rig() -> Rig:
    return load_rig("set-a")


def test_a_node_runs_writes_its_outputs_and_says_its_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="canflock")
    built: list[Toy] = []

    def build(p: Process) -> Toy:
        built.append(Toy(p))
        return built[-1]

    code = run_node(args(tmp_path), "toy", build, ticks, rig=rig, bus_url="virtual:shell-test")
    assert code == 0
    toy = built[0]
    assert len(toy.ticks) == 5 and toy.closed
    assert np.all(np.diff(toy.ticks) > 0)  # one tick per deadline of its grid
    stats = json.loads((tmp_path / "toy.json").read_text())
    assert stats["ticks"] == 5 and stats["loop"]["count"] == 5
    assert np.load(tmp_path / "toy.npz")["t"].size == 5
    lines = [r.getMessage() for r in caplog.records if r.name.startswith("canflock")]
    assert any(line.startswith("toy: 5 ticks; 5 ticks, ") for line in lines), lines


def test_bad_input_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    def bad_rig() -> Rig:
        raise ScenarioFileError("x.toml", "rates.control_hz", "must be > 0 (got -1.0)")

    def refuse(_rig: Rig) -> None:
        raise SetupError("--id 9: the scenario has followers 1..4")

    def never(_p: Process) -> Toy:
        raise AssertionError("the node must not be built")

    assert run_node(args(None), "toy", never, ticks, rig=bad_rig) == 2
    assert capsys.readouterr().err == "canflock: x.toml: rates.control_hz: must be > 0 (got -1.0)\n"
    assert run_node(args(None), "toy", never, ticks, rig=rig, check=refuse) == 2
    assert capsys.readouterr().err == "canflock: --id 9: the scenario has followers 1..4\n"
    assert run_node(args(None), "toy", never, ticks, rig=rig, bus_url="virtual:bad name!") == 2
    assert capsys.readouterr().err.startswith("canflock: ")


def test_outputs_that_cannot_be_written_are_exit_1(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = run_node(args(blocker / "nodes"), "toy", Toy, ticks, rig=rig, bus_url="virtual:s2")
    assert code == 1
