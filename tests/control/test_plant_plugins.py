"""Plant and reference plugins: found by module:attribute, validated like every table, the same
derivative in the lockstep simulator (single and batch), the virtual network engine and a
motor's plant runner; the DC motor is the built-in plant; bad ones are one sentence."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from canflock.control import plugins
from canflock.control.check import check_scenario
from canflock.control.compiled import BUILTIN_DERIVS, kernels_for, source
from canflock.control.controllers import OpenLoop
from canflock.control.load import LoadStep
from canflock.control.netsim import ideal_views, simulate_network
from canflock.control.plant_runner import PlantRunner
from canflock.control.plants import PlantModel
from canflock.control.plugins import PluginError
from canflock.control.scenario import Scenario
from canflock.control.simulate import simulate, simulate_batch, stage_grid
from canflock.control.variation import Step, Variation
from canflock.rig import scenario_file
from canflock.rig.scenario_file import ScenarioFileError
from tests.plugin_source import importable

#: one worker runs every test of the test plugins: one cold compile of their kernels, then the cache
pytestmark = pytest.mark.xdist_group("plugin-kernels")


@pytest.fixture(scope="module")
def mod(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    yield from importable(tmp_path_factory)


def friction(mod: str, *more: str) -> Scenario:
    """Set A on the friction plant under the test PD law (the tests' union kernel: see
    tests/plugin_source.py)."""
    return scenario_file.load(
        "set-a", [f"plant.kind={mod}:FRICTION", f"controller.kind={mod}:PD", *more]
    )


def python_rk4(s: Scenario, u: float, index: int) -> np.ndarray:
    """Follower ``index``'s angle at the control instants, integrated in plain Python from the
    plugin's own derivative (classical RK4, u held, channels at the stage times)."""
    plugin = plugins.plant_of(s.plant)
    deriv = plugin.deriv_function(s.plant)
    p = plugin.constants(s.plant, s)[index - 1]
    tab = plugin.tables(s.plant, s, stage_grid(s))[index - 1]
    x = tuple(plugin.initial(s.plant, s)[index - 1])
    h, m = s.dt / s.rates.substeps, s.rates.substeps
    out = [x[0]]
    for k in range(s.steps):
        for j in range(m):
            j0 = 2 * (k * m + j)
            k1 = deriv(p, x, u, tuple(tab[j0]))
            k2 = deriv(
                p,
                tuple(a + 0.5 * h * b for a, b in zip(x, k1, strict=True)),
                u,
                tuple(tab[j0 + 1]),
            )
            k3 = deriv(
                p,
                tuple(a + 0.5 * h * b for a, b in zip(x, k2, strict=True)),
                u,
                tuple(tab[j0 + 1]),
            )
            k4 = deriv(
                p, tuple(a + h * b for a, b in zip(x, k3, strict=True)), u, tuple(tab[j0 + 2])
            )
            x = tuple(
                a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
            )
        out.append(x[0])
    return np.array(out)


def test_the_dc_motor_is_the_built_in_plant_plugin() -> None:
    dc = plugins.PLANTS.builtin["dc_motor"]
    assert plugins.plant_of(PlantModel()) is dc
    assert dc.model(PlantModel()) == BUILTIN_DERIVS[0]
    assert dc.model(PlantModel(model="electrical")) == BUILTIN_DERIVS[1]
    assert dc.channels == ("a", "b", "w")
    s = scenario_file.load("set-a", ["plant.kind=dc_motor", "plant.model=electrical"])
    assert isinstance(s.plant, PlantModel) and s.plant.model == "electrical"
    assert plugins.PLANTS.kind_of(s.plant) == "dc_motor"
    # every kernel integrates the built-in plants first, with their RK4 unrolled
    text = source(("canflock.control.laws:open_loop",), BUILTIN_DERIVS)
    assert "def _advance_0(x, u, h, substeps, tab, s_base, pc):" in text
    assert "x2 = x2 + h / 6.0 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])" in text


def test_a_plant_plugin_runs_its_own_derivative_in_the_lockstep_simulator(mod: str) -> None:
    s = friction(mod, "controller.kind=open_loop", "controller.u=0.7", "scenario.duration_s=1")
    assert type(s.plant).__name__ == "Friction" and s.plant.coulomb_nm == 0.05
    traj = simulate(s)
    assert traj.diverged_at_s is None and np.isfinite(traj.theta).all()
    np.testing.assert_allclose(traj.theta[3], python_rk4(s, 0.7, 3), rtol=0, atol=1e-12)
    assert np.isnan(traj.a).all() and np.isnan(traj.b).all()  # no DC channels a and b
    assert (traj.current == 0.0).all()  # two states: nothing in the current column


def test_set_a_converges_on_a_plant_plugin_under_a_plugin_law(mod: str) -> None:
    traj = simulate(friction(mod))
    summary = traj.summary()
    assert traj.diverged_at_s is None and summary.J < 0.05
    assert np.abs(traj.theta[1:, -1] - traj.theta[0, -1]).max() < 0.01


