"""End-to-end protection, in the spirit of AUTOSAR E2E profile 1 (see the DBC's top comment).

Protected messages (Reference, State_n, StateAux_n, StateFD_n) start with ``crc``
(byte 0) and ``counter`` (byte 1):

- crc = CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected) over the 16-bit
  frame id, low byte first, then every payload byte after the crc byte. The id bytes are folded
  into a per-id initial register value (``crc_init``), so a frame only walks its payload.
- counter = +1 mod 256 per frame of that id, starting at 0.

``E2ESender`` fills both in; ``E2EReceiver`` is the one object a node feeds every received
frame. It never raises: each frame is either ``Accepted`` (the decoded value and how many frames
of that id were lost since the previous accepted one) or ``Rejected`` with a ``Reason``, and
every rejection is counted by reason. Checks, in order: unknown_id, bad_length, not_finite /
stale (timestamps), bad_crc, out_of_range, repeated / skipped (counter). Heartbeat and Emcy are
unprotected (CANopen-style): only their length and ranges are checked.
"""

from __future__ import annotations

import enum
import struct
import sys
from collections.abc import Callable, Mapping
from typing import NamedTuple, Protocol

from canflock.protocol.codec import (
    Buffer,
    Clamped,
    Codec,
    DbcError,
    Decoded,
    EncodeError,
    MessageCodec,
    SignalSpec,
    UnknownMessageError,
    Values,
    _compile_factory,
    _decode_parts,
    _encode_parts,
    _struct_format,
)
from canflock.protocol.codec import codec as _default_codec

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF


def _crc8_table(poly: int) -> tuple[int, ...]:
    """CRC-8 (MSB first) of every byte value: the 256-entry table of the byte-wise loop (a
    tuple: the fastest sequence to index)."""
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


CRC8_TABLE = _crc8_table(CRC8_POLY)
_TABLE_XOROUT = tuple(c ^ CRC8_XOROUT for c in CRC8_TABLE)  # last step with xorout folded in


def crc8(data: Buffer, init: int = CRC8_INIT) -> int:
    """CRC-8 SAE J1850 of ``data`` starting from register ``init``; crc8(b"123456789") = 0x4B."""
    c = init
    for b in data:
        c = CRC8_TABLE[c ^ b]
    return c ^ CRC8_XOROUT


def crc_init(frame_id: int) -> int:
    """The CRC register after the 16-bit frame id (low byte first), from init 0xFF."""
    return CRC8_TABLE[CRC8_TABLE[CRC8_INIT ^ (frame_id & 0xFF)] ^ ((frame_id >> 8) & 0xFF)]


def e2e_crc(frame_id: int, data: Buffer) -> int:
    """The crc byte of a protected frame: over the frame id and ``data[1:]``."""
    return crc8(memoryview(data)[1:], crc_init(frame_id))


class Reason(enum.Enum):
    """Why the receiver rejected a frame."""

    UNKNOWN_ID = "unknown_id"  # not in the DBC (or a 29-bit identifier)
    BAD_LENGTH = "bad_length"  # length, or classic/FD format, not the DBC's
    BAD_CRC = "bad_crc"
    REPEATED = "repeated"  # counter delta 0
    SKIPPED = "skipped"  # counter delta > max_delta, or going backwards
    STALE = "stale"  # |now - timestamp| > max_age_s
    OUT_OF_RANGE = "out_of_range"  # a raw value outside its DBC range (e.g. int16 -32768)
    NOT_FINITE = "not_finite"  # timestamp or now NaN/inf (decoded values are integers)
    MALFORMED = "malformed"  # arguments of the wrong type: not a frame at all


_REASONS = tuple(Reason)
_UNKNOWN_ID, _BAD_LENGTH, _BAD_CRC, _REPEATED, _SKIPPED, _STALE = range(6)
_OUT_OF_RANGE, _NOT_FINITE, _MALFORMED = range(6, 9)
_ACCEPTED, _LOST = 9, 10  # the receiver's counts list: one per reason, then these two
_new = tuple.__new__


