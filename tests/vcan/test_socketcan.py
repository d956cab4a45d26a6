"""Real SocketCAN (vcan0, kernel CAN): python-can's socketcan interface, our bus URLs and the
``canflock vcan`` helper. Marked ``vcan``: deselected where the kernel has no CAN; on these
machines they run in the VM (``./dev test-vcan``)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import pytest

from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.sim_bus.url import open_bus

pytestmark = pytest.mark.vcan
CLI = [sys.executable, "-m", "canflock.cli"]


def test_frames_cross_between_two_sockets_with_kernel_timestamps() -> None:
    with (
        open_bus("socketcan:vcan0") as tx,
        open_bus("socketcan:vcan0") as rx,
        open_bus("socketcan:vcan0") as rx2,
    ):
        ref = codec().by_id(ids.REFERENCE_ID)
        data = ref.encode({"crc": 0, "counter": 7, "angle_rad": 0.5, "speed_rad_s": -1.0})
        before = time.time()
        tx.send(can.Message(arbitration_id=ids.REFERENCE_ID, data=data, is_extended_id=False))
        got, got2 = rx.recv(5.0), rx2.recv(5.0)
        after = time.time()
    assert got is not None and got2 is not None
    assert bytes(got.data) == data and got.arbitration_id == ids.REFERENCE_ID
    assert got.channel == "vcan0"
    # the kernel stamps the frame once, on the epoch time base: every socket sees that stamp
    assert before <= got.timestamp <= after
    assert got.timestamp == got2.timestamp
    v = ref.decode(bytes(got.data))
    assert v.counter == 7 and v.angle_rad == pytest.approx(0.5, abs=1e-7)


def test_kernel_acceptance_filters_and_can_fd() -> None:
    with (
        open_bus("socketcan:vcan0?fd=1") as tx,
        open_bus("socketcan:vcan0?fd=1") as rx,
    ):
        rx.set_filters([{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
        for fid in (0x122, 0x123, 0x124):
            tx.send(can.Message(arbitration_id=fid, data=bytes(range(20)), is_fd=True,
                                is_extended_id=False))  # fmt: skip
        got = rx.recv(5.0)
        assert got is not None and got.arbitration_id == 0x123
        assert got.is_fd and bytes(got.data)[:20] == bytes(range(20)) and len(got.data) == 20
        assert rx.recv(0.2) is None  # the kernel dropped the others


def test_the_vcan_helper_sees_the_kernel_and_manages_interfaces() -> None:
    status = subprocess.run(
        [*CLI, "vcan", "status", "vcan0", "--json"], capture_output=True, text=True, check=False
    )
    assert status.returncode == 0, status.stderr
    s = json.loads(status.stdout)
    assert s["socketcan"] is True and s["socketcan_problem"] is None
    up = subprocess.run([*CLI, "vcan", "up", "vcan9"], capture_output=True, text=True, check=False)
    assert up.returncode == 0, up.stderr
    with open_bus("socketcan:vcan9") as bus:
        bus.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
    again = subprocess.run(
        [*CLI, "vcan", "up", "vcan9"], capture_output=True, text=True, check=False
    )
    assert again.returncode == 0  # idempotent
    down = subprocess.run(
        [*CLI, "vcan", "down", "vcan9"], capture_output=True, text=True, check=False
    )
    assert down.returncode == 0, down.stderr
    with pytest.raises(Exception, match="vcan9"):
        open_bus("socketcan:vcan9")
