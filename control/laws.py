"""The built-in control laws, written as controller plugins (``canflock.control.plugins``).

Each law is a *step function* with the signature every controller plugin has::

    step(p, i, theta, omega, w, mem, dt) -> u

    p      float64[:]    the controller's packed parameters (its ``pack()``)
    i      int           the follower's node index, 1..n (node 0 is the leader's reference)
    theta  float64[n+1]  the rig's angles as follower i knows them (rad); theta[i] is its own
    omega  float64[n+1]  the same for the speeds (rad/s)
    w      float64[n+1]  the weights of the nodes follower i listens to (row i of the
                         controller's graph; 0: not listened to, its theta/omega are stale)
    mem    float64[m]    follower i's own memory (zeros at the start, kept between calls)
    dt     float         the control period (s)

They are plain Python functions: ``canflock.control.compiled`` compiles them (numba, inlined)
into the kernels of the lockstep simulator, the virtual network engine and the motor processes,
the same way it compiles a user's plugin. The helpers they call are compiled functions.

Sign convention (eq. 13): errors are reference minus follower, so a follower that lags gets
u > 0. The packed layouts are those of the parameter classes in ``canflock.control.controllers``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from canflock.control.codes import P_UMAX


@njit(cache=True, inline="always", error_model="numpy")
def apf_force(e: float, k: float, d: float, d1: float, rho2: float, dead_zone: bool) -> float:
    """APF force f(e), eq. 8. e in rad.

    -rho2 on (-d, -d1); k e + e/(e+d)^2 on [-d1, d); 0 for |e| >= d when dead_zone (as
    printed). Without the dead zone the formula continues for e >= d and -rho2 holds for
    e <= -d, so f is defined (and bounded below) everywhere and never reaches the pole at -d.
    """
    if dead_zone and abs(e) >= d:
        return 0.0
    if e < -d1:
        return -rho2
    return k * e + e / ((e + d) * (e + d))


@njit(cache=True, inline="always", error_model="numpy")
def sat(v: float, limit: float) -> float:
    """v clamped to [-limit, limit]."""
    if v > limit:
        return limit
    if v < -limit:
        return -limit
    return v


def open_loop(
    p: np.ndarray,
    i: int,
    theta: np.ndarray,
    omega: np.ndarray,
    w: np.ndarray,
    mem: np.ndarray,
    dt: float,
) -> float:
    """u = p[1], saturated."""
    return sat(p[1], p[P_UMAX])


def apf(
    p: np.ndarray,
    i: int,
    theta: np.ndarray,
    omega: np.ndarray,
    w: np.ndarray,
    mem: np.ndarray,
    dt: float,
) -> float:
    """Eq. 8: u_i = sum_j w_j f(theta_j - theta_i), saturated."""
    k, d, d1, rho2, dz = p[1], p[2], p[3], p[4], p[5] > 0.5
    u = 0.0
    for j in range(theta.shape[0]):
        wj = w[j]
        if wj != 0.0:
            u += wj * apf_force(theta[j] - theta[i], k, d, d1, rho2, dz)
    return sat(u, p[P_UMAX])


def apf_smc(
    p: np.ndarray,
    i: int,
    theta: np.ndarray,
    omega: np.ndarray,
    w: np.ndarray,
    mem: np.ndarray,
    dt: float,
) -> float:
    """Eq. 14: the APF force plus k2 sw(s), s = c e1 + e2 over the weighted in-neighbour
    means of the angle and speed errors; sw = sgn, or sat(s / phi) in the boundary layer."""
    k, d, d1, rho2, dz = p[1], p[2], p[3], p[4], p[5] > 0.5
    u, wsum, e1, e2 = 0.0, 0.0, 0.0, 0.0
    for j in range(theta.shape[0]):
        wj = w[j]
        if wj != 0.0:
            ej = theta[j] - theta[i]
            u += wj * apf_force(ej, k, d, d1, rho2, dz)
            wsum += wj
            e1 += wj * ej
            e2 += wj * (omega[j] - omega[i])
    k2, c, use_sat, phi = p[6], p[7], p[8] > 0.5, p[9]
    s = (c * e1 + e2) / wsum
    if use_sat:
        u += k2 * sat(s / phi, 1.0)
    elif s > 0.0:
        u += k2
    elif s < 0.0:
        u -= k2
    return sat(u, p[P_UMAX])


def pid(
    p: np.ndarray,
    i: int,
    theta: np.ndarray,
    omega: np.ndarray,
    w: np.ndarray,
    mem: np.ndarray,
    dt: float,
) -> float:
    """Leader tracking u = kp e1 + ki int(e1) + kd e2 plus, for each follower j the graph
    links to, w_j (kc (theta_j - theta_i) + kcd (omega_j - omega_i)); mem[0] = int(e1) with
    clamping anti-windup (no integration while saturated and the error pushes further out)."""
    kp, ki, kd, kc, kcd = p[1], p[2], p[3], p[4], p[5]
    e1 = theta[0] - theta[i]
    e2 = omega[0] - omega[i]
    u = kp * e1 + ki * mem[0] + kd * e2
    for j in range(1, theta.shape[0]):
        wj = w[j]
        if wj != 0.0:
            u += wj * (kc * (theta[j] - theta[i]) + kcd * (omega[j] - omega[i]))
    out = sat(u, p[P_UMAX])
    if out == u or e1 * u < 0.0:
        mem[0] += e1 * dt
    return out


@njit(cache=True, error_model="numpy")
def apf_part(p: np.ndarray, adj: np.ndarray, theta: np.ndarray, out: np.ndarray) -> None:
    """The APF term sum_j A_ij f(theta_j - theta_i) of every follower along a trajectory.

    p: packed APF or APF+SMC parameters (k at p[1]); theta (N, T) with row 0 the reference;
    writes out (n, T). Used by the robustness check (u1 of eq. 14) without re-simulating.
    """
    k, d, d1, rho2, dz = p[1], p[2], p[3], p[4], p[5] > 0.5
    N, T = theta.shape
    for t in range(T):
        for i in range(1, N):
            acc = 0.0
            for j in range(N):
                w = adj[i, j]
                if w != 0.0:
                    acc += w * apf_force(theta[j, t] - theta[i, t], k, d, d1, rho2, dz)
            out[i - 1, t] = acc
