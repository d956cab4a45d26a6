"""The motor's object dictionary: its EDS reads back (canopen.import_od) to the same objects,
and its PDO mappings are the DBC's layouts: a frame the codec encodes decodes through
canopen's PDO maps to the same raw values."""

from __future__ import annotations

import io
import math
from typing import Any

import canopen
import pytest
from canopen.objectdictionary import ODVariable, import_od

from canflock.protocol import motor_od
from canflock.protocol.codec import codec, database
from canflock.protocol.motor_od import PDOS, Device, Gain

DEVICE = Device(
    controller="apf_smc",
    gains=(Gain("k1", 30.0, "the gain"), Gain("u_max", math.nan, "NaN: unset.")),
    limit_descriptions={"stop_gain": "the safe stop's rate. Allowed: (0, 1000]."},
    software_version="0.1.0",
)
ATTRIBUTES = (
    "name", "index", "subindex", "data_type", "access_type", "default", "relative", "factor",
    "unit", "description", "pdo_mappable", "min", "max",
)  # fmt: skip


def variables(od: canopen.ObjectDictionary) -> dict[tuple[int, int], ODVariable]:
    out = {}
    for index in od:
        obj = od[index]
        members = [obj] if isinstance(obj, ODVariable) else [obj[s] for s in obj]
        out.update({(v.index, v.subindex): v for v in members})
    return out


def read_eds(text: str, node: int | None) -> canopen.ObjectDictionary:
    """canopen.import_od of EDS text (it wants a file name to tell the format by)."""
    f = io.StringIO(text)
    f.name = "canflock_motor.eds"  # type: ignore[misc]
    return import_od(f, node)


def same(a: Any, b: Any) -> bool:
    return (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)) or (
        a == b
    )


@pytest.mark.parametrize("fd", [False, True])
@pytest.mark.parametrize("node", [1, 16])
def test_the_eds_reads_back_to_the_same_objects(node: int, fd: bool) -> None:
    device = Device(**{**DEVICE.__dict__, "fd": fd})
    built = motor_od.dictionary(device, node)
    read = read_eds(motor_od.eds(device), node)
    assert [(o.index, o.name, type(o)) for o in map(read.__getitem__, read)] == [
        (o.index, o.name, type(o)) for o in map(built.__getitem__, built)
    ]
    got, want = variables(read), variables(built)
    assert got.keys() == want.keys()
    for key, v in want.items():
        for attr in ATTRIBUTES:
            assert same(getattr(got[key], attr), getattr(v, attr)), (hex(key[0]), key[1], attr)
    info, mine = read.device_information, built.device_information
    for attr in ("vendor_name", "vendor_number", "product_name", "product_number",
                 "revision_number", "allowed_baudrates", "nr_of_RXPDO", "nr_of_TXPDO"):  # fmt: skip
        assert getattr(info, attr) == getattr(mine, attr), attr
    assert read[0x1014].default == 0x80 + node and read[0x1200][1].default == 0x600 + node


def test_the_eds_is_the_same_text_every_time_and_a_nodes_file_has_no_nodeid() -> None:
    assert motor_od.eds(DEVICE) == motor_od.eds(DEVICE)
    text = motor_od.eds(DEVICE, 5)
    assert "$NODEID" not in text
    assert read_eds(text, None)[0x1801][1].default == 0x285


def test_a_tpdo_is_valid_only_in_its_layout() -> None:
    classic = motor_od.dictionary(DEVICE, 3)
    fd = motor_od.dictionary(Device(fd=True), 3)
    valid = motor_od.PDO_NOT_VALID
    assert [classic[i][1].default & valid for i in (0x1801, 0x1802, 0x1803)] == [0, 0, valid]
    assert [fd[i][1].default & valid for i in (0x1801, 0x1802, 0x1803)] == [valid, valid, 0]
    assert 0x1800 not in classic  # TPDO1 unused: the Reference (0x1C0) wins arbitration
    assert classic[0x1400][1].default == 0x1C0  # the leader's (node 0x40) TPDO1


def test_the_pdo_cob_ids_are_the_dbcs_frame_ids() -> None:
    dbc = {m.name: m.frame_id for m in database().messages}
    for fd in (False, True):
        od = motor_od.dictionary(Device(fd=fd), 3)
        for pdo in PDOS:
            name = "Reference" if pdo.message == "Reference" else f"{pdo.message}_3"
            cob = od[pdo.comm][1].default & ~motor_od.PDO_NOT_VALID
            assert cob == dbc[name], pdo


def test_every_mapping_is_its_dbc_messages_layout() -> None:
    od = motor_od.dictionary(Device(fd=True), 1)
    for pdo in PDOS:
        msg = codec().by_name(pdo.message if pdo.message == "Reference" else f"{pdo.message}_1")
        assert [f[0] for f in pdo.fields] == list(msg.signal_names)
        offset = 0
        for spec, (_, index, sub) in zip(msg.signals, pdo.fields, strict=True):
            var = od.get_variable(index, sub)
            assert var is not None and var.pdo_mappable
            assert (spec.offset * 8, spec.size * 8) == (offset, len(var))
            assert var.factor == pytest.approx(spec.scale, rel=1e-12)
            assert (var.data_type in canopen.objectdictionary.SIGNED_TYPES) == spec.signed
            offset += len(var)
        assert offset == msg.length * 8


FRAMES = {  # message, node, values (physical)
    "Reference": {"crc": 0, "counter": 7, "angle_rad": -1.2345678, "speed_rad_s": 0.987},
    "State_1": {"crc": 0, "counter": 200, "angle_rad": 2.5, "speed_rad_s": -16.25},
    "StateAux_1": {
        "crc": 0, "counter": 3, "control_effort": -98.76, "ref_counter": 9, "flags": 0x21,
        "current_a": 1.234,
    },
    "StateFD_1": {
        "crc": 0, "counter": 255, "flags": 4, "ref_counter": 1, "angle_rad": -0.5,
        "speed_rad_s": 1.000001, "control_effort": 1234.5678, "tx_time_us": 4_000_000_000,
    },
}  # fmt: skip


@pytest.mark.parametrize("name", list(FRAMES))
def test_a_codec_frame_decodes_through_canopens_pdo_map_to_the_same_values(name: str) -> None:
    msg = codec().by_name(name)
    values = FRAMES[name]
    data = msg.encode(values)
    network = canopen.Network()  # not connected: frames are fed to it
    # a TPDO is enabled in its own layout only (TPDO4: fd)
    node = network.add_node(1, motor_od.dictionary(Device(fd=name == "StateFD_1"), 1))
    pdos = node.rpdo if name == "Reference" else node.tpdo
    pdos.read(from_od=True)
    pdo = next(p for p in PDOS if p.message == name.removesuffix("_1"))
    pdo_map = pdos[(pdo.comm & 0xFF) + 1]  # 0x1400: RPDO1, 0x1801: TPDO2, ...
    network.notify(pdo_map.cob_id, bytearray(data), 0.0)
    decoded = msg.decode(data)
    for spec, var in zip(msg.signals, pdo_map.map, strict=True):
        raw = round(getattr(decoded, spec.name) / spec.scale)
        assert var.raw == raw, spec.name
        assert var.phys == pytest.approx(values[spec.name], abs=spec.scale / 2), spec.name
