"""Control laws through ``outputs()``: APF (eq. 8), APF + SMC (eq. 14) and the baselines."""

from __future__ import annotations

import numpy as np
import pytest

from canflock.control.controllers import (
    APF,
    APFSMC,
    CrossCoupling,
    MasterSlavePID,
    OpenLoop,
    RelativeCoupling,
    continuous_rho2,
)
from canflock.control.errors import ParamError
from canflock.control.law import outputs
from canflock.control.topology import Topology, chain, complete, star

K, D, D1, K2, C, PHI = 30.0, 0.45, 0.1125, 20.0, 20.0, 0.05
RHO2 = continuous_rho2(K, D, D1)
# leader at index 0; tracking errors e1 = theta_0 - theta_i = 0.2, 0.05, -0.2, 0.5
THETA = np.array([0.3, 0.1, 0.25, 0.5, -0.2])
OMEGA = np.array([1.0, 0.2, 3.0, 0.9, -0.5])
A_STAR = star(4)


def f_ref(e: float, k: float = K, d: float = D, d1: float = D1, dead_zone: bool = True) -> float:
    """Eq. 8 written out independently of the kernel."""
    if dead_zone and abs(e) >= d:
        return 0.0
    if e < -d1:
        return -continuous_rho2(k, d, d1)
    return k * e + e / (e + d) ** 2


def test_apf_star_is_force_of_tracking_error() -> None:
    """Star graph: u_i = f(e1_i), e1 = x_d - x_i (0 beyond d with the dead zone)."""
    e1 = THETA[0] - THETA[1:]
    u = outputs(APF(k=K, d=D, d1=D1), A_STAR, THETA, OMEGA)
    np.testing.assert_allclose(u, [f_ref(e) for e in e1], rtol=1e-13)
    assert u[3] == 0.0  # e1 = 0.5 >= d
    u_nodz = outputs(APF(k=K, d=D, d1=D1, dead_zone=False), A_STAR, THETA, OMEGA)
    assert u_nodz[3] == pytest.approx(f_ref(0.5, dead_zone=False))
    assert u_nodz[2] == -RHO2


def test_apf_smc_sgn() -> None:
    """Eq. 14: u = f_k1(e1) + k2 sgn(c e1 + e2), e2 = x_d' - x_i'."""
    ctrl = APFSMC(k1=K, d=D, d1=D1, k2=K2, c=C)
    e1, e2 = THETA[0] - THETA[1:], OMEGA[0] - OMEGA[1:]
    expected = [f_ref(a) + K2 * np.sign(C * a + b) for a, b in zip(e1, e2, strict=True)]
    np.testing.assert_allclose(outputs(ctrl, A_STAR, THETA, OMEGA), expected, rtol=1e-13)
    # s = 0 exactly: no switching term
    theta0, omega0 = np.array([0.0, 0.0]), np.array([0.0, 0.0])
    assert outputs(ctrl, star(1), theta0, omega0)[0] == 0.0


def test_apf_smc_sat_boundary_layer() -> None:
    """switching="sat": u = f_k1(e1) + k2 clip(s / phi, -1, 1)."""
    ctrl = APFSMC(k1=K, d=D, d1=D1, k2=K2, c=C, switching="sat", phi=PHI)
    theta = np.array([0.0, -0.001, 0.002, -0.3, 0.01])
    omega = np.array([0.0, 0.01, 0.0, 0.0, -0.5])
    e1, e2 = theta[0] - theta[1:], omega[0] - omega[1:]
    s = C * e1 + e2
    expected = [f_ref(a) + K2 * np.clip(si / PHI, -1, 1) for a, si in zip(e1, s, strict=True)]
    u = outputs(ctrl, star(4), theta, omega)
    np.testing.assert_allclose(u, expected, rtol=1e-13)
    assert np.abs(s[:2] / PHI).max() < 1  # inside the layer: linear in s
    assert abs(s[2] / PHI) > 1  # outside: saturated at k2


def test_apf_chain_and_flocking_sum_forces_over_in_neighbours() -> None:
    """u_i = sum_j A_ij f(theta_j - theta_i) on a chain and on the star with coupling."""
    th = THETA * 0.3
    u_chain = outputs(APF(k=K, d=D, d1=D1), chain(4), th, OMEGA)
    np.testing.assert_allclose(u_chain, [f_ref(th[i - 1] - th[i]) for i in range(1, 5)])
    A = Topology("star", follower_coupling=0.5).matrix(4)
    expected = []
    for i in range(1, 5):
        total = f_ref(th[0] - th[i])
        for j in (i - 1, i + 1):
            if 1 <= j <= 4:
                total += 0.5 * f_ref(th[j] - th[i])
        expected.append(total)
    np.testing.assert_allclose(outputs(APF(k=K, d=D, d1=D1), A, th, OMEGA), expected)


def test_apf_smc_on_graph_uses_weighted_mean_errors() -> None:
    """On a general graph s = c e1 + e2 with e1, e2 the in-neighbour weighted means."""
    th, om = THETA * 0.3, OMEGA
    A = Topology("star", follower_coupling=0.5).matrix(4)
    ctrl = APFSMC(k1=K, d=D, d1=D1, k2=K2, c=C, switching="sat", phi=1.0)
    u = outputs(ctrl, A, th, om)
    for i in range(1, 5):
        w = A[i]
        force = sum(w[j] * f_ref(th[j] - th[i]) for j in range(5) if w[j])
        e1 = (w * (th - th[i])).sum() / w.sum()
        e2 = (w * (om - om[i])).sum() / w.sum()
        assert u[i - 1] == pytest.approx(force + K2 * np.clip(C * e1 + e2, -1, 1), rel=1e-12)


