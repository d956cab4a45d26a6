"""One motor's plant advanced period by period: what a motor process runs in real time.

The lockstep simulator integrates all motors of a scenario over its whole horizon at once;
a motor process only knows its own motor and may run until stopped. ``PlantRunner`` gives it
the same numerics (the compiled ``plant_advance`` of its plant plugin: RK4 substeps with the
control held) with the plant's channel tables (the parameter variation and the loads) computed
window by window, so a run of any length costs a few evaluations per second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from canflock.control.compiled import kernels_for
from canflock.control.plant_data import plant_data, tables
from canflock.control.scenario import Scenario

WINDOW_PERIODS = 1000  # control periods per table window


@dataclass
class PlantState:
    """Angle (rad), speed (rad/s) and the third state (the DC motor's armature current, A; 0
    for a plant of two states) of one motor, views of its state vector x."""

    x: np.ndarray

    @property
    def theta(self) -> float:
        return float(self.x[0])

    @property
    def omega(self) -> float:
        return float(self.x[1])

    @property
    def current(self) -> float:
        return float(self.x[2])

    def as_array(self) -> np.ndarray:
        return self.x[:3].copy()


@dataclass
class PlantRunner:
    """Follower ``index`` (1-based) of a scenario, advanced one control period at a time.

    ``period`` k covers [k dt, (k+1) dt) with u held; ``advance(u, k)`` moves the state from the
    start of period k to its end. The plant's channel tables (the DC motor's a(t), b(t) and
    -T_L/J) on the RK4 half-step grid are evaluated WINDOW_PERIODS periods at a time, for every
    follower as the lockstep simulator does (a variation or load may name followers), and this
    follower's row kept.
    """

    scenario: Scenario
    index: int
    state: PlantState = field(init=False)
    _window: int = field(default=-1, init=False)
    _tab: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        s = self.scenario
        if not 1 <= self.index <= s.n:
            raise ValueError(f"follower {self.index} does not exist (1..{s.n})")
        i = self.index - 1
        pd = plant_data(s)
        self.state = PlantState(pd.x0[i].copy())
        self._pc = np.ascontiguousarray(pd.constants[i])
        #: d(speed')/du of this follower near rest, which the safe stop divides by
        self.gain = float(pd.gain[i])
        self._names = pd.channels
        self._substeps = s.rates.substeps
        self._h = s.dt / self._substeps
        kernels = kernels_for((), [pd.model])
        self._code = kernels.plant_code(pd.model)
        self._advance = kernels.module.plant_advance

    def _tables(self, window: int) -> np.ndarray:
        if window != self._window:
            per = 2 * self._substeps
            j = np.arange(window * WINDOW_PERIODS * per, (window + 1) * WINDOW_PERIODS * per + 1)
            t = j * (self._h / 2.0)
            self._tab = np.ascontiguousarray(tables(self.scenario, t)[self.index - 1])
            self._window = window
        return self._tab

    def parameters(self, t: float) -> tuple[float, float]:
        """The DC motor's a(t), b(t) in effect at time t (at the control instant of its
        period); NaN for a plant without those channels."""
        k = max(0, math.floor(t / self.scenario.dt + 1e-9))
        tab = self._tables(k // WINDOW_PERIODS)
        s0 = 2 * self._substeps * (k % WINDOW_PERIODS)
        a = float(tab[s0, self._names.index("a")]) if "a" in self._names else math.nan
        b = float(tab[s0, self._names.index("b")]) if "b" in self._names else math.nan
        return a, b

    def warm_up(self) -> None:
        """One period of a copy (this runner untouched): numba compiles the plant step, or
        loads it from its on-disk cache, before the node reports ready."""
        PlantRunner(self.scenario, self.index).advance(0.0, 0)

    def advance(self, u: float, period: int) -> PlantState:
        """Integrate period ``period`` with u held; returns the new state."""
        tab = self._tables(period // WINDOW_PERIODS)
        s_base = 2 * self._substeps * (period % WINDOW_PERIODS)
        self._advance(self._code, self.state.x, u, self._h, self._substeps, tab, s_base, self._pc)
        return self.state
