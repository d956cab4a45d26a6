"""The python ``canopen`` library as the NMT master of a rig on the simulated bus: NMT start,
heartbeat monitoring, SDO read and write of a gain, PDO reception per the shipped EDS, EMCY
decoding (the checks: tests/nodes/canopen_master.py; the same on SocketCAN in the VM:
tests/vcan/test_canopen_vcan.py)."""

from __future__ import annotations

from pathlib import Path

from tests.nodes.canopen_master import Rig, check, run_master

WAIT_S = 60.0  # the nodes compile or load their kernels while the master waits


def test_a_canopen_master_runs_the_rig(tmp_path: Path) -> None:
    # a quarter of the demo's rate: this is about the protocol, not the real time
    rig = Rig(tmp_path, "simbus:co", ["rates.control_hz=250"])
    try:
        sock = tmp_path / "run" / "co.sock"
        seen = run_master({"interface": "simbus", "channel": str(sock)}, WAIT_S, pdos=100)
        check(seen, rig, WAIT_S)
    finally:
        rig.close()
