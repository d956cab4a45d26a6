"""The gateway's payload: CAN frames carried over zenoh in batches (``canflock gateway``).

Layout (little endian), one put carries a batch of frames::

    header  u8 version (1) | u8 reserved (0) | u16 count | u32 origin | u32 seq
    frame   f64 timestamp | u32 arbitration_id | u8 flags | u8 len | len bytes data

``origin`` is the segment's id (CRC-32 of its name, ``segment_id``), ``seq`` counts the puts of
one origin (modulo 2**32; ``canflock.protocol.sequence``), so a receiver counts gaps (missed
puts) and reorders (a seq older than the newest seen). ``timestamp`` is the frame's receive
time on its own bus (the bus's shared clock, epoch seconds). ``flags``: bit 0 extended id, 1
FD, 2 bit rate switch, 3 error frame, 4 remote frame. ``len`` is the data length in bytes (for
a remote frame: its DLC, with no data bytes). Decoding is strict (``PayloadError``): every
frame must be a valid classic or FD frame, and no byte may trail.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

ID_MASK = 0x1FFFFFFF
VERSION = 1
HEADER = struct.Struct("<BBHII")
#: the zenoh encoding of a batch (type/subtype;schema); another one is counted and dropped
ENCODING = f"application/octet-stream;canflock-gateway-v{VERSION}"
FRAME = struct.Struct("<dIBB")
F_EXTENDED, F_FD, F_BRS, F_ERROR, F_REMOTE = 1, 2, 4, 8, 16
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
MAX_BATCH = 1024
SEQ_MOD = 1 << 32


class PayloadError(ValueError):
    """Bytes that are not a gateway payload."""


class FilterError(ValueError):
    """An identifier filter that cannot be parsed."""


@dataclass(frozen=True)
class Frame:
    """One CAN frame as the gateway carries it (timestamp: bus time on its own segment)."""

    timestamp: float
    arbitration_id: int
    data: bytes = b""
    extended: bool = False
    fd: bool = False
    brs: bool = False
    error: bool = False
    remote: bool = False
    dlc: int = 0  # a remote frame's DLC; otherwise len(data)

    @property
    def flags(self) -> int:
        return (
            (F_EXTENDED if self.extended else 0)
            | (F_FD if self.fd else 0)
            | (F_BRS if self.brs else 0)
            | (F_ERROR if self.error else 0)
            | (F_REMOTE if self.remote else 0)
        )


@dataclass(frozen=True)
class Batch:
    """A decoded payload."""

    origin: int
    seq: int
    frames: tuple[Frame, ...]


def segment_id(name: str) -> int:
    """The origin id of a segment: CRC-32 of its name."""
    return zlib.crc32(name.encode())


def _check_frame(f: Frame) -> None:
    if not 0 <= f.arbitration_id <= (ID_MASK if f.extended else 0x7FF):
        raise PayloadError(f"identifier {f.arbitration_id:#x} out of range")
    n = f.dlc if f.remote else len(f.data)
    if f.remote and f.data:
        raise PayloadError("a remote frame carries no data")
    if f.fd and (n not in FD_LENGTHS or f.remote):
        raise PayloadError(f"invalid CAN FD frame (length {n}, remote {f.remote})")
    if not f.fd and (n > 8 or f.brs):
        raise PayloadError(f"invalid classic CAN frame (length {n}, brs {f.brs})")
    if f.remote and f.dlc > 15:
        raise PayloadError(f"remote frame DLC {f.dlc} > 15")


def encode(origin: int, seq: int, frames: Sequence[Frame]) -> bytes:
    """The bytes of one payload (see the module docstring); PayloadError for a bad frame."""
    if not 0 < len(frames) <= MAX_BATCH:
        raise PayloadError(f"a payload carries 1..{MAX_BATCH} frames (got {len(frames)})")
    parts = [HEADER.pack(VERSION, 0, len(frames), origin & 0xFFFFFFFF, seq % SEQ_MOD)]
    for f in frames:
        _check_frame(f)
        n = f.dlc if f.remote else len(f.data)
        parts.append(FRAME.pack(f.timestamp, f.arbitration_id, f.flags, n))
        parts.append(f.data)
    return b"".join(parts)


def decode(data: bytes) -> Batch:
    """A payload from its bytes; PayloadError if they are not one (strict: no trailing bytes)."""
    if len(data) < HEADER.size:
        raise PayloadError(f"{len(data)} bytes is shorter than the header")
    version, reserved, count, origin, seq = HEADER.unpack_from(data)
    if version != VERSION or reserved != 0:
        raise PayloadError(f"unknown payload version {version}.{reserved}")
    if not 0 < count <= MAX_BATCH:
        raise PayloadError(f"frame count {count} out of 1..{MAX_BATCH}")
    at = HEADER.size
    frames = []
    for _ in range(count):
        if len(data) < at + FRAME.size:
            raise PayloadError("payload truncated in a frame header")
        ts, fid, flags, n = FRAME.unpack_from(data, at)
        at += FRAME.size
        if flags & ~0x1F:
            raise PayloadError(f"unknown frame flags {flags:#x}")
        remote = bool(flags & F_REMOTE)
        size = 0 if remote else n
        if len(data) < at + size:
            raise PayloadError("payload truncated in frame data")
        f = Frame(
            ts,
            fid,
            bytes(data[at : at + size]),
            bool(flags & F_EXTENDED),
            bool(flags & F_FD),
            bool(flags & F_BRS),
            bool(flags & F_ERROR),
            remote,
            n,
        )
        _check_frame(f)
        frames.append(f)
        at += size
    if at != len(data):
        raise PayloadError(f"{len(data) - at} trailing bytes")
    return Batch(origin, seq, tuple(frames))
