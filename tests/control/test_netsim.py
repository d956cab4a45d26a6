"""The network kernel: views of an ideal network give the lockstep simulator; each mode and
each delay does what the views say."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from canflock.control.controllers import APFSMC, MasterSlavePID
from canflock.control.netsim import (
    MODE_SAFE_STOP,
    MODE_TRACKING,
    MODE_WAITING,
    NetworkViews,
    WireGrid,
    ideal_views,
    simulate_network,
)
from canflock.control.scenario import Scenario
from canflock.control.simulate import simulate
from canflock.control.topology import Topology
from canflock.control.variation import Variation

SET_A = APFSMC(k1=30.0, d=0.45, d1=0.1125, k2=20.0, c=20.0)
EXACT = WireGrid()


def scenario(**kw: object) -> Scenario:
    base = Scenario(variation=Variation("b1"), controller=SET_A, duration_s=2.0)
    return base.replace(**kw)


@pytest.mark.parametrize(
    "s",
    [
        scenario(),
        scenario(topology=Topology(follower_coupling=0.5)),
        scenario(controller=MasterSlavePID()),
        scenario(controller=dataclasses.replace(SET_A, switching="sat")),
    ],
    ids=["apf_smc", "flocking", "pid", "apf_smc_sat"],
)
def test_ideal_views_give_the_lockstep_simulator(s: Scenario) -> None:
    net = simulate_network(s, ideal_views(s), stop_gain=20.0)
    lock = simulate(s)
    np.testing.assert_array_equal(net.theta, lock.theta[1:])
    np.testing.assert_array_equal(net.u, lock.u)
    np.testing.assert_array_equal(net.trajectory.theta, lock.theta)  # phase 0: no resampling
    assert net.trajectory.summary().J == lock.summary().J


def test_a_delayed_reference_costs_tracking() -> None:
    """Every follower d ticks behind: the tracking error grows with d (the sync error between
    followers, the paper's J, hardly moves: they all lag alike)."""
    s = scenario()
    runs = [simulate_network(s, ideal_views(s, d), 20.0).trajectory.summary() for d in (0, 2, 5)]
    track = [r.J_by_reading["track"] for r in runs]
    assert track[0] < track[1] < track[2]
    assert max(r.J for r in runs) < 1.05 * min(r.J for r in runs)


def test_waiting_and_safe_stop_modes() -> None:
    s = scenario(duration_s=0.5)
    v = ideal_views(s)
    mode = v.mode.copy()
    mode[:, :10] = MODE_WAITING
    mode[:, 200:] = MODE_SAFE_STOP
    theta0 = v.theta0.copy()
    theta0[mode != MODE_TRACKING] = np.nan  # never read outside tracking
    views = NetworkViews(v.phase_s, mode, theta0, v.omega0, v.nbr_tick, EXACT, EXACT)
    run = simulate_network(s, views, stop_gain=20.0)
    assert np.all(run.u[:, :10] == 0.0)
    assert np.all(run.theta[:, :11] == run.theta[:, :1])  # at rest until it moves
    b = s.nominal_b()[:, None]
    np.testing.assert_array_equal(run.u[:, 200:], -20.0 * run.omega[:, 200:] / b)
    assert np.all(np.abs(run.omega[:, -1]) < 0.01 * np.abs(run.omega[:, 200]))  # brought to rest
    assert run.safe_stops().tolist() == [1, 1, 1, 1]
    assert np.isfinite(run.trajectory.theta).all()


def test_neighbour_states_travel_on_the_wire_grid() -> None:
    """Quantized neighbour states differ from exact ones by the grid, no more."""
    s = scenario(topology=Topology(follower_coupling=0.5), duration_s=1.0)
    v = ideal_views(s)
    coarse = WireGrid(step=1e-3)
    q = NetworkViews(v.phase_s, v.mode, v.theta0, v.omega0, v.nbr_tick, coarse, coarse)
    exact, rounded = simulate_network(s, v, 20.0), simulate_network(s, q, 20.0)
    assert not np.array_equal(exact.theta, rounded.theta)
    assert np.max(np.abs(exact.theta - rounded.theta)) < 0.01
    half = WireGrid(step=0.5)  # rounds half to even, as the codec's round()
    np.testing.assert_array_equal(half.apply(np.array([0.25, 0.75, 1.25, -2.0])), [0, 1, 1, -2])
    clamp = WireGrid(step=0.5, lo=-1.0, hi=1.0, raw_min=-2, raw_max=2)
    np.testing.assert_array_equal(clamp.apply(np.array([-7.0, 0.74, 7.0])), [-1.0, 0.5, 1.0])


def test_a_stale_neighbour_is_its_initial_state() -> None:
    """nbr_tick -1 (no frame yet): the neighbour's initial state, as a motor starts with."""
    s = scenario(topology=Topology(kind="chain"), duration_s=0.3)
    v = ideal_views(s)
    never = np.full_like(v.nbr_tick, -1)
    views = NetworkViews(v.phase_s, v.mode, v.theta0, v.omega0, never, EXACT, EXACT)
    run = simulate_network(s, views, 20.0)
    start = s.initial.theta_rad[0]  # follower 2 chases follower 1 where it started
    assert abs(run.theta[1, -1] - start) < 0.01 < abs(run.theta[0, -1] - start)


def test_phases_put_the_trajectory_on_the_common_grid() -> None:
    s = scenario(duration_s=0.5)
    v = ideal_views(s)
    phase = np.array([0.2, 0.4, 0.6, 0.8]) * s.dt
    views = NetworkViews(phase, v.mode, v.theta0, v.omega0, v.nbr_tick, EXACT, EXACT)
    run = simulate_network(s, views, 20.0)
    t = run.trajectory.t
    for i in range(4):
        np.testing.assert_allclose(
            run.trajectory.theta[i + 1], np.interp(t, t + phase[i], run.theta[i])
        )
    assert run.trajectory.theta[1:, 0].tolist() == run.theta[:, 0].tolist()


def test_views_are_checked() -> None:
    s = scenario(duration_s=0.1)
    v = ideal_views(s)
    with pytest.raises(ValueError, match="mode"):
        simulate_network(
            s,
            NetworkViews(v.phase_s, v.mode[:, :-1], v.theta0, v.omega0, v.nbr_tick, EXACT, EXACT),
            20.0,
        )
    ahead = v.nbr_tick + 1
    with pytest.raises(ValueError, match="later tick"):
        simulate_network(
            s, NetworkViews(v.phase_s, v.mode, v.theta0, v.omega0, ahead, EXACT, EXACT), 20.0
        )
    with pytest.raises(ValueError, match="step"):
        WireGrid(step=-1.0)
