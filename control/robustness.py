"""Robustness check of a scenario (PAPER-NOTES): can b cross zero, is k2 large enough.

The reaching condition of eq. 16-19 is circular as printed (Delta_f of eq. 17 contains k2).
A usable sufficient condition, from s' = c e2 + x_d'' + a x2 - b u1 - b k2 sgn(s) with
b >= b_bar - delta2 > 0:

    k2 (b_bar - delta2) >= F + eta,   F = sup |x_d'' + a x2 + c e2 - b u1|

It needs delta2 < b_bar; where b can reach zero no k2 is enough, and every controller here
turns into positive feedback while b < 0. Both sides are measured along a simulated
trajectory: b_bar - delta2 as the smallest b(t) the run saw (the same for a symmetric
variation, tighter for a one-sided one), F as the sup the proof assumes, evaluated where the
system actually went. ``k2_required`` covers the whole run, ``k2_required_sliding`` only the
time after s first crosses zero (the sliding phase, after the reaching time).

Two more checks: the discrete boundary layer sat(s/phi) is unstable when b k2 Ts / phi > 2;
and APF alone has the closed loop e'' + a e' + b K e = forcing near e = 0, with
K = k + 1/d^2, so its damping ratio zeta = a / (2 sqrt(b K)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from canflock.control.controllers import APF, APFSMC
from canflock.control.laws import apf_part
from canflock.control.scenario import Scenario
from canflock.control.variation import first_sign_change


@dataclass(frozen=True)
class Robustness:
    """Per-follower arrays (n,) unless said otherwise; None where it does not apply."""

    b_nominal: np.ndarray
    b_min: np.ndarray
    delta2: np.ndarray
    b_crosses_zero_at_s: float | None
    b_negative_fraction: float
    F: np.ndarray | None = None
    k2: float | None = None
    k2_required: np.ndarray | None = None
    k2_required_sliding: np.ndarray | None = None
    condition_holds: bool | None = None
    boundary_layer_ratio: float | None = None
    apf_zeta: np.ndarray | None = None
    apf_omega_n: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready values (inf as None)."""

        def arr(x: np.ndarray | None) -> list[float | None] | None:
            if x is None:
                return None
            return [float(v) if math.isfinite(v) else None for v in x]

        return {
            "b_nominal": arr(self.b_nominal),
            "b_min": arr(self.b_min),
            "delta2": arr(self.delta2),
            "b_crosses_zero_at_s": self.b_crosses_zero_at_s,
            "b_negative_fraction": self.b_negative_fraction,
            "F": arr(self.F),
            "k2": self.k2,
            "k2_required": arr(self.k2_required),
            "k2_required_sliding": arr(self.k2_required_sliding),
            "condition_holds": self.condition_holds,
            "boundary_layer_ratio": self.boundary_layer_ratio,
            "apf_zeta": arr(self.apf_zeta),
            "apf_omega_n_rad_s": arr(self.apf_omega_n),
            "warnings": list(self.warnings),
        }


def _required(F: np.ndarray, margin: np.ndarray, eta: float) -> np.ndarray:
    """(F + eta) / margin, inf where the margin (smallest b) is not positive."""
    safe = np.where(margin > 0, margin, 1.0)
    return np.where(margin > 0, (F + eta) / safe, np.inf)


def check(
    scenario: Scenario,
    t: np.ndarray,
    theta: np.ndarray,
    omega: np.ndarray,
    accel_ref: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
) -> Robustness:
    """The robustness report of a scenario along a trajectory (arrays as in Trajectory)."""
    b_nom = scenario.nominal_b()
    a_nom = scenario.nominal_a()
    finite = np.isfinite(theta[1:]).all(axis=0)
    b_min = b.min(axis=1)
    delta2 = np.abs(b - b_nom[:, None]).max(axis=1)
    cross = first_sign_change(t, b)
    neg_frac = float((b <= 0).any(axis=0).mean())
    warnings: list[str] = []
    if cross is not None:
        warnings.append(
            f"b(t) reaches zero at t = {cross:.3f} s and is <= 0 for {100 * neg_frac:.1f} % of the "
            f"run: the control direction flips and no gain can keep the loop stable"
        )
    ctrl = scenario.controller
    out: dict[str, object] = {}
    if isinstance(ctrl, APF | APFSMC):
        k = ctrl.k if isinstance(ctrl, APF) else ctrl.k1
        K = k + 1.0 / ctrl.d**2
        wn = np.sqrt(np.maximum(b_nom, 0.0) * K)
        out["apf_omega_n"] = wn
        out["apf_zeta"] = np.where(wn > 0, a_nom / (2 * np.where(wn > 0, wn, 1.0)), np.inf)
    if isinstance(ctrl, APFSMC):
        A = ctrl.graph(scenario.adjacency)
        u1 = np.empty((scenario.n, t.size))
        th = np.ascontiguousarray(np.nan_to_num(theta))
        apf_part(ctrl.pack(), A, th, u1)
        e2 = omega[:1] - omega[1:]
        expr = accel_ref[None, :] + a * omega[1:] + ctrl.c * e2 - b * u1
        size = np.where(finite[None, :], np.abs(expr), 0.0)
        F = size.max(axis=1)
        margin = b_min
        s_surf = ctrl.c * (theta[:1] - theta[1:]) + e2
        F_slide = np.full(scenario.n, np.nan)
        for i in range(scenario.n):  # from the first crossing of s = 0 (the reaching time)
            flips = np.flatnonzero(np.diff(np.sign(s_surf[i])) != 0)
            if flips.size:
                F_slide[i] = size[i, flips[0] + 1 :].max()
        required = _required(F, margin, scenario.metrics.eta)
        holds = bool(np.all(ctrl.k2 >= required))
        out.update(
            F=F,
            k2=ctrl.k2,
            k2_required=required,
            condition_holds=holds,
            k2_required_sliding=_required(F_slide, margin, scenario.metrics.eta),
        )
        if not holds:
            worst = float(np.max(required))
            need = (
                "no k2 is enough (b reaches 0)" if not np.isfinite(worst) else f"k2 >= {worst:.3g}"
            )
            warnings.append(f"sliding-mode reaching condition fails for k2 = {ctrl.k2:g}: {need}")
        if ctrl.switching == "sat":
            ratio = float(np.nanmax(b) * ctrl.k2 * scenario.dt / ctrl.phi)
            out["boundary_layer_ratio"] = ratio
            if ratio > 2:
                warnings.append(
                    f"discrete boundary layer unstable: b k2 Ts / phi = {ratio:.2f} > 2 (raise phi)"
                )
    return Robustness(
        b_nominal=b_nom,
        b_min=b_min,
        delta2=delta2,
        b_crosses_zero_at_s=cross,
        b_negative_fraction=neg_frac,
        warnings=warnings,
        **out,  # type: ignore[arg-type]
    )
