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

The right-hand sides and RK4 steps are compiled with numba in ``canflock.control.kernel``
(``reduced_rhs``, ``electrical_rhs``, ``rk4_reduced``, ``rk4_electrical``): the only plant
equations in the project, called by the lockstep kernel and the motor processes alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from canflock.control.codes import PLANT_ELECTRICAL, PLANT_REDUCED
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

    @property
    def code(self) -> int:
        """Integer code of the plant for the compiled kernel."""
        return PLANT_REDUCED if self.model == "reduced" else PLANT_ELECTRICAL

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
