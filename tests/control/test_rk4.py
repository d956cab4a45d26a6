"""Fourth-order convergence of the RK4 plants (eq. 11) and the L -> 0 limit of eq. 10.

Everything runs through the public ``simulate`` with an open-loop controller (u constant, so
the zero-order hold is exact) on one follower whose solution is known in closed form.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from canflock.control.compiled import BUILTIN_DERIVS, kernels_for
from canflock.control.controllers import OpenLoop
from canflock.control.plants import MotorParams, PlantModel
from canflock.control.scenario import Initial, Rates, Scenario
from canflock.control.simulate import Trajectory, simulate
from canflock.control.variation import Sinusoid, Variation

U, X10, X20, DURATION = 0.7, 0.1, 0.3, 2.0
#: ce = 0: a = 0, b = ku / (J R) = 2
NO_EMF = MotorParams("no_emf", R_ohm=1.0, km_nm_a=1.0, ce_v_s=0.0, J_kgm2=1.0, ku=2.0)
#: a = km ce / (J R) = 4, b = 3
LAG = MotorParams("lag", R_ohm=1.0, km_nm_a=2.0, ce_v_s=2.0, J_kgm2=1.0, ku=3.0)
B_AMP, B_FREQ = 1.5, 4.0  # b(t) = 2 + 1.5 sin 4t
FIXED = Variation()


def run(motor: MotorParams, rates: Rates, variation: Variation = FIXED) -> Trajectory:
    return simulate(
        Scenario(
            motors=(motor,),
            controller=OpenLoop(u=U),
            duration_s=DURATION,
            rates=rates,
            initial=Initial(theta_rad=(X10,), omega_rad_s=(X20,)),
            variation=variation,
        )
    )


def exact_no_emf(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x2' = b(t) u with b = b0 + A sin(w t): integrate twice."""
    b0, A, w = NO_EMF.b("paper"), B_AMP, B_FREQ
    x2 = X20 + U * (b0 * t + A / w * (1 - np.cos(w * t)))
    x1 = X10 + X20 * t + U * (b0 * t**2 / 2 + A / w * (t - np.sin(w * t) / w))
    return x1, x2


