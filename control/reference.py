"""Reference profiles theta_0 = f(t) of the leader, with the derivatives the controllers use.

``evaluate(t)`` returns a (3, len(t)) array: x_d, x_d' and x_d'' (rad, rad/s, rad/s^2),
vectorized over t, the derivatives exact (not differenced). The paper's reference is
``Sine()``: theta_0 = sin t. Besides sines there are the usual test signals of a motion rig:
``Step``, ``Ramp``, a trapezoidal-speed point-to-point move ``Trapezoid`` and the minimum-jerk
S-curve ``SCurve``. Piecewise profiles take the right-hand value at a breakpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from canflock.control.errors import ParamError, require_finite, require_positive
from canflock.control.plants import STRICT_DATA


@dataclass(frozen=True)
class Sine:
    """x_d = offset + amplitude sin(frequency t + phase); the paper uses sin t."""

    amplitude_rad: float = 1.0
    frequency_rad_s: float = 1.0
    phase_rad: float = 0.0
    offset_rad: float = 0.0
    kind: Literal["sine"] = "sine"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("amplitude_rad", "phase_rad", "offset_rad"):
            require_finite(key, getattr(self, key))
        require_positive("frequency_rad_s", self.frequency_rad_s)

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(3, len(t)): position, speed, acceleration."""
        w, arg = self.frequency_rad_s, self.frequency_rad_s * t + self.phase_rad
        s, c = np.sin(arg), np.cos(arg)
        return np.stack(
            (
                self.offset_rad + self.amplitude_rad * s,
                self.amplitude_rad * w * c,
                -self.amplitude_rad * w * w * s,
            )
        )


@dataclass(frozen=True)
class MultiSine:
    """A sum of sines, x_d = offset + sum_k A_k sin(w_k t + phi_k)."""

    amplitudes_rad: tuple[float, ...]
    frequencies_rad_s: tuple[float, ...]
    phases_rad: tuple[float, ...] = ()
    offset_rad: float = 0.0
    kind: Literal["multisine"] = "multisine"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if not self.amplitudes_rad:
            raise ParamError("amplitudes_rad", "needs at least one component")
        if len(self.frequencies_rad_s) != len(self.amplitudes_rad):
            raise ParamError("frequencies_rad_s", "needs one frequency per amplitude")
        if self.phases_rad and len(self.phases_rad) != len(self.amplitudes_rad):
            raise ParamError("phases_rad", "needs one phase per amplitude (or none)")
        for k, f in enumerate(self.frequencies_rad_s):
            require_positive(f"frequencies_rad_s[{k}]", f)

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(3, len(t)): position, speed, acceleration."""
        out = np.zeros((3, t.size))
        out[0] = self.offset_rad
        phases = self.phases_rad or (0.0,) * len(self.amplitudes_rad)
        for amp, w, ph in zip(self.amplitudes_rad, self.frequencies_rad_s, phases, strict=True):
            part = Sine(amp, w, ph).evaluate(t)
            out += part
        return out


@dataclass(frozen=True)
class Step:
    """x_d = offset + amplitude for t >= time_s, offset before.

    Speed and acceleration are 0 everywhere: the derivative of the jump (a Dirac impulse) is
    not carried, so a controller's feed-forward of x_d' and x_d'' sees no kick at time_s.
    """

    amplitude_rad: float
    time_s: float = 0.0
    offset_rad: float = 0.0
    kind: Literal["step"] = "step"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("amplitude_rad", "time_s", "offset_rad"):
            require_finite(key, getattr(self, key))

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(3, len(t)): position, speed (0), acceleration (0)."""
        t = np.asarray(t, dtype=float)
        out = np.zeros((3, t.size))
        out[0] = self.offset_rad + np.where(t >= self.time_s, self.amplitude_rad, 0.0)
        return out


