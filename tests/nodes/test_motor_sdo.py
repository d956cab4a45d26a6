"""The motor's SDO server against python-canopen as an independent master: a RemoteNode built
from the shipped EDS, on a python-can virtual bus, the server stepped by a small loop of the
test with a clock of its own (no real timing is asserted)."""

from __future__ import annotations

import math
import threading
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import resources

import can
import canopen
import numpy as np
import pytest
from canopen.sdo import SdoAbortedError

from canflock.control.controllers import APFSMC
from canflock.control.law import Law
from canflock.control.topology import Topology
from canflock.nodes.motor_sdo import MotorSdo, Write
from canflock.protocol import cia402, motor_od
from canflock.protocol.codec import codec
from canflock.rig import device
from canflock.rig.rig import Network

NODE = 3
SET_A = APFSMC(k1=30.0, d=0.45, d1=0.1125, k2=20.0, c=20.0)


@dataclass
class FakeDrive:
    """The Drive a motor would be: plain attributes."""

    law: Law
    network: Network = field(default_factory=Network)
    power: cia402.PowerStateMachine = field(
        default_factory=lambda: cia402.PowerStateMachine(auto_enable=False)
    )
    position_rad: float = 1.2345678
    velocity_rad_s: float = -0.5
    control_effort: float = 12.5
    current_a: float = 0.25
    target_rad: float | None = None
    error_register: int = 0


@dataclass
class Rig:
    drive: FakeDrive
    server: MotorSdo
    master: canopen.RemoteNode


@pytest.fixture(scope="module")
def law() -> Law:
    return Law(SET_A, Topology().matrix(4), 4, 1e-3)


@pytest.fixture(scope="module")
def dev() -> motor_od.Device:
    return device.device(device.default_rig())


@pytest.fixture
def rig(law: Law, dev: motor_od.Device) -> Iterator[Rig]:
    channel = f"sdo-{uuid.uuid4().hex}"
    device_bus = can.Bus(interface="virtual", channel=channel)
    law.set_parameter("k2", 20.0)  # the module's law, as SET_A
    drive = FakeDrive(law)
    server = MotorSdo(dev, NODE, drive, device_bus)
    stop = threading.Event()

    def serve() -> None:  # the motor's receive loop, on a stepped clock: 1 ms a frame
        t = 0.0
        while not stop.is_set():
            msg = device_bus.recv(0.01)
            if msg is not None:
                t += 0.001
                server.on_frame(msg, t)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.01  # its receive thread stops within that at disconnect
    network.connect(interface="virtual", channel=channel)
    eds = resources.files("canflock.protocol").joinpath(device.EDS_FILE)
    with resources.as_file(eds) as path:
        master = network.add_node(NODE, str(path))
    master.sdo.RESPONSE_TIMEOUT = 2.0  # only a failing test waits for it
    try:
        yield Rig(drive, server, master)
    finally:
        network.disconnect()
        stop.set()
        thread.join()
        device_bus.shutdown()


def test_a_gain_is_read_and_set_over_sdo_and_reaches_the_law(rig: Rig) -> None:
    gains = rig.master.sdo["Controller gains"]
    assert gains["k2"].raw == 20.0  # REAL64: a segmented upload
    gains["k2"].raw = 35.0  # a segmented download
    assert rig.drive.law.parameters()["k2"] == 35.0 and rig.drive.law.p[6] == 35.0
    assert gains["k2"].raw == 35.0
    assert math.isnan(gains["u_max"].raw)  # unset
    (w,) = rig.server.writes
    assert w == Write(w.t, motor_od.GAINS_INDEX, 4, "Controller gains.k2", 20.0, 35.0)
    assert w.t > 0


def test_a_refused_gain_is_aborted_with_value_range_exceeded_and_counted(rig: Rig) -> None:
    with pytest.raises(SdoAbortedError) as err:
        rig.master.sdo["Controller gains"]["k2"].raw = -1.0  # k2 must be > 0
    assert err.value.code == 0x06090030
    with pytest.raises(SdoAbortedError) as err:
        rig.master.sdo["Controller gains"]["d1"].raw = 0.5  # d1 must be < d
    assert err.value.code == 0x06090030
    assert rig.drive.law.parameters()["k2"] == 20.0
    assert rig.server.aborts[0x06090030] == 2 and rig.server.writes == []


def test_the_device_name_is_a_segmented_upload_and_the_identity_expedited(rig: Rig) -> None:
    assert rig.master.sdo["Manufacturer device name"].raw == "canflock motor"
    assert rig.master.sdo["Identity object"]["Serial number"].raw == NODE
    assert rig.master.sdo["Device type"].raw == 0x00020192
    with pytest.raises(SdoAbortedError) as err:
        rig.master.sdo["Device type"].raw = 0  # const
    assert err.value.code == 0x06010002


