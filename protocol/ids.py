"""Node ids, frame identifiers and the enumerated values of canflock.dbc.

Everything here is written down from the DBC (its comments, VAL_ tables and identifiers);
tests/protocol/test_ids.py checks it against the DBC, so the two cannot drift apart.

Identifiers are CANopen's (CiA 301 predefined connection set); none is reused for another
meaning. The motors leave their TPDO1 (0x180 + n) unused: the Reference, the rig's
time-critical broadcast, then wins arbitration against every motor frame (as it did at 0x080
before the frame set was CANopen's)::

    0x000        NMT (the Supervisor is the NMT master)
    0x080 + n    EMCY (motors, Leader)
    0x1C0        Reference (the Leader's TPDO1: 0x180 + 0x40; each motor's RPDO1)
    0x280 + n    State_n (TPDO2)               0x380 + n    StateAux_n (TPDO3)
    0x480 + n    StateFD_n (TPDO4, CAN FD)
    0x580 + n    SDO server -> client          0x600 + n    SDO client -> server (motors)
    0x700 + n    Heartbeat (every node: one byte, its NMT state)

The Reference, State, StateAux and StateFD are the periodic process data (``is_periodic``):
what a bus log's thinning keeps one in ``stride`` of; every other frame is an event.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from types import MappingProxyType

MAX_MOTORS = 16
MOTOR_NODES = range(1, MAX_MOTORS + 1)
LEADER_NODE = 0x40
BRIDGE_NODE = 0x41
SUPERVISOR_NODE = 0x42
NODES = (*MOTOR_NODES, LEADER_NODE, BRIDGE_NODE, SUPERVISOR_NODE)
EMCY_NODES = (*MOTOR_NODES, LEADER_NODE)  # the DBC has no Emcy of the Bridge or Supervisor

NMT_ID = 0x000
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
REFERENCE_ID = TPDO1_BASE + LEADER_NODE  # 0x1C0, the Leader's TPDO1
STATE_BASE = 0x280  # TPDO2
AUX_BASE = 0x380  # TPDO3
STATE_FD_BASE = 0x480  # TPDO4
SDO_TX_BASE = 0x580  # server -> client (the motor's answers)
SDO_RX_BASE = 0x600  # client -> server (a master's requests)
HEARTBEAT_BASE = 0x700
MAX_STANDARD_ID = 0x7FF

NMT_ALL = 0  # NMT node_id: every node


class FrameKind(enum.Enum):
    """What a frame identifier carries."""

    NMT = "nmt"
    REFERENCE = "reference"
    EMCY = "emcy"
    STATE = "state"
    STATE_AUX = "state_aux"
    STATE_FD = "state_fd"
    HEARTBEAT = "heartbeat"
    SDO_REQUEST = "sdo_request"
    SDO_RESPONSE = "sdo_response"
    UNKNOWN = "unknown"


class NmtCommand(enum.IntEnum):
    """NMT.command_specifier, CiA 301 module control (VAL_ table of the DBC)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """Heartbeat.nmt_state, CiA 301 (VAL_ table of the DBC)."""

    BOOT_UP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


class MotorStatus(enum.IntEnum):
    """What a motor does (its samples' status column; on the bus: StateAux.flags, the EMCYs and
    the CiA 402 statusword)."""

    WAITING = 0
    RUNNING = 1
    EXTRAPOLATING = 2
    SAFE_STOP = 3


class EmcyCode(enum.IntEnum):
    """Emcy.error_code, CANopen-style."""

    ERROR_RESET = 0x0000
    SOFTWARE_OVERRUN = 0x6100  # software / loop overrun
    REFERENCE_TIMEOUT = 0x8130
    PROTOCOL_ERROR = 0x8200  # protocol / E2E error
    USER_SOFTWARE = 0x6200  # the controller (a plugin's step) gave an unusable u


class EmcyReason(enum.IntEnum):
    """Emcy.reason, canflock's own detail of the error code."""

    REFERENCE_TIMEOUT = 1
    SAFE_STOP = 2  # safe stop reached
    E2E_REJECTIONS = 3
    LOOP_OVERRUN = 4
    RESUMED = 5
    STATE_OUT_OF_RANGE = 6
    LAW_NOT_FINITE = 7  # the control law returned NaN or inf: the motor stopped for good
    PLANT_NOT_FINITE = 8  # the plant's state turned NaN or inf: the motor stopped for good


class StateFlags(enum.IntFlag):
    """StateAux.flags (and StateFD.flags, same bits)."""

    U_CLAMPED = 1 << 0  # control effort u clamped to its range
    STATE_CLAMPED = 1 << 1  # angle or speed clamped to its range
    EXTRAPOLATING = 1 << 2
    SAFE_STOP = 1 << 3
    REFERENCE_TIMEOUT = 1 << 4
    E2E_REJECTIONS = 1 << 5  # E2E rejections since the last frame


