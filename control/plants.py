"""DC motor plants of the paper: the reduced model (eq. 11) and the full electrical model (eq. 10).

Conventions (used everywhere in canflock):

- ``x1`` is the shaft angle theta in rad, ``x2`` the speed omega in rad/s, ``i`` the armature
  current in A, ``u`` the control output (the plant input of eq. 11).
- Reduced model, eq. 11, with a load torque T_L as a disturbance::

      x1' = x2
      x2' = -a(t) x2 + b(t) u - T_L / J

  with a = km ce / (J R) and b as one of two named forms:

  ``"paper"``  b = ku / (J R), as printed (the default);
  ``"km"``     b = km ku / (J R), the consistent DC-motor model (the torque constant kept).

- Full electrical model, eq. 10: L di/dt = U - R i - ce omega, J omega' = km i - T_L, with the
  armature voltage U = g u. The drive gain g is chosen so that the model tends to the reduced
  model with the *same* a and b as L -> 0: g = ku (``"km"`` form) or g = ku / km (``"paper"``).
  Written with kappa = km / J and lam = R / L::

      x1' = x2
      x2' = kappa i - T_L / J
      i'  = lam ((b(t) u - a(t) x2) / kappa - i)

  so a time-varying a(t) acts as a varying back-EMF constant and b(t) as a varying drive gain.

The DC motor is the built-in plant plugin ``dc_motor`` (``canflock.control.plugins``): its
derivatives are ``canflock.control.dynamics.dc_reduced`` and ``dc_electrical``, which the
kernels of ``canflock.control.compiled`` integrate (RK4) in the lockstep simulator, the virtual
network engine and the motor processes alike; ``PlantModel`` is its parameter class and holds
its hooks (constants, tables: the parameter variation and loads, initial state, input gain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from canflock.control.errors import ParamError, require_finite, require_positive

BForm = Literal["paper", "km"]
PlantKind = Literal["reduced", "electrical"]
B_FORMS: tuple[BForm, ...] = ("paper", "km")

#: pydantic reads this (a plain dict, no import) when a scenario file is validated.
STRICT_DATA = {"extra": "forbid", "allow_inf_nan": False}


@dataclass(frozen=True)
class MotorParams:
    """Nominal parameters of one DC motor (a row of Table 1).

    R_ohm: armature resistance; km_nm_a: torque constant; ce_v_s: back-EMF constant;
    J_kgm2: rotor inertia; ku: drive gain. The nominal a and b follow eq. 11.
    """

    name: str
    R_ohm: float
    km_nm_a: float
    ce_v_s: float
    J_kgm2: float
    ku: float

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("R_ohm", "km_nm_a", "J_kgm2", "ku"):
            require_positive(key, getattr(self, key))
        require_finite("ce_v_s", self.ce_v_s)
        if self.ce_v_s < 0:
            raise ParamError("ce_v_s", f"must be >= 0 (got {self.ce_v_s})")

    @property
    def a(self) -> float:
        """Nominal a = km ce / (J R) in 1/s, eq. 11."""
        return self.km_nm_a * self.ce_v_s / (self.J_kgm2 * self.R_ohm)

    def b(self, form: BForm) -> float:
        """Nominal b in rad/s^2 per unit u, eq. 11, in the named form ("paper" or "km")."""
        if form == "paper":
            return self.ku / (self.J_kgm2 * self.R_ohm)
        if form == "km":
            return self.km_nm_a * self.ku / (self.J_kgm2 * self.R_ohm)
        raise ParamError("b_form", f"unknown form {form!r} (choose from {', '.join(B_FORMS)})")

    def drive_gain(self, form: BForm) -> float:
        """g in U = g u for the electrical model, so that L -> 0 gives the reduced model's b."""
        return self.ku if form == "km" else self.ku / self.km_nm_a


#: Table 1 of the paper: M0 (leader) and the followers M1..M4.
TABLE1: tuple[MotorParams, ...] = (
    MotorParams("M0", 7.77, 6.0, 1.2, 0.6, 11.0),
    MotorParams("M1", 7.77, 6.0, 1.2, 0.6, 11.0),
    MotorParams("M2", 6.0, 6.5, 2.0, 1.2, 16.6),
    MotorParams("M3", 6.5, 7.0, 2.0, 1.07, 15.9),
    MotorParams("M4", 7.0, 5.5, 2.0, 1.0, 16.0),
)


