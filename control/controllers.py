"""Controllers: APF (eq. 8), APF + sliding mode (eq. 14) and the classical baselines.

All controllers share one shape: ``(state, reference, params) -> u``. The state of the rig is
the vector of angles ``theta`` and speeds ``omega`` over nodes 0..n, where node 0 carries the
leader's reference (theta_0 = x_d, omega_0 = x_d'); ``params`` is the controller's packed
parameter vector and the graph it uses; ``z`` holds controller memory (PID integrators).

Sign convention (the paper's equations, eq. 13): errors are reference minus follower,
e1 = x_d - x1, e2 = x_d' - x2, so a follower that lags has e > 0 and gets u > 0. (Fig. 6 of
the paper plots theta_i - theta_d, the opposite sign; canflock uses e = x_d - x everywhere.)

The laws themselves are the step functions of ``canflock.control.laws``, registered as the
built-in controller plugins (``canflock.control.plugins``); the dataclasses below only hold and
check the gains and pack them for those functions, so the lockstep kernel, the virtual network
engine and the motor processes run the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from canflock.control.codes import N_PARAMS, P_UMAX
from canflock.control.errors import ParamError, require_nonnegative, require_positive
from canflock.control.plants import STRICT_DATA
from canflock.control.topology import complete, star

Switching = Literal["sgn", "sat"]


def continuous_rho2(k: float, d: float, d1: float) -> float:
    """rho2 = k d1 + d1 / (d - d1)^2: the lower bound that makes f continuous at e = -d1."""
    return k * d1 + d1 / (d - d1) ** 2


def apf_sup(k: float, d: float) -> float:
    """sup of k e + e/(e+d)^2 on [-d1, d): k d + 1/(4 d), reached as e -> d (the paper's
    undefined rho1)."""
    return k * d + 1.0 / (4.0 * d)


def _u_max(value: float | None) -> float:
    if value is None:
        return math.inf
    require_positive("u_max", value)
    return value


def _check_apf(k: float, d: float, d1: float, rho2: float | None, kname: str) -> None:
    require_positive(kname, k)
    require_positive("d", d)
    require_positive("d1", d1)
    if d1 >= d:
        raise ParamError("d1", f"must be smaller than d (got d1 = {d1}, d = {d})")
    if rho2 is not None:
        require_positive("rho2", rho2)


@dataclass(frozen=True)
class OpenLoop:
    """u = constant (tests and open-loop experiments).

    u: the constant command; u_max: the saturation of u (unset: none).
    """

    u: float = 0.0
    u_max: float | None = None
    kind: Literal["open_loop"] = "open_loop"

    code: ClassVar[int] = 0  # its step's place in compiled.BUILTIN_STEPS
    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _u_max(self.u_max)

    def pack(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[P_UMAX], p[1] = _u_max(self.u_max), self.u
        return p

    def graph(self, A: np.ndarray) -> np.ndarray:
        return A


@dataclass(frozen=True)
class APF:
    """Artificial potential field controller, eq. 8: u_i = sum_j A_ij f(theta_j - theta_i).

    For the paper's star graph that is u = f(e1).

    k: the gain of f(e) = k e + e/(e+d)^2 on [-d1, d); d: the range of the potential, rad;
    d1: below -d1 the force is the constant -rho2, rad; rho2: that constant (unset: the
    continuity value ``continuous_rho2``); dead_zone: true keeps f = 0 for |e| >= d as
    printed, false continues the formula; u_max: the saturation of u (unset: none).
    """

    k: float
    d: float
    d1: float
    rho2: float | None = None
    dead_zone: bool = True
    u_max: float | None = None
    kind: Literal["apf"] = "apf"

    code: ClassVar[int] = 1  # its step's place in compiled.BUILTIN_STEPS
    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_apf(self.k, self.d, self.d1, self.rho2, "k")
        _u_max(self.u_max)

    @property
    def rho2_value(self) -> float:
        """rho2 in use (the continuity value unless given)."""
        return self.rho2 if self.rho2 is not None else continuous_rho2(self.k, self.d, self.d1)

    def pack(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[:6] = (_u_max(self.u_max), self.k, self.d, self.d1, self.rho2_value, self.dead_zone)
        return p

    def graph(self, A: np.ndarray) -> np.ndarray:
        return A


@dataclass(frozen=True)
class APFSMC:
    """APF + sliding mode, eq. 14: u = u1 + k2 sw(s), s = c e1 + e2.

    u1 is the guarded APF force with gain k1 (eq. 14 prints k1 e1 + e1/(e1+d)^2, singular at
    e1 = -d; the eq. 8 form is used instead). sw is sgn (as printed) or the boundary layer
    sat(s/phi). On a general graph e1, e2 are the in-neighbour weighted means of
    theta_j - theta_i and omega_j - omega_i (the leader error for the star).

    k1: the APF force's gain (k of ``apf``); d: as for ``apf``; d1: as for ``apf``; k2: the
    switching gain; c: the slope of the sliding surface s; rho2: as for ``apf``; dead_zone: as
    for ``apf``; switching: sw, sgn or sat; phi: the boundary layer's width; u_max: the
    saturation of u (unset: none).
    """

    k1: float
    d: float
    d1: float
    k2: float
    c: float
    rho2: float | None = None
    dead_zone: bool = True
    switching: Switching = "sgn"
    phi: float = 0.05
    u_max: float | None = None
    kind: Literal["apf_smc"] = "apf_smc"

    code: ClassVar[int] = 2  # its step's place in compiled.BUILTIN_STEPS
    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_apf(self.k1, self.d, self.d1, self.rho2, "k1")
        require_positive("k2", self.k2)
        require_positive("c", self.c)
        require_positive("phi", self.phi)
        if self.switching not in ("sgn", "sat"):
            raise ParamError("switching", f"must be 'sgn' or 'sat' (got {self.switching!r})")
        _u_max(self.u_max)

    @property
    def rho2_value(self) -> float:
        """rho2 in use (the continuity value unless given)."""
        return self.rho2 if self.rho2 is not None else continuous_rho2(self.k1, self.d, self.d1)

    def pack(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[:10] = (
            _u_max(self.u_max),
            self.k1,
            self.d,
            self.d1,
            self.rho2_value,
            self.dead_zone,
            self.k2,
            self.c,
            self.switching == "sat",
            self.phi,
        )
        return p

    def graph(self, A: np.ndarray) -> np.ndarray:
        return A


def _check_pid(kp: float, ki: float, kd: float) -> None:
    require_positive("kp", kp)
    require_nonnegative("ki", ki)
    require_nonnegative("kd", kd)


@dataclass(frozen=True)
class MasterSlavePID:
    """Master-slave PD/PID: every follower tracks the leader alone,
    u = kp e1 + ki int(e1) + kd e2 (clamping anti-windup under u_max).

    kp: the proportional gain; ki: the integral gain; kd: the gain of the speed error e2;
    u_max: the saturation of u (unset: none).
    """

    kp: float = 400.0
    ki: float = 100.0
    kd: float = 40.0
    u_max: float | None = None
    kind: Literal["pid"] = "pid"

    code: ClassVar[int] = 3  # its step's place in compiled.BUILTIN_STEPS
    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_pid(self.kp, self.ki, self.kd)
        _u_max(self.u_max)

    def pack(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[:6] = (_u_max(self.u_max), self.kp, self.ki, self.kd, 0.0, 0.0)
        return p

    def graph(self, A: np.ndarray) -> np.ndarray:
        return star(A.shape[0] - 1)


@dataclass(frozen=True)
class _CoupledPID:
    """Master-slave PID plus coupling to other followers: for each j the controller's graph
    links to, w_ij (kc (theta_j - theta_i) + kcd (omega_j - omega_i)). The schemes differ by
    that graph (``graph``).

    kp: the proportional gain; ki: the integral gain; kd: the gain of the speed error e2;
    kc: the coupling gain of the angle differences; kcd: the coupling gain of the speed
    differences; u_max: the saturation of u (unset: none).
    """

    kp: float = 400.0
    ki: float = 100.0
    kd: float = 40.0
    kc: float = 200.0
    kcd: float = 20.0
    u_max: float | None = None

    code: ClassVar[int] = 3  # its step's place in compiled.BUILTIN_STEPS
    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _check_pid(self.kp, self.ki, self.kd)
        require_nonnegative("kc", self.kc)
        require_nonnegative("kcd", self.kcd)
        _u_max(self.u_max)

    def pack(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[:6] = (_u_max(self.u_max), self.kp, self.ki, self.kd, self.kc, self.kcd)
        return p


@dataclass(frozen=True)
class CrossCoupling(_CoupledPID):
    """Cross-coupling (Koren 1980), extended to n motors as adjacent coupling: each follower
    is coupled to its ring neighbours i-1 and i+1 (weight 1/2 each), so a motor that lags its
    neighbours is pushed."""

    kind: Literal["cross_coupling"] = "cross_coupling"

    def graph(self, A: np.ndarray) -> np.ndarray:
        n = A.shape[0] - 1
        G = star(n)
        for i in range(1, n + 1):
            neighbours = {i % n + 1, (i - 2) % n + 1} - {i}
            for j in neighbours:
                G[i, j] = 1.0 / len(neighbours)
        return G


@dataclass(frozen=True)
class RelativeCoupling(_CoupledPID):
    """Relative coupling (Perez-Pinal 2004): each follower is coupled to *all* other
    followers with weight 1/(n-1) (the mean of the pairwise terms)."""

    kind: Literal["relative_coupling"] = "relative_coupling"

    def graph(self, A: np.ndarray) -> np.ndarray:
        n = A.shape[0] - 1
        G = complete(n)
        if n > 1:
            G[1:, 1:] /= n - 1
        return G


BuiltinController = OpenLoop | APF | APFSMC | MasterSlavePID | CrossCoupling | RelativeCoupling
#: a controller's parameters: a built-in's, or those of any controller plugin
#: (``canflock.control.plugins``)
Controller = BuiltinController | Any
CONTROLLERS: dict[str, type[BuiltinController]] = {
    "open_loop": OpenLoop,
    "apf": APF,
    "apf_smc": APFSMC,
    "pid": MasterSlavePID,
    "cross_coupling": CrossCoupling,
    "relative_coupling": RelativeCoupling,
}
