"""The broker's client protocol: length-prefixed binary records over a Unix stream socket.

Every record is ``u32 length`` (of what follows, little endian) then ``u8 type`` and a body:

=========  ====  =============================================================================
HELLO      C>B   u8 version, u8 flags (1 receive_own_messages, 2 fd), u32 error mask,
                 name (utf-8, <= 64 B)
WELCOME    B>C   u8 version, u16 node index, f64 clock offset (epoch - monotonic), f64 now,
                 u32 bitrate, u32 data bitrate (the segment's rates: a client that asked for
                 others refuses to join)
TX         C>B   u32 arbitration id, u8 flags, u8 dlc, u8 length, data
RX         B>C   f64 delivery time, f64 wire start, u32 arbitration id, u8 flags, u8 dlc,
                 u8 length, u16 sender index, data
STATE      B>C   u8 state (0 error active, 1 error passive, 2 bus-off), u8 tec, u8 rec,
                 u32 frames refused so far (transmit queue full or bus-off)
CONTROL    C>B   JSON object (``{"op": "stats"}``, ``{"op": "faults", ...}``, ...)
REPLY      B>C   JSON object
=========  ====  =============================================================================

Frame flags: 1 extended id, 2 CAN FD, 4 bit-rate switch, 8 remote, 16 error state indicator,
32 own echo (RX only), 64 error frame. The dlc is python-can's ``Message.dlc``: the length of
the data, except for a remote frame, which carries no data and a DLC of 0..8. Bit-rate switch
and error state indicator exist in CAN FD frames only; CAN FD has no remote frames. An error
frame (SocketCAN's ``CAN_ERR_FLAG``) carries its error class as its identifier and at most 8
bytes; it reaches a node whose error mask (SocketCAN's ``CAN_RAW_ERR_FILTER``, 0: none)
shares a bit with that class, whatever its acceptance filters. Times are seconds on the
broker's shared clock (monotonic, expressed in epoch seconds: ``time.monotonic() + offset``).
A malformed record raises ``WireError``; the broker drops a client that sends one, and every
other client goes on (a valid CAN FD frame from a client without fd is refused and counted).

Acceptance filters (a CAN controller's hardware filters, python-can's ``set_filters``) are the
CONTROL request ``{"op": "filters", "filters": [...], "seq": n}``: at most ``MAX_FILTERS``
objects ``{"can_id": int, "can_mask": int, "extended": bool}`` ("extended" optional; ids and
masks 0..0x1FFFFFFF), or ``[]`` / ``null`` for everything; ``seq`` (optional, a non-negative
integer) is echoed. A frame reaches the client when ``id & can_mask == can_id & can_mask``
(and its extended flag equals "extended", when given) for at least one filter; the own echo
is filtered the same way. The request replaces the connection's filters and is answered with
the REPLY ``{"op": "filters", "ok": true, "count": n, "seq": n}``: every RX record before
that reply was routed under the old filters, every one after it under the new ones. Anything
else in the request (a wrong type, a value out of range, an unknown key, more than
``MAX_FILTERS``) is a protocol error: the broker drops the client.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

VERSION = 2  # 2: the dlc in TX and RX, the error mask in HELLO, error frames
MAX_RECORD = 4096  # bytes of a record body a client may send (and of every other record)
MAX_REPLY = 1 << 20  # bytes of a REPLY body: stats grow with the clients (a full rig > 4096)
MAX_NAME = 64
MAX_FILTERS = 64
MAX_ID = 0x1FFFFFFF  # 29-bit identifiers (and the widest filter mask)
ERR_MASK = 0x1FFFFFFF  # every error class (SocketCAN's CAN_ERR_MASK)

HELLO, WELCOME, TX, RX, STATE, CONTROL, REPLY = range(1, 8)
F_EXTENDED, F_FD, F_BRS, F_REMOTE, F_ESI, F_OWN, F_ERROR = 1, 2, 4, 8, 16, 32, 64
TX_FLAGS = F_EXTENDED | F_FD | F_BRS | F_REMOTE | F_ESI | F_ERROR  # what a client may set

_LEN = struct.Struct("<I")
_HELLO = struct.Struct("<BBBI")  # type, version, flags, error mask
_WELCOME = struct.Struct("<BBHddII")
_TX = struct.Struct("<BIBBB")
_RX = struct.Struct("<BddIBBBH")
RX_HEADER = _RX  # for receivers that parse RX records on their hot path
TX_HEADER = _TX  # for the broker's hot path
_STATE = struct.Struct("<BBBBI")
VALID_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


class WireError(ValueError):
    """A record that does not follow the protocol."""


@dataclass(frozen=True)
class WireFrame:
    """A CAN frame as it travels between broker and clients."""

    arbitration_id: int
    data: bytes
    flags: int = 0
    deliver_s: float = 0.0
    start_s: float = 0.0
    sender: int = 0
    dlc: int = -1  # -1: len(data)

    def __post_init__(self) -> None:
        if self.dlc < 0:
            object.__setattr__(self, "dlc", len(self.data))


def _record(body: bytes) -> bytes:
    return _LEN.pack(len(body)) + body


frame_record = _record  # a record from a body packed by the caller (hot paths)


def hello(name: str, receive_own: bool, fd: bool, err_mask: int = 0) -> bytes:
    raw = name.encode()
    if not 0 < len(raw) <= MAX_NAME:
        raise WireError(f"client name must be 1..{MAX_NAME} bytes")
    flags = (1 if receive_own else 0) | (2 if fd else 0)
    return _record(_HELLO.pack(HELLO, VERSION, flags, err_mask & ERR_MASK) + raw)


def welcome(index: int, offset: float, now: float, bitrate: int, data_bitrate: int) -> bytes:
    return _record(_WELCOME.pack(WELCOME, VERSION, index, offset, now, bitrate, data_bitrate))


def check_frame(arbitration_id: int, data: bytes, flags: int, dlc: int = -1) -> None:
    """Raise WireError unless this is a valid CAN or CAN FD frame (or error frame) as a
    client may send it (dlc -1: len(data))."""
    limit = 0x1FFFFFFF if flags & F_EXTENDED else 0x7FF
    if not 0 <= arbitration_id <= limit:
        raise WireError(f"identifier 0x{arbitration_id:X} out of range")
    if flags & ~TX_FLAGS:
        raise WireError(f"frame flags 0x{flags:X} out of range")
    if flags & F_FD:
        if len(data) not in VALID_FD_LENGTHS:
            raise WireError(f"{len(data)} is not a CAN FD length")
        if flags & (F_REMOTE | F_ERROR):
            raise WireError("CAN FD has no remote or error frames")
    elif len(data) > 8:
        raise WireError(f"classic frame with {len(data)} bytes")
    elif flags & (F_BRS | F_ESI):
        raise WireError("bit-rate switch and error state indicator are CAN FD only")
    if flags & F_REMOTE:
        if data or flags & F_ERROR or not -1 <= dlc <= 8:
            raise WireError(f"a remote frame has no data and a DLC of 0..8, not {dlc}")
    elif dlc not in (-1, len(data)):
        raise WireError(f"DLC {dlc} of a frame with {len(data)} bytes")


def tx(arbitration_id: int, data: bytes, flags: int, dlc: int = -1) -> bytes:
    check_frame(arbitration_id, data, flags, dlc)
    n = len(data)
    return _record(_TX.pack(TX, arbitration_id, flags, n if dlc < 0 else dlc, n) + data)


def rx(frame: WireFrame) -> bytes:
    return _record(
        _RX.pack(
            RX,
            frame.deliver_s,
            frame.start_s,
            frame.arbitration_id,
            frame.flags,
            frame.dlc,
            len(frame.data),
            frame.sender,
        )
        + frame.data
    )


def state(code: int, tec: int, rec: int, refused: int = 0) -> bytes:
    return _record(_STATE.pack(STATE, code, min(tec, 255), min(rec, 255), refused & 0xFFFFFFFF))


def control(obj: dict[str, Any], kind: int = CONTROL) -> bytes:
    body = json.dumps(obj, separators=(",", ":")).encode()
    if len(body) + 1 > (MAX_REPLY if kind == REPLY else MAX_RECORD):
        raise WireError("control record too large")
    return _record(bytes((kind,)) + body)


#: a filter as the broker keeps it: (can_id & can_mask, can_mask, extended: 0, 1 or -1 any)
Filter = tuple[int, int, int]
_FILTER_KEYS = frozenset(("can_id", "can_mask", "extended"))
_FILTERS_KEYS = frozenset(("op", "filters", "seq"))


def _wire_int(value: object, what: str, limit: int) -> int:
    if type(value) is not int or not 0 <= value <= limit:  # bool is not an identifier
        raise WireError(f"filter {what} must be an integer in 0..0x{limit:X}, not {value!r}")
    return value


def filters_request(filters: list[dict[str, Any]], seq: int | None = None) -> bytes:
    """The CONTROL record setting a connection's acceptance filters (checked first)."""
    request: dict[str, Any] = {"op": "filters", "filters": filters}
    if seq is not None:
        request["seq"] = seq
    check_filters(request)
    return control(request)


