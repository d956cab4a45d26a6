"""The example plugin package (examples/canflock-laws), installed beside canflock and found by
its entry points: both laws run in the lockstep simulator and do what they claim."""

from __future__ import annotations

import numpy as np
import pytest

from canflock.control import plugins
from canflock.control.simulate import Trajectory, simulate, simulate_batch
from canflock.rig import scenario_file


@pytest.fixture(scope="module")
def runs() -> dict[str, Trajectory]:
    """Both laws in one batch: one kernel holds them both (one compilation)."""
    scenarios = {
        "super_twisting": scenario_file.load("set-a", ["controller.kind=super_twisting"]),
        "consensus": scenario_file.load(
            "set-a", ["controller.kind=consensus", "topology.kind=chain"]
        ),
    }
    return dict(zip(scenarios, simulate_batch(list(scenarios.values())), strict=True))


def jump_p99(traj: object) -> float:
    """The 99th percentile of |u[k+1] - u[k]| of M1 after t = 1 s: how far u jumps from one
    period to the next (APF + SMC with sgn: 2 k2 = 40, about 950 times a second)."""
    t, u = traj.t, traj.u[0]  # type: ignore[attr-defined]
    return float(np.percentile(np.abs(np.diff(u[t >= 1.0])), 99))


def test_the_laws_are_found_by_their_entry_point_names() -> None:
    for name in ("super_twisting", "consensus"):
        plugin = plugins.resolve(name)
        assert plugin.name == name and plugin.step_ref.startswith("canflock_laws:")
    s = scenario_file.load("set-a", ["controller.kind=super_twisting"])
    assert plugins.kind_of(s.controller) == "super_twisting"


def test_super_twisting_converges_without_the_chattering_of_apf_smc(
    runs: dict[str, Trajectory],
) -> None:
    smc = simulate(scenario_file.load("set-a"))
    sta = runs["super_twisting"]
    assert sta.diverged_at_s is None and max(sta.summary().steady) < 1e-3
    # u of APF + SMC jumps by 2 k2 almost every period; the super-twisting u is continuous
    # (in discrete time it moves by about beta dt a period)
    assert jump_p99(smc) > 30.0 and jump_p99(sta) < 0.05 * jump_p99(smc)
    tv_smc, tv_sta = smc.summary().chattering, sta.summary().chattering  # TV(u) per second
    assert (tv_sta < 0.05 * tv_smc).all()


def test_consensus_tracks_on_a_chain_of_neighbours(runs: dict[str, Trajectory]) -> None:
    traj = runs["consensus"]
    assert traj.diverged_at_s is None and max(traj.summary().steady) < 0.02
