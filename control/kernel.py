"""The compiled numerics of canflock: plant equations, the lockstep and network kernels, with a
placeholder for the control law.

The kernels call ``law_one``, which runs a controller plugin's step function by code. This file
itself runs no law: ``canflock.control.compiled`` writes a copy of it per set of controllers
with the placeholder replaced by the dispatch over their steps, and names the copy after a hash
of all it is compiled from (numba's on-disk cache is keyed on the file of the function it
compiles, and would not see an edit in another file). The plant functions are used from here
directly (they call nothing outside this file). Everything here is plain numpy-style code over
floats and arrays, compiled with numpy's error model: a division by zero in a law gives inf or
NaN (which the callers count and handle), never an exception inside a kernel.

The lockstep kernel ``run_batch`` advances a batch of B scenarios of n followers each over K
control periods: at every control instant t_k the controller samples the state and the leader
reference and computes u_k, which is held (zero-order hold) over [t_k, t_k + dt) while the
plant takes ``substeps`` RK4 steps of h = dt / substeps. Scenarios run in parallel (numba
prange); each is independent and deterministic.

Time-varying plant data come as tables on the half-step grid t = j h / 2, j = 0 .. 2 K substeps,
so every RK4 stage reads its exact value: ``a_tab``, ``b_tab`` and ``w_tab`` (the disturbance
acceleration -T_L/J), each (U, n, S), shared by all scenarios with the same ``tab_idx``. The
reference comes as ``ref_tab`` (R, 3, K+1) on the control grid, shared through ``ref_idx``.

A scenario whose state leaves +-``limit`` (or turns non-finite) is stopped: its remaining
samples are NaN and ``diverged[b]`` holds the first control index past the limit (-1 if none).

The network kernel ``run_network`` runs ONE scenario the way the motor processes do on a bus:
follower i computes its u at its own tick k from what it knows then (``canflock.control.netsim``
builds those views from a bus schedule): the reference angle and speed it extrapolated, and for
each neighbour j the tick of j's latest state frame it received, whose values it reads from the
trajectory recorded so far, on the wire's grid (quantized as the frame carries them).

Equations: ``canflock.control.plants`` for the model; ``canflock.control.laws`` for the
built-in laws and the step signature, ``canflock.control.controllers`` for their parameters.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from canflock.control.codes import PLANT_REDUCED  # compiled in as a constant: see codes.py

# --- plants (eq. 10, 11) ---------------------------------------------------------------------


@njit(cache=True, inline="always", error_model="numpy")
def reduced_rhs(x2: float, u: float, a: float, b: float, w: float) -> tuple[float, float]:
    """Eq. 11: (x1', x2') for angle x1, speed x2, input u, disturbance accel w = -T_L/J."""
    return x2, -a * x2 + b * u + w


@njit(cache=True, inline="always", error_model="numpy")
def electrical_rhs(
    x2: float, i: float, u: float, a: float, b: float, w: float, kappa: float, lam: float
) -> tuple[float, float, float]:
    """Eq. 10 in the (a, b, kappa, lam) form of the module docstring: (x1', x2', i')."""
    return x2, kappa * i + w, lam * ((b * u - a * x2) / kappa - i)


@njit(cache=True, error_model="numpy")
def rk4_reduced(
    x1: float,
    x2: float,
    u: float,
    h: float,
    a0: float,
    am: float,
    a1: float,
    b0: float,
    bm: float,
    b1: float,
    w0: float,
    wm: float,
    w1: float,
) -> tuple[float, float]:
    """One classical RK4 step of eq. 11 over [t, t+h] with u held (ZOH).

    a, b, w are given at the start (0), midpoint (m) and end (1) of the step.
    """
    k1x, k1v = reduced_rhs(x2, u, a0, b0, w0)
    k2x, k2v = reduced_rhs(x2 + 0.5 * h * k1v, u, am, bm, wm)
    k3x, k3v = reduced_rhs(x2 + 0.5 * h * k2v, u, am, bm, wm)
    k4x, k4v = reduced_rhs(x2 + h * k3v, u, a1, b1, w1)
    return (
        x1 + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
        x2 + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
    )


@njit(cache=True, error_model="numpy")
def rk4_electrical(
    x1: float,
    x2: float,
    i: float,
    u: float,
    h: float,
    a0: float,
    am: float,
    a1: float,
    b0: float,
    bm: float,
    b1: float,
    w0: float,
    wm: float,
    w1: float,
    kappa: float,
    lam: float,
) -> tuple[float, float, float]:
    """One classical RK4 step of eq. 10 (see module docstring) with u held (ZOH)."""
    k1x, k1v, k1i = electrical_rhs(x2, i, u, a0, b0, w0, kappa, lam)
    k2x, k2v, k2i = electrical_rhs(x2 + 0.5 * h * k1v, i + 0.5 * h * k1i, u, am, bm, wm, kappa, lam)
    k3x, k3v, k3i = electrical_rhs(x2 + 0.5 * h * k2v, i + 0.5 * h * k2i, u, am, bm, wm, kappa, lam)
    k4x, k4v, k4i = electrical_rhs(x2 + h * k3v, i + h * k3i, u, a1, b1, w1, kappa, lam)
    return (
        x1 + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
        x2 + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        i + h / 6.0 * (k1i + 2.0 * k2i + 2.0 * k3i + k4i),
    )


@njit(cache=True, inline="always", error_model="numpy")
def plant_advance(
    reduced: bool,
    x1: float,
    x2: float,
    cur: float,
    u: float,
    h: float,
    substeps: int,
    a_row: np.ndarray,
    b_row: np.ndarray,
    w_row: np.ndarray,
    s_base: int,
    kappa: float,
    lam: float,
) -> tuple[float, float, float]:
    """One control period of one motor: ``substeps`` RK4 steps of h with u held (ZOH).

    a_row, b_row, w_row: that motor's tables on the half-step grid; s_base: the grid index of
    the period's start (2 k substeps for period k). Returns (angle, speed, current). The
    lockstep kernel and the motor processes both advance their plants with this function.
    """
    for m in range(substeps):
        s0 = s_base + 2 * m
        a0, am, a1 = a_row[s0], a_row[s0 + 1], a_row[s0 + 2]
        b0, bm, b1 = b_row[s0], b_row[s0 + 1], b_row[s0 + 2]
        w0, wm, w1 = w_row[s0], w_row[s0 + 1], w_row[s0 + 2]
        if reduced:
            x1, x2 = rk4_reduced(x1, x2, u, h, a0, am, a1, b0, bm, b1, w0, wm, w1)
        else:
            x1, x2, cur = rk4_electrical(
                x1, x2, cur, u, h, a0, am, a1, b0, bm, b1, w0, wm, w1, kappa, lam
            )
    return x1, x2, cur


# --- the control law: one branch per controller step (see canflock.control.compiled) ------------


# canflock:laws-begin
@njit(cache=True, inline="always", error_model="numpy")
def law_one(
    code: int,
    p: np.ndarray,
    adj: np.ndarray,
    i: int,
    theta: np.ndarray,
    omega: np.ndarray,
    z: np.ndarray,
    dt: float,
) -> float:
    """u of follower i (1..n) with the controller of ``code``; updates z[i-1] in place.

    theta, omega: (n+1,) with node 0 = leader reference. adj: (n+1, n+1), row i = weights of
    the nodes follower i listens to. p: packed parameters. This file runs no law itself: each
    kernel module of ``canflock.control.compiled`` replaces this function with the dispatch
    over its controllers' step functions.
    """
    raise RuntimeError("kernel.py runs no control law: use canflock.control.compiled")


# canflock:laws-end


@njit(cache=True, inline="always", error_model="numpy")
def law_all(
    code: int,
    p: np.ndarray,
    adj: np.ndarray,
    theta: np.ndarray,
    omega: np.ndarray,
    z: np.ndarray,
    dt: float,
    u: np.ndarray,
) -> None:
    """law_one for every follower; writes u (n,)."""
    for i in range(1, theta.shape[0]):
        u[i - 1] = law_one(code, p, adj, i, theta, omega, z, dt)


# --- the lockstep kernel ---------------------------------------------------------------------


@njit(parallel=True, cache=True, error_model="numpy")
def run_batch(
    codes: np.ndarray,
    params: np.ndarray,
    adj: np.ndarray,
    plant: np.ndarray,
    elec: np.ndarray,
    x0: np.ndarray,
    tab_idx: np.ndarray,
    a_tab: np.ndarray,
    b_tab: np.ndarray,
    w_tab: np.ndarray,
    ref_idx: np.ndarray,
    ref_tab: np.ndarray,
    dt: float,
    substeps: int,
    limit: float,
    n_mem: int,
    theta_out: np.ndarray,
    omega_out: np.ndarray,
    cur_out: np.ndarray,
    u_out: np.ndarray,
    diverged: np.ndarray,
) -> None:
    """Simulate B scenarios; see the module docstring for the table layouts.

    codes (B,), params (B, P), adj (B, n+1, n+1), plant (B,), elec (B, n, 2) = (kappa, lam),
    x0 (B, n, 3) = (angle, speed, current). Outputs, time last, at the control instants:
    theta_out and omega_out (B, n+1, K+1) with row 0 the reference, cur_out and u_out
    (B, n, K+1); diverged (B,). n_mem: floats of controller memory per follower.
    """
    B = codes.shape[0]
    n = x0.shape[1]
    K = u_out.shape[2] - 1
    h = dt / substeps
    for bi in prange(B):
        theta = np.empty(n + 1)
        omega = np.empty(n + 1)
        z = np.zeros((n, n_mem))
        u = np.empty(n)
        x1 = x0[bi, :, 0].copy()
        x2 = x0[bi, :, 1].copy()
        cur = x0[bi, :, 2].copy()
        ti = tab_idx[bi]
        ri = ref_idx[bi]
        code = codes[bi]
        p = params[bi]
        g = adj[bi]
        reduced = plant[bi] == PLANT_REDUCED
        stop = -1
        for k in range(K + 1):
            theta[0] = ref_tab[ri, 0, k]
            omega[0] = ref_tab[ri, 1, k]
            for i in range(n):
                theta[i + 1] = x1[i]
                omega[i + 1] = x2[i]
            law_all(code, p, g, theta, omega, z, dt, u)
            _store(theta_out[bi], omega_out[bi], cur_out[bi], u_out[bi], k, theta, omega, cur, u)
            if k == K:
                break
            _advance(reduced, x1, x2, cur, u, h, substeps, a_tab[ti], b_tab[ti], w_tab[ti], k,
                     elec[bi])  # fmt: skip
            if _beyond(x1, x2, cur, limit):
                stop = k + 1
            if stop >= 0:
                # the reference row stays valid; every follower sample from here on is NaN
                _nan_from(theta_out[bi, 1:], omega_out[bi, 1:], cur_out[bi], u_out[bi], stop)
                for kk in range(stop, K + 1):
                    theta_out[bi, 0, kk] = ref_tab[ri, 0, kk]
                    omega_out[bi, 0, kk] = ref_tab[ri, 1, kk]
                break
        diverged[bi] = stop


@njit(cache=True, inline="always", error_model="numpy")
def _advance(
    reduced: bool,
    x1: np.ndarray,
    x2: np.ndarray,
    cur: np.ndarray,
    u: np.ndarray,
    h: float,
    substeps: int,
    a: np.ndarray,
    b: np.ndarray,
    w: np.ndarray,
    k: int,
    elec: np.ndarray,
) -> None:
    """Every follower's plant over period k with its u held (tables (n, S), elec (n, 2))."""
    for i in range(x1.shape[0]):
        x1[i], x2[i], cur[i] = plant_advance(
            reduced, x1[i], x2[i], cur[i], u[i], h, substeps,
            a[i], b[i], w[i], 2 * k * substeps, elec[i, 0], elec[i, 1],
        )  # fmt: skip


@njit(cache=True, inline="always", error_model="numpy")
def _beyond(x1: np.ndarray, x2: np.ndarray, cur: np.ndarray, limit: float) -> bool:
    """True when a follower's state left +-limit or is not finite (the run diverged)."""
    for i in range(x1.shape[0]):
        if not (abs(x1[i]) < limit and abs(x2[i]) < limit and abs(cur[i]) < limit):
            return True
    return False


@njit(cache=True, inline="always", error_model="numpy")
def _store(
    theta_out: np.ndarray,
    omega_out: np.ndarray,
    cur_out: np.ndarray,
    u_out: np.ndarray,
    k: int,
    theta: np.ndarray,
    omega: np.ndarray,
    cur: np.ndarray,
    u: np.ndarray,
) -> None:
    """Sample k of one scenario: the rig state (reference row 0), currents and u."""
    for i in range(theta.shape[0]):
        theta_out[i, k] = theta[i]
        omega_out[i, k] = omega[i]
    for i in range(u.shape[0]):
        cur_out[i, k] = cur[i]
        u_out[i, k] = u[i]


@njit(cache=True, inline="always", error_model="numpy")
def _nan_from(
    theta_out: np.ndarray, omega_out: np.ndarray, cur_out: np.ndarray, u_out: np.ndarray, k0: int
) -> None:
    """Every follower sample from k0 on is NaN (a diverged run): arrays (n, K+1)."""
    n, K1 = u_out.shape
    for kk in range(k0, K1):
        for i in range(n):
            theta_out[i, kk] = np.nan
            omega_out[i, kk] = np.nan
            cur_out[i, kk] = np.nan
            u_out[i, kk] = np.nan


# --- the network kernel (one scenario, every follower on its own view of the bus) ---------------

MODE_WAITING = 0  # no reference received yet: u = 0
MODE_TRACKING = 1  # the control law on the (extrapolated) reference
MODE_SAFE_STOP = 2  # the reference is older than the extrapolation limit: u = -g omega / b
WIRE_STEP, WIRE_LO, WIRE_HI, WIRE_RAW_MIN, WIRE_RAW_MAX = range(5)  # a wire grid, see wire_value


@njit(cache=True, inline="always", error_model="numpy")
def wire_value(v: float, q: np.ndarray) -> float:
    """v as a frame carries it: clamped to [lo, hi], rounded (half to even) to raw = v / step,
    raw clamped to [raw_min, raw_max], then raw * step (the codec's encode and decode).
    step 0: exact values (clamped only)."""
    if v < q[WIRE_LO]:
        v = q[WIRE_LO]
    elif v > q[WIRE_HI]:
        v = q[WIRE_HI]
    if q[WIRE_STEP] == 0.0:
        return v
    raw = np.rint(v / q[WIRE_STEP])
    if raw < q[WIRE_RAW_MIN]:
        raw = q[WIRE_RAW_MIN]
    elif raw > q[WIRE_RAW_MAX]:
        raw = q[WIRE_RAW_MAX]
    return raw * q[WIRE_STEP]


@njit(cache=True, error_model="numpy")
def run_network(
    code: int,
    p: np.ndarray,
    adj: np.ndarray,
    plant: int,
    elec: np.ndarray,
    x0: np.ndarray,
    a_tab: np.ndarray,
    b_tab: np.ndarray,
    w_tab: np.ndarray,
    dt: float,
    substeps: int,
    limit: float,
    n_mem: int,
    mode: np.ndarray,
    theta0: np.ndarray,
    omega0: np.ndarray,
    nbr_tick: np.ndarray,
    q_angle: np.ndarray,
    q_speed: np.ndarray,
    stop_gain: float,
    b_nom: np.ndarray,
    theta_out: np.ndarray,
    omega_out: np.ndarray,
    cur_out: np.ndarray,
    u_out: np.ndarray,
) -> int:
    """One scenario of n followers over K periods, each follower on its own view.

    code, p, adj, plant, elec (n, 2), x0 (n, 3) and the tables (n, S) as one scenario of
    ``run_batch``; n_mem as there. Views per follower i (0-based) and tick k: mode (n, K+1)
    (MODE_*); theta0, omega0 (n, K+1): the reference it uses (read in MODE_TRACKING only);
    nbr_tick (n, n, K+1): the tick m <= k of follower j's latest state i has received (-1:
    none yet, i then uses j's initial state, as a motor does before its first frame);
    q_angle, q_speed: the wire grids of those state frames (WIRE_*). Safe stop:
    u = -stop_gain omega / b_nom[i]; a non-finite u is replaced by 0. Outputs at the ticks:
    theta_out, omega_out, cur_out, u_out (n, K+1), the state at the start of each period and
    the u held over it. Returns the first tick past ``limit`` (samples NaN from there) or -1.
    """
    n = x0.shape[0]
    K = u_out.shape[1] - 1
    h = dt / substeps
    theta = np.zeros(n + 1)
    omega = np.zeros(n + 1)
    z = np.zeros((n, n_mem))
    u = np.empty(n)
    x1 = x0[:, 0].copy()
    x2 = x0[:, 1].copy()
    cur = x0[:, 2].copy()
    reduced = plant == PLANT_REDUCED
    for k in range(K + 1):
        for i in range(n):
            theta_out[i, k], omega_out[i, k], cur_out[i, k] = x1[i], x2[i], cur[i]
        for i in range(n):
            md = mode[i, k]
            if md == MODE_TRACKING:
                theta[0] = theta0[i, k]
                omega[0] = omega0[i, k]
                _neighbours(i, k, adj, nbr_tick, x0, theta_out, omega_out, q_angle, q_speed,
                            theta, omega)  # fmt: skip
                theta[i + 1] = x1[i]
                omega[i + 1] = x2[i]
                ui = law_one(code, p, adj, i + 1, theta, omega, z, dt)
            elif md == MODE_SAFE_STOP:
                ui = -stop_gain * x2[i] / b_nom[i]
            else:
                ui = 0.0
            if not np.isfinite(ui):
                ui = 0.0
            u[i] = ui
            u_out[i, k] = ui
        if k == K:
            break
        _advance(reduced, x1, x2, cur, u, h, substeps, a_tab, b_tab, w_tab, k, elec)
        if _beyond(x1, x2, cur, limit):
            _nan_from(theta_out, omega_out, cur_out, u_out, k + 1)
            return k + 1
    return -1


@njit(cache=True, inline="always", error_model="numpy")
def _neighbours(
    i: int,
    k: int,
    adj: np.ndarray,
    nbr_tick: np.ndarray,
    x0: np.ndarray,
    theta_out: np.ndarray,
    omega_out: np.ndarray,
    q_angle: np.ndarray,
    q_speed: np.ndarray,
    theta: np.ndarray,
    omega: np.ndarray,
) -> None:
    """Into theta, omega: what follower i knows at tick k of the followers its law listens
    to: the wire values of their latest received state, or their initial state before one."""
    n = x0.shape[0]
    for j in range(n):
        if j != i and adj[i + 1, j + 1] != 0.0:
            m = nbr_tick[i, j, k]
            if m < 0:
                theta[j + 1] = x0[j, 0]
                omega[j + 1] = x0[j, 1]
            else:
                theta[j + 1] = wire_value(theta_out[j, m], q_angle)
                omega[j + 1] = wire_value(omega_out[j, m], q_speed)