def check_filters(request: dict[str, Any]) -> tuple[Filter, ...]:
    """The filters of a ``{"op": "filters", ...}`` request as the broker keeps them (empty:
    everything); WireError if the request is malformed."""
    if not _FILTERS_KEYS.issuperset(request) or "filters" not in request:
        raise WireError(f"a filters request has the keys op, filters, seq; not {sorted(request)}")
    if "seq" in request:
        _wire_int(request["seq"], "seq", 2**53)
    items = request["filters"]
    if items is None:
        return ()
    if not isinstance(items, list) or len(items) > MAX_FILTERS:
        raise WireError(f"filters must be a list of at most {MAX_FILTERS} objects")
    out: list[Filter] = []
    for item in items:
        if not isinstance(item, dict) or not _FILTER_KEYS.issuperset(item):
            raise WireError(f"a filter has the keys can_id, can_mask, extended; not {item!r}")
        can_id = _wire_int(item.get("can_id"), "can_id", MAX_ID)
        mask = _wire_int(item.get("can_mask"), "can_mask", MAX_ID)
        extended = item.get("extended")
        if "extended" in item and type(extended) is not bool:
            raise WireError(f"filter extended must be true or false, not {extended!r}")
        out.append((can_id & mask, mask, -1 if extended is None else int(extended)))
    return tuple(out)


