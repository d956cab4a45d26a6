"""Controller plugins: found by module:attribute, validated like the built-in tables, compiled
into the same kernels, and bad ones answered with one sentence."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from canflock.control import plugins
from canflock.control.compiled import BUILTIN_STEPS, kernels_for, source
from canflock.control.controllers import APF
from canflock.control.law import Law, check
from canflock.control.plugins import PluginError
from canflock.control.simulate import simulate
from canflock.rig import scenario_file
from tests.plugin_source import importable

#: one worker runs every test of the test plugins: one cold compile of their kernels, then the cache
pytestmark = pytest.mark.xdist_group("plugin-kernels")


@pytest.fixture(scope="module")
def laws(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    yield from importable(tmp_path_factory)


def scenario_with(kind: str, *more: str) -> object:
    return scenario_file.load("set-a", [f"controller.kind={kind}", *more])


def test_a_plugin_named_in_a_scenario_runs_in_the_lockstep_simulator(laws: str) -> None:
    s = scenario_file.load("set-a", [f"controller.kind={laws}:PD", "controller.kp=300"])
    assert type(s.controller).__name__ == "Gains" and s.controller.kp == 300.0
    assert plugins.kind_of(s.controller) == f"{laws}:PD"
    traj = simulate(s)
    assert np.isfinite(traj.theta).all() and traj.diverged_at_s is None
    # a PD law tracks the sine: every follower ends within a few mrad of the reference
    assert np.abs(traj.theta[1:, -1] - traj.theta[0, -1]).max() < 0.01


def test_a_plugin_law_is_its_python_step_with_its_memory(laws: str) -> None:
    s = scenario_with(f"{laws}:PD")
    plugin = plugins.plugin_of(s.controller)
    law = Law(s.controller, s.adjacency, s.n, s.dt)
    assert law.z.shape == (s.n, 1)
    step = plugin.step_function()
    p, mem = plugin.pack(s.controller), np.zeros(1)
    theta, omega = np.array([0.3, 0.1, -0.2, 0.0, 0.4]), np.zeros(5)
    for _ in range(3):
        assert law(2, theta, omega) == step(p, 2, theta, omega, law.adj[2], mem, s.dt)
    assert law.z[1, 0] == pytest.approx(3 * s.dt) and law.z[0, 0] == 0.0


def test_the_built_ins_have_their_module_and_a_plugin_set_exactly_its_own(laws: str) -> None:
    from canflock.control.compiled import BUILTIN_DERIVS, key_for

    builtin = kernels_for([])
    assert builtin.steps == BUILTIN_STEPS and builtin.derivs == BUILTIN_DERIVS
    for name, plugin in plugins.BUILTIN.items():  # the classes' codes (results.json has them)
        assert builtin.code(plugin) == plugin.params.code, name
    pd = plugins.resolve(f"{laws}:PD")
    apf_smc = plugins.resolve("apf_smc")
    assert key_for([pd]) == ((f"{laws}:pd",), ())
    assert key_for([apf_smc, pd], BUILTIN_DERIVS[:1]) == (
        ("canflock.control.laws:apf_smc", f"{laws}:pd"), BUILTIN_DERIVS[:1],
    )  # fmt: skip
    assert key_for([apf_smc], BUILTIN_DERIVS[1:]) == (BUILTIN_STEPS, BUILTIN_DERIVS)
    # the tests' union module (loaded first) serves PD alone
    mine = kernels_for([pd])
    assert mine.path != builtin.path and mine.path.read_text() == source(mine.steps, mine.derivs)
    assert mine.steps[mine.code(pd)] == f"{laws}:pd"


def test_the_plugins_parameters_are_checked_like_every_table(laws: str) -> None:
    with pytest.raises(scenario_file.ScenarioFileError, match=r"controller\.kq: unknown key"):
        scenario_with(f"{laws}:PD", "controller.kq=1")
    with pytest.raises(scenario_file.ScenarioFileError, match=r"controller\.kp: must be > 0"):
        scenario_with(f"{laws}:PD", "controller.kp=-1")
    with pytest.raises(scenario_file.ScenarioFileError, match=r"controller\.kd"):
        scenario_with(f"{laws}:PD", "controller.kd='fast'")


@pytest.mark.parametrize(
    ("kind", "reason"),
    [
        ("no_such_module_xyz:PD", r"cannot import 'no_such_module_xyz' \(ModuleNotFoundError"),
        ("{m}:NOPE", r"module 'canflock_test_plugins' has no 'NOPE'"),
        ("{m}:NOT_A_PLUGIN", r"3 is not a canflock ControllerPlugin"),
        ("super_law", r"unknown kind 'super_law' \(choose from open_loop, apf"),
    ],
)
def test_a_plugin_that_cannot_be_found_is_one_sentence(laws: str, kind: str, reason: str) -> None:
    with pytest.raises(scenario_file.ScenarioFileError, match=rf"controller\.kind: .*{reason}"):
        scenario_with(kind.format(m=laws))


def test_a_wrong_signature_and_a_step_that_does_not_compile_are_named(laws: str) -> None:
    with pytest.raises(PluginError, match=r"the step must take \(p, i, theta, omega, w, mem, dt"):
        plugins.resolve(f"{laws}:WRONG_SIGNATURE")
    s = scenario_with(f"{laws}:NO_COMPILE")
    theta0 = np.array([0.0, *s.initial.theta_rad])
    with pytest.raises(PluginError, match=r"'untyped': its step does not compile: .*no_such"):
        check(s.controller, s.adjacency, theta0, s.dt)
    check(scenario_with(f"{laws}:PD").controller, s.adjacency, theta0, s.dt)  # a good one passes


def test_a_non_finite_u_is_a_value_not_an_exception(laws: str) -> None:
    s = scenario_with(f"{laws}:NOT_FINITE")
    law = Law(s.controller, s.adjacency, s.n, s.dt)
    assert np.isnan(law(1, np.zeros(s.n + 1), np.zeros(s.n + 1)))  # 0/0 under numpy's model


def test_a_plugin_needs_a_dataclass_and_memory_as_a_count() -> None:
    with pytest.raises(PluginError, match="params must be a dataclass"):
        plugins.ControllerPlugin("x", int, "m:f")
    with pytest.raises(PluginError, match="memory must be an int >= 0"):
        plugins.ControllerPlugin("x", scenario_file.Rig, "m:f", memory=-1)
    with pytest.raises(PluginError, match="APF is already the parameter class of controller 'apf'"):
        plugins.ControllerPlugin("my_apf", APF, "m:f")


def test_a_local_step_cannot_be_imported_by_a_kernel() -> None:
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class P:
        k: float = 1.0

    def local(p, i, theta, omega, w, mem, dt):  # type: ignore[no-untyped-def]
        return 0.0

    with pytest.raises(PluginError, match="must be a module-level function"):
        _ = plugins.ControllerPlugin("local", P, local).step_ref


def test_a_kernel_loaded_for_more_plugins_serves_fewer_but_never_the_built_ins(
    laws: str,
) -> None:
    from canflock.control.compiled import BUILTIN_DERIVS

    union = kernels_for([plugins.resolve(f"{laws}:PD")], [])
    assert union.derivs != BUILTIN_DERIVS  # the union module of the fixture, friction in it
    plant = plugins.PLANTS.resolve(f"{laws}:FRICTION")
    assert kernels_for([], [plant.model(plant.params())]) is union
    builtin = kernels_for([])
    assert builtin is not union and builtin.derivs == BUILTIN_DERIVS
