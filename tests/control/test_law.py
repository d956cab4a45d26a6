"""The control-law facade is the compiled kernel's law, with its memory, for every controller,
and that law is its step function (``canflock.control.laws``) as Python runs it."""

from __future__ import annotations

import numpy as np
import pytest

from canflock.control.compiled import kernels_for
from canflock.control.controllers import APF, APFSMC, CONTROLLERS, Controller
from canflock.control.law import Law, outputs
from canflock.control.plugins import plugin_of
from canflock.control.topology import Topology

SET_A: dict[str, Controller] = {
    "apf": APF(k=30.0, d=0.45, d1=0.1125),
    "apf_smc": APFSMC(k1=30.0, d=0.45, d1=0.1125, k2=20.0, c=20.0),
}


def controller(kind: str) -> Controller:
    return SET_A[kind] if kind in SET_A else CONTROLLERS[kind]()


@pytest.mark.parametrize("kind", sorted(CONTROLLERS))
def test_a_law_call_is_the_kernel_call_with_the_nodes_memory(kind: str) -> None:
    ctrl = controller(kind)
    n, dt = 4, 1e-3
    A = Topology(kind="chain").matrix(n)
    rng = np.random.default_rng(1)
    law = Law(ctrl, A, n, dt)
    plugin = plugin_of(ctrl)
    kernels = kernels_for([plugin])
    step = plugin.step_function()  # the plain Python function
    p, G = plugin.pack(ctrl), plugin.graph(ctrl, A)
    z = np.zeros((n, max(1, plugin.memory)))
    z_py = z.copy()
    for _ in range(5):  # memory carries over from call to call (PID integral)
        theta, omega = rng.normal(size=n + 1), rng.normal(size=n + 1)
        for i in range(1, n + 1):
            want = kernels.module.law_one(kernels.code(plugin), p, G, i, theta, omega, z, dt)
            assert law(i, theta, omega) == want
            assert step(p, i, theta, omega, G[i], z_py[i - 1], dt) == pytest.approx(want, 1e-12)
    np.testing.assert_array_equal(law.z, z)
    np.testing.assert_allclose(z_py, z, rtol=1e-12)


def test_warm_up_changes_nothing_and_a_law_agrees_with_outputs() -> None:
    ctrl = CONTROLLERS["pid"]()
    A = Topology().matrix(3)
    law = Law(ctrl, A, 3, 1e-3)
    theta, omega = np.array([0.3, 0.1, -0.2, 0.0]), np.array([1.0, 0.0, 0.5, -0.5])
    before = (theta.copy(), omega.copy())
    law.warm_up(2, theta, omega)
    assert not law.z.any()
    np.testing.assert_array_equal(theta, before[0])
    np.testing.assert_array_equal(omega, before[1])
    u = [law(i, theta, omega) for i in (1, 2, 3)]
    np.testing.assert_allclose(u, outputs(ctrl, A, theta, omega, dt=1e-3), rtol=0, atol=0)


def test_a_follower_listens_to_its_in_neighbours() -> None:
    A = Topology(kind="chain", follower_coupling=0.5).matrix(4)
    law = Law(controller("apf"), A, 4, 1e-3)
    assert [law.listens_to(i) for i in (1, 2, 3, 4)] == [[2], [1, 3], [2, 4], [3]]
    assert Law(controller("apf"), Topology().matrix(4), 4, 1e-3).listens_to(2) == []