def exact_lag(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x2' = -a x2 + b u: first-order lag towards b u / a."""
    a, b = LAG.a, LAG.b("paper")
    x_inf = b * U / a
    decay = np.exp(-a * t)
    x2 = x_inf + (X20 - x_inf) * decay
    x1 = X10 + x_inf * t + (X20 - x_inf) * (1 - decay) / a
    return x1, x2


def max_error(traj: Trajectory, exact: object) -> float:
    x1, x2 = exact(traj.t)  # type: ignore[operator]
    return max(np.abs(traj.theta[1] - x1).max(), np.abs(traj.omega[1] - x2).max())


def assert_fourth_order(errors: list[float]) -> None:
    ratios = [errors[i] / errors[i + 1] for i in range(len(errors) - 1)]
    for ratio in ratios:
        assert 12.0 < ratio < 20.0, ratios
        assert 3.5 < math.log2(ratio) < 4.4, ratios


def test_closed_forms_are_consistent() -> None:
    """The closed forms have x1' = x2 (checked by finite differences) and the right start."""
    t = np.linspace(0, DURATION, 20001)
    for exact in (exact_no_emf, exact_lag):
        x1, x2 = exact(t)
        assert x1[0] == pytest.approx(X10) and x2[0] == pytest.approx(X20)
        np.testing.assert_allclose(np.gradient(x1, t)[1:-1], x2[1:-1], atol=1e-6)
    assert NO_EMF.a == 0.0 and LAG.a == 4.0


def test_fourth_order_time_varying_b_over_control_rate() -> None:
    """a = 0, b(t) = b0 + A sin(w t): halving dt (control_hz doubled) cuts the error 16x."""
    variation = Variation(components=(Sinusoid("b", B_AMP, frequency_rad_s=B_FREQ),))
    errors = [
        max_error(run(NO_EMF, Rates(control_hz=hz, substeps=1), variation), exact_no_emf)
        for hz in (5, 10, 20, 40, 80)
    ]
    assert errors[0] > 1e-5  # far from round-off, so the ratios are meaningful
    assert_fourth_order(errors)


def test_fourth_order_time_varying_b_over_substeps() -> None:
    """Same plant, control rate fixed, RK4 substeps doubled."""
    variation = Variation(components=(Sinusoid("b", B_AMP, frequency_rad_s=B_FREQ),))
    errors = [
        max_error(run(NO_EMF, Rates(control_hz=5, substeps=m), variation), exact_no_emf)
        for m in (1, 2, 4, 8)
    ]
    assert_fourth_order(errors)


def test_fourth_order_first_order_lag() -> None:
    """Constant a = 4, b = 3 (fixed parameters): the classic lag solution, h halved."""
    errors = [
        max_error(run(LAG, Rates(control_hz=5, substeps=m)), exact_lag) for m in (2, 4, 8, 16)
    ]
    assert errors[0] > 1e-6
    assert_fourth_order(errors)
    errors_hz = [
        max_error(run(LAG, Rates(control_hz=hz, substeps=1)), exact_lag) for hz in (20, 40, 80)
    ]
    assert_fourth_order(errors_hz)


def test_rk4_step_local_error_is_fifth_order() -> None:
    """One RK4 step of the DC motor's reduced model (the generated plant_advance) with constant
    a, b: local error O(h^5), ratio 32 per halving."""
    a, b, u, x1, x2 = 4.0, 3.0, U, X10, X20
    x_inf = b * u / a
    kernels = kernels_for(())
    code = kernels.plant_code(BUILTIN_DERIVS[0])  # the reduced DC motor
    tab = np.array([[a, b, 0.0]] * 3)
    local = []
    for h in (0.1, 0.05, 0.025):
        x = np.array([x1, x2, 0.0])
        kernels.module.plant_advance(code, x, u, h, 1, tab, 0, np.zeros(2))
        y1, y2 = x[0], x[1]
        decay = math.exp(-a * h)
        e2 = x_inf + (x2 - x_inf) * decay
        e1 = x1 + x_inf * h + (x2 - x_inf) * (1 - decay) / a
        local.append(max(abs(y1 - e1), abs(y2 - e2)))
    for i in range(2):
        assert 26.0 < local[i] / local[i + 1] < 38.0, local


ELEC_MOTOR = MotorParams("elec", R_ohm=2.0, km_nm_a=1.5, ce_v_s=1.0, J_kgm2=0.5, ku=3.0)


@pytest.mark.parametrize("b_form", ["paper", "km"])
@pytest.mark.parametrize("varying", [False, True], ids=["fixed_b", "sinusoid_b"])
def test_electrical_tends_to_reduced_as_inductance_vanishes(b_form: str, varying: bool) -> None:
    """Eq. 10 -> eq. 11 as L -> 0: the speed gap shrinks in proportion to L."""
    comps = (Sinusoid("b", 0.5, frequency_rad_s=3.0, relative=True),) if varying else ()
    common = {
        "motors": (ELEC_MOTOR,),
        "controller": OpenLoop(u=0.8),
        "duration_s": 1.0,
        "rates": Rates(control_hz=1000, substeps=10),
        "initial": Initial(theta_rad=(0.0,), omega_rad_s=(0.2,)),
        "variation": Variation(components=comps),
    }
    reduced = simulate(Scenario(plant=PlantModel(b_form=b_form), **common))  # type: ignore[arg-type]
    gaps = []
    inductances = (4e-3, 2e-3, 1e-3, 5e-4)
    for L in inductances:
        plant = PlantModel(model="electrical", b_form=b_form, inductance_h=L)  # type: ignore[arg-type]
        elec = simulate(Scenario(plant=plant, **common))  # type: ignore[arg-type]
        assert elec.diverged_at_s is None
        np.testing.assert_array_equal(elec.b, reduced.b)
        gaps.append(np.abs(elec.omega[1] - reduced.omega[1]).max())
        assert np.abs(elec.theta[1] - reduced.theta[1]).max() < gaps[-1]
    for i in range(len(gaps) - 1):
        assert 1.7 < gaps[i] / gaps[i + 1] < 2.3, gaps
    per_henry = [g / L for g, L in zip(gaps, inductances, strict=True)]
    assert max(per_henry) / min(per_henry) < 1.1
    assert gaps[-1] < 2e-3