@dataclass(frozen=True)
class Ramp:
    """x_d = offset + slope max(t - start_s, 0): constant speed from start_s on.

    The speed jumps from 0 to slope at start_s (its impulse in x_d'' is not carried);
    acceleration is 0.
    """

    slope_rad_s: float
    start_s: float = 0.0
    offset_rad: float = 0.0
    kind: Literal["ramp"] = "ramp"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("slope_rad_s", "start_s", "offset_rad"):
            require_finite(key, getattr(self, key))

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(3, len(t)): position, speed, acceleration (0)."""
        t = np.asarray(t, dtype=float)
        on = t >= self.start_s
        out = np.zeros((3, t.size))
        out[0] = self.offset_rad + np.where(on, self.slope_rad_s * (t - self.start_s), 0.0)
        out[1] = np.where(on, self.slope_rad_s, 0.0)
        return out


@dataclass(frozen=True)
class Trapezoid:
    """A point-to-point move of distance_rad with a trapezoidal speed profile.

    From start_s: accelerate at a_max_rad_s2 up to v_max_rad_s, cruise, decelerate at
    a_max_rad_s2 to rest, then hold offset + distance. When the distance is too short to reach
    v_max (|D| < v_max^2 / a_max) the profile is triangular with peak speed sqrt(|D| a_max).
    A negative distance moves backwards (the mirror image). Speed is continuous; acceleration
    steps between +a_max, 0 and -a_max.
    """

    distance_rad: float
    v_max_rad_s: float
    a_max_rad_s2: float
    start_s: float = 0.0
    offset_rad: float = 0.0
    kind: Literal["trapezoid"] = "trapezoid"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("distance_rad", "start_s", "offset_rad"):
            require_finite(key, getattr(self, key))
        require_positive("v_max_rad_s", self.v_max_rad_s)
        require_positive("a_max_rad_s2", self.a_max_rad_s2)
        if not math.isfinite(self.duration_s):
            raise ParamError("distance_rad", "makes the move's duration overflow")

    def phases(self) -> tuple[float, float, float]:
        """(t_acc, t_cruise, v_peak): acceleration time (= deceleration time), cruise time
        (0 for a triangular profile) in s, and the peak speed magnitude in rad/s."""
        d, v, a = abs(self.distance_rad), self.v_max_rad_s, self.a_max_rad_s2
        if d * a >= v * v:  # trapezoidal: v_max is reached after v/a, covering v^2/(2a)
            return v / a, max(d / v - v / a, 0.0), v
        t_acc = math.sqrt(d / a)
        return t_acc, 0.0, a * t_acc

    @property
    def duration_s(self) -> float:
        """Time of the move from start_s to rest, 2 t_acc + t_cruise."""
        t_acc, t_cruise, _ = self.phases()
        return 2.0 * t_acc + t_cruise

    @property
    def peak_speed_rad_s(self) -> float:
        """Largest |speed|: v_max, or sqrt(|D| a_max) for a triangular profile."""
        return self.phases()[2]

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(3, len(t)): position, speed, acceleration."""
        t_acc, t_cruise, v_p = self.phases()
        a, d = self.a_max_rad_s2, abs(self.distance_rad)
        total = 2.0 * t_acc + t_cruise
        s = np.asarray(t, dtype=float) - self.start_s
        rest = np.maximum(total - s, 0.0)  # time left to the end of the move
        accel, cruise, decel = s < t_acc, s < t_acc + t_cruise, s < total
        pos = np.where(
            accel,
            0.5 * a * s * s,
            np.where(
                cruise, 0.5 * a * t_acc * t_acc + v_p * (s - t_acc), d - 0.5 * a * rest * rest
            ),
        )
        spd = np.where(accel, a * s, np.where(cruise, v_p, a * rest))
        acc = np.where(accel, a, np.where(cruise, 0.0, -a))
        before, after = s < 0.0, ~decel
        pos = np.where(before, 0.0, np.where(after, d, pos))
        spd = np.where(before | after, 0.0, spd)
        acc = np.where(before | after, 0.0, acc)
        sign = math.copysign(1.0, self.distance_rad)
        return np.stack((self.offset_rad + sign * pos, sign * spd, sign * acc))


@dataclass(frozen=True)
class SCurve:
    """The minimum-jerk move, an S-curve with continuous speed and acceleration.

    x_d = offset + D (10 tau^3 - 15 tau^4 + 6 tau^5), tau = (t - start_s) / duration_s clipped
    to [0, 1] (Flash and Hogan 1985). Speed and acceleration are 0 at both ends, the peak speed
    is 1.875 D / duration_s at mid-move and the peak |acceleration| 5.77 D / duration_s^2; the
    jerk (not returned) steps to 60 D / duration_s^3 at the ends.
    """

    distance_rad: float
    duration_s: float
    start_s: float = 0.0
    offset_rad: float = 0.0
    kind: Literal["scurve"] = "scurve"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("distance_rad", "start_s", "offset_rad"):
            require_finite(key, getattr(self, key))
        require_positive("duration_s", self.duration_s)

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(3, len(t)): position, speed, acceleration."""
        D, T = self.distance_rad, self.duration_s
        tau = np.clip((np.asarray(t, dtype=float) - self.start_s) / T, 0.0, 1.0)
        t2 = tau * tau
        return np.stack(
            (
                self.offset_rad + D * t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2),
                D / T * 30.0 * t2 * (1.0 - tau) ** 2,
                D / (T * T) * 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau),
            )
        )


Reference = Sine | MultiSine | Step | Ramp | Trapezoid | SCurve
REFERENCES: dict[str, type[Reference]] = {
    "sine": Sine,
    "multisine": MultiSine,
    "step": Step,
    "ramp": Ramp,
    "trapezoid": Trapezoid,
    "scurve": SCurve,
}


class ProfileError(ValueError):
    """A reference profile whose ``evaluate`` gives something other than (3, len(t)) floats."""


def evaluate_reference(reference: object, t: np.ndarray) -> np.ndarray:
    """``reference.evaluate(t)`` as a (3, len(t)) float64 array: the built-in profiles' and a
    plugin's alike. ProfileError (one sentence) when a plugin's gives another shape or
    raises; values that are not finite are returned as they are (the callers count them)."""
    name = type(reference).__name__
    try:
        out = np.asarray(reference.evaluate(t), dtype=np.float64)  # type: ignore[attr-defined]
    except Exception as exc:  # a plugin's own code: one sentence, not a traceback
        raise ProfileError(
            f"reference {name}: evaluate raised {type(exc).__name__}: {exc}"
        ) from None
    if out.shape != (3, t.size):
        raise ProfileError(
            f"reference {name}: evaluate(t) must give (3, len(t)) = (3, {t.size}) values "
            f"(angle, speed, acceleration), got shape {out.shape}"
        )
    return out