def test_a_batch_mixes_plants_and_each_equals_its_own_run(mod: str) -> None:
    base = friction(mod, "scenario.duration_s=1")
    mixed = [
        base,
        base.replace(plant=PlantModel()),
        base.replace(plant=PlantModel(model="electrical")),
        base.replace(load=(LoadStep(torque_nm=0.3, time_s=0.2, motors=(2,)),)),
    ]
    for alone, together in zip(mixed, simulate_batch(mixed), strict=True):
        single = simulate(alone)
        np.testing.assert_array_equal(together.theta, single.theta)
        np.testing.assert_array_equal(together.u, single.u)
        np.testing.assert_array_equal(together.current, single.current)


def test_the_network_engine_on_ideal_views_is_the_lockstep_run(mod: str) -> None:
    s = friction(mod, "scenario.duration_s=1")
    lock = simulate(s)
    net = simulate_network(s, ideal_views(s), stop_gain=20.0)
    np.testing.assert_allclose(net.trajectory.theta, lock.theta, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["friction", "dc"])
def test_a_motors_plant_runner_is_the_lockstep_plant_with_per_follower_loads(
    mod: str, kind: str
) -> None:
    """A variation and a load on follower 2 alone: each follower's runner, period by period,
    follows its own row of the lockstep run (a runner once evaluated them for one motor)."""
    s = friction(mod, "controller.kind=open_loop", "controller.u=0.5", "scenario.duration_s=1.5")
    if kind == "dc":
        s = s.replace(
            plant=PlantModel(),
            variation=Variation(components=(Step("b", 0.3, amplitude=0.5, motors=(2,)),)),
        )
    s = s.replace(load=(LoadStep(torque_nm=0.4, time_s=0.6, motors=(2,)),))
    traj = simulate(s)
    for index in (1, 2):
        runner = PlantRunner(s, index)
        theta = [runner.state.theta]
        for k in range(s.steps):
            theta.append(runner.advance(0.5, k).theta)
        np.testing.assert_allclose(theta, traj.theta[index], rtol=0, atol=1e-12)
    assert abs(traj.theta[2, -1] - traj.theta[1, -1]) > 1e-3  # follower 2 did feel its load


def test_a_plant_of_four_states_runs_in_a_motor_runner(mod: str) -> None:
    s = scenario_file.load(
        "set-a",
        [f"plant.kind={mod}:TWO_MASS", "controller.kind=open_loop", "controller.u=1.0",
         "scenario.duration_s=0.5"],
    )  # fmt: skip
    runner = PlantRunner(s, 1)
    assert runner.state.x.shape == (4,)
    theta = [runner.state.theta]
    for k in range(s.steps):
        theta.append(runner.advance(1.0, k).theta)
    np.testing.assert_allclose(theta, python_rk4(s, 1.0, 1), rtol=0, atol=1e-12)
    assert runner.state.current == runner.state.x[2]  # the third state is the current column


def test_the_plants_parameters_are_checked_like_every_table(mod: str) -> None:
    for override, key, says in [
        ("plant.mass=3", "plant.mass", "unknown key"),
        ("plant.coulomb_nm=-1", "plant.coulomb_nm", "must be >= 0"),
        ("plant.gain_nm='x'", "plant.gain_nm", "valid number"),
    ]:
        with pytest.raises(ScenarioFileError) as err:
            friction(mod, override)
        assert err.value.key == key and says in err.value.reason, err.value


@pytest.mark.parametrize(
    ("kind", "says"),
    [
        ("{m}:NOPE", r"plant '{m}:NOPE': module '{m}' has no 'NOPE'"),
        ("no_such_plants_abc:X", "cannot import 'no_such_plants_abc'"),
        ("{m}:PLANT_WRONG_SIGNATURE", "the deriv must take (p, x, u, c) -> dx (got (p, x, u))"),
        ("{m}:CHIRP", "is not a canflock PlantPlugin"),
        ("no_such_plant", "unknown kind 'no_such_plant' (choose from dc_motor, an entry point"),
    ],
)
def test_a_plant_that_cannot_be_used_is_one_sentence(mod: str, kind: str, says: str) -> None:
    with pytest.raises(ScenarioFileError) as err:
        friction(mod).replace()  # the module imports
        scenario_file.load("set-a", [f"plant.kind={kind.format(m=mod)}"])
    assert err.value.key == "plant.kind" and says.format(m=mod) in err.value.reason, err.value


@pytest.mark.parametrize(
    ("name", "says"),
    [
        ("PLANT_NO_COMPILE", "plant 'untyped': its derivative does not compile: Unknown attribute"),
        ("TOO_FEW_STATES", "plant 'short': its derivative does not compile"),
    ],
)
def test_a_derivative_that_does_not_compile_is_found_before_a_run(
    mod: str, name: str, says: str
) -> None:
    s = scenario_file.load("set-a", [f"plant.kind={mod}:{name}"])
    with pytest.raises(PluginError, match=None) as err:
        check_scenario(s)
    assert says in str(err.value) and "\n" not in str(err.value), err.value