# Which flag an encoder sets when it clamps a signal (signals without a bit set none).
CLAMP_FLAGS: Mapping[str, StateFlags] = MappingProxyType(
    {
        "control_effort": StateFlags.U_CLAMPED,
        "angle_rad": StateFlags.STATE_CLAMPED,
        "speed_rad_s": StateFlags.STATE_CLAMPED,
    }
)


def _require(kind: str, node: int, allowed: tuple[int, ...] | range, what: str) -> None:
    if isinstance(node, bool) or not isinstance(node, int) or node not in allowed:
        raise ValueError(f"{kind}: {what} (got {node!r})")


def state_id(n: int) -> int:
    """State_n identifier (TPDO2), 0x280 + n, n a motor 1..16."""
    _require("state_id", n, MOTOR_NODES, f"node must be a motor 1..{MAX_MOTORS}")
    return STATE_BASE + n


def aux_id(n: int) -> int:
    """StateAux_n identifier (TPDO3), 0x380 + n, n a motor 1..16."""
    _require("aux_id", n, MOTOR_NODES, f"node must be a motor 1..{MAX_MOTORS}")
    return AUX_BASE + n


def state_fd_id(n: int) -> int:
    """StateFD_n identifier (TPDO4, CAN FD), 0x480 + n, n a motor 1..16."""
    _require("state_fd_id", n, MOTOR_NODES, f"node must be a motor 1..{MAX_MOTORS}")
    return STATE_FD_BASE + n


def heartbeat_id(node: int) -> int:
    """Heartbeat identifier, 0x700 + node, for a motor 1..16, Leader, Bridge or Supervisor."""
    _require(
        "heartbeat_id",
        node,
        NODES,
        f"node must be a motor 1..{MAX_MOTORS}, Leader 0x40, Bridge 0x41 or Supervisor 0x42",
    )
    return HEARTBEAT_BASE + node


def emcy_id(node: int) -> int:
    """Emcy identifier, 0x080 + node, for a motor 1..16 or the Leader (the only Emcy senders)."""
    _require(
        "emcy_id",
        node,
        EMCY_NODES,
        f"node must be a motor 1..{MAX_MOTORS} or the Leader 0x40 (no other node sends Emcy)",
    )
    return EMCY_BASE + node


def sdo_rx_id(n: int) -> int:
    """SDO request identifier (client -> server), 0x600 + n, n a motor 1..16."""
    _require("sdo_rx_id", n, MOTOR_NODES, f"node must be a motor 1..{MAX_MOTORS}")
    return SDO_RX_BASE + n


def sdo_tx_id(n: int) -> int:
    """SDO response identifier (server -> client), 0x580 + n, n a motor 1..16."""
    _require("sdo_tx_id", n, MOTOR_NODES, f"node must be a motor 1..{MAX_MOTORS}")
    return SDO_TX_BASE + n


def classify(arbitration_id: int) -> tuple[FrameKind, int | None]:
    """(kind, node id) of an 11-bit identifier; the node is None for NMT and the Reference
    (they are not per motor) and for unknown identifiers."""
    if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int):
        return FrameKind.UNKNOWN, None
    if arbitration_id == NMT_ID:
        return FrameKind.NMT, None
    if arbitration_id == REFERENCE_ID:
        return FrameKind.REFERENCE, None
    if not 0 <= arbitration_id <= MAX_STANDARD_ID:
        return FrameKind.UNKNOWN, None
    base, node = arbitration_id & 0x780, arbitration_id & 0x07F
    if base == EMCY_BASE and node in EMCY_NODES:
        return FrameKind.EMCY, node
    if base == HEARTBEAT_BASE and node in NODES:
        return FrameKind.HEARTBEAT, node
    if node in MOTOR_NODES:
        kind = _PER_MOTOR.get(base)
        if kind is not None:
            return kind, node
    return FrameKind.UNKNOWN, None


#: the kinds of periodic process data: the PDOs sent on the control tick (GenMsgCycleTime of
#: the DBC: Reference and State 1 ms, StateAux 10 ms; StateFD in place of both). Heartbeats
#: have a cycle time too (100 ms), but they are liveness, not process data.
PERIODIC_KINDS = frozenset(
    {FrameKind.REFERENCE, FrameKind.STATE, FrameKind.STATE_AUX, FrameKind.STATE_FD}
)


def is_periodic(arbitration_id: int) -> bool:
    """Whether an 11-bit identifier carries periodic process data (``PERIODIC_KINDS``): the
    Reference 0x1C0, State 0x280 + n, StateAux 0x380 + n and StateFD 0x480 + n of a motor n
    1..16. NMT, EMCY, SDO, heartbeats and unknown identifiers are events (a bus log's
    thinning keeps every one of them)."""
    return classify(arbitration_id)[0] in PERIODIC_KINDS


_PER_MOTOR = {
    SDO_TX_BASE: FrameKind.SDO_RESPONSE,
    SDO_RX_BASE: FrameKind.SDO_REQUEST,
    STATE_BASE: FrameKind.STATE,
    AUX_BASE: FrameKind.STATE_AUX,
    STATE_FD_BASE: FrameKind.STATE_FD,
}
