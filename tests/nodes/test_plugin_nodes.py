"""A controller plugin on the motor nodes (stepped clock, virtual-time segment): it runs there
unchanged, and a law that gives NaN stops its own motor with an EMCY while the others run on."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from canflock.protocol.ids import EmcyCode, EmcyReason, MotorStatus
from canflock.rig import scenario_file as sf
from tests.nodes.test_nodes_lockstep import Rig4
from tests.plugin_source import importable

#: one worker runs every test of the test plugins: one cold compile of their kernels, then the cache
pytestmark = pytest.mark.xdist_group("plugin-kernels")


@pytest.fixture(scope="module")
def module(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    yield from importable(tmp_path_factory)


def rig_with(module: str, broken: int) -> Rig4:
    return Rig4(
        sf.load_rig(
            "set-a",
            [
                "scenario.duration_s=2.0",
                f"controller.kind={module}:PD",
                f"controller.broken={broken}",
            ],
        )
    )


def test_a_plugin_law_runs_on_the_motor_nodes(module: str) -> None:
    r = rig_with(module, broken=0)
    try:
        r.start()
        r.run(2.0)
        assert all(m.status == MotorStatus.RUNNING for m in r.motors)
        for m in r.motors:
            s = m.samples.as_dict()
            err = np.abs(s["ref_theta"] - s["theta"])[-100:]
            assert np.nanmax(err) < 0.01  # a PD law tracks the sine
    finally:
        r.close()


def test_a_law_that_gives_nan_stops_its_motor_and_the_rig_runs_on(module: str) -> None:
    r = rig_with(module, broken=2)
    try:
        r.start()
        r.run(2.0)
        broken = r.motors[1]
        assert broken.status == MotorStatus.SAFE_STOP and broken.law_not_finite == 1
        assert np.isfinite(broken.samples.as_dict()["u"]).all()  # the safe stop's u, never NaN
        assert broken.statistics(None)["law_not_finite"] == 1
        assert "the law gave NaN or inf" in broken.report(None)
        others = [m for k, m in enumerate(r.motors) if k != 1]
        assert all(m.status == MotorStatus.RUNNING and m.law_not_finite == 0 for m in others)
        emcy = [e for e in r.sup.emergencies if e["reason"] == EmcyReason.LAW_NOT_FINITE]
        assert [(e["node"], e["code"]) for e in emcy] == [(2, EmcyCode.USER_SOFTWARE)]
    finally:
        r.close()
