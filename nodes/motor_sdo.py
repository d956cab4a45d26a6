"""The SDO server of a motor: canopen's ``LocalNode`` over the motor's object dictionary,
driven from the motor's own tick.

The node is attached to the motor's python-can bus through a ``canopen.Network`` that is not
connected: there is no Notifier thread. The motor hands the server each frame it receives for
0x600 + n, from its own receive loop, so requests are served in the motor's tick, in order,
and a test steps it with a clock of its own::

    sdo = MotorSdo.for_rig(rig, index, drive=self, bus=bus)  # MotorNode.__init__
    # the acceptance filter passes sdo.rx_id; in the receive loop of step(now):
    if msg.arbitration_id == sdo.rx_id:
        sdo.on_frame(msg, now)               # answers on the same bus, never raises
    # statistics(): {"sdo": sdo.statistics(), ...}

Reads serve the drive's live values (``Drive``: position, speed, the CiA 402 statusword, the
gains, the limits, ...) in the dictionary's raw units; writes apply controlword, mode, gains,
limits and the heartbeat time to the drive, each checked by the drive's own rule (the law's
parameter class, the rig's ``Network``): a refused value is the SDO abort 0x06090030 (value
range exceeded), counted with every other abort code the server sends. Every accepted write is
recorded (time, index, sub, name, old, new) for the run's statistics.

canopen's own NMT slave stays out of it: its write hook of 0x1017 would start a periodic
heartbeat task (a thread); here 0x1017 goes to the drive, and the motor sends its heartbeats
itself. NMT commands (0x000) are the motor's too: ``on_frame`` takes only SDO requests.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

import can
import canopen
from canopen.objectdictionary import ODVariable, datatypes
from canopen.sdo.constants import (
    ABORT_GENERAL_ERROR,
    ABORT_INVALID_VALUE,
    ABORT_NO_DATA_AVAILABLE,
    RESPONSE_ABORTED,
)
from canopen.sdo.exceptions import SdoAbortedError

from canflock.control.errors import ParamError
from canflock.control.law import Law
from canflock.protocol import cia402, motor_od
from canflock.rig.rig import Network, NetworkError, Rig

log = logging.getLogger(__name__)

_INT_RANGES = {
    datatypes.UNSIGNED8: (0, 0xFF), datatypes.UNSIGNED16: (0, 0xFFFF),
    datatypes.UNSIGNED32: (0, 0xFFFF_FFFF), datatypes.INTEGER8: (-0x80, 0x7F),
    datatypes.INTEGER16: (-0x8000, 0x7FFF), datatypes.INTEGER32: (-0x8000_0000, 0x7FFF_FFFF),
}  # fmt: skip


class Drive(Protocol):
    """What the server reads and writes: the motor node implements it.

    ``network`` is the ``[network]`` table the drive runs under now: the server replaces it
    (``dataclasses.replace``, checked by ``Network``) on a write of the heartbeat time (0x1017)
    or a limit (0x2300), so the motor reads ``heartbeat_ms``, ``stop_gain``,
    ``extrapolate_s`` and ``drive_hold_periods`` from it each tick (a property whose setter
    also reschedules the heartbeat will do). ``law`` is the running ``Law`` (gains, 0x2200);
    ``power`` the CiA 402 machine (0x6040, 0x6041). The rest are read-only values of the last
    period: angle and speed (rad, rad/s), u, current (A), the last reference angle (None
    before the first) and the CiA 301 error register (0x1001).
    """

    network: Network

    @property
    def law(self) -> Law: ...
    @property
    def power(self) -> cia402.PowerStateMachine: ...
    @property
    def position_rad(self) -> float: ...
    @property
    def velocity_rad_s(self) -> float: ...
    @property
    def control_effort(self) -> float: ...
    @property
    def current_a(self) -> float: ...
    @property
    def target_rad(self) -> float | None: ...
    @property
    def error_register(self) -> int: ...


@dataclasses.dataclass(frozen=True)
class Write:
    """One accepted SDO download: the motor's time (s), index, sub-index, the entry's name,
    the value before and after (physical: rad, 1/s, ms, a gain's own unit)."""

    t: float
    index: int
    sub: int
    name: str
    old: float | int
    new: float | int


class _Network(canopen.Network):
    """A network that is not connected: frames come from ``MotorSdo.on_frame``; what the
    server sends goes on the bus, and the aborts among it are counted by code."""

    def __init__(self, bus: can.BusABC, aborts: Counter[int]) -> None:
        super().__init__(bus)
        self.aborts = aborts

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        data = bytes(data)
        if len(data) == 8 and data[0] == RESPONSE_ABORTED:
            self.aborts[struct.unpack_from("<L", data, 4)[0]] += 1
        super().send_message(can_id, data, remote)


class _Node(canopen.LocalNode):
    """A LocalNode without canopen's heartbeat producer (see the module docstring)."""

    def add_write_callback(self, callback: Callable[..., None]) -> None:
        if callback == self.nmt.on_write:  # LocalNode.__init__ registers it: 0x1017 is ours
            return
        super().add_write_callback(callback)  # type: ignore[no-untyped-call]


def raw(var: ODVariable, value: float) -> int | float:
    """A physical value as the entry's raw value: / factor, rounded and held to the type's
    range for an integer (NaN: 0), the value itself for a real."""
    if var.data_type not in _INT_RANGES:
        return float(value)
    lo, hi = _INT_RANGES[var.data_type]
    x = value / var.factor if var.factor != 1 else value
    if math.isnan(x):
        return 0
    return int(min(max(round(x) if math.isfinite(x) else x, lo), hi))


class MotorSdo:
    """The SDO server of motor ``node`` (see the module docstring)."""

    def __init__(self, device: motor_od.Device, node: int, drive: Drive, bus: can.BusABC) -> None:
        self.od = motor_od.dictionary(device, node)
        self.sources = {
            (obj.index, v.sub): v.source for obj in motor_od.objects(device) for v in obj.members
        }
        self.drive = drive
        self.aborts: Counter[int] = Counter()
        self.writes: list[Write] = []
        self.requests = 0
        self.errors = 0  # frames the server could not handle (logged; never raised)
        self.mode = cia402.CYCLIC_SYNCHRONOUS_POSITION
        self._now = 0.0
        self.network = _Network(bus, self.aborts)
        self.node = _Node(node, self.od)
        self.network.add_node(self.node)
        self.network.unsubscribe(0, self.node.nmt.on_command)  # NMT is the motor's
        self.node.add_read_callback(self._read)  # type: ignore[no-untyped-call]
        self.node.add_write_callback(self._write)
        self.rx_id = self.node.sdo.rx_cobid
        self.tx_id = self.node.sdo.tx_cobid

    @classmethod
    def for_rig(cls, rig: Rig, node: int, drive: Drive, bus: can.BusABC) -> MotorSdo:
        """The server of motor ``node`` of ``rig``."""
        from canflock.rig.device import device

        return cls(device(rig), node, drive, bus)

    def on_frame(self, msg: can.Message, now: float) -> bool:
        """Serve one received frame at the motor's time ``now``: False (untouched) unless it
        is an SDO request to this node. Never raises: a frame the server cannot handle (not 8
        bytes, as CiA 301's SDO always is, or one canopen fails on) is counted in ``errors``,
        the first one logged as a warning, the others at debug level (a babbling master must
        not flood the motor's log)."""
        if msg.arbitration_id != self.rx_id or msg.is_extended_id or msg.is_remote_frame:
            return False
        self._now = now
        self.requests += 1
        if len(msg.data) != 8:
            n = len(msg.data)
            self._error("SDO request %s of %d bytes ignored (an SDO frame has 8)", msg.data, n)
            return True
        try:
            self.network.notify(msg.arbitration_id, bytearray(msg.data), msg.timestamp)
        except Exception as exc:  # a malformed request, a full bus: the motor runs on
            self._error("SDO request %s not served: %s", msg.data, exc)
        return True

    def _error(self, what: str, data: bytes | bytearray, detail: object) -> None:
        self.errors += 1
        level = logging.WARNING if self.errors == 1 else logging.DEBUG
        log.log(level, what, bytes(data).hex(), detail)

    # --- the object dictionary's live entries --------------------------------------------------
    def _value(self, source: str, var: ODVariable) -> float | int:
        """The physical value an entry serves (``source`` of motor_od)."""
        d = self.drive
        if source == "gain":
            return d.law.parameters()[var.name]
        if source == "limit":
            value: float | int = getattr(d.network, var.name)
            return value
        values: dict[str, Callable[[], float | int]] = {
            "position_rad": lambda: d.position_rad,
            "velocity_rad_s": lambda: d.velocity_rad_s,
            "control_effort": lambda: d.control_effort,
            "current_a": lambda: d.current_a,
            "target_rad": lambda: d.target_rad or 0.0,
            "statusword": d.power.statusword,
            "controlword": lambda: d.power.controlword,
            "mode": lambda: self.mode,
            "error_register": lambda: d.error_register,
            "heartbeat_ms": lambda: d.network.heartbeat_ms,
        }
        return values[source]()

    def _read(self, index: int, subindex: int, od: ODVariable) -> int | float | None:
        source = self.sources.get((index, subindex), "")
        if not source:
            return None  # the stored default
        if source == "pdo":
            raise SdoAbortedError(ABORT_NO_DATA_AVAILABLE)
        try:
            return raw(od, self._value(source, od))
        except Exception:
            self.errors += 1
            log.exception("SDO read of 0x%04X:%02X failed", index, subindex)
            raise SdoAbortedError(ABORT_GENERAL_ERROR) from None

    def _write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        source = self.sources.get((index, subindex), "")
        if not source:
            return  # stored by the LocalNode (nothing of ours is writable without a source)
        value: Any = od.decode_raw(data)
        try:
            old = self._value(source, od)
            self._apply(source, od, value)
        except (ParamError, NetworkError) as exc:
            log.info("SDO write of 0x%04X:%02X refused: %s", index, subindex, exc)
            raise SdoAbortedError(ABORT_INVALID_VALUE) from None
        except SdoAbortedError:
            raise
        except Exception:
            self.errors += 1
            log.exception("SDO write of 0x%04X:%02X failed", index, subindex)
            raise SdoAbortedError(ABORT_GENERAL_ERROR) from None
        self.writes.append(Write(self._now, index, subindex, od.qualname, old, value))

    def _apply(self, source: str, var: ODVariable, value: Any) -> None:
        d = self.drive
        if source == "controlword":
            d.power.write_controlword(value)
        elif source == "mode":
            if value != cia402.CYCLIC_SYNCHRONOUS_POSITION:
                raise SdoAbortedError(ABORT_INVALID_VALUE)  # csp is the only mode
            self.mode = value
        elif source == "heartbeat_ms":
            d.network = dataclasses.replace(d.network, heartbeat_ms=float(value))
        elif source == "limit":
            d.network = dataclasses.replace(d.network, **{var.name: value})
        elif source == "gain":
            d.law.set_parameter(var.name, value)
        else:  # a read-only source: the LocalNode refuses the write before it gets here
            raise SdoAbortedError(ABORT_GENERAL_ERROR)

    def statistics(self) -> dict[str, Any]:
        """Requests served, accepted writes, aborts sent by code, frames not handled."""
        return {
            "requests": self.requests,
            "writes": [dataclasses.asdict(w) for w in self.writes],
            "aborts": {f"0x{code:08X}": n for code, n in sorted(self.aborts.items())},
            "errors": self.errors,
        }
