"""The built-in plant derivatives, written as plant plugins (``canflock.control.plugins``).

Each is a *derivative function* with the signature every plant plugin has::

    deriv(p, x, u, c) -> dx

    p   float64[:]   this follower's plant constants (the plant parameters' ``constants()`` row)
    x   tuple        the state (dim floats): x[0] the angle (rad), x[1] the speed (rad/s), then
                     whatever else the plant needs (the DC motor's armature current, A)
    u   float        the control output, held over the control period (zero-order hold)
    c   tuple        the plant's time-varying channels at this instant, C floats (its
                     ``tables()`` on the RK4 half-step grid: every stage reads its exact value)
    dx  tuple        dx/dt, dim floats

They are plain Python functions: ``canflock.control.compiled`` compiles them (numba, inlined)
into the RK4 step of the lockstep simulator, the virtual network engine and the motor
processes, the same way it compiles a user's plugin.

The DC motor of the paper (``canflock.control.plants``): constants p = (kappa, lam) = (km / J,
R / L), channels c = (a(t), b(t), w(t) = -T_L / J).
"""

from __future__ import annotations

import numpy as np


def dc_reduced(
    p: np.ndarray, x: tuple[float, float], u: float, c: tuple[float, float, float]
) -> tuple[float, float]:
    """Eq. 11: x1' = x2, x2' = -a x2 + b u + w."""
    return x[1], -c[0] * x[1] + c[1] * u + c[2]


def dc_electrical(
    p: np.ndarray, x: tuple[float, float, float], u: float, c: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Eq. 10 in the (a, b, kappa, lam) form of ``canflock.control.plants``: (x1', x2', i')."""
    return x[1], p[0] * x[2] + c[2], p[1] * ((c[1] * u - c[0] * x[1]) / p[0] - x[2])
