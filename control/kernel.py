"""The compiled numerics of canflock: plant equations, the lockstep and network kernels, with a
placeholder for the control law.

The kernels call ``law_one``, which runs a controller plugin's step function by code, and
``plant_advance``, which integrates a plant plugin's derivative function by code. This file
itself runs neither: ``canflock.control.compiled`` writes a copy of it per set of controllers
and plants with the placeholders replaced by the dispatch over their functions, and names the
copy after a hash of all it is compiled from (numba's on-disk cache is keyed on the file of the
function it compiles, and would not see an edit in another file). Everything here is plain
numpy-style code over floats and arrays, compiled with numpy's error model: a division by zero
in a law gives inf or NaN (which the callers count and handle), never an exception inside a
kernel.

The lockstep kernel ``run_batch`` advances a batch of B scenarios of n followers each over K
control periods: at every control instant t_k the controller samples the state and the leader
reference and computes u_k, which is held (zero-order hold) over [t_k, t_k + dt) while the
plant takes ``substeps`` RK4 steps of h = dt / substeps. Scenarios run in parallel (numba
prange); each is independent and deterministic.

Time-varying plant data come as tables on the half-step grid t = j h / 2, j = 0 .. 2 K substeps,
so every RK4 stage reads its exact value: ``tabs`` (U, n, S, C), the C channels of the plant
(the DC motor's a(t), b(t) and the disturbance acceleration w = -T_L/J), shared by all
scenarios with the same ``tab_idx``. The
reference comes as ``ref_tab`` (R, 3, K+1) on the control grid, shared through ``ref_idx``.

A scenario whose state leaves +-``limit`` (or turns non-finite) is stopped: its remaining
samples are NaN and ``diverged[b]`` holds the first control index past the limit (-1 if none).

The network kernel ``run_network`` runs ONE scenario the way the motor processes do on a bus:
follower i computes its u at its own tick k from what it knows then (``canflock.control.netsim``
builds those views from a bus schedule): the reference angle and speed it extrapolated, and for
each neighbour j the tick of j's latest state frame it received, whose values it reads from the
trajectory recorded so far, on the wire's grid (quantized as the frame carries them).

Equations: ``canflock.control.plants`` for the DC motor, ``canflock.control.dynamics`` for the
built-in derivatives and their signature; ``canflock.control.laws`` for the built-in laws and
the step signature, ``canflock.control.controllers`` for their parameters.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# --- the plants: one RK4 step per plant derivative (see canflock.control.compiled) -------------


# canflock:plants-begin
@njit(cache=True, inline="always", error_model="numpy")
def plant_advance(
    code: int,
    x: np.ndarray,
    u: float,
    h: float,
    substeps: int,
    tab: np.ndarray,
    s_base: int,
    pc: np.ndarray,
) -> None:
    """One control period of one follower's plant: ``substeps`` classical RK4 steps of h with
    u held (ZOH), the state x (W,) updated in place (its first ``dim`` floats).

    tab (S, C): the plant's channels on the half-step grid, s_base the grid index of the
    period's start (2 k substeps for period k), so a step reads them at its start, midpoint
    and end; pc: the follower's plant constants. This file integrates no plant itself: each
    kernel module of ``canflock.control.compiled`` replaces this function with the dispatch
    over its plants' derivative functions. The lockstep kernel, the network kernel and the
    motor processes all advance their plants with it.
    """
    raise RuntimeError("kernel.py integrates no plant: use canflock.control.compiled")


# canflock:plants-end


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
    pconst: np.ndarray,
    x0: np.ndarray,
    tab_idx: np.ndarray,
    tabs: np.ndarray,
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

    codes (B,), params (B, P), adj (B, n+1, n+1), plant (B,) the plant derivative's code,
    pconst (B, n, Q) the plant constants, x0 (B, n, W) the initial states (W >= 3: angle,
    speed, then the plant's own; x[2] is recorded as the current), tabs (U, n, S, C) the
    plants' channels. Outputs, time last, at the control instants: theta_out and omega_out
    (B, n+1, K+1) with row 0 the reference, cur_out and u_out (B, n, K+1); diverged (B,).
    n_mem: floats of controller memory per follower.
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
        x = x0[bi].copy()
        ti = tab_idx[bi]
        ri = ref_idx[bi]
        code = codes[bi]
        p = params[bi]
        g = adj[bi]
        pl = plant[bi]
        stop = -1
        for k in range(K + 1):
            theta[0] = ref_tab[ri, 0, k]
            omega[0] = ref_tab[ri, 1, k]
            for i in range(n):
                theta[i + 1] = x[i, 0]
                omega[i + 1] = x[i, 1]
            law_all(code, p, g, theta, omega, z, dt, u)
            _store(theta_out[bi], omega_out[bi], cur_out[bi], u_out[bi], k, theta, omega, x, u)
            if k == K:
                break
            _advance(pl, x, u, h, substeps, tabs[ti], k, pconst[bi])
            if _beyond(x, limit):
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
    plant: int,
    x: np.ndarray,
    u: np.ndarray,
    h: float,
    substeps: int,
    tab: np.ndarray,
    k: int,
    pconst: np.ndarray,
) -> None:
    """Every follower's plant over period k with its u held (x (n, W), tab (n, S, C),
    pconst (n, Q))."""
    for i in range(x.shape[0]):
        plant_advance(plant, x[i], u[i], h, substeps, tab[i], 2 * k * substeps, pconst[i])


@njit(cache=True, inline="always", error_model="numpy")
def _beyond(x: np.ndarray, limit: float) -> bool:
    """True when a follower's state left +-limit or is not finite (the run diverged)."""
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            if not abs(x[i, j]) < limit:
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
    x: np.ndarray,
    u: np.ndarray,
) -> None:
    """Sample k of one scenario: the rig state (reference row 0), currents (x[:, 2]) and u."""
    for i in range(theta.shape[0]):
        theta_out[i, k] = theta[i]
        omega_out[i, k] = omega[i]
    for i in range(u.shape[0]):
        cur_out[i, k] = x[i, 2]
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
    pconst: np.ndarray,
    x0: np.ndarray,
    tab: np.ndarray,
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

    code, p, adj, plant, pconst (n, Q), x0 (n, W) and tab (n, S, C) as one scenario of
    ``run_batch``; n_mem as there. Views per follower i (0-based) and tick k: mode (n, K+1)
    (MODE_*); theta0, omega0 (n, K+1): the reference it uses (read in MODE_TRACKING only);
    nbr_tick (n, n, K+1): the tick m <= k of follower j's latest state i has received (-1:
    none yet, i then uses j's initial state, as a motor does before its first frame);
    q_angle, q_speed: the wire grids of those state frames (WIRE_*). Safe stop:
    u = -stop_gain omega / b_nom[i] (the plant's input gain); a non-finite u is replaced by 0.
    Outputs at the ticks: theta_out, omega_out, cur_out, u_out (n, K+1), the state at the
    start of each period and the u held over it. Returns the first tick past ``limit``
    (samples NaN from there) or -1.
    """
    n = x0.shape[0]
    K = u_out.shape[1] - 1
    h = dt / substeps
    theta = np.zeros(n + 1)
    omega = np.zeros(n + 1)
    z = np.zeros((n, n_mem))
    u = np.empty(n)
    x = x0.copy()
    for k in range(K + 1):
        for i in range(n):
            theta_out[i, k], omega_out[i, k], cur_out[i, k] = x[i, 0], x[i, 1], x[i, 2]
        for i in range(n):
            md = mode[i, k]
            if md == MODE_TRACKING:
                theta[0] = theta0[i, k]
                omega[0] = omega0[i, k]
                _neighbours(i, k, adj, nbr_tick, x0, theta_out, omega_out, q_angle, q_speed,
                            theta, omega)  # fmt: skip
                theta[i + 1] = x[i, 0]
                omega[i + 1] = x[i, 1]
                ui = law_one(code, p, adj, i + 1, theta, omega, z, dt)
            elif md == MODE_SAFE_STOP:
                ui = -stop_gain * x[i, 1] / b_nom[i]
            else:
                ui = 0.0
            if not np.isfinite(ui):
                ui = 0.0
            u[i] = ui
            u_out[i, k] = ui
        if k == K:
            break
        _advance(plant, x, u, h, substeps, tab, k, pconst)
        if _beyond(x, limit):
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
