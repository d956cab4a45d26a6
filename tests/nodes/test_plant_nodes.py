"""A plant plugin and a reference plugin on the nodes (stepped clock, virtual-time segment):
the motors integrate the plugin's derivative, the leader sends the plugin's profile, and a
profile that turns NaN is counted by the leader (its last value held) while the rig runs on."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from canflock.control.simulate import simulate
from canflock.protocol.ids import EmcyCode, EmcyReason, MotorStatus
from canflock.rig import scenario_file as sf
from tests.nodes.test_nodes_lockstep import Rig4
from tests.plugin_source import importable

#: one worker runs every test of the test plugins: one cold compile of their kernels, then the cache
pytestmark = pytest.mark.xdist_group("plugin-kernels")


@pytest.fixture(scope="module")
def module(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    yield from importable(tmp_path_factory)


def run_rig(overrides: list[str], seconds: float) -> Rig4:
    r = Rig4(sf.load_rig("set-a", [f"scenario.duration_s={seconds}", *overrides]))
    r.start()
    r.run(seconds)
    return r


def test_a_plant_plugin_and_a_reference_plugin_run_on_the_nodes(module: str) -> None:
    overrides = [
        f"plant.kind={module}:FRICTION",
        f"reference.kind={module}:CHIRP",
        f"controller.kind={module}:PD",
    ]
    r = run_rig(overrides, 3.0)
    try:
        assert all(m.status == MotorStatus.RUNNING for m in r.motors)
        ref = r.leader.log.as_dict()
        t = ref["t"]
        np.testing.assert_allclose(ref["target"], 0.5 * np.sin(t + 0.1 * t * t), atol=1e-12)
        lock = simulate(sf.load("set-a", ["scenario.duration_s=3.0", *overrides]))
        for i, m in enumerate(r.motors, start=1):
            s = m.samples.as_dict()
            err = np.abs(s["ref_theta"] - s["theta"])[-100:]
            assert np.nanmax(err) < 0.02  # the PD law tracks the chirp on the friction motors
            # the node's plant ends where the lockstep run of the same plugins ends
            assert abs(s["theta"][-1] - lock.theta[i, -1]) < 0.02
        assert r.leader.reference_not_finite == 0
    finally:
        r.close()


def test_a_reference_that_turns_nan_is_counted_and_held(module: str) -> None:
    r = run_rig([f"reference.kind={module}:CHIRP", "reference.nan_after_s=1.0"], 2.0)
    try:
        leader = r.leader
        assert leader.reference_not_finite > 900  # every period after 1 s
        sent = leader.log.as_dict()
        assert np.isfinite(sent["theta"]).all() and np.isfinite(sent["omega"]).all()
        late = sent["t"] > 1.01
        assert np.ptp(sent["theta"][late]) == 0.0  # the last finite value, held
        assert leader.statistics(None)["reference_not_finite"] == leader.reference_not_finite
        assert "the reference was NaN or inf" in leader.report(None)
        assert all(m.status == MotorStatus.RUNNING for m in r.motors)
    finally:
        r.close()


def test_a_plant_that_turns_nan_stops_its_motor_and_the_rig_runs_on(module: str) -> None:
    r = run_rig([f"plant.kind={module}:FRICTION", "plant.broken=2"], 1.5)
    try:
        broken = r.motors[1]
        assert broken.status == MotorStatus.SAFE_STOP and broken.plant_not_finite == 1
        samples = broken.samples.as_dict()
        for key in ("u", "theta", "omega"):  # never a NaN in a sample or on the bus
            assert np.isfinite(samples[key]).all(), key
        late = samples["t"] > 0.6
        assert np.ptp(samples["theta"][late]) == 0.0  # held at its last finite state
        others = [m for k, m in enumerate(r.motors) if k != 1]
        assert all(m.status == MotorStatus.RUNNING and m.plant_not_finite == 0 for m in others)
        assert "the plant's state turned NaN or inf" in broken.report(None)
        assert broken.statistics(None)["plant_not_finite"] == 1
        emcy = [e for e in r.sup.emergencies if e["reason"] == EmcyReason.PLANT_NOT_FINITE]
        assert [(e["node"], e["code"]) for e in emcy] == [(2, EmcyCode.USER_SOFTWARE)]
    finally:
        r.close()
