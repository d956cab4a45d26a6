"""Reference profiles: exact derivatives, boundary values, validation, scenario files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from canflock.control.errors import ParamError
from canflock.control.reference import (
    REFERENCES,
    MultiSine,
    Ramp,
    SCurve,
    Sine,
    Step,
    Trapezoid,
)
from canflock.rig import scenario_file as sf

H = 1e-5  # grid step of the numerical derivatives, s


def grid(t0: float, t1: float) -> np.ndarray:
    return np.arange(t0, t1, H)


def assert_derivatives(x: np.ndarray, t: np.ndarray, keep: np.ndarray, scale: float) -> None:
    """x[1] = d/dt x[0] and x[2] = d/dt x[1] on the grid points where ``keep`` holds."""
    v_num, a_num = np.gradient(x[0], t), np.gradient(x[1], t)
    np.testing.assert_allclose(x[1][keep], v_num[keep], atol=1e-6 * scale, rtol=0)
    np.testing.assert_allclose(x[2][keep], a_num[keep], atol=1e-4 * scale, rtol=0)


def away_from(t: np.ndarray, *breaks: float, margin: float = 5 * H) -> np.ndarray:
    keep = np.ones(t.shape, dtype=bool)
    keep[:2] = keep[-2:] = False
    for b in breaks:
        keep &= np.abs(t - b) > margin
    return keep


# --- the sines keep their behaviour --------------------------------------------------------


def test_sine_is_the_papers_reference() -> None:
    t = np.linspace(0.0, 7.0, 50)
    np.testing.assert_allclose(Sine().evaluate(t), [np.sin(t), np.cos(t), -np.sin(t)])


def test_multisine_is_a_sum_of_sines() -> None:
    t = np.linspace(0.0, 7.0, 50)
    m = MultiSine((1.0, 0.5), (1.0, 3.0), (0.0, 0.2), offset_rad=0.1)
    want = Sine(1.0, 1.0).evaluate(t) + Sine(0.5, 3.0, 0.2).evaluate(t)
    want[0] += 0.1
    np.testing.assert_allclose(m.evaluate(t), want)


# --- exact derivatives against numerical ones ----------------------------------------------


@pytest.mark.parametrize(
    ("ref", "breaks", "span"),
    [
        (Step(0.7, time_s=0.4, offset_rad=-0.2), (0.4,), (0.0, 1.0)),
        (Ramp(1.5, start_s=0.3, offset_rad=0.1), (0.3,), (0.0, 1.0)),
        (Ramp(-2.0), (0.0,), (-0.5, 0.5)),
        (Trapezoid(2.0, 1.0, 4.0, start_s=0.2), (0.2, 0.45, 2.2, 2.45), (0.0, 2.7)),
        (Trapezoid(-2.0, 1.0, 4.0, offset_rad=0.5), (0.0, 0.25, 2.0, 2.25), (-0.2, 2.5)),
        (Trapezoid(0.1, 1.0, 4.0), (0.0, math.sqrt(0.1 / 4), 2 * math.sqrt(0.1 / 4)), (-0.1, 0.4)),
        (SCurve(1.2, 0.8, start_s=0.1, offset_rad=-0.3), (0.1, 0.9), (0.0, 1.0)),
        (SCurve(-3.0, 2.0), (0.0, 2.0), (-0.3, 2.3)),
    ],
    ids=lambda p: type(p).__name__ if hasattr(p, "evaluate") else None,
)
def test_speed_and_acceleration_are_derivatives_of_position(
    ref: Step | Ramp | Trapezoid | SCurve, breaks: tuple[float, ...], span: tuple[float, float]
) -> None:
    t = grid(*span)
    x = ref.evaluate(t)
    assert x.shape == (3, t.size)
    scale = max(1.0, float(np.abs(x).max()))
    assert_derivatives(x, t, away_from(t, *breaks), scale)


def test_evaluate_is_vectorized_pointwise() -> None:
    """Each column of evaluate(t) is what evaluate gives for that t alone."""
    t = np.linspace(-0.5, 3.0, 37)
    for ref in (Step(1.0, 0.5), Ramp(2.0, 0.5), Trapezoid(1.0, 1.0, 2.0, 0.1), SCurve(1.0, 2.0)):
        whole = ref.evaluate(t)
        for k, tk in enumerate(t):
            np.testing.assert_array_equal(whole[:, k], ref.evaluate(np.array([tk]))[:, 0])


# --- boundary values -----------------------------------------------------------------------


def test_step_jumps_at_its_time_without_derivatives() -> None:
    x = Step(0.7, time_s=0.4, offset_rad=-0.2).evaluate(np.array([0.0, 0.3999, 0.4, 5.0]))
    np.testing.assert_allclose(x[0], [-0.2, -0.2, 0.5, 0.5])
    assert not x[1:].any()


def test_ramp_starts_at_start() -> None:
    x = Ramp(1.5, start_s=0.3, offset_rad=0.1).evaluate(np.array([0.0, 0.3, 1.3]))
    np.testing.assert_allclose(x, [[0.1, 0.1, 1.6], [0.0, 1.5, 1.5], [0.0, 0.0, 0.0]])


def test_trapezoid_reaches_distance_at_duration_and_cruises_at_v_max() -> None:
    ref = Trapezoid(2.0, 1.0, 4.0)
    # t_acc = v/a = 0.25 s covering v^2/(2a) = 0.125 rad twice, cruise (2 - 0.25) / 1 = 1.75 s
    assert ref.phases() == (0.25, 1.75, 1.0)
    assert ref.duration_s == 2.25 and ref.peak_speed_rad_s == 1.0
    end = ref.evaluate(np.array([ref.duration_s, ref.duration_s + 10.0]))
    np.testing.assert_array_equal(end, [[2.0, 2.0], [0.0, 0.0], [0.0, 0.0]])
    t = grid(0.0, ref.duration_s)
    x = ref.evaluate(t)
    assert x[1].max() == 1.0 and np.abs(x[2]).max() == 4.0
    mid = ref.evaluate(np.array([0.25, 1.125, 2.0]))
    np.testing.assert_allclose(mid[0], [0.125, 1.0, 1.875])
    np.testing.assert_allclose(mid[1], [1.0, 1.0, 1.0])


def test_short_trapezoid_is_triangular_with_peak_sqrt_d_a() -> None:
    ref = Trapezoid(0.1, 1.0, 4.0, start_s=1.0, offset_rad=0.3)
    t_acc = math.sqrt(0.1 / 4.0)
    assert ref.phases() == pytest.approx((t_acc, 0.0, math.sqrt(0.1 * 4.0)), rel=1e-15)
    assert ref.duration_s == pytest.approx(2 * t_acc, rel=1e-15)
    x = ref.evaluate(np.array([1.0 + t_acc, 1.0 + ref.duration_s]))
    np.testing.assert_allclose(x[:, 0], [0.35, math.sqrt(0.4), -4.0])
    np.testing.assert_allclose(x[:, 1], [0.4, 0.0, 0.0], atol=1e-15)
    assert ref.peak_speed_rad_s == pytest.approx(math.sqrt(0.4))
    assert ref.peak_speed_rad_s < ref.v_max_rad_s


def test_negative_trapezoid_mirrors_the_positive_one() -> None:
    t = np.linspace(-1.0, 4.0, 101)
    fwd = Trapezoid(2.0, 1.0, 4.0).evaluate(t)
    back = Trapezoid(-2.0, 1.0, 4.0, offset_rad=1.0).evaluate(t)
    np.testing.assert_allclose(back, -fwd + np.array([[1.0], [0.0], [0.0]]))
    assert Trapezoid(-2.0, 1.0, 4.0).duration_s == 2.25


def test_zero_distance_trapezoid_holds() -> None:
    ref = Trapezoid(0.0, 1.0, 1.0, offset_rad=0.2)
    assert ref.duration_s == 0.0
    np.testing.assert_array_equal(
        ref.evaluate(np.array([-1.0, 0.0, 1.0])), [[0.2] * 3, [0.0] * 3, [0.0] * 3]
    )


def test_scurve_endpoints_rest_and_midpoint() -> None:
    ref = SCurve(1.2, 0.8, start_s=0.1, offset_rad=-0.3)
    x = ref.evaluate(np.array([-5.0, 0.1, 0.5, 0.9, 9.0]))
    np.testing.assert_allclose(x[0], [-0.3, -0.3, 0.3, 0.9, 0.9], atol=1e-15)
    np.testing.assert_allclose(x[1], [0.0, 0.0, 1.875 * 1.2 / 0.8, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(x[2], [0.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)
    # the peak acceleration 10/sqrt(3) D/T^2 at tau = (3 - sqrt 3)/6
    tau = (3 - math.sqrt(3)) / 6
    acc = ref.evaluate(np.array([0.1 + tau * 0.8]))[2, 0]
    assert acc == pytest.approx(10 / math.sqrt(3) * 1.2 / 0.64)


# --- validation ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "key"),
    [
        (lambda: Step(math.nan), "amplitude_rad"),
        (lambda: Step(1.0, time_s=math.inf), "time_s"),
        (lambda: Ramp(1.0, offset_rad=math.nan), "offset_rad"),
        (lambda: Ramp(math.inf), "slope_rad_s"),
        (lambda: Trapezoid(1.0, 0.0, 1.0), "v_max_rad_s"),
        (lambda: Trapezoid(1.0, 1.0, -2.0), "a_max_rad_s2"),
        (lambda: Trapezoid(math.nan, 1.0, 1.0), "distance_rad"),
        (lambda: Trapezoid(1e300, 1e-300, 1.0), "distance_rad"),
        (lambda: Trapezoid(1.0, 1.0, 1.0, start_s=math.nan), "start_s"),
        (lambda: SCurve(1.0, 0.0), "duration_s"),
        (lambda: SCurve(math.inf, 1.0), "distance_rad"),
    ],
)
def test_validation_names_the_key(make: object, key: str) -> None:
    with pytest.raises(ParamError) as err:
        make()  # type: ignore[operator]
    assert err.value.key == key


def test_every_kind_is_registered() -> None:
    assert set(REFERENCES) == {"sine", "multisine", "step", "ramp", "trapezoid", "scurve"}
    for kind, cls in REFERENCES.items():
        assert cls.__dataclass_fields__["kind"].default == kind


# --- trapezoid over its parameters ---------------------------------------------------------


@given(
    distance=st.floats(1e-3, 100.0),
    v_max=st.floats(1e-2, 100.0),
    a_max=st.floats(1e-2, 1000.0),
    start=st.floats(-10.0, 10.0),
)
def test_trapezoid_is_consistent(distance: float, v_max: float, a_max: float, start: float) -> None:
    ref = Trapezoid(distance, v_max, a_max, start_s=start)
    T = ref.duration_s
    t = start + np.linspace(-0.1 * T, 1.1 * T, 4001)
    x, v, a = ref.evaluate(t)
    tol = 1e-12
    assert np.all(np.diff(x) >= -tol * distance)
    assert np.all(np.abs(v) <= v_max * (1 + tol))
    assert np.all(np.abs(a) <= a_max)
    assert x[0] == 0.0 and x[-1] == distance
    assert ref.evaluate(np.array([start + T]))[0, 0] == pytest.approx(distance, rel=1e-12)
    peak = min(v_max, math.sqrt(distance * a_max))
    assert ref.peak_speed_rad_s == pytest.approx(peak, rel=1e-12)
    assert v.max() == pytest.approx(peak, rel=2e-3)  # the grid point nearest the peak
    # the area under the speed is the distance
    assert np.trapezoid(v, t) == pytest.approx(distance, rel=1e-3)
    mirrored = Trapezoid(-distance, v_max, a_max, start_s=start).evaluate(t)
    np.testing.assert_array_equal(mirrored, -np.stack((x, v, a)))


# --- scenario files ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("table", "want"),
    [
        (
            'kind = "trapezoid"\ndistance_rad = 1.5\nv_max_rad_s = 2\na_max_rad_s2 = 8.0',
            Trapezoid(1.5, 2.0, 8.0),
        ),
        ('kind = "scurve"\ndistance_rad = -1.0\nduration_s = 2.0', SCurve(-1.0, 2.0)),
        ('kind = "step"\namplitude_rad = 0.2\ntime_s = 1.0', Step(0.2, 1.0)),
        ('kind = "ramp"\nslope_rad_s = 0.5', Ramp(0.5)),
    ],
)
def test_scenario_file_loads_profiles(tmp_path: Path, table: str, want: object) -> None:
    path = tmp_path / "s.toml"
    path.write_text(f'extends = "set-a"\n\n[reference]\n{table}\n')
    scenario = sf.load(str(path))
    assert scenario.reference == want
    assert scenario.name == "set-a"


def test_scenario_file_names_the_profile_key(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        'extends = "set-a"\n[reference]\nkind = "trapezoid"\ndistance_rad = 1.0\n'
        "v_max_rad_s = -1.0\na_max_rad_s2 = 1.0\n"
    )
    with pytest.raises(sf.ScenarioFileError) as err:
        sf.load(str(path))
    assert err.value.key == "reference.v_max_rad_s"
    path.write_text('extends = "set-a"\n[reference]\nkind = "scurve"\ndistance_rad = 1.0\n')
    with pytest.raises(sf.ScenarioFileError) as err:
        sf.load(str(path))
    assert (err.value.key, err.value.reason) == ("reference.duration_s", "missing (required)")