class Reader:
    """Splits a byte stream into records; ``feed`` returns the complete ones as
    (type, parsed body) pairs, raising WireError on anything malformed (a length above
    ``max_record`` included: the reader never waits for, nor buffers, more than that)."""

    def __init__(self, max_record: int = MAX_RECORD) -> None:
        self._buf = bytearray()
        self._max = max_record

    def feed(self, chunk: bytes) -> list[tuple[int, Any]]:
        return [parse(body) for body in self.records(chunk)]

    def records(self, chunk: bytes) -> list[bytes]:
        """The complete record bodies in the stream so far (unparsed)."""
        self._buf += chunk
        out: list[bytes] = []
        buf = self._buf
        pos = 0
        end = len(buf)
        while end - pos >= 4:
            (length,) = _LEN.unpack_from(buf, pos)
            if not 1 <= length <= self._max:
                raise WireError(f"record length {length} out of range")
            if end - pos - 4 < length:
                break
            out.append(bytes(buf[pos + 4 : pos + 4 + length]))
            pos += 4 + length
        del buf[:pos]
        return out


def parse(body: bytes) -> tuple[int, Any]:
    """(type, value) of one record body."""
    if not body:
        raise WireError("empty record")
    kind = body[0]
    try:
        if kind == TX:
            _, ident, flags, dlc, n = _TX.unpack_from(body)
            data = body[_TX.size :]
            if len(data) != n:
                raise WireError("TX length does not match its data")
            check_frame(ident, data, flags, dlc)
            return kind, WireFrame(ident, data, flags, dlc=dlc)
        if kind == RX:
            _, deliver, start, ident, flags, dlc, n, sender = _RX.unpack_from(body)
            data = body[_RX.size :]
            if len(data) != n:
                raise WireError("RX length does not match its data")
            return kind, WireFrame(ident, data, flags, deliver, start, sender, dlc)
        if kind == HELLO:
            if len(body) >= 2 and body[1] != VERSION:
                raise WireError(f"HELLO of protocol version {body[1]}, not {VERSION}")
            _, _version, flags, err_mask = _HELLO.unpack_from(body)
            name = body[_HELLO.size :].decode()
            if not 0 < len(name) <= MAX_NAME or err_mask & ~ERR_MASK:
                raise WireError("bad HELLO")
            return kind, (name, bool(flags & 1), bool(flags & 2), err_mask)
        if kind == WELCOME:
            return kind, _WELCOME.unpack_from(body)[1:]
        if kind == STATE:
            return kind, _STATE.unpack_from(body)[1:]
        if kind in (CONTROL, REPLY):
            obj = json.loads(body[1:].decode())
            if not isinstance(obj, dict):
                raise WireError("control body must be a JSON object")
            return kind, obj
    except WireError:
        raise
    # ValueError: also an integer too long for int(); RecursionError: JSON nested too deep
    except (struct.error, ValueError, RecursionError) as exc:
        raise WireError(f"malformed record of type {kind}: {exc}") from None
    raise WireError(f"unknown record type {kind}")
