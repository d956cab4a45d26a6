"""Node ids, identifiers and enumerations against the DBC they are written down from."""

from __future__ import annotations

import re

import pytest

from canflock.protocol import ids
from canflock.protocol.codec import database
from canflock.protocol.ids import FrameKind


def _expected(name: str) -> tuple[FrameKind, int | None]:
    """(kind, node) a DBC message name stands for."""
    nodes = {
        "Leader": ids.LEADER_NODE,
        "Bridge": ids.BRIDGE_NODE,
        "Supervisor": ids.SUPERVISOR_NODE,
    }
    if name in ("Reference", "NMT"):
        return FrameKind[name.upper()], None
    family, _, node = name.partition("_")
    node = node.removeprefix("Motor_")
    kind = {
        "State": FrameKind.STATE,
        "StateAux": FrameKind.STATE_AUX,
        "StateFD": FrameKind.STATE_FD,
        "Heartbeat": FrameKind.HEARTBEAT,
        "Emcy": FrameKind.EMCY,
    }[family]
    return kind, nodes[node] if node in nodes else int(node)


def test_classify_every_message_of_the_dbc() -> None:
    for msg in database().messages:
        assert ids.classify(msg.frame_id) == _expected(msg.name), msg.name


def test_classify_everything_else_is_unknown() -> None:
    known = {m.frame_id for m in database().messages}
    for n in ids.MOTOR_NODES:  # the SDO channels: not in the DBC (the EDS describes them)
        assert ids.classify(ids.sdo_rx_id(n)) == (FrameKind.SDO_REQUEST, n)
        assert ids.classify(ids.sdo_tx_id(n)) == (FrameKind.SDO_RESPONSE, n)
        known |= {ids.sdo_rx_id(n), ids.sdo_tx_id(n)}
    for frame_id in range(0x800):
        if frame_id not in known:
            assert ids.classify(frame_id) == (FrameKind.UNKNOWN, None), hex(frame_id)
    for odd in (-1, 0x800, 0x1FFFFFFF, 0x10181, True, None, 385.0, "0x181"):
        assert ids.classify(odd) == (FrameKind.UNKNOWN, None)  # type: ignore[arg-type]


def test_id_functions_cover_exactly_the_dbc() -> None:
    made = {ids.REFERENCE_ID, ids.NMT_ID}
    for n in ids.MOTOR_NODES:
        made |= {ids.state_id(n), ids.aux_id(n), ids.state_fd_id(n)}
    made |= {ids.heartbeat_id(n) for n in ids.NODES}
    made |= {ids.emcy_id(n) for n in ids.EMCY_NODES}
    assert made == {m.frame_id for m in database().messages}
    assert (ids.state_id(1), ids.aux_id(16), ids.state_fd_id(3)) == (0x281, 0x390, 0x483)
    assert (ids.heartbeat_id(ids.SUPERVISOR_NODE), ids.emcy_id(ids.LEADER_NODE)) == (0x742, 0xC0)
    assert ids.MAX_MOTORS == 16 and len(ids.MOTOR_NODES) == 16
    assert (ids.LEADER_NODE, ids.BRIDGE_NODE, ids.SUPERVISOR_NODE) == (0x40, 0x41, 0x42)
    assert (ids.NMT_ID, ids.REFERENCE_ID, ids.sdo_rx_id(3), ids.sdo_tx_id(3)) == (
        0,
        0x1C0,
        0x603,
        0x583,
    )


def test_no_frame_reuses_a_predefined_canopen_identifier() -> None:
    """CiA 301: 0x000 is NMT, 0x080 SYNC, 0x081-0x0FF EMCY, 0x100 TIME, 0x181-0x57F PDOs,
    0x581-0x67F SDO, 0x701-0x77F NMT error control (heartbeat), 0x7E4/0x7E5 LSS; each frame
    of the DBC sits where its meaning belongs, and the node part of the id is the sender's."""
    senders = {
        "Leader": ids.LEADER_NODE,
        "Bridge": ids.BRIDGE_NODE,
        "Supervisor": ids.SUPERVISOR_NODE,
    }
    senders |= {f"Motor_{n}": n for n in ids.MOTOR_NODES}
    for msg in database().messages:
        fid, (sender,) = msg.frame_id, msg.senders
        if msg.name == "NMT":
            assert fid == 0 and sender == "Supervisor"
            continue
        node = fid & 0x7F
        assert node == senders[sender], msg.name
        family = msg.name.split("_")[0]
        ranges = {
            "Emcy": (0x081, 0x0FF),
            "Reference": (0x181, 0x1FF),  # TPDO1
            "State": (0x281, 0x2FF),  # TPDO2
            "StateAux": (0x381, 0x3FF),  # TPDO3
            "StateFD": (0x481, 0x4FF),  # TPDO4
            "Heartbeat": (0x701, 0x77F),
        }[family]
        assert ranges[0] <= fid <= ranges[1], msg.name
    used = {m.frame_id for m in database().messages}
    assert not used & {0x080, 0x100, 0x7E4, 0x7E5}
    assert not any(0x581 <= f <= 0x67F for f in used)  # the SDO channels are the SDO's
    # the Reference wins arbitration against every motor frame but an EMCY
    motor = [m.frame_id for m in database().messages if m.senders[0].startswith("Motor_")]
    assert min(f for f in motor if f >= 0x100) > ids.REFERENCE_ID