@dataclass(frozen=True)
class PlantModel:
    """Which plant every follower runs: ``reduced`` (eq. 11) or ``electrical`` (eq. 10).

    b_form: "paper" or "km"; None (the default) means "paper" unless the variation reading
    prescribes the km form (see ``canflock.control.variation``).

    inductance_h is the armature inductance L of the electrical model (Table 1 does not give
    one; 0.05 H puts L/R near 7 ms, well below the 0.3-0.6 s mechanical time constants).
    """

    model: PlantKind = "reduced"
    b_form: BForm | None = None
    inductance_h: float = 0.05

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if self.model not in ("reduced", "electrical"):
            raise ParamError("model", f"unknown plant {self.model!r} (reduced or electrical)")
        if self.b_form is not None and self.b_form not in B_FORMS:
            raise ParamError("b_form", f"unknown form {self.b_form!r} (paper or km)")
        require_positive("inductance_h", self.inductance_h)

    # the plant plugin's hooks (canflock.control.plugins.PlantPlugin), each given the validated
    # canflock.control.scenario.Scenario (not imported here: the scenario imports this module)
    def constants(self, scenario: Any) -> np.ndarray:
        """(n, 2): kappa = km / J and lam = R / L of each follower (p of the derivative)."""
        return self.electrical_constants(scenario.motors)

    def tables(self, scenario: Any, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """a(t), b(t) (the scenario's variation around the nominal values of eq. 11, in its b
        form) and w(t) = -T_L / J (its loads), each (n, len(t))."""
        a, b = scenario.variation.evaluate(t, scenario.nominal_a(), scenario.nominal_b())
        return a, b, disturbance(scenario.load, t, scenario.motors)

    def initial(self, scenario: Any) -> np.ndarray:
        """(n, 2) angle and speed, or (n, 3) with the current for the electrical model: the
        scenario's ``initial.current_a``, else the current of electrical equilibrium at u = 0
        (di/dt = 0)."""
        n = scenario.n
        x0 = scenario.initial.state(n)
        if self.model == "reduced":
            return x0[:, :2]
        if not scenario.initial.current_a:
            a, b, _ = self.tables(scenario, np.zeros(1))
            kappa = self.electrical_constants(scenario.motors)[:, 0]
            for i in range(n):
                x0[i, 2] = steady_current(x0[i, 1], 0.0, a[i, 0], b[i, 0], kappa[i])
        return x0

    def input_gain(self, scenario: Any) -> np.ndarray:
        """The nominal b of each follower, in the scenario's b form."""
        return scenario.nominal_b()

    def check(self, scenario: Any) -> None:
        """The b form agrees with the variation reading; RK4 is stable on the electrical pole."""
        req = scenario.variation.required_b_form
        if req is not None and self.b_form not in (None, req):
            raise ParamError(
                "plant.b_form",
                f"the variation reading {scenario.variation.reading!r} uses the {req!r} form of "
                f"b; set plant.b_form = {req!r} or leave it out",
            )
        if not self.rk4_stable(scenario.motors, scenario.dt / scenario.rates.substeps):
            raise ParamError(
                "rates.substeps",
                "RK4 is unstable on the electrical pole R/L at this step; raise substeps or "
                "plant.inductance_h",
            )

    def electrical_constants(self, motors: tuple[MotorParams, ...]) -> np.ndarray:
        """(n, 2) array of kappa = km/J and lam = R/L per motor."""
        return np.array(
            [[m.km_nm_a / m.J_kgm2, m.R_ohm / self.inductance_h] for m in motors], dtype=float
        )

    def rk4_stable(self, motors: tuple[MotorParams, ...], h_s: float) -> bool:
        """Whether RK4 with step h stays stable on the electrical pole -R/L (|h lam| < 2.78)."""
        if self.model == "reduced":
            return True
        return all(h_s * m.R_ohm / self.inductance_h < 2.78 for m in motors)


def steady_current(x2: float, u: float, a: float, b: float, kappa: float) -> float:
    """Armature current at which di/dt = 0 for speed x2 and input u (a natural initial i)."""
    return (b * u - a * x2) / kappa if math.isfinite(kappa) and kappa > 0 else 0.0


def dc_model(params: PlantModel) -> tuple[int, str]:
    """The DC motor plugin's (dim, derivative) for ``params``: eq. 11 or eq. 10."""
    if params.model == "reduced":
        return 2, "canflock.control.dynamics:dc_reduced"
    return 3, "canflock.control.dynamics:dc_electrical"


def disturbance(
    loads: tuple[Any, ...], t: np.ndarray, motors: tuple[MotorParams, ...]
) -> np.ndarray:
    """w(t) = -T_L(t) / J as an (n, len(t)) array (zeros without loads): the loads of
    ``canflock.control.load`` (each one's ``torque(t, n)``) on motors of inertia J."""
    n = len(motors)
    total = np.zeros((n, t.size))
    if not loads:
        return total
    for load in loads:
        total += load.torque(t, n)
    inertia = np.array([m.J_kgm2 for m in motors])[:, None]
    return -total / inertia