def test_modes_of_operation_takes_csp_alone(rig: Rig) -> None:
    rig.master.sdo["Modes of operation"].raw = 8
    for mode in (1, 3, 9, -1):
        with pytest.raises(SdoAbortedError) as err:
            rig.master.sdo["Modes of operation"].raw = mode
        assert err.value.code == 0x06090030
    assert rig.master.sdo["Modes of operation display"].raw == 8


def test_shutdown_switch_on_enable_operation_give_the_statuswords(rig: Rig) -> None:
    sdo = rig.master.sdo
    assert sdo["Statusword"].raw & 0x6F == 0x40  # switch on disabled
    seen = []
    for cw in (0x06, 0x07, 0x0F):
        sdo["Controlword"].raw = cw
        seen.append(sdo["Statusword"].raw & 0x6F)
    assert seen == [0x21, 0x23, 0x27]
    assert rig.drive.power.may_drive() and rig.drive.power.master
    assert sdo["Statusword"].raw & cia402.REMOTE_BIT


def test_a_heartbeat_time_write_reaches_the_drive_and_starts_no_task(rig: Rig) -> None:
    sdo = rig.master.sdo
    assert sdo["Producer heartbeat time"].raw == 100
    sdo["Producer heartbeat time"].raw = 250
    assert rig.drive.network.heartbeat_ms == 250.0
    assert rig.server.node.nmt._send_task is None  # canopen's own heartbeat never started
    for bad in (0, 5):  # the rig needs heartbeats: [10, 10000] ms
        with pytest.raises(SdoAbortedError) as err:
            sdo["Producer heartbeat time"].raw = bad
        assert err.value.code == 0x06090030
    assert rig.drive.network.heartbeat_ms == 250.0


def test_limits_are_set_within_the_networks_bounds(rig: Rig) -> None:
    limits = rig.master.sdo["Drive limits"]
    assert limits["stop_gain"].raw == 20.0
    limits["stop_gain"].raw = 50.0
    limits["drive_hold_periods"].raw = 5
    assert (rig.drive.network.stop_gain, rig.drive.network.drive_hold_periods) == (50.0, 5)
    with pytest.raises(SdoAbortedError) as err:
        limits["extrapolate_s"].raw = 11.0  # (0, 10] s
    assert err.value.code == 0x06090030
    assert [w.name for w in rig.server.writes] == [
        "Drive limits.stop_gain", "Drive limits.drive_hold_periods",
    ]  # fmt: skip


def test_live_values_are_served_in_raw_units_and_pdo_only_ones_say_no_data(rig: Rig) -> None:
    sdo = rig.master.sdo
    assert sdo["Position actual value"].raw == 12345678  # 1e-7 rad
    assert sdo["Position actual value"].phys == pytest.approx(1.2345678)
    assert sdo["Velocity actual value"].raw == -500  # 1e-3 rad/s
    assert sdo["Target position"].raw == 0  # no reference yet
    rig.drive.target_rad, rig.drive.error_register = 0.5, 0x81
    assert sdo["Target position"].raw == 5_000_000 and sdo["Error register"].raw == 0x81
    rig.drive.position_rad = 1e9  # out of INTEGER32: held at its end, not an error
    assert sdo["Position actual value"].raw == 0x7FFF_FFFF
    with pytest.raises(SdoAbortedError) as err:
        _ = sdo["State E2E"]["counter"].raw
    assert err.value.code == 0x08000024


def test_the_masters_pdo_map_from_the_eds_decodes_a_codec_state_frame(rig: Rig) -> None:
    tpdo = rig.master.tpdo
    tpdo.read(from_od=True)
    msg = codec().by_name(f"State_{NODE}")
    values = {"crc": 0x5A, "counter": 17, "angle_rad": -2.25, "speed_rad_s": 3.5}
    data = msg.encode(values)
    rig.master.network.notify(tpdo[2].cob_id, bytearray(data), 0.0)
    assert tpdo[2].cob_id == 0x280 + NODE
    assert tpdo[2]["Position actual value"].raw == round(msg.decode(data).angle_rad / 1e-7)
    assert tpdo[2]["Position actual value"].phys == pytest.approx(-2.25)
    assert tpdo[2]["Velocity actual value 16"].phys == pytest.approx(3.5)


def test_a_malformed_request_is_counted_and_other_frames_are_left_alone(law: Law) -> None:
    bus = can.Bus(interface="virtual", channel=f"sdo-{uuid.uuid4().hex}")
    try:
        server = MotorSdo.for_rig(device.default_rig(), NODE, FakeDrive(law), bus)
        assert not server.on_frame(
            can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False), 0
        )
        assert server.on_frame(
            can.Message(arbitration_id=0x600 + NODE, data=b"", is_extended_id=False), 0.0
        )
        assert server.errors == 1 and server.requests == 1
        assert server.statistics()["errors"] == 1
    finally:
        bus.shutdown()
    np.testing.assert_array_equal(law.p[:2], Law(SET_A, law._A, 4, 1e-3).p[:2])
