"""`canflock experiment` with its real modes: virtual time (``canflock.studies.experiments.virtual``) and the
real processes on the simulated bus. Checks of the whole chain, on data, never on timing.

Tolerances: J may not decrease by more than 1 % from one delay to the next (on the mean over
repetitions); virtual and realtime J agree within 25 % at zero added delay (the tolerance of
the demo against the lockstep simulator in test_demo.py), when the realtime run kept real time
(no node missed more than 10 % of its deadlines; such a run is repeated, up to 3 times).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from canflock.studies.experiments.plan import load_plan
from canflock.studies.experiments.run import run_sweep

MONOTONE_TOLERANCE = 0.01  # J(d_k+1) >= (1 - tol) J(d_k), means over repetitions
MODES_TOLERANCE = 0.25  # |J_realtime / J_virtual - 1| at zero added delay
REAL_TIME_OVERRUNS = 0.10
ATTEMPTS = 3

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
    plan = load_plan("delay-controllers", repetitions=2).subset(
        lambda p: p.axes["controller"] in ("apf_smc_sgn", "apf_smc_sat") and p.axes["jitter_s"] == 0
    )
    out = tmp_path / "out"
    run_sweep(plan, out, jobs=2)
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


@pytest.mark.slow
def test_virtual_and_realtime_agree_at_zero_added_delay(tmp_path: Path) -> None:
    plan = load_plan("virtual-vs-realtime", repetitions=1).subset(
        lambda p: p.axes["case"] == "nominal"
    )
    out = tmp_path / "out"
    for attempt in range(ATTEMPTS):
        run_sweep(plan, out, fresh=attempt > 0)
        by_mode = {r["mode"]: r for r in rows(out)}
        assert set(by_mode) == {"virtual", "realtime"}
        assert all(r["status"] == "ok" for r in by_mode.values()), by_mode
        overruns = by_mode["realtime"].get("overrun_share_max") or 0.0
        if overruns <= REAL_TIME_OVERRUNS:
            break
    virtual, real = by_mode["virtual"], by_mode["realtime"]
    assert abs(real["J"] / virtual["J"] - 1) <= MODES_TOLERANCE, (virtual["J"], real["J"])
    for r in (virtual, real):
        assert r["t_track_all_s_0.05"] is not None and r["t_track_all_s_0.05"] < 0.5, r
        assert r["latency_n"] > 1000 and 0 < r["latency_p50_s"] < 0.005, r
        assert r["bound_reference_s"] > 0
    assert real["loop_lateness_p99_s"] is not None  # measured only where processes ran
    assert virtual["loop_lateness_p99_s"] is None
    assert "## Modes against virtual" in (out / "report.md").read_text()
