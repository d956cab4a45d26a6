"""A scenario: everything the control core needs to run one rig, as validated data.

The same object drives the lockstep simulator (here) and, through the scenario file
(``canflock.rig.scenario_file``), every process of the distributed rig. Construction checks
everything that can be checked before a run and raises ``ParamError`` naming the key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from canflock.control import plugins
from canflock.control.controllers import APF, APFSMC, Controller
from canflock.control.errors import ParamError, require_finite, require_positive
from canflock.control.load import Load
from canflock.control.metrics import MetricsConfig
from canflock.control.plants import STRICT_DATA, TABLE1, BForm, MotorParams, PlantModel
from canflock.control.reference import Reference, Sine
from canflock.control.topology import Topology
from canflock.control.variation import Variation

#: Initial follower angles of the paper's simulations (M1..M4), rad. Speeds are not given: 0.
PAPER_THETA0 = (-0.1, -0.2, -0.25, -0.4)


@dataclass(frozen=True)
class Rates:
    """control_hz: controller rate (ZOH); substeps: RK4 plant steps per control period."""

    control_hz: float = 1000.0
    substeps: int = 2

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        require_positive("control_hz", self.control_hz)
        if self.substeps < 1:
            raise ParamError("substeps", f"must be >= 1 (got {self.substeps})")


@dataclass(frozen=True)
class Initial:
    """Initial follower state. Empty omega/current mean zeros (the paper gives no speeds).

    theta_rad: angles, rad; omega_rad_s: speeds, rad/s; current_a: armature currents of the
    electrical plant, A.
    """

    theta_rad: tuple[float, ...] = PAPER_THETA0
    omega_rad_s: tuple[float, ...] = ()
    current_a: tuple[float, ...] = ()

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("theta_rad", "omega_rad_s", "current_a"):
            for k, v in enumerate(getattr(self, key)):
                require_finite(f"{key}[{k}]", v)

    def state(self, n: int) -> np.ndarray:
        """(n, 3) initial (angle, speed, current)."""
        x = np.zeros((n, 3))
        x[:, 0] = self.theta_rad
        if self.omega_rad_s:
            x[:, 1] = self.omega_rad_s
        if self.current_a:
            x[:, 2] = self.current_a
        return x


def _default_controller() -> Controller:
    return APFSMC(k1=30.0, d=0.45, d1=0.1125, k2=20.0, c=20.0)


@dataclass(frozen=True)
class Scenario:
    """One rig: followers, plant, variation, load, reference, graph, controller, rates.

    duration_s is the simulated (or run) time; metrics.horizon_s defaults to it.

    name: what the command line's output and the reports call the scenario; description: one
    line about it (``canflock scenario list`` shows it); seed: the scenario's seed (a sweep
    sets it for each repetition; random-walk components and bus faults take their own).
    """

    name: str = "scenario"
    description: str = ""
    duration_s: float = 10.0
    seed: int = 0
    motors: tuple[MotorParams, ...] = TABLE1[1:]
    plant: PlantModel | Any = field(default_factory=PlantModel)
    variation: Variation = field(default_factory=Variation)
    load: tuple[Load, ...] = ()
    reference: Reference = field(default_factory=Sine)
    topology: Topology = field(default_factory=Topology)
    controller: Controller = field(default_factory=_default_controller)
    rates: Rates = field(default_factory=Rates)
    initial: Initial = field(default_factory=Initial)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        require_positive("duration_s", self.duration_s)
        if self.seed < 0:
            raise ParamError("seed", f"must be >= 0 (got {self.seed})")
        n = len(self.motors)
        if n < 1:
            raise ParamError("motors", "needs at least one follower")
        try:
            plugins.plugin_of(self.controller)
        except plugins.PluginError as exc:
            raise ParamError("controller", str(exc)) from None
        self._check_initial(n)
        try:
            plant = plugins.plant_of(self.plant)
        except plugins.PluginError as exc:
            raise ParamError("plant", str(exc)) from None
        try:
            A = self.topology.matrix(n)
        except ParamError as exc:
            raise exc.within("topology") from None
        self._check_components(n)
        self._check_dead_zone(A)
        if self.metrics.horizon_s is not None and self.metrics.horizon_s > self.duration_s + 1e-9:
            raise ParamError(
                "metrics.horizon_s",
                f"is longer than the run ({self.metrics.horizon_s} s > duration_s = "
                f"{self.duration_s} s)",
            )
        if self.steps < 1:
            raise ParamError("duration_s", "is shorter than one control period")
        plant.check(self.plant, self)

    def _check_initial(self, n: int) -> None:
        init = self.initial
        if len(init.theta_rad) != n:
            raise ParamError(
                "initial.theta_rad", f"has {len(init.theta_rad)} values for {n} followers"
            )
        for key in ("omega_rad_s", "current_a"):
            vals = getattr(init, key)
            if vals and len(vals) != n:
                raise ParamError(f"initial.{key}", f"has {len(vals)} values for {n} followers")

    def _check_components(self, n: int) -> None:
        for k, comp in enumerate(self.variation.components):
            for m in comp.motors:
                if not 1 <= m <= n:
                    raise ParamError(
                        f"variation.components[{k}].motors", f"follower {m} does not exist (1..{n})"
                    )
        for k, load in enumerate(self.load):
            for m in load.motors:
                if not 1 <= m <= n:
                    raise ParamError(f"load[{k}].motors", f"follower {m} does not exist (1..{n})")

    def _check_dead_zone(self, A: np.ndarray) -> None:
        """With the printed dead zone, an initial error beyond d means no control at all."""
        ctrl = self.controller
        if not isinstance(ctrl, APF | APFSMC) or not ctrl.dead_zone:
            return
        theta = np.concatenate(
            ([self.reference.evaluate(np.zeros(1))[0, 0]], self.initial.theta_rad)
        )
        G = ctrl.graph(A)
        errs = [abs(theta[j] - theta[i]) for i, j in zip(*np.nonzero(G), strict=True)]
        worst = max(errs, default=0.0)
        if worst >= ctrl.d:
            raise ParamError(
                "controller.d",
                f"must be larger than the largest initial error ({worst:.4g} rad): with the "
                f"printed dead zone f = 0 for |e| >= d, so those followers get no control "
                f"(raise d or set dead_zone = false)",
            )

    # derived quantities -------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of followers."""
        return len(self.motors)

    @property
    def dt(self) -> float:
        """Control period in s."""
        return 1.0 / self.rates.control_hz

    @property
    def steps(self) -> int:
        """Number of control periods K (the run has K+1 control instants)."""
        return round(self.duration_s * self.rates.control_hz)

    @property
    def b_form(self) -> BForm:
        """The b form in use: the plant's, else the reading's, else "paper"."""
        own = self.plant.b_form if isinstance(self.plant, PlantModel) else None
        return own or self.variation.required_b_form or "paper"

    @property
    def adjacency(self) -> np.ndarray:
        """The scenario graph, (n+1) x (n+1)."""
        return self.topology.matrix(self.n)

    def nominal_a(self) -> np.ndarray:
        """a_bar per follower (n,)."""
        return np.array([m.a for m in self.motors])

    def nominal_b(self) -> np.ndarray:
        """b_bar per follower (n,) in the scenario's b form."""
        return np.array([m.b(self.b_form) for m in self.motors])

    def replace(self, **changes: object) -> Scenario:
        """A copy with fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def with_controller(self, controller: Controller) -> Scenario:
        """The same rig under another controller."""
        return self.replace(controller=controller)

    def uses_apf(self) -> bool:
        """True for controllers with an APF part (APF, APF+SMC)."""
        return isinstance(self.controller, APF | APFSMC)
