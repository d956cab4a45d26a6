"""The lockstep simulator with a network in the loop: every follower on its own view of the bus.

On a bus, follower i runs its controller at its own ticks t_ik = k dt + phase_i, on what it has
received by then: the leader's latest reference (extrapolated by its age), and the latest
state frame of each neighbour. Which frames those are depends only on the bus (its schedule of
periodic frames, delays, losses), not on the motors, so it can be worked out before the run:
``NetworkViews`` holds it as plain arrays (this package knows nothing of buses and frames), and
``simulate_network`` runs the compiled kernel (``run_network``, ``canflock.control.kernel``) on it.
``canflock.studies.experiments.virtual`` builds the views from a bus schedule.

Plant, control law and safe stop are the motor processes' (``canflock.nodes.motor``): the same
compiled functions, the same order of operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from canflock.control.kernel import (
    MODE_SAFE_STOP,
    MODE_TRACKING,
    MODE_WAITING,
    WIRE_HI,
    WIRE_LO,
    WIRE_RAW_MAX,
    WIRE_RAW_MIN,
    WIRE_STEP,
)
from canflock.control.law import compile_group, listen_graph
from canflock.control.plant_data import plant_data
from canflock.control.reference import evaluate_reference
from canflock.control.scenario import Scenario
from canflock.control.simulate import (
    DIVERGENCE_LIMIT,
    Trajectory,
    _channel,
    control_grid,
    plant_tables,
)

__all__ = [
    "MODE_SAFE_STOP",
    "MODE_TRACKING",
    "MODE_WAITING",
    "NetworkRun",
    "NetworkViews",
    "WireGrid",
    "ideal_views",
    "simulate_network",
]


@dataclass(frozen=True)
class WireGrid:
    """How a value travels in a frame: clamped to [lo, hi], raw = round(v / step) (half to
    even) clamped to [raw_min, raw_max], received as raw * step. step 0: exactly (clamped)."""

    step: float = 0.0
    lo: float = -np.inf
    hi: float = np.inf
    raw_min: float = -np.inf
    raw_max: float = np.inf

    def __post_init__(self) -> None:
        if not (np.isfinite(self.step) and self.step >= 0):
            raise ValueError(f"WireGrid.step: must be a finite number >= 0 (got {self.step})")
        if not (self.lo <= self.hi and self.raw_min <= self.raw_max):
            raise ValueError("WireGrid: needs lo <= hi and raw_min <= raw_max")

    def packed(self) -> np.ndarray:
        q = np.empty(5)
        q[WIRE_STEP], q[WIRE_LO], q[WIRE_HI] = self.step, self.lo, self.hi
        q[WIRE_RAW_MIN], q[WIRE_RAW_MAX] = self.raw_min, self.raw_max
        return q

    def apply(self, v: np.ndarray) -> np.ndarray:
        """The received values of ``v`` (vectorized, the same arithmetic as the kernel)."""
        v = np.clip(v, self.lo, self.hi)
        if self.step == 0.0:
            return v
        return np.clip(np.rint(v / self.step), self.raw_min, self.raw_max) * self.step


@dataclass(frozen=True, eq=False)
class NetworkViews:
    """What every follower knows at each of its ticks (followers 0-based, ticks k = 0..K).

    phase_s (n,): follower i ticks at k dt + phase_s[i] (the leader at phase 0); mode (n, K+1):
    MODE_WAITING (no reference yet, u = 0), MODE_TRACKING or MODE_SAFE_STOP; theta0, omega0
    (n, K+1): the reference angle (extrapolated to the tick) and speed it uses when tracking;
    nbr_tick (n, n, K+1): the tick of follower j's latest state frame i has received by its
    tick k (-1: none yet); angle, speed: the wire grids of those state frames.
    """

    phase_s: np.ndarray
    mode: np.ndarray
    theta0: np.ndarray
    omega0: np.ndarray
    nbr_tick: np.ndarray
    angle: WireGrid
    speed: WireGrid

    def check(self, n: int, K: int) -> None:
        """ValueError unless the arrays fit n followers and K periods."""
        shapes = {
            "phase_s": (self.phase_s.shape, (n,)),
            "mode": (self.mode.shape, (n, K + 1)),
            "theta0": (self.theta0.shape, (n, K + 1)),
            "omega0": (self.omega0.shape, (n, K + 1)),
            "nbr_tick": (self.nbr_tick.shape, (n, n, K + 1)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"NetworkViews.{name}: shape {got}, expected {want}")
        if np.any(self.nbr_tick > np.arange(K + 1)):
            raise ValueError("NetworkViews.nbr_tick: a state from a later tick than the view")


def ideal_views(s: Scenario, ref_delay: int = 0) -> NetworkViews:
    """Every follower at phase 0 sees the reference of ``ref_delay`` ticks ago and every
    neighbour's state of this tick, on exact wire grids: the lockstep simulator's assumptions
    (for delay 0, ``simulate_network`` then gives ``simulate``'s run)."""
    n, K = s.n, s.steps
    ref = evaluate_reference(s.reference, control_grid(s))
    k = np.clip(np.arange(K + 1) - ref_delay, 0, K)
    exact = WireGrid()
    return NetworkViews(
        phase_s=np.zeros(n),
        mode=np.full((n, K + 1), MODE_TRACKING),
        theta0=np.tile(ref[0, k], (n, 1)),
        omega0=np.tile(ref[1, k], (n, 1)),
        nbr_tick=np.broadcast_to(np.arange(K + 1), (n, n, K + 1)).copy(),
        angle=exact,
        speed=exact,
    )


@dataclass(frozen=True, eq=False)
class NetworkRun:
    """A run on the network: the samples at each follower's own ticks, and the trajectory.

    theta, omega, u, current, mode (n, K+1): follower i at its ticks k dt + phase_s[i] (the
    state at the start of period k, the u held over it). ``trajectory``: the same run on the
    common grid t_k = k dt, as a demo run is scored (``canflock.nodes.summary``): angles,
    speeds and currents interpolated in time, u held, row 0 the leader's reference f(t_k).
    """

    scenario: Scenario
    phase_s: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    u: np.ndarray
    current: np.ndarray
    mode: np.ndarray
    diverged_at_s: float | None
    trajectory: Trajectory

    def safe_stops(self) -> np.ndarray:
        """Transitions into the safe stop, per follower (n,)."""
        stop = self.mode == MODE_SAFE_STOP
        starts = stop[:, 1:] & ~stop[:, :-1]
        return (starts.sum(axis=1) + stop[:, 0]).astype(np.int64)


def _on_grid(t: np.ndarray, ts: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Samples v at times ts, interpolated at t (held before the first sample)."""
    return np.interp(t, ts, v)


def _held(t: np.ndarray, ts: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples (ts, v) at t (the first sample before it)."""
    k = np.clip(np.searchsorted(ts, t + 1e-9, side="right") - 1, 0, v.size - 1)
    return v[k]


def _trajectory(
    s: Scenario,
    views: NetworkViews,
    stop: int,
    samples: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    tab: np.ndarray,
) -> Trajectory:
    """The run on the lockstep simulator's grid: each follower's (theta, omega, current, u)
    samples, taken at its own phase, interpolated (u held) onto the control grid, the
    reference in row 0; NaN from a divergence at tick ``stop`` on (-1: none)."""
    theta, omega, current, u = samples
    n, K1 = u.shape
    t = control_grid(s)
    ref = evaluate_reference(s.reference, t)
    grid_theta = np.empty((n + 1, K1))
    grid_omega = np.empty((n + 1, K1))
    grid_cur = np.empty((n, K1))
    grid_u = np.empty((n, K1))
    grid_theta[0], grid_omega[0] = ref[0], ref[1]
    for i in range(n):
        ts = t + views.phase_s[i]
        grid_theta[i + 1] = _on_grid(t, ts, theta[i])
        grid_omega[i + 1] = _on_grid(t, ts, omega[i])
        grid_cur[i] = _on_grid(t, ts, current[i])
        grid_u[i] = _held(t, ts, u[i])
    if stop >= 0:  # NaN from the divergence on, as the lockstep simulator leaves it
        grid_theta[1:, stop:] = np.nan
        grid_omega[1:, stop:] = np.nan
        grid_cur[:, stop:] = np.nan
        grid_u[:, stop:] = np.nan
    ctrl_cols = slice(0, None, 2 * s.rates.substeps)
    return Trajectory(
        scenario=s,
        t=t,
        theta=grid_theta,
        omega=grid_omega,
        accel_ref=ref[2],
        u=grid_u,
        current=grid_cur,
        a=_channel(s, tab[:, ctrl_cols], "a"),
        b=_channel(s, tab[:, ctrl_cols], "b"),
        diverged_at_s=None if stop < 0 else float(t[stop]),
    )


def simulate_network(scenario: Scenario, views: NetworkViews, stop_gain: float) -> NetworkRun:
    """Run ``scenario`` with every follower on its own view (see the module docstring).

    stop_gain: the safe stop's speed decay rate (1/s), u = -stop_gain omega / b_bar.
    """
    s = scenario
    n, K = s.n, s.steps
    views.check(n, K)
    tab = plant_tables(s)
    pd = plant_data(s)
    law = compile_group([s.controller], [pd.model])
    theta = np.empty((n, K + 1))
    omega = np.empty((n, K + 1))
    current = np.empty((n, K + 1))
    u = np.empty((n, K + 1))
    stop = law.kernels.module.run_network(
        int(law.codes[0]),
        law.params[0],
        listen_graph(s.controller, s.adjacency),
        law.kernels.plant_code(pd.model),
        pd.constants,
        pd.x0,
        tab,
        s.dt,
        s.rates.substeps,
        DIVERGENCE_LIMIT,
        law.n_mem,
        np.ascontiguousarray(views.mode, dtype=np.int64),
        np.ascontiguousarray(views.theta0, dtype=np.float64),
        np.ascontiguousarray(views.omega0, dtype=np.float64),
        np.ascontiguousarray(views.nbr_tick, dtype=np.int64),
        views.angle.packed(),
        views.speed.packed(),
        float(stop_gain),
        pd.gain,
        theta,
        omega,
        current,
        u,
    )
    t = control_grid(s)
    diverged = None if stop < 0 else float(t[stop])
    traj = _trajectory(s, views, stop, (theta, omega, current, u), tab)
    return NetworkRun(
        scenario=s,
        phase_s=views.phase_s,
        theta=theta,
        omega=omega,
        u=u,
        current=current,
        mode=np.asarray(views.mode),
        diverged_at_s=diverged,
        trajectory=traj,
    )
