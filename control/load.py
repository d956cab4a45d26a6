"""Load torque T_L(t) on the followers (eq. 10): the classic disturbance test.

Both plants see it as the acceleration w = -T_L / J (rad/s^2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from canflock.control.errors import ParamError, require_finite, require_nonnegative
from canflock.control.plants import STRICT_DATA, disturbance

__all__ = ["LOADS", "Load", "LoadSinusoid", "LoadStep", "disturbance"]


def _check_ids(motors: tuple[int, ...]) -> None:
    """Follower ids start at 1 (as a variation component's do)."""
    for m in motors:
        if m < 1:
            raise ParamError("motors", f"follower ids start at 1 (got {m})")


def _motor_mask(motors: tuple[int, ...], n: int) -> np.ndarray:
    if not motors:
        return np.ones((n, 1))
    mask = np.zeros((n, 1))
    for m in motors:
        if not 1 <= m <= n:
            raise ParamError("motors", f"follower {m} does not exist (ids 1..{n})")
        mask[m - 1] = 1.0
    return mask


@dataclass(frozen=True)
class LoadStep:
    """T_L = torque_nm for t >= time_s on the listed followers (all when empty).

    motors: the followers it acts on (numbers from 1; empty: all).
    """

    time_s: float
    torque_nm: float
    motors: tuple[int, ...] = ()
    kind: Literal["step"] = "step"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        require_nonnegative("time_s", self.time_s)
        require_finite("torque_nm", self.torque_nm)
        _check_ids(self.motors)

    def torque(self, t: np.ndarray, n: int) -> np.ndarray:
        """(n, len(t)) load torque in N m."""
        return self.torque_nm * (t >= self.time_s)[None, :] * _motor_mask(self.motors, n)


@dataclass(frozen=True)
class LoadSinusoid:
    """T_L = torque_nm sin(frequency t + phase) on the listed followers (all when empty).

    motors: the followers it acts on (numbers from 1; empty: all).
    """

    torque_nm: float
    frequency_rad_s: float = 1.0
    phase_rad: float = 0.0
    motors: tuple[int, ...] = ()
    kind: Literal["sinusoid"] = "sinusoid"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        for key in ("torque_nm", "frequency_rad_s", "phase_rad"):
            require_finite(key, getattr(self, key))
        _check_ids(self.motors)

    def torque(self, t: np.ndarray, n: int) -> np.ndarray:
        """(n, len(t)) load torque in N m."""
        wave = np.sin(self.frequency_rad_s * t + self.phase_rad)[None, :]
        return self.torque_nm * wave * _motor_mask(self.motors, n)


Load = LoadStep | LoadSinusoid
LOADS: dict[str, type[LoadStep] | type[LoadSinusoid]] = {"step": LoadStep, "sinusoid": LoadSinusoid}
