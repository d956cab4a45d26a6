"""One motor's plant advanced period by period: what a motor process runs in real time.

The lockstep simulator integrates all motors of a scenario over its whole horizon at once;
a motor process only knows its own motor and may run until stopped. ``PlantRunner`` gives it
the same numerics (``kernel.plant_advance``: RK4 substeps with the control held) with the
variation and load tables of the scenario computed window by window, so a run of any length
costs a few evaluations per second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from canflock.control.codes import PLANT_REDUCED
from canflock.control.kernel import plant_advance
from canflock.control.load import disturbance
from canflock.control.plants import steady_current
from canflock.control.scenario import Scenario

WINDOW_PERIODS = 1000  # control periods per table window


@dataclass
class PlantState:
    """Angle (rad), speed (rad/s), armature current (A) of one motor."""

    theta: float
    omega: float
    current: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.theta, self.omega, self.current])


@dataclass
class PlantRunner:
    """Follower ``index`` (1-based) of a scenario, advanced one control period at a time.

    ``period`` k covers [k dt, (k+1) dt) with u held; ``advance(u, k)`` moves the state from the
    start of period k to its end. The tables of a(t), b(t) and -T_L/J on the RK4 half-step grid
    are evaluated WINDOW_PERIODS periods at a time, exactly as the lockstep simulator does.
    """

    scenario: Scenario
    index: int
    state: PlantState = field(init=False)
    _window: int = field(default=-1, init=False)
    _tabs: tuple[np.ndarray, np.ndarray, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        s = self.scenario
        if not 1 <= self.index <= s.n:
            raise ValueError(f"follower {self.index} does not exist (1..{s.n})")
        i = self.index - 1
        x0 = s.initial.state(s.n)[i]
        self.state = PlantState(float(x0[0]), float(x0[1]), float(x0[2]))
        self._motor = s.motors[i : i + 1]
        self._a_nom = s.nominal_a()[i : i + 1]
        self._b_nom = s.nominal_b()[i : i + 1]
        self._substeps = s.rates.substeps
        self._h = s.dt / self._substeps
        self._reduced = s.plant.code == PLANT_REDUCED
        kappa, lam = s.plant.electrical_constants(s.motors)[i]
        self._kappa, self._lam = float(kappa), float(lam)
        if not self._reduced and not s.initial.current_a:
            a0, b0 = self.parameters(0.0)
            self.state.current = steady_current(self.state.omega, 0.0, a0, b0, self._kappa)

    def _tables(self, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if window != self._window:
            s = self.scenario
            per = 2 * self._substeps
            j = np.arange(window * WINDOW_PERIODS * per, (window + 1) * WINDOW_PERIODS * per + 1)
            t = j * (self._h / 2.0)
            a, b = s.variation.evaluate(t, self._a_nom, self._b_nom)
            w = disturbance(s.load, t, self._motor)
            self._tabs = (a[0].copy(), b[0].copy(), w[0].copy())
            self._window = window
        return self._tabs

    def parameters(self, t: float) -> tuple[float, float]:
        """a(t), b(t) in effect at time t (at the control instant of its period)."""
        k = max(0, math.floor(t / self.scenario.dt + 1e-9))
        a, b, _ = self._tables(k // WINDOW_PERIODS)
        s0 = 2 * self._substeps * (k % WINDOW_PERIODS)
        return float(a[s0]), float(b[s0])

    def warm_up(self) -> None:
        """One period of a copy (this runner untouched): numba compiles the plant step, or
        loads it from its on-disk cache, before the node reports ready."""
        PlantRunner(self.scenario, self.index).advance(0.0, 0)

    def advance(self, u: float, period: int) -> PlantState:
        """Integrate period ``period`` with u held; returns the new state."""
        a, b, w = self._tables(period // WINDOW_PERIODS)
        s_base = 2 * self._substeps * (period % WINDOW_PERIODS)
        st = self.state
        st.theta, st.omega, st.current = plant_advance(
            self._reduced, st.theta, st.omega, st.current, u, self._h, self._substeps,
            a, b, w, s_base, self._kappa, self._lam,
        )  # fmt: skip
        return st
