"""The python ``canopen`` library as the NMT master of a rig on a real vcan0 (python-can's
socketcan on both sides): the same checks as on the simulated bus
(tests/nodes/canopen_master.py). Marked ``vcan``: ``./dev test-vcan`` runs it in the VM, where
Python runs about 16x slower, so the rig runs at 100 Hz with long waits."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.nodes.canopen_master import Rig, check, run_master

pytestmark = pytest.mark.vcan
WAIT_S = 400.0  # emulation: the nodes start in minutes


def test_a_canopen_master_runs_the_rig_on_vcan(tmp_path: Path) -> None:
    overrides = ["rates.control_hz=100", "network.extrapolate_s=0.5"]
    rig = Rig(tmp_path, "socketcan:vcan0", overrides)
    try:
        seen = run_master({"interface": "socketcan", "channel": "vcan0"}, WAIT_S, pdos=30)
        check(seen, rig, WAIT_S)
    finally:
        rig.close()