def test_pid_integrates_e1_in_memory() -> None:
    """u = kp e1 + ki z + kd e2 with z += e1 dt after each sample."""
    ctrl = MasterSlavePID(kp=2.0, ki=3.0, kd=0.5)
    theta, omega = np.array([0.4, 0.1, 0.5]), np.array([1.0, 0.5, 1.5])
    e1, e2 = np.array([0.3, -0.1]), np.array([0.5, -0.5])
    z = np.zeros((2, 2))
    u0 = outputs(ctrl, star(2), theta, omega, z, dt=0.1)
    np.testing.assert_allclose(u0, 2.0 * e1 + 0.5 * e2)
    np.testing.assert_allclose(z[:, 0], 0.1 * e1)
    u1 = outputs(ctrl, star(2), theta, omega, z, dt=0.1)
    np.testing.assert_allclose(u1, 2.0 * e1 + 3.0 * 0.1 * e1 + 0.5 * e2)
    np.testing.assert_allclose(z[:, 0], 0.2 * e1)
    np.testing.assert_array_equal(z[:, 1], 0.0)  # a wider memory than the law uses is kept as is


def test_pid_clamping_anti_windup() -> None:
    """Saturated at u_max and pushed further out: z frozen; an error that unwinds integrates."""
    ctrl = MasterSlavePID(kp=2.0, ki=3.0, kd=0.0, u_max=0.5)
    z = np.zeros((1, 2))
    for _ in range(5):
        u = outputs(ctrl, star(1), np.array([1.0, 0.0]), np.zeros(2), z, dt=0.1)
        assert u[0] == 0.5
    assert z[0, 0] == 0.0
    z[0, 0] = 10.0  # wound up: ki z = 30 keeps u saturated although e1 < 0
    u = outputs(ctrl, star(1), np.array([0.0, 0.1]), np.zeros(2), z, dt=0.1)
    assert u[0] == 0.5
    assert z[0, 0] == pytest.approx(10.0 - 0.01)
    z[0, 0] = 0.0  # not saturated: integrates normally
    u = outputs(ctrl, star(1), np.array([0.1, 0.0]), np.zeros(2), z, dt=0.1)
    assert u[0] == pytest.approx(0.2)
    assert z[0, 0] == pytest.approx(0.01)


def test_coupling_graphs() -> None:
    """Master-slave: star; cross coupling: star + ring neighbours (1/2); relative: complete."""
    A = chain(4)
    np.testing.assert_array_equal(MasterSlavePID().graph(A), star(4))
    G = CrossCoupling().graph(A)
    expected = star(4)
    for i, (left, right) in {1: (4, 2), 2: (1, 3), 3: (2, 4), 4: (3, 1)}.items():
        expected[i, left] = expected[i, right] = 0.5
    np.testing.assert_array_equal(G, expected)
    R = RelativeCoupling().graph(A)
    expected = complete(4)
    expected[1:, 1:] /= 3
    np.testing.assert_allclose(R, expected)
    np.testing.assert_allclose(R[1:, 0], 1.0)
    np.testing.assert_allclose(R[1:, 1:].sum(axis=1), 1.0)


def test_cross_and_relative_coupling_outputs() -> None:
    """PID on the leader error plus kc, kcd on the weighted neighbour differences."""
    gains = {"kp": 2.0, "ki": 0.0, "kd": 0.5, "kc": 3.0, "kcd": 0.25}
    th, om = THETA, OMEGA
    for ctrl in (CrossCoupling(**gains), RelativeCoupling(**gains)):
        G = ctrl.graph(A_STAR)
        u = outputs(ctrl, A_STAR, th, om)
        for i in range(1, 5):
            expected = 2.0 * (th[0] - th[i]) + 0.5 * (om[0] - om[i])
            for j in range(1, 5):
                expected += G[i, j] * (3.0 * (th[j] - th[i]) + 0.25 * (om[j] - om[i]))
            assert u[i - 1] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    "ctrl",
    [
        APF(k=K, d=D, d1=D1, u_max=0.3),
        APFSMC(k1=K, d=D, d1=D1, k2=K2, c=C, u_max=0.3),
        APFSMC(k1=K, d=D, d1=D1, k2=K2, c=C, switching="sat", u_max=0.3),
        MasterSlavePID(u_max=0.3),
        CrossCoupling(u_max=0.3),
        RelativeCoupling(u_max=0.3),
    ],
    ids=lambda c: type(c).__name__,
)
def test_u_max_saturates_every_controller(ctrl: object) -> None:
    """|u| <= u_max, reached with the sign of the leader error when the law asks for more."""
    theta = np.array([0.0, 0.3, -0.3, 0.25, -0.25])
    u = outputs(ctrl, A_STAR, theta, np.zeros(5))  # type: ignore[arg-type]
    np.testing.assert_array_equal(u, 0.3 * np.sign(theta[0] - theta[1:]))


def test_open_loop_constant_and_saturated() -> None:
    """OpenLoop: u constant for every follower, clipped to u_max."""
    np.testing.assert_array_equal(outputs(OpenLoop(u=5.0), A_STAR, THETA, OMEGA), 5.0)
    np.testing.assert_array_equal(outputs(OpenLoop(u=5.0, u_max=0.3), A_STAR, THETA, OMEGA), 0.3)
    np.testing.assert_array_equal(outputs(OpenLoop(u=-5.0, u_max=0.3), A_STAR, THETA, OMEGA), -0.3)


def test_open_loop_refuses_a_u_max_of_zero_when_made() -> None:
    """As every law does: a scenario file with u_max = 0 fails its check, not its run."""
    with pytest.raises(ParamError, match="u_max"):
        OpenLoop(u=1.0, u_max=0.0)
