"""APF force f(e) of eq. 8 (``laws.apf_force``) and the gain checks of the controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.control.controllers import APF, APFSMC, apf_sup, continuous_rho2
from canflock.control.errors import ParamError
from canflock.control.laws import apf_force

K, D, D1 = 30.0, 0.45, 0.1125
RHO2 = continuous_rho2(K, D, D1)

gains = st.tuples(
    st.floats(0.1, 200.0),  # k
    st.floats(0.05, 5.0),  # d
    st.floats(0.05, 0.95),  # d1 / d
).map(lambda g: (g[0], g[1], g[1] * g[2]))


def f(e: float, rho2: float = RHO2, dead_zone: bool = True) -> float:
    return apf_force(e, K, D, D1, rho2, dead_zone)


def test_continuous_rho2_value() -> None:
    """rho2 = k d1 + d1 / (d - d1)^2 equals -(k e + e/(e+d)^2) at e = -d1."""
    assert pytest.approx(K * D1 + D1 / (D - D1) ** 2) == RHO2
    assert pytest.approx(-K * D1 - D1 / (D - D1) ** 2) == -RHO2


@settings(deadline=None, max_examples=80)
@given(gains)
def test_continuous_at_minus_d1_with_default_rho2(g: tuple[float, float, float]) -> None:
    """Eq. 8 with rho2 = continuous_rho2: |f(-d1 - eps) - f(-d1)| -> 0 as eps -> 0."""
    k, d, d1 = g
    rho2 = continuous_rho2(k, d, d1)
    at = apf_force(-d1, k, d, d1, rho2, True)
    assert at == pytest.approx(-rho2, rel=1e-12, abs=1e-12)
    slope = k + (d + d1) / (d - d1) ** 3  # |f'| just right of -d1
    previous = math.inf
    for eps in (1e-3 * d, 1e-5 * d, 1e-7 * d, 1e-9 * d):
        left = apf_force(-d1 - eps, k, d, d1, rho2, True)
        right = apf_force(-d1 + eps, k, d, d1, rho2, True)
        assert abs(left - at) <= 1e-9 * (1 + rho2)
        jump = abs(right - left)
        assert jump <= slope * eps + 1e-9 * (1 + rho2)
        assert jump <= previous + 1e-9 * (1 + rho2)
        previous = jump


@settings(deadline=None, max_examples=50)
@given(gains, st.floats(0.2, 5.0).filter(lambda r: abs(r - 1.0) > 0.05))
def test_jump_at_minus_d1_when_rho2_is_not_the_continuity_value(
    g: tuple[float, float, float], scale: float
) -> None:
    """Any other rho2 leaves a jump of |rho2 - continuous_rho2| at e = -d1."""
    k, d, d1 = g
    rho2 = scale * continuous_rho2(k, d, d1)
    eps = 1e-9 * d
    jump = apf_force(-d1 + eps, k, d, d1, rho2, True) - apf_force(-d1 - eps, k, d, d1, rho2, True)
    assert abs(jump) == pytest.approx(abs(rho2 - continuous_rho2(k, d, d1)), rel=1e-4)


@settings(deadline=None, max_examples=80)
@given(gains, st.floats(1e-6, 1 - 1e-6), st.booleans())
def test_signs_of_eq9(g: tuple[float, float, float], frac: float, dead_zone: bool) -> None:
    """Eq. 9: f > 0 on (0, d), f(0) = 0, f < 0 on (-d, 0)."""
    k, d, d1 = g
    rho2 = continuous_rho2(k, d, d1)
    assert apf_force(0.0, k, d, d1, rho2, dead_zone) == 0.0
    assert apf_force(frac * d, k, d, d1, rho2, dead_zone) > 0.0
    assert apf_force(-frac * d, k, d, d1, rho2, dead_zone) < 0.0


def test_piecewise_values() -> None:
    """-rho2 on (-d, -d1); k e + e/(e+d)^2 on [-d1, d)."""
    for e in (-0.44, -0.3, -0.1126):
        assert f(e) == -RHO2
    for e in (-0.1125, -0.05, 0.0, 0.2, 0.449):
        assert f(e) == pytest.approx(K * e + e / (e + D) ** 2, rel=1e-14)


def test_dead_zone_is_zero_beyond_d() -> None:
    """dead_zone=True: f = 0 for |e| >= d (as printed), including |e| = d."""
    for e in (D, -D, 0.46, -0.46, 3.0, -3.0, 1e6, -1e6):
        assert f(e) == 0.0


def test_without_dead_zone() -> None:
    """No dead zone: the formula continues for e >= d, -rho2 for e <= -d (never the pole)."""
    for e in (D, 0.6, 2.0, 100.0):
        assert f(e, dead_zone=False) == pytest.approx(K * e + e / (e + D) ** 2, rel=1e-14)
    for e in (-D, -D - 1e-12, -0.6, -2.0, -1e6):
        assert f(e, dead_zone=False) == -RHO2
    grid = np.linspace(-5.0, 5.0, 20001)
    values = np.array([f(e, dead_zone=False) for e in grid])
    assert np.all(np.isfinite(values))
    assert values.min() == -RHO2


@settings(deadline=None, max_examples=50)
@given(gains)
def test_sup_is_apf_sup_approached_at_d(g: tuple[float, float, float]) -> None:
    """sup of f on [-d1, d) is k d + 1/(4 d), approached as e -> d (the undefined rho1)."""
    k, d, d1 = g
    rho2 = continuous_rho2(k, d, d1)
    sup = apf_sup(k, d)
    assert sup == pytest.approx(k * d + 1 / (4 * d))
    grid = np.linspace(-d1, d, 2001)[:-1]
    values = np.array([apf_force(e, k, d, d1, rho2, True) for e in grid])
    assert values.max() <= sup * (1 + 1e-12)
    assert np.all(np.diff(values) > 0)  # increasing, so the sup is at the open end
    near = apf_force(d * (1 - 1e-9), k, d, d1, rho2, True)
    assert near == pytest.approx(sup, rel=1e-7)


@pytest.mark.parametrize(
    ("make", "key"),
    [
        (lambda: APF(k=30, d=0.45, d1=0.45), "d1"),
        (lambda: APF(k=30, d=0.45, d1=0.5), "d1"),
        (lambda: APF(k=0, d=0.45, d1=0.1), "k"),
        (lambda: APF(k=-1, d=0.45, d1=0.1), "k"),
        (lambda: APF(k=30, d=0, d1=0.1), "d"),
        (lambda: APF(k=30, d=0.45, d1=0), "d1"),
        (lambda: APF(k=30, d=0.45, d1=0.1, rho2=-1.0), "rho2"),
        (lambda: APF(k=30, d=0.45, d1=0.1, u_max=0.0), "u_max"),
        (lambda: APF(k=math.nan, d=0.45, d1=0.1), "k"),
        (lambda: APFSMC(k1=0, d=0.45, d1=0.1, k2=20, c=20), "k1"),
        (lambda: APFSMC(k1=30, d=0.45, d1=0.6, k2=20, c=20), "d1"),
        (lambda: APFSMC(k1=30, d=0.45, d1=0.1, k2=0, c=20), "k2"),
        (lambda: APFSMC(k1=30, d=0.45, d1=0.1, k2=20, c=-1), "c"),
        (lambda: APFSMC(k1=30, d=0.45, d1=0.1, k2=20, c=20, phi=0), "phi"),
        (lambda: APFSMC(k1=30, d=0.45, d1=0.1, k2=20, c=20, switching="tanh"), "switching"),
    ],
)
def test_controllers_reject_bad_gains(make: object, key: str) -> None:
    """Bad gains raise ParamError naming the key."""
    with pytest.raises(ParamError) as info:
        make()  # type: ignore[operator]
    assert info.value.key == key
    assert str(info.value).startswith(f"{key}: ")


def test_rho2_value_defaults_to_continuity() -> None:
    """rho2=None packs continuous_rho2; an explicit rho2 is kept."""
    assert APF(k=K, d=D, d1=D1).rho2_value == RHO2
    assert APF(k=K, d=D, d1=D1).pack()[4] == RHO2
    assert APF(k=K, d=D, d1=D1, rho2=2.0).rho2_value == 2.0
    assert APFSMC(k1=K, d=D, d1=D1, k2=20, c=20).rho2_value == RHO2
