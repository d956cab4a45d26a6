"""Time-varying plant parameters (eq. 12): a(t) = a_bar + Delta_a(t), b(t) = b_bar + Delta_b(t).

Experiment 2 of the paper prints Delta_a = sin t, Delta_b = 10 sin t. With the paper's b
(about 2.3) that makes b negative for about 2.67 s of every 2 pi s, first at t = 3.38 s, and
every controller then turns into positive feedback. The named *readings* make that choice
explicit (see PAPER-NOTES):

=========  ==========================================  =======================
reading    Delta_a, Delta_b                              b form
=========  ==========================================  =======================
none       0, 0 (fixed parameters, Experiment 1)         scenario's
literal    sin t, 10 sin t (as printed)                  scenario's ("paper")
b1         sin t, sin t (Delta_b read as 0.1x)           scenario's
rel10      sin t, 0.1 b_bar sin t  (b (1 + 0.1 sin t))   scenario's
km         sin t, 10 sin t                               "km" (b stays positive)
=========  ==========================================  =======================

User components (sinusoid, step, seeded random walk) add to the reading, on a or b, absolute
or relative to the nominal value, for all motors or a listed subset (1-based follower ids).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from canflock.control.errors import (
    ParamError,
    require_finite,
    require_nonnegative,
    require_positive,
)
from canflock.control.plants import STRICT_DATA, BForm

Target = Literal["a", "b"]
Reading = Literal["none", "literal", "b1", "rel10", "km"]
READINGS: tuple[Reading, ...] = ("none", "literal", "b1", "rel10", "km")


def _check_common(target: str, motors: tuple[int, ...]) -> None:
    if target not in ("a", "b"):
        raise ParamError("target", f"must be 'a' or 'b' (got {target!r})")
    for m in motors:
        if m < 1:
            raise ParamError("motors", f"follower ids start at 1 (got {m})")


def _scaled(
    shape: np.ndarray,
    amplitude: float,
    relative: bool,
    motors: tuple[int, ...],
    nominal: np.ndarray,
) -> np.ndarray:
    """amplitude * shape(t), times the nominal value if relative, on the listed followers.

    Returns an array that broadcasts to (n, len(t)): (1, len(t)) when it is the same for all.
    """
    n = nominal.size
    scale = amplitude * (nominal[:, None] if relative else np.ones((1, 1)))
    if motors:
        mask = np.zeros((n, 1))
        for m in motors:
            if m > n:
                raise ParamError("motors", f"follower {m} does not exist (there are {n})")
            mask[m - 1] = 1.0
        scale = scale * mask
    return scale * shape[None, :]


@dataclass(frozen=True)
class Sinusoid:
    """Delta = amplitude sin(frequency t + phase), times the nominal value if relative.

    target: the parameter it varies, a or b (eq. 11); motors: the followers it applies to
    (numbers from 1; empty: all).
    """

    target: Target
    amplitude: float
    frequency_rad_s: float = 1.0
    phase_rad: float = 0.0
    relative: bool = False
    motors: tuple[int, ...] = ()
    kind: Literal["sinusoid"] = "sinusoid"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_common(self.target, self.motors)
        for key in ("amplitude", "frequency_rad_s", "phase_rad"):
            require_finite(key, getattr(self, key))

    def delta(self, t: np.ndarray, nominal: np.ndarray) -> np.ndarray:
        """Variation for nominal values (n,), broadcastable to (n, len(t))."""
        shape = np.sin(self.frequency_rad_s * t + self.phase_rad)
        return _scaled(shape, self.amplitude, self.relative, self.motors, nominal)


@dataclass(frozen=True)
class Step:
    """Delta = amplitude for t >= time_s (0 before), times the nominal value if relative.

    target: the parameter it varies, a or b (eq. 11); motors: the followers it applies to
    (numbers from 1; empty: all).
    """

    target: Target
    time_s: float
    amplitude: float
    relative: bool = False
    motors: tuple[int, ...] = ()
    kind: Literal["step"] = "step"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_common(self.target, self.motors)
        require_nonnegative("time_s", self.time_s)
        require_finite("amplitude", self.amplitude)

    def delta(self, t: np.ndarray, nominal: np.ndarray) -> np.ndarray:
        """Variation for nominal values (n,), broadcastable to (n, len(t))."""
        shape = (t >= self.time_s).astype(float)
        return _scaled(shape, self.amplitude, self.relative, self.motors, nominal)


@dataclass(frozen=True)
class RandomWalk:
    """A seeded Brownian walk: increments N(0, sigma^2 interval_s) at knots interval_s apart,
    linearly interpolated in between (so the plant sees a continuous parameter), starting at 0.

    sigma is in units of the parameter per sqrt(s) (times the nominal value if relative).
    Each follower gets its own stream, derived from (seed, follower id).

    target: the parameter it varies, a or b (eq. 11); motors: the followers it applies to
    (numbers from 1; empty: all).
    """

    target: Target
    sigma: float
    seed: int = 0
    interval_s: float = 0.01
    relative: bool = False
    motors: tuple[int, ...] = ()
    kind: Literal["random_walk"] = "random_walk"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_common(self.target, self.motors)
        require_nonnegative("sigma", self.sigma)
        require_positive("interval_s", self.interval_s)
        if self.seed < 0:
            raise ParamError("seed", f"must be >= 0 (got {self.seed})")

    def delta(self, t: np.ndarray, nominal: np.ndarray) -> np.ndarray:
        """Variation for nominal values (n,), broadcastable to (n, len(t))."""
        n = nominal.size
        t_end = float(t[-1]) if t.size else 0.0
        knots = np.arange(int(np.ceil(t_end / self.interval_s)) + 2) * self.interval_s
        out = np.empty((n, t.size))
        for i in range(n):
            rng = np.random.default_rng([self.seed, i + 1])
            steps = rng.normal(0.0, self.sigma * np.sqrt(self.interval_s), knots.size - 1)
            walk = np.concatenate(([0.0], np.cumsum(steps)))
            out[i] = np.interp(t, knots, walk)
        return _scaled(np.ones(1), 1.0, self.relative, self.motors, nominal) * out


Component = Sinusoid | Step | RandomWalk
COMPONENTS: dict[str, type[Sinusoid] | type[Step] | type[RandomWalk]] = {
    "sinusoid": Sinusoid,
    "step": Step,
    "random_walk": RandomWalk,
}


def reading_components(reading: Reading) -> tuple[Component, ...]:
    """The variation of a named reading as components (see the module table)."""
    sin_a = Sinusoid("a", 1.0)
    if reading == "none":
        return ()
    if reading in ("literal", "km"):
        return (sin_a, Sinusoid("b", 10.0))
    if reading == "b1":
        return (sin_a, Sinusoid("b", 1.0))
    if reading == "rel10":
        return (sin_a, Sinusoid("b", 0.1, relative=True))
    raise ParamError("reading", f"unknown reading {reading!r} (choose from {', '.join(READINGS)})")


@dataclass(frozen=True)
class Variation:
    """A named reading plus user components. ``evaluate`` gives a(t) and b(t) per follower."""

    reading: Reading = "none"
    components: tuple[Component, ...] = ()

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if self.reading not in READINGS:
            raise ParamError(
                "reading", f"unknown reading {self.reading!r} (choose from {', '.join(READINGS)})"
            )

    @property
    def required_b_form(self) -> BForm | None:
        """The b form this reading prescribes ("km" for the km reading), or None."""
        return "km" if self.reading == "km" else None

    @property
    def is_fixed(self) -> bool:
        """True when the parameters never vary."""
        return self.reading == "none" and not self.components

    def all_components(self) -> tuple[Component, ...]:
        """Reading components followed by the user components."""
        return reading_components(self.reading) + self.components

    def evaluate(
        self, t: np.ndarray, a_nom: np.ndarray, b_nom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """a(t), b(t) as (n, len(t)) arrays for nominal (n,) vectors."""
        a = np.empty((a_nom.size, t.size))
        a[:] = a_nom[:, None]
        b = np.empty((b_nom.size, t.size))
        b[:] = b_nom[:, None]
        for comp in self.all_components():
            if comp.target == "a":
                a += comp.delta(t, a_nom)
            else:
                b += comp.delta(t, b_nom)
        return a, b


def first_sign_change(t: np.ndarray, b: np.ndarray) -> float | None:
    """Earliest time at which any row of b(t) is <= 0, or None if b stays positive."""
    bad = np.nonzero((b <= 0).any(axis=0))[0]
    return float(t[bad[0]]) if bad.size else None