@pytest.mark.parametrize("fn", [ids.state_id, ids.aux_id, ids.state_fd_id])
@pytest.mark.parametrize("bad", [0, 17, -1, ids.LEADER_NODE, True, 1.0, "1"])
def test_motor_ids_reject_other_nodes(fn: object, bad: object) -> None:
    with pytest.raises(ValueError, match=r"motor 1\.\.16 \(got"):
        fn(bad)  # type: ignore[operator]


def test_heartbeat_and_emcy_ids_reject_unknown_nodes() -> None:
    for bad in (0, 17, 0x3F, 0x43, 0x7F):
        with pytest.raises(ValueError, match="heartbeat_id"):
            ids.heartbeat_id(bad)
    for bad in (0, 17, ids.BRIDGE_NODE, ids.SUPERVISOR_NODE):
        with pytest.raises(ValueError, match="no other node sends Emcy"):
            ids.emcy_id(bad)


def test_enums_match_the_value_tables() -> None:
    db = database()
    command = db.get_message_by_name("NMT").get_signal_by_name("command_specifier")
    assert {k: str(v) for k, v in command.choices.items()} == {
        int(c): c.name.lower() for c in ids.NmtCommand
    }
    for msg in db.messages:
        if msg.name.startswith("Heartbeat_"):
            nmt = msg.get_signal_by_name("nmt_state")
            assert {k: str(v) for k, v in nmt.choices.items()} == {
                int(s): s.name.lower() for s in ids.NmtState
            }


def _comment(name: str) -> str:
    comment = database().get_message_by_name(name).comment
    assert isinstance(comment, str)
    return comment


def test_enums_match_the_comments() -> None:
    heartbeat = _comment("Heartbeat_Motor_1").split("the NMT state:")[1].split(".")[0]
    states = dict(re.findall(r"(\d+) ([a-z-]+)", heartbeat))
    assert states == {str(int(s)): s.name.lower().replace("_", "-") for s in ids.NmtState}
    emcy = _comment("Emcy_Motor_1")
    for code in ids.EmcyCode:
        assert f"{int(code):#06x}" in emcy
    reasons = emcy.split("canflock reason (")[1].split(")")[0]
    numbers = [int(n) for n in re.findall(r"(\d+) [a-zA-Z]", reasons)]
    assert numbers == [int(r) for r in ids.EmcyReason]
    bits = [int(b) for b in re.findall(r"bit(\d)", _comment("StateAux_1"))]
    assert bits == [int(f).bit_length() - 1 for f in ids.StateFlags]
    nmt = _comment("NMT").split("command_specifier ")[1].split(";")[0]
    commands = dict(re.findall(r"(\d+) ([a-z -]+?)(?:,|$)", nmt))
    assert {
        int(k): v.replace(" remote node", "")
        .replace("enter ", "enter_")
        .replace(" ", "_")
        .replace("-", "_")
        for k, v in commands.items()
    } == {int(c): c.name.lower() for c in ids.NmtCommand}
    assert "node_id 0 = every node" in _comment("NMT") and ids.NMT_ALL == 0


def test_clamp_flags_name_signals_of_the_flagged_messages() -> None:
    db = database()
    for name in ("StateAux_1", "StateFD_1"):
        signals = {s.name for s in db.get_message_by_name(name).signals}
        assert "flags" in signals
    aux = {s.name for s in db.get_message_by_name("StateAux_1").signals}
    fd = {s.name for s in db.get_message_by_name("StateFD_1").signals}
    assert set(ids.CLAMP_FLAGS) <= aux | fd
    assert ids.CLAMP_FLAGS["control_effort"] == ids.StateFlags.U_CLAMPED


def test_the_periodic_process_data_are_the_frames_with_a_cycle_time() -> None:
    """GenMsgCycleTime of the DBC: Reference and State 1 ms, StateAux 10 ms; StateFD (no
    cycle time: it is sent in place of both) is periodic too; heartbeats (100 ms) are
    liveness, not process data; the rest has none."""
    for msg in database().messages:
        kind = ids.classify(msg.frame_id)[0]
        timed = msg.cycle_time is not None and msg.cycle_time > 0
        expected = (timed and kind is not FrameKind.HEARTBEAT) or kind is FrameKind.STATE_FD
        assert ids.is_periodic(msg.frame_id) == expected, msg.name
        assert kind is not FrameKind.HEARTBEAT or msg.cycle_time == 100
    for n in ids.MOTOR_NODES:
        assert not ids.is_periodic(ids.sdo_rx_id(n)) and not ids.is_periodic(ids.sdo_tx_id(n))
    assert [f for f in range(0x800) if ids.is_periodic(f)] == [
        0x1C0,
        *range(0x281, 0x291),
        *range(0x381, 0x391),
        *range(0x481, 0x491),
    ]
    for odd in (0x10000281, -1, True, None):
        assert not ids.is_periodic(odd)  # type: ignore[arg-type]
