"""Two synchronization laws the paper does not have, written as canflock controller plugins.

This package is an example of what a canflock user writes: it imports canflock's plugin
interface and nothing else of it, and canflock never imports it (it is found through the
entry points of pyproject.toml, group ``canflock.controllers``).

- ``super_twisting``: the APF force of eq. 8 plus a second-order sliding mode (the
  super-twisting algorithm, Levant 1993) on s = c e1 + e2:
  u = u_apf + alpha |s|^(1/2) sgn(s) + v, dv/dt = beta sgn(s). The discontinuity sits under an
  integral, so u is continuous: none of the sign switching of u that APF + SMC (eq. 14) has.
- ``consensus``: second-order consensus with neighbour coupling (Ren and Beard, 2008):
  u_i = (1 / sum_j w_j) sum_j w_j (kp (theta_j - theta_i) + kd (omega_j - omega_i)) over the
  nodes follower i listens to, the leader (node 0) among them where the graph links it. On a
  star this is a PD tracking law; on a chain or ring each follower is pulled by its neighbours.

Errors are reference (or neighbour) minus follower, as everywhere in canflock (eq. 13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from canflock.control.errors import ParamError, require_positive
from canflock.control.laws import apf_force, sat
from canflock.control.plugins import ControllerPlugin

__all__ = ["CONSENSUS", "SUPER_TWISTING", "Consensus", "SuperTwisting"]


@dataclass(frozen=True)
class SuperTwisting:
    """APF (k1, d, d1 as in eq. 8, the continuity rho2) plus the super-twisting term on
    s = c e1 + e2 with gains alpha (on |s|^(1/2)) and beta (the integrated sign)."""

    k1: float = 30.0
    d: float = 0.45
    d1: float = 0.1125
    c: float = 20.0
    alpha: float = 8.0
    beta: float = 400.0
    dead_zone: bool = True
    u_max: float | None = None

    def __post_init__(self) -> None:
        for key in ("k1", "d", "d1", "c", "alpha", "beta"):
            require_positive(key, getattr(self, key))
        if self.d1 >= self.d:
            raise ParamError("d1", f"must be smaller than d (got d1 = {self.d1}, d = {self.d})")
        if self.u_max is not None:
            require_positive("u_max", self.u_max)

    def pack(self) -> np.ndarray:
        rho2 = self.k1 * self.d1 + self.d1 / (self.d - self.d1) ** 2
        u_max = math.inf if self.u_max is None else self.u_max
        return np.array(
            [u_max, self.k1, self.d, self.d1, rho2, self.dead_zone, self.c, self.alpha, self.beta]
        )


def super_twisting(p, i, theta, omega, w, mem, dt):  # type: ignore[no-untyped-def]
    """The step (signature of canflock.control.laws); mem[0] = v, the integral term."""
    k, d, d1, rho2, dz = p[1], p[2], p[3], p[4], p[5] > 0.5
    c, alpha, beta = p[6], p[7], p[8]
    u, wsum, e1, e2 = 0.0, 0.0, 0.0, 0.0
    for j in range(theta.shape[0]):
        wj = w[j]
        if wj != 0.0:
            ej = theta[j] - theta[i]
            u += wj * apf_force(ej, k, d, d1, rho2, dz)
            wsum += wj
            e1 += wj * ej
            e2 += wj * (omega[j] - omega[i])
    s = (c * e1 + e2) / wsum
    sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
    u += alpha * math.sqrt(abs(s)) * sgn + mem[0]
    out = sat(u, p[0])
    if out == u:  # no integration while saturated (anti-windup)
        mem[0] += beta * sgn * dt
    return out


SUPER_TWISTING = ControllerPlugin(
    "super_twisting", SuperTwisting, super_twisting, memory=1,
    description="APF + super-twisting second-order sliding mode (continuous u)",
)  # fmt: skip


@dataclass(frozen=True)
class Consensus:
    """Second-order consensus gains kp (angle) and kd (speed) over the scenario's graph."""

    kp: float = 400.0
    kd: float = 40.0
    u_max: float | None = None

    def __post_init__(self) -> None:
        require_positive("kp", self.kp)
        require_positive("kd", self.kd)
        if self.u_max is not None:
            require_positive("u_max", self.u_max)


def consensus(p, i, theta, omega, w, mem, dt):  # type: ignore[no-untyped-def]
    """The step: the weighted mean of the neighbours' PD pulls (leader included)."""
    kp, kd = p[0], p[1]
    u, wsum = 0.0, 0.0
    for j in range(theta.shape[0]):
        wj = w[j]
        if wj != 0.0 and j != i:
            u += wj * (kp * (theta[j] - theta[i]) + kd * (omega[j] - omega[i]))
            wsum += wj
    return sat(u / wsum, p[2])


CONSENSUS = ControllerPlugin(
    "consensus", Consensus, consensus,
    description="second-order consensus with neighbour coupling (Ren and Beard)",
)  # fmt: skip
