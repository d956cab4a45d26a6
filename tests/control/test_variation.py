"""Parameter variation (eq. 12, Experiment 2): the named readings and the user components."""

from __future__ import annotations

import math

import numpy as np
import pytest

from canflock.control.errors import ParamError
from canflock.control.plants import TABLE1, PlantModel
from canflock.control.scenario import Scenario
from canflock.control.simulate import plant_tables, stage_grid
from canflock.control.variation import (
    RandomWalk,
    Sinusoid,
    Step,
    Variation,
    first_sign_change,
)

FOLLOWERS = TABLE1[1:]
A_NOM = np.array([m.a for m in FOLLOWERS])
B_PAPER = np.array([m.b("paper") for m in FOLLOWERS])
B_KM = np.array([m.b("km") for m in FOLLOWERS])
T = np.linspace(0.0, 4 * math.pi, 4001)
S = np.sin(T)[None, :]


def test_nominal_values_of_paper_notes() -> None:
    """Table 1 -> a and b (paper form, km form) as listed in PAPER-NOTES."""
    np.testing.assert_allclose(A_NOM, [1.5444, 1.8056, 2.0129, 1.5714], atol=5e-5)
    np.testing.assert_allclose(B_PAPER, [2.3595, 2.3056, 2.2861, 2.2857], atol=5e-5)
    np.testing.assert_allclose(B_KM, [14.157, 14.986, 16.003, 12.571], atol=5e-4)


@pytest.mark.parametrize(
    ("reading", "delta_b"),
    [
        ("none", lambda b: 0 * S),
        ("literal", lambda b: 10 * S),
        ("b1", lambda b: S),
        ("rel10", lambda b: 0.1 * b[:, None] * S),
        ("km", lambda b: 10 * S),
    ],
)
def test_readings_give_documented_a_and_b(reading: str, delta_b: object) -> None:
    """Module table: a = a_bar + sin t (except none); b = b_bar + Delta_b."""
    b_nom = B_KM if reading == "km" else B_PAPER
    a, b = Variation(reading).evaluate(T, A_NOM, b_nom)  # type: ignore[arg-type]
    delta_a = 0 * S if reading == "none" else S
    np.testing.assert_allclose(a, A_NOM[:, None] + delta_a, atol=1e-12)
    np.testing.assert_allclose(b, b_nom[:, None] + delta_b(b_nom), atol=1e-12)  # type: ignore[operator]


def test_km_reading_switches_the_scenario_to_km_form() -> None:
    """km reading: b form "km", b = km ku/(J R) + 10 sin t, stays positive; conflicts rejected."""
    s = Scenario(variation=Variation("km"), duration_s=1.0)
    assert s.b_form == "km"
    np.testing.assert_allclose(s.nominal_b(), B_KM)
    b = plant_tables(s)[:, :, 1]  # the DC motor's channels: a, b, w
    np.testing.assert_allclose(b, B_KM[:, None] + 10 * np.sin(stage_grid(s))[None, :])
    _, b_long = Variation("km").evaluate(T, A_NOM, B_KM)
    assert b_long.min() > 2.5
    assert first_sign_change(T, b_long) is None
    with pytest.raises(ParamError) as info:
        Scenario(variation=Variation("km"), plant=PlantModel(b_form="paper"))
    assert info.value.key == "plant.b_form"
    assert Scenario(variation=Variation("literal")).b_form == "paper"


def test_literal_b_changes_sign() -> None:
    """Literal: b_M1 = 2.3595 + 10 sin t first reaches 0 at pi + asin(b_bar/10), ~3.38 s."""
    t = np.linspace(0.0, 2 * math.pi, 200001)
    _, b = Variation("literal").evaluate(t, A_NOM, B_PAPER)
    expected_m1 = math.pi + math.asin(B_PAPER[0] / 10)
    assert expected_m1 == pytest.approx(3.38, abs=0.005)
    found_m1 = first_sign_change(t, b[:1])
    assert found_m1 == pytest.approx(expected_m1, abs=1e-4)
    # over all followers the smallest b (M4) crosses first
    found_all = first_sign_change(t, b)
    assert found_all == pytest.approx(math.pi + math.asin(B_PAPER.min() / 10), abs=1e-4)
    assert found_all <= found_m1
    negative = (b[0] <= 0).mean() * 2 * math.pi  # time per period with b_M1 <= 0
    assert negative == pytest.approx(math.pi - 2 * math.asin(B_PAPER[0] / 10), abs=1e-3)
    for reading in ("b1", "rel10", "none"):
        _, b_ok = Variation(reading).evaluate(t, A_NOM, B_PAPER)  # type: ignore[arg-type]
        assert first_sign_change(t, b_ok) is None