def test_a_plant_plugin_declares_a_dataclass_and_a_dimension() -> None:
    with pytest.raises(PluginError, match="params must be a dataclass"):
        plugins.PlantPlugin("x", int, 2, "m:f")
    with pytest.raises(PluginError, match="dim must be an int >= 2"):
        plugins.PlantPlugin("x", type("P", (), {"__dataclass_fields__": {}}), 1, "m:f")


def test_a_plant_that_turns_non_finite_is_a_divergence_not_an_exception(mod: str) -> None:
    traj = simulate(friction(mod, "plant.broken=2", "scenario.duration_s=1"))
    assert traj.diverged_at_s == pytest.approx(0.501, abs=2e-3)


def test_a_reference_plugin_drives_the_leader_and_the_simulator(mod: str) -> None:
    s = scenario_file.load("set-a", [f"reference.kind={mod}:CHIRP", "reference.rate_rad_s2=0.3"])
    assert plugins.REFERENCES.kind_of(s.reference) == f"{mod}:CHIRP"
    check_scenario(s)
    traj = simulate(s)
    t = traj.t
    # set A's sine amplitude is not taken over by a plugin (its default, 0.5 rad, is)
    np.testing.assert_allclose(traj.theta[0], 0.5 * np.sin(t + 0.15 * t * t), atol=1e-12)
    assert traj.summary().J < 0.05  # the rig follows a rising frequency too


def test_a_reference_that_is_not_finite_or_has_the_wrong_shape_is_found_before_a_run(
    mod: str,
) -> None:
    s = scenario_file.load("set-a", [f"reference.kind={mod}:CHIRP", "reference.nan_after_s=4.5"])
    with pytest.raises(
        PluginError,
        match=r"reference 'chirp': evaluate gives a value that is not finite at t = 4\.5 s",
    ):
        check_scenario(s)
    s = scenario_file.load("set-a", [f"reference.kind={mod}:WRONG_SHAPE"])
    with pytest.raises(PluginError, match=r"must give \(3, len\(t\)\).*got shape \(2, "):
        check_scenario(s)


def test_the_built_in_profiles_are_reference_plugins() -> None:
    names = list(plugins.REFERENCES.builtin)
    assert names == ["sine", "multisine", "step", "ramp", "trapezoid", "scurve"]
    with pytest.raises(ScenarioFileError, match=r"an entry point of canflock\.references"):
        scenario_file.load("set-a", ["reference.kind=zigzag"])
    assert kernels_for(()).derivs == BUILTIN_DERIVS
    assert np.isfinite(simulate(scenario_file.load("set-a", ["scenario.duration_s=0.1"])).u).all()


def test_open_loop_on_a_plugin_plant_has_the_plants_input_gain(mod: str) -> None:
    s = friction(mod)
    assert isinstance(s.controller, type(s.controller)) and not isinstance(s.controller, OpenLoop)
    np.testing.assert_allclose(plugins.plant_of(s.plant).input_gain(s.plant, s), 1.4 / 0.6)


def test_plants_and_profiles_are_found_by_entry_point(mod: str, tmp_path: Path) -> None:
    """A package's entry points (groups canflock.plants, canflock.references) name them."""
    dist = tmp_path / "my_plants-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plants\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[canflock.plants]\nfriction = {mod}:FRICTION\n\n"
        f"[canflock.references]\nchirp = {mod}:CHIRP\nbroken = {mod}:NOPE\n"
    )
    sys.path.insert(0, str(tmp_path))
    try:
        s = scenario_file.load("set-a", ["plant.kind=friction", "reference.kind=chirp"])
        assert type(s.plant).__name__ == "Friction" and type(s.reference).__name__ == "Chirp"
        with pytest.raises(ScenarioFileError) as err:
            scenario_file.load("set-a", ["reference.kind=broken"])
        assert "reference 'broken' (entry point" in err.value.reason, err.value
        assert "cannot import it" in err.value.reason
    finally:
        sys.path.remove(str(tmp_path))


def test_the_dc_motors_tables_are_computed_once_for_runs_of_the_same_plant() -> None:
    """Two runs of one plant under other gains share its tables; a trajectory's a and b are
    its own copies (writing them changes no later run)."""
    from canflock.control import simulate as sim

    s = scenario_file.load("set-a", ["scenario.duration_s=1"])
    first = simulate(s)
    first.b[:] = -1.0
    again = simulate(s.replace(controller=OpenLoop(u=0.0)))
    np.testing.assert_array_equal(again.b, simulate(s).b)
    assert (again.b > 0).all()
    assert sim._DC_TABLES.nbytes() <= sim.CHUNK_BYTES or len(sim._DC_TABLES._tables) == 1
