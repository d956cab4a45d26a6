"""`canflock experiment` with its real modes: virtual time (``canflock.studies.experiments.virtual``) and the
real processes on the simulated bus. Checks of the whole chain, on data, never on timing.

Tolerance: J may not decrease by more than 1 % from one delay to the next (on the mean over
repetitions, in virtual time, which is deterministic). How close realtime J comes to virtual
J is a figure of the host's real time, measured by the benchmarks, not asserted here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from canflock.studies.experiments import report as report_module
from canflock.studies.experiments.plan import load_plan
from canflock.studies.experiments.run import run_sweep

MONOTONE_TOLERANCE = 0.01  # J(d_k+1) >= (1 - tol) J(d_k), means over repetitions

SMALL = """
name = "small-virtual"
base = "set-a"
mode = "virtual"
repetitions = 2
seed = 3
duration_s = 1.0

[[axis]]
kind = "delay"
values = [0.0, 0.002]

[[axis]]
kind = "loss"
values = [0.0, 0.05]
"""


@pytest.fixture(autouse=True)
def _no_plots(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests read tables and text: the plots (about a second a PNG) are not drawn
    (tests/studies/test_experiment.py looks at them)."""
    monkeypatch.setattr(report_module, "write_plots", lambda out, plan, records: [])


def rows(out: Path) -> list[dict[str, Any]]:
    data: list[dict[str, Any]] = json.loads((out / "results.json").read_text())
    return data


def test_virtual_mode_gives_identical_tables_for_identical_seeds(tmp_path: Path) -> None:
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    plan = load_plan(str(path))
    a, b = tmp_path / "a", tmp_path / "b"
    run_sweep(plan, a)
    run_sweep(plan, b, jobs=2)
    assert all(r["status"] == "ok" for r in rows(a)), [r["error"] for r in rows(a)]
    assert len(rows(a)) == 8
    assert (a / "results.csv").read_text() == (b / "results.csv").read_text()


def test_delay_degrades_J_of_apf_smc_monotonically_in_sweep_1(tmp_path: Path) -> None:
    plan = load_plan("delay-controllers", repetitions=1).subset(
        lambda p: (
            p.axes["controller"] in ("apf_smc_sgn", "apf_smc_sat")
            and p.axes["jitter_s"] == 0
            and p.axes["delay_s"] in (0.0, 0.001, 0.002, 0.005)
        )
    )
    out = tmp_path / "out"
    run_sweep(plan, out)
    table = rows(out)
    assert all(r["status"] == "ok" for r in table), [r["error"] for r in table]
    for controller in ("apf_smc_sgn", "apf_smc_sat"):
        delays = sorted({r["delay_s"] for r in table if r["controller"] == controller})
        mean = []
        for d in delays:
            js = [r["J"] for r in table if r["controller"] == controller and r["delay_s"] == d]
            mean.append(sum(js) / len(js))
        for d, lo, hi in zip(delays[1:], mean, mean[1:], strict=False):
            assert hi >= (1 - MONOTONE_TOLERANCE) * lo, (controller, d, mean)
        assert mean[-1] > mean[0], (controller, mean)  # 5 ms costs something


MODES = """
name = "small-modes"
base = "set-a"
modes = ["virtual", "realtime"]
repetitions = 1
seed = 0
duration_s = 2.0

[set]
rates.control_hz = 250.0
network.extrapolate_s = 0.5

[[axis]]
kind = "followers"
values = [2]
"""


@pytest.mark.slow
def test_the_realtime_mode_runs_the_rig_and_both_modes_fill_one_table(tmp_path: Path) -> None:
    """The same point in virtual time and as the real processes: one row each, both converged,
    the processes' loop lateness measured, the modes side by side in the report. How close
    their J are is a benchmark figure (bench/bench_rig.py: the rig against lockstep)."""
    path = tmp_path / "modes.toml"
    path.write_text(MODES)
    out = tmp_path / "out"
    run_sweep(load_plan(str(path)), out)
    by_mode = {r["mode"]: r for r in rows(out)}
    assert set(by_mode) == {"virtual", "realtime"}
    assert all(r["status"] == "ok" for r in by_mode.values()), by_mode
    for r in by_mode.values():
        assert r["followers"] == 2 and r["J"] > 0, r
        assert r["t_track_all_s_0.05"] is not None, r  # every follower reached the band
        assert r["latency_n"] > 0 and 0 < r["latency_p50_s"] <= r["latency_p99_s"], r
        assert r["bound_reference_s"] > 0
    real, virtual = by_mode["realtime"], by_mode["virtual"]
    assert real["loop_lateness_p99_s"] is not None  # measured only where processes ran
    assert virtual["loop_lateness_p99_s"] is None
    assert "## Modes against virtual" in (out / "report.md").read_text()