class Accepted(NamedTuple):
    """A frame that passed every check.

    ``lost``: frames of this id missing between the previous accepted one and this one
    (counter gap - 1; 0 for the first frame and for unprotected messages). ``resynced``: the
    receiver jumped to a new counter after a gap it rejected as skipped; ``lost`` is then only
    known modulo 256.
    """

    value: Decoded
    lost: int
    resynced: bool


class Rejected(NamedTuple):
    """A frame the receiver refused, and why."""

    frame_id: int
    reason: Reason


class FrameLike(Protocol):
    """What ``feed_message`` reads of a received frame (a python-can Message fits)."""

    @property
    def arbitration_id(self) -> int: ...
    @property
    def data(self) -> Buffer: ...
    @property
    def timestamp(self) -> float: ...
    @property
    def is_fd(self) -> bool: ...
    @property
    def is_extended_id(self) -> bool: ...


def _crc_expr(var: str, first: int, last: int) -> str:
    """CRC register after bytes var[first..last] from ``_I``, xorout applied."""
    expr = "_I"
    for k in range(first, last):
        expr = f"_T[{expr} ^ {var}[{k}]]"
    return f"_TX[{expr} ^ {var}[{last}]]"


def _check_protection(msg: MessageCodec) -> bool:
    """True if msg is protected; DbcError if it has a crc or counter in the wrong place."""
    names = msg.signal_names
    if "crc" not in names and "counter" not in names:
        return False
    for k, name in enumerate(("crc", "counter")):
        s = msg.signals[k] if k < len(msg.signals) else None
        if s is None or s.name != name or s.offset != k or s.size != 1 or s.signed:
            raise DbcError(f"{msg.name}: E2E needs crc at byte 0 and counter at byte 1")
        if (s.raw_min, s.raw_max, s.scale) != (0, 255, 1):
            raise DbcError(f"{msg.name}.{name}: must be a raw byte 0..255")
    return True


_RX_HEAD = """\
def _make(_V, _new, _unpack, _T, _TX, _I, _A, _counts, _R, _M, _D):
    _NM = -_M
    last = -1  # counter of the last accepted frame, -1 before the first
    cand = -1  # counter of the last frame rejected as skipped, -1 if none
    def reset():
        nonlocal last, cand
        last = cand = -1
    def rx(d, ts, now, fd):
        nonlocal last, cand
"""

_RX_COUNTER = f"""\
        lost = ((x1 - last) & 255) - 1
        resynced = False
        if lost:
            if last < 0:
                lost = 0
            elif lost < 0:
                _counts[{_REPEATED}] += 1
                return _R[{_REPEATED}]
            elif lost >= _D:
                if cand < 0 or x1 != (cand + 1) & 255:
                    cand = x1
                    _counts[{_SKIPPED}] += 1
                    return _R[{_SKIPPED}]
                resynced = True
            _counts[{_LOST}] += lost
        last = x1
        cand = -1
"""


def _reject(code: int) -> str:
    return f"            _counts[{code}] += 1\n            return _R[{code}]"


def _rx_source(msg: MessageCodec, protected: bool) -> str:
    """Source of the generated receiver of one message: rx(d, ts, now, fd) -> Accepted |
    Rejected, with the counter state in closure cells and the counts in the shared list."""
    unpack, bad, value = _decode_parts(msg.signals)
    parts = [
        _RX_HEAD,
        f"        if len(d) != {msg.length} or {'not fd' if msg.is_fd else 'fd'}:",
        _reject(_BAD_LENGTH),
    ]
    if protected:
        parts.append(f"""\
        age = now - ts
        if not _NM <= age <= _M:
            k = {_STALE} if age - age == 0.0 else {_NOT_FINITE}
            _counts[k] += 1
            return _R[k]
        if {_crc_expr("d", 1, msg.length - 1)} != d[0]:
{_reject(_BAD_CRC)}""")
    parts.append(f"        {unpack}")
    if bad:
        parts += [f"        if {bad}:", _reject(_OUT_OF_RANGE)]
    parts.append(_RX_COUNTER if protected else "        lost, resynced = 0, False")
    parts.append(f"""\
        _counts[{_ACCEPTED}] += 1
        return _new(_A, ({value}, lost, resynced))
    return rx, reset""")
    return "\n".join(p.rstrip("\n") for p in parts) + "\n"


