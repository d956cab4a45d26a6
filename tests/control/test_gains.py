"""A running law's gains: read by name, set at run time in place (the compiled step reads the
new value on its next call), checked as the scenario's values are."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from canflock.control import gains
from canflock.control.controllers import APFSMC, MasterSlavePID
from canflock.control.errors import ParamError
from canflock.control.law import Law
from canflock.control.topology import Topology

SET_A = APFSMC(k1=30.0, d=0.45, d1=0.1125, k2=20.0, c=20.0)


def test_the_gains_of_apf_smc_are_its_number_fields_and_the_rest_say_why() -> None:
    found = {g.name: g for g in gains.gains(SET_A)}
    assert list(found) == ["k1", "d", "d1", "k2", "c", "rho2", "phi", "u_max"]
    assert found["k2"] == gains.Gain("k2", 20.0, False, False)
    assert math.isnan(found["u_max"].value) and found["u_max"].optional
    assert set(gains.fixed(SET_A)) == {"dead_zone", "switching"}
    assert "switch" in gains.fixed(SET_A)["dead_zone"]


def test_a_set_gain_changes_the_next_u_in_place_and_keeps_the_array() -> None:
    n, dt = 2, 1e-3
    law = Law(SET_A, Topology().matrix(n), n, dt)
    theta, omega = np.array([0.3, 0.1, 0.2]), np.array([1.0, 0.0, 0.5])
    p = law.p
    before = law(1, theta, omega)
    law.set_parameter("k1", 60.0)
    assert law.p is p  # the same array the compiled step reads
    assert law.parameters()["k1"] == 60.0
    after = law(1, theta, omega)
    assert after != before
    fresh = Law(APFSMC(k1=60.0, d=0.45, d1=0.1125, k2=20.0, c=20.0), law._A, n, dt)
    assert after == fresh(1, theta, omega)


def test_an_optional_gain_is_set_and_unset_with_nan() -> None:
    law = Law(MasterSlavePID(), Topology().matrix(1), 1, 1e-3)
    theta, omega = np.array([10.0, 0.0]), np.zeros(2)
    assert law(1, theta, omega) > 1.0
    law.set_parameter("u_max", 1.0)
    assert law.parameters()["u_max"] == 1.0 and law(1, theta, omega) == 1.0
    law.set_parameter("u_max", math.nan)
    assert law.controller.u_max is None and math.isnan(law.parameters()["u_max"])


@pytest.mark.parametrize(
    ("name", "value", "reason"),
    [
        ("k2", -1.0, "must be > 0"),  # the class's own check
        ("d1", 0.5, "smaller than d"),
        ("k2", math.inf, "finite"),
        ("k2", math.nan, "finite"),  # NaN unsets optional gains only
        ("dead_zone", 0.0, "switch"),
        ("nope", 1.0, "no such parameter"),
    ],
)
def test_a_refused_value_leaves_the_law_as_it_was(name: str, value: float, reason: str) -> None:
    law = Law(SET_A, Topology().matrix(1), 1, 1e-3)
    p = law.p.copy()
    with pytest.raises(ParamError, match=reason):
        law.set_parameter(name, value)
    np.testing.assert_array_equal(law.p, p)
    assert law.controller == SET_A


@dataclass(frozen=True)
class _Plugin:
    """A plugin's parameters with an int field and no annotations that resolve."""

    steps: int = 3
    gain: "Undefined" = 1.0  # type: ignore[name-defined]  # noqa: F821, UP037


def test_an_int_field_takes_integers_and_an_unresolved_annotation_is_judged_by_value() -> None:
    found = {g.name: g for g in gains.gains(_Plugin())}
    assert found["steps"].integer and not found["gain"].integer
    assert gains.with_gain(_Plugin(), "steps", 4.0).steps == 4
    with pytest.raises(ParamError, match="integer"):
        gains.with_gain(_Plugin(), "steps", 4.5)