def test_random_walk_seeded() -> None:
    """Deterministic for a seed, different across seeds and followers, starts at 0."""
    t = np.linspace(0.0, 2.0, 401)
    ones = np.ones(3)
    rw = RandomWalk("a", sigma=0.5, seed=7)
    d1, d2 = rw.delta(t, ones), RandomWalk("a", sigma=0.5, seed=7).delta(t, ones)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(d1[:, 0], 0.0)
    assert not np.allclose(d1, RandomWalk("a", sigma=0.5, seed=8).delta(t, ones))
    assert not np.allclose(d1[0], d1[1]) and not np.allclose(d1[1], d1[2])
    assert np.all(np.isfinite(d1)) and np.abs(d1).max() > 0
    np.testing.assert_array_equal(RandomWalk("a", sigma=0.0).delta(t, ones), 0.0)
    # the walk up to 1 s does not depend on how long the run is
    np.testing.assert_allclose(rw.delta(t[:201], ones), d1[:, :201])


def test_motor_subset_masks() -> None:
    """motors=(...) applies a component to those followers (1-based) only."""
    nominal = np.array([1.0, 2.0, 3.0, 4.0])
    t = np.linspace(0.0, 3.0, 31)
    d = Sinusoid("b", 2.0, motors=(2, 4)).delta(t, nominal)
    np.testing.assert_array_equal(d[[0, 2]], 0.0)
    np.testing.assert_allclose(d[[1, 3]], 2.0 * np.sin(t)[None, :].repeat(2, axis=0))
    step = Step("a", time_s=1.0, amplitude=0.5, motors=(3,)).delta(t, nominal)
    assert step[2].tolist() == [0.0] * 10 + [0.5] * 21
    np.testing.assert_array_equal(step[[0, 1, 3]], 0.0)
    walk = RandomWalk("a", sigma=1.0, motors=(1,)).delta(t, nominal)
    np.testing.assert_array_equal(walk[1:], 0.0)
    with pytest.raises(ParamError) as info:
        Sinusoid("b", 1.0, motors=(5,)).delta(t, nominal)
    assert info.value.key == "motors"
    with pytest.raises(ParamError):
        Sinusoid("b", 1.0, motors=(0,))
    with pytest.raises(ParamError) as info:
        Scenario(variation=Variation(components=(Step("a", 0.0, 1.0, motors=(9,)),)))
    assert info.value.key == "variation.components[0].motors"


def test_relative_components_scale_with_nominal() -> None:
    """relative=True multiplies the variation by the nominal value of each follower."""
    nominal = np.array([1.0, 2.0, 5.0])
    t = np.linspace(0.0, 3.0, 31)
    for absolute, relative in (
        (Sinusoid("a", 0.3, 2.0, 0.5), Sinusoid("a", 0.3, 2.0, 0.5, relative=True)),
        (Step("b", 1.0, 0.3), Step("b", 1.0, 0.3, relative=True)),
        (RandomWalk("a", 0.3, seed=2), RandomWalk("a", 0.3, seed=2, relative=True)),
    ):
        np.testing.assert_allclose(
            relative.delta(t, nominal), nominal[:, None] * absolute.delta(t, nominal)
        )
    a, b = Variation(components=(Sinusoid("b", 0.5, relative=True),)).evaluate(t, nominal, nominal)
    np.testing.assert_array_equal(a, nominal[:, None].repeat(t.size, axis=1))
    np.testing.assert_allclose(b, nominal[:, None] * (1 + 0.5 * np.sin(t))[None, :])


def test_bad_variation_inputs() -> None:
    """Unknown readings and targets name their key."""
    with pytest.raises(ParamError) as info:
        Variation("double")  # type: ignore[arg-type]
    assert info.value.key == "reading"
    with pytest.raises(ParamError) as info:
        Sinusoid("c", 1.0)  # type: ignore[arg-type]
    assert info.value.key == "target"
    with pytest.raises(ParamError) as info:
        RandomWalk("a", sigma=-1.0)
    assert info.value.key == "sigma"


@pytest.mark.parametrize("motor", [0, -1, 5])
def test_a_load_or_variation_on_a_follower_that_does_not_exist_is_refused_at_the_check(
    motor: int,
) -> None:
    """Follower ids run 1..n: a load on follower 0 or -1 is refused when it is made (it passed
    the scenario check before and failed at run time), as a variation component is, and an id
    past n when the scenario is made."""
    from canflock.control.errors import ParamError
    from canflock.control.load import LoadSinusoid, LoadStep
    from canflock.control.variation import Step

    says = "follower ids start at 1" if motor < 1 else "follower 5 does not exist"
    with pytest.raises(ParamError, match=says):
        Scenario(load=(LoadStep(torque_nm=1.0, time_s=0.5, motors=(motor,)),))
    with pytest.raises(ParamError, match=says):
        Scenario(load=(LoadSinusoid(torque_nm=1.0, motors=(motor,)),))
    with pytest.raises(ParamError, match=says):
        Scenario(variation=Variation(components=(Step("b", 0.5, amplitude=1.0, motors=(motor,)),)))