def _make_protect(msg: MessageCodec) -> Callable[[Values, int], bytes | None]:
    """Generated sender fast path: the protected frame of in-range payload values with counter
    c, or None (the caller then takes the generic path, which raises the precise error)."""
    payload: tuple[SignalSpec, ...] = msg.signals[2:]
    reads, ok, raws = _encode_parts(payload)
    lines = [
        "def _make(_T, _TX, _I, _pack, _ONE):",
        "    def protect(v, c):",
        "        try:",
        f"            if len(v) == {len(payload)}:",
        *(f"                {line}" for line in reads),
        f"                if {ok}:",
        f"                    t = _pack({', '.join(['c', *raws])})",
        f"                    return _ONE[{_crc_expr('t', 0, msg.length - 2)}] + t",
        "        except Exception:",
        "            pass",
        "        return None",
        "    return protect",
        "",
    ]
    tail = _struct_format(msg.signals[1:], 1, msg.length)
    make = _compile_factory("\n".join(lines), "E2E protect " + msg.struct.format)
    protect: Callable[[Values, int], bytes | None] = make(
        CRC8_TABLE, _TABLE_XOROUT, crc_init(msg.frame_id), struct.Struct(tail).pack, _ONE_BYTE
    )
    return protect


_ONE_BYTE = tuple(bytes((b,)) for b in range(256))


class _TxSlot:
    __slots__ = ("counter", "msg", "protect")

    def __init__(self, msg: MessageCodec) -> None:
        self.msg = msg
        self.protect = _make_protect(msg)
        self.counter = 0


class E2ESender:
    """Encodes protected frames: values + the id's next counter + crc, in one call.

    ``values`` maps each payload signal (every signal but crc and counter) to its physical
    value; a crc or counter given is ignored. Errors as ``MessageCodec.encode``; the counter
    only advances when a frame is made.
    """

    def __init__(self, codec: Codec | None = None) -> None:
        c = codec if codec is not None else _default_codec()
        self._slots = {m.frame_id: _TxSlot(m) for m in c if _check_protection(m)}

    def frame(self, frame_id: int, values: Values, *, clamp: bool = False) -> bytes:
        """The next protected frame of ``frame_id`` (clamping out-of-range values if asked)."""
        slot = self._slot(frame_id)
        c = slot.counter
        data = slot.protect(values, c)
        if data is None:
            data = self._slow(slot, values, c, clamp).data
        slot.counter = (c + 1) & 0xFF
        return data

    def frame_clamped(self, frame_id: int, values: Values) -> Clamped:
        """The next protected frame with out-of-range values clamped, and which were."""
        slot = self._slot(frame_id)
        c = slot.counter
        data = slot.protect(values, c)
        out = Clamped(data, ()) if data is not None else self._slow(slot, values, c, True)
        slot.counter = (c + 1) & 0xFF
        return out

    def next_counter(self, frame_id: int) -> int:
        """The counter the next frame of ``frame_id`` will carry."""
        return self._slot(frame_id).counter

    def _slot(self, frame_id: int) -> _TxSlot:
        slot = self._slots.get(frame_id)
        if slot is None:
            raise UnknownMessageError(f"{frame_id!r} is not the id of an E2E-protected message")
        return slot

    @staticmethod
    def _slow(slot: _TxSlot, values: Values, counter: int, clamp: bool) -> Clamped:
        if not isinstance(values, Mapping):
            raise EncodeError(f"{slot.msg.name}: values must be a mapping of signal to value")
        full = {**values, "crc": 0, "counter": counter}
        data, clamped = slot.msg.encode_slow(full, clamp=clamp)
        crc = e2e_crc(slot.msg.frame_id, data)
        return Clamped(_ONE_BYTE[crc] + data[1:], clamped)


