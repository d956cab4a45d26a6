"""canflock.api: the stable names, their docstrings, and each wrapper on a small case."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from canflock import api
from canflock.control.simulate import simulate
from canflock.rig.scenario_file import load_rig
from canflock.studies.experiments import report as report_module
from tests.recording import rig as fake_rig

STABLE = {
    "DemoResult", "Loaded", "Recording", "RecordingError", "Retention", "Rig", "RunData",
    "Scenario",
    "ScenarioFileError", "SweepError", "Trajectory",
    "iter_samples", "load", "read_recording", "read_run", "run_rig", "run_sweep", "simulate",
}  # fmt: skip
RIG = ["rates.control_hz=250", "network.extrapolate_s=0.5"]


def test_all_is_exactly_the_stable_list() -> None:
    assert sorted(api.__all__) == sorted(STABLE)
    assert len(api.__all__) == len(set(api.__all__))


@pytest.mark.parametrize("name", sorted(STABLE))
def test_every_stable_name_is_documented(name: str) -> None:
    doc = getattr(api, name).__doc__
    assert doc and doc.strip(), name


def test_the_module_docstring_has_an_example() -> None:
    assert api.__doc__ and "api.load(" in api.__doc__ and "api.simulate(" in api.__doc__


def test_load_and_simulate_give_the_j_of_the_cli() -> None:
    loaded = api.load("set-a")
    assert isinstance(loaded.rig, api.Rig) and loaded.scenario is loaded.rig.scenario
    J = api.simulate(loaded).summary().J
    assert math.isfinite(J)
    assert J == simulate(load_rig("set-a").scenario).summary().J
    assert api.simulate(loaded.rig).summary().J == J == api.simulate(loaded.scenario).summary().J
    out = subprocess.run(
        [sys.executable, "-m", "canflock.cli", "simulate", "set-a", "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert json.loads(out.stdout)["metrics"]["J"] == pytest.approx(J, rel=1e-12)


def test_overrides_reach_the_rig_and_its_data() -> None:
    loaded = api.load("set-a", RIG)
    assert loaded.rig.scenario.rates.control_hz == 250
    assert loaded.data["rates"]["control_hz"] == 250


@pytest.mark.parametrize(
    ("source", "overrides"),
    [("no-such-preset", ()), ("set-a", ("controller.k2",)), ("set-a", ("colour.x=1",))],
)
def test_a_bad_source_is_a_scenario_file_error(source: str, overrides: tuple[str, ...]) -> None:
    with pytest.raises(api.ScenarioFileError) as err:
        api.load(source, overrides)
    assert isinstance(err.value, ValueError) and str(err.value)


def test_run_rig_on_the_simulated_bus(tmp_path: Path) -> None:
    loaded = api.load("set-a", RIG)
    result = api.run_rig(loaded, tmp_path / "run", 2.0, zenoh=False, part_rows=100)
    assert result.exit_code == 0, (result.dead, result.warnings)
    assert result.dead == {} and result.run == tmp_path / "run"
    assert loaded.data["scenario"].get("duration_s") != 2.0  # the caller's data is untouched
    run = api.read_run(result.run)
    assert run.summary is not None and math.isfinite(run.summary["metrics"]["demo"]["J"])
    assert run.summary == result.summary
    for i in range(1, loaded.scenario.n + 1):
        samples = run.nodes[f"motor-{i}"]
        assert samples and all(isinstance(v, np.ndarray) for v in samples.values())
        assert max(v.size for v in samples.values()) > 100, f"motor-{i}"
        assert f"motor-{i}" in run.stats
        parts = list(api.iter_samples(result.run, f"motor-{i}"))
        assert len(parts) >= 3  # 100 rows each at 250 Hz over 2 s: read back as one
        np.testing.assert_array_equal(
            np.concatenate([p["sample_t"] for p in parts]), samples["sample_t"]
        )
        assert np.all(np.diff(samples["sample_t"]) > 0)  # in order, none twice
    assert "leader" in run.nodes


def test_run_rig_refuses_a_duration_that_is_not_positive(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="seconds"):
        api.run_rig(api.load("set-a"), tmp_path / "run", 0.0)
    assert not (tmp_path / "run").exists()


def test_read_run_of_a_folder_that_is_no_run(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        api.read_run(tmp_path)


def test_read_recording(tmp_path: Path) -> None:
    path = tmp_path / "small.rrd"
    fake_rig.record(path, 20)
    rec = api.read_recording(path)
    assert isinstance(rec, api.Recording) and rec.complete
    assert any(e.bus_time_ns.size == 20 for e in rec.entities.values())
    with pytest.raises(api.RecordingError):
        api.read_recording(tmp_path / "none.rrd")


TINY = """
name = "tiny"
base = "set-a"
repetitions = 1
duration_s = 0.5

[[axis]]
kind = "loss"
values = [0.0, 0.1]
"""


def test_run_sweep_in_virtual_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(report_module, "write_plots", lambda out, plan, records: [])
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(TINY)
    outcome = api.run_sweep(sweep, tmp_path / "out")
    assert (outcome.total, outcome.ran, outcome.failed) == (2, 2, 0)
    assert (tmp_path / "out" / "report.md").exists()
    with pytest.raises(api.SweepError):
        api.run_sweep(tmp_path / "missing.toml", tmp_path / "out2")