class E2EReceiver:
    """Checks and decodes every received frame; never raises (see the module docstring).

    max_delta: the largest accepted counter step (1 = no frame may be lost); after a frame
    rejected as skipped, the next one whose counter follows it by 1 is accepted (resync), so a
    sender that stopped and came back resumes after one frame. max_age_s: the largest
    |now - timestamp| accepted, in s (None: timestamps are only checked to be finite).
    """

    def __init__(
        self, codec: Codec | None = None, *, max_delta: int = 3, max_age_s: float | None = 0.05
    ) -> None:
        if isinstance(max_delta, bool) or not isinstance(max_delta, int):
            raise ValueError(f"max_delta must be an int 1..255 (got {max_delta!r})")
        if not 1 <= max_delta <= 255:
            raise ValueError(f"max_delta must be 1..255 (got {max_delta})")
        if max_age_s is not None and not 0 < max_age_s < float("inf"):
            raise ValueError(f"max_age_s must be None or a finite number > 0 (got {max_age_s})")
        self._max_delta = max_delta
        self._max_age_s = max_age_s
        max_age = sys.float_info.max if max_age_s is None else float(max_age_s)
        self._counts = [0] * (_LOST + 1)
        self._rx: dict[int, Callable[[Buffer, float, float, bool], Accepted | Rejected]] = {}
        self._resets: list[Callable[[], None]] = []
        for msg in codec if codec is not None else _default_codec():
            protected = _check_protection(msg)
            make = _compile_factory(_rx_source(msg, protected), "E2E receive " + msg.struct.format)
            rejected = tuple(Rejected(msg.frame_id, r) for r in _REASONS)
            rx, reset = make(
                msg.value_type,
                _new,
                msg.struct.unpack,
                CRC8_TABLE,
                _TABLE_XOROUT,
                crc_init(msg.frame_id),
                Accepted,
                self._counts,
                rejected,
                max_age,
                max_delta,
            )
            self._rx[msg.frame_id] = rx
            self._resets.append(reset)

    @property
    def max_delta(self) -> int:
        """The largest accepted counter step."""
        return self._max_delta

    @property
    def max_age_s(self) -> float | None:
        """The largest accepted |now - timestamp| in s, or None."""
        return self._max_age_s

    @property
    def accepted(self) -> int:
        """Frames accepted so far."""
        return self._counts[_ACCEPTED]

    @property
    def lost(self) -> int:
        """Frames lost so far (the sum of Accepted.lost)."""
        return self._counts[_LOST]

    @property
    def rejected(self) -> int:
        """Frames rejected so far."""
        return sum(self._counts[:_ACCEPTED])

    @property
    def rejections(self) -> dict[Reason, int]:
        """Frames rejected so far, by reason (every reason listed)."""
        return dict(zip(_REASONS, self._counts[:_ACCEPTED], strict=True))

    def reset(self) -> None:
        """Forget every counter (the next frame of each id is accepted as a first one)."""
        for reset in self._resets:
            reset()

    def feed_message(self, msg: FrameLike, now: float) -> Accepted | Rejected:
        """``feed`` of a python-can style message."""
        try:
            args = (msg.arbitration_id, msg.data, msg.timestamp, now, msg.is_fd)
            extended = msg.is_extended_id
        except Exception:
            return self._malformed(None)
        return self.feed(*args, is_extended_id=extended)

    def feed(
        self,
        arbitration_id: int,
        data: Buffer,
        timestamp: float,
        now: float,
        is_fd: bool = False,
        *,
        is_extended_id: bool = False,
    ) -> Accepted | Rejected:
        """Check one received frame (timestamps in s) and decode it if it passes."""
        try:
            rx = self._rx.get(arbitration_id)
            if rx is not None and not is_extended_id:
                return rx(data, timestamp, now, is_fd)
            if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int):
                return self._malformed(arbitration_id)
            self._counts[_UNKNOWN_ID] += 1
            return Rejected(arbitration_id, Reason.UNKNOWN_ID)
        except Exception:
            return self._malformed(arbitration_id)

    def _malformed(self, arbitration_id: object) -> Rejected:
        self._counts[_MALFORMED] += 1
        frame_id = arbitration_id if isinstance(arbitration_id, int) else -1
        return Rejected(frame_id, Reason.MALFORMED)


__all__ = [
    "CRC8_INIT",
    "CRC8_POLY",
    "CRC8_TABLE",
    "CRC8_XOROUT",
    "Accepted",
    "E2EReceiver",
    "E2ESender",
    "FrameLike",
    "Reason",
    "Rejected",
    "crc8",
    "crc_init",
    "e2e_crc",
]
