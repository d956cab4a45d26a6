"""``canflock gateway``: one local CAN bus joined to the zenoh key space, both directions.

Each gateway owns one *segment* (a bus: any bus URL). It publishes the frames it takes from
its bus on ``canflock/<rig>/can/<segment>/frames`` and subscribes to
``canflock/<rig>/can/*/frames``, sending to its bus every frame that comes from another
segment. Its statistics go out every second on ``canflock/<rig>/gateway/<segment>/stats``
(JSON) and it holds the liveliness token ``canflock/<rig>/nodes/gateway-<segment>``.

No echo loops, guarded three ways: a payload whose origin is this segment is never sent to
the bus; the bus is opened without ``receive_own_messages``, so the frames the gateway writes
are not read back; and the (id, data) of every frame injected in the last ``ECHO_WINDOW_S`` is
remembered, so if such a frame still reappears on the bus (a bus that loops back, another
gateway on the same segment) it is suppressed and counted, never republished. (The cost: a
local frame with exactly the id and data of a frame injected less than ``ECHO_WINDOW_S``
earlier is not forwarded; it is counted as ``echo_suppressed``.)

Identifier filters per direction (``--to-zenoh``, ``--from-zenoh``): a comma-separated list of
``ID`` (exact), ``LO-HI`` (inclusive range) or ``ID/MASK``, hexadecimal; default everything.
The to-zenoh filter is also installed as the bus's acceptance filter, and always checked here.

Payload layout (little endian), one put carries a batch of frames::

    header  u8 version (1) | u8 reserved (0) | u16 count | u32 origin | u32 seq
    frame   f64 timestamp | u32 arbitration_id | u8 flags | u8 len | len bytes data

``origin`` is the segment's id (CRC-32 of its name), ``seq`` counts the puts of one origin
(modulo 2**32), so a receiver counts gaps (missed puts) and reorders (a seq older than the
newest seen). ``timestamp`` is the frame's receive time on its own bus (the bus's shared
clock, epoch seconds). ``flags``: bit 0 extended id, 1 FD, 2 bit rate switch, 3 error frame,
4 remote frame. ``len`` is the data length in bytes (for a remote frame: its DLC, with no
data bytes). Decoding is strict (``PayloadError``).

Guarantees (stated plainly): puts are zenoh ``Reliability.RELIABLE`` with
``CongestionControl.BLOCK`` by default: on a live link nothing is lost and the frames of one
gateway arrive in order; when zenoh's queue is full the gateway waits (back pressure on the
bus reader), it does not drop. On link loss the frames in flight are lost; the receiving
gateway counts the gap in ``seq``, and the motors' own E2E counters detect the loss,
reorder or repeat of their references. ``--best-effort`` and ``--drop`` trade that for
latency under congestion. A frame for the local bus that the bus refuses, or does not take
within ``SEND_TIMEOUT_S`` (1 s), is counted (``bus_send_failed``) and dropped. Batching is
off by default (one put per frame); ``--batch-us N`` puts up to ``--batch-max`` frames
collected within N microseconds.
``--express`` asks zenoh not to batch the gateway's messages in its transport.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import struct
import sys
import threading
import time
import zlib
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

VERSION = 1
HEADER = struct.Struct("<BBHII")
FRAME = struct.Struct("<dIBB")
F_EXTENDED, F_FD, F_BRS, F_ERROR, F_REMOTE = 1, 2, 4, 8, 16
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
MAX_BATCH = 1024
ID_MASK = 0x1FFFFFFF
ECHO_WINDOW_S = 0.5
STATS_PERIOD_S = 1.0
SEND_TIMEOUT_S = 1.0  # a frame the bus does not take within this is dropped and counted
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

    @staticmethod
    def from_message(msg: can.Message) -> Frame:
        data = b"" if msg.is_remote_frame else bytes(msg.data)
        return Frame(
            msg.timestamp,
            msg.arbitration_id,
            data,
            msg.is_extended_id,
            msg.is_fd,
            msg.bitrate_switch,
            msg.is_error_frame,
            msg.is_remote_frame,
            msg.dlc if msg.is_remote_frame else len(data),
        )

    def to_message(self) -> can.Message:
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            data=None if self.remote else self.data,
            is_extended_id=self.extended,
            is_fd=self.fd,
            bitrate_switch=self.brs,
            is_error_frame=self.error,
            is_remote_frame=self.remote,
            dlc=self.dlc if self.remote else None,
            check=False,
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


# --- identifier filters -------------------------------------------------------------------------
_TERM = re.compile(r"^(0x[0-9a-f]+|[0-9a-f]+)(?:(-|/)(0x[0-9a-f]+|[0-9a-f]+))?$", re.IGNORECASE)


@dataclass(frozen=True)
class IdFilter:
    """Identifiers that pass: (id & mask) == (value & mask) for one of ``masks``; no terms =
    everything passes. Masks cover the 29 identifier bits (standard and extended alike)."""

    masks: tuple[tuple[int, int], ...] = ()

    def __call__(self, arbitration_id: int) -> bool:
        if not self.masks:
            return True
        return any((arbitration_id & m) == v for v, m in self.masks)

    def can_filters(self) -> list[dict[str, int]] | None:
        """As python-can acceptance filters (None: everything)."""
        if not self.masks:
            return None
        return [{"can_id": v, "can_mask": m} for v, m in self.masks]


def _range_blocks(lo: int, hi: int) -> list[tuple[int, int]]:
    """[lo, hi] as aligned power-of-two blocks (value, mask)."""
    out = []
    while lo <= hi:
        size = lo & -lo if lo else 1 << 29
        while size > hi - lo + 1:
            size >>= 1
        out.append((lo, ID_MASK & ~(size - 1)))
        lo += size
    return out


def parse_filter(text: str | None) -> IdFilter:
    """``ID[-ID][/MASK],...`` in hex (``0x080,0x180-0x18F,0x700/0x780``); '' or None: all."""
    if not text:
        return IdFilter()
    masks: list[tuple[int, int]] = []
    for term in text.split(","):
        m = _TERM.match(term.strip())
        if not m:
            raise FilterError(
                f"bad identifier filter {term!r}: write ID, LO-HI or ID/MASK in hex, "
                "e.g. 0x180-0x18F"
            )
        a = int(m.group(1), 16)
        b = int(m.group(3), 16) if m.group(3) else None
        if a > ID_MASK or (b is not None and b > ID_MASK):
            raise FilterError(f"identifier filter {term!r} exceeds 29 bits")
        if m.group(2) == "-":
            assert b is not None
            if b < a:
                raise FilterError(f"identifier range {term!r} is empty (high < low)")
            masks.extend(_range_blocks(a, b))
        elif m.group(2) == "/":
            assert b is not None
            masks.append((a & b, b))
        else:
            masks.append((a, ID_MASK))
    return IdFilter(tuple(masks))


# --- the node -----------------------------------------------------------------------------------
COUNTERS = (
    "to_zenoh_frames",
    "to_zenoh_puts",
    "from_zenoh_frames",
    "from_zenoh_puts",
    "filtered_to_zenoh",
    "filtered_from_zenoh",
    "own_origin",
    "echo_suppressed",
    "bus_send_failed",
    "payload_errors",
    "gaps",
    "missed",
    "reorders",
)


@dataclass
class SeqTracker:
    """Gaps and reorders in one origin's sequence."""

    expected: int | None = None

    def feed(self, seq: int) -> tuple[int, bool]:
        """(puts missed before this one, whether it is older than the newest seen)."""
        if self.expected is None:
            self.expected = (seq + 1) % SEQ_MOD
            return 0, False
        ahead = (seq - self.expected) % SEQ_MOD
        if ahead < SEQ_MOD // 2:
            self.expected = (seq + 1) % SEQ_MOD
            return ahead, False
        return 0, True


@dataclass
class Gateway:
    """Both directions of one segment, pure (no bus, no zenoh, no clock: times are passed)."""

    segment: str
    to_zenoh: IdFilter = field(default_factory=IdFilter)
    from_zenoh: IdFilter = field(default_factory=IdFilter)
    batch_s: float = 0.0
    batch_max: int = 64

    def __post_init__(self) -> None:
        self.origin = segment_id(self.segment)
        self.seq = 0
        self.counts: Counter[str] = Counter({k: 0 for k in COUNTERS})
        self.per_origin: dict[int, SeqTracker] = {}
        self.pending: list[Frame] = []
        self.pending_since = 0.0
        self.injected: deque[tuple[float, tuple[int, bytes]]] = deque()
        self.injected_count: Counter[tuple[int, bytes]] = Counter()
        self.lock = threading.Lock()  # the two directions run on two threads

    # bus -> zenoh
    def take(self, msg: can.Message, now: float) -> bytes | None:
        """One frame from the bus; the payload to put now, if any."""
        if not self.to_zenoh(msg.arbitration_id):
            self.counts["filtered_to_zenoh"] += 1
            return None
        key = (msg.arbitration_id, bytes(msg.data))
        with self.lock:
            self._expire(now)
            if self.injected_count[key] > 0:
                self.injected_count[key] -= 1
                self.counts["echo_suppressed"] += 1
                return None
        if not self.pending:
            self.pending_since = now
        self.pending.append(Frame.from_message(msg))
        if self.batch_s <= 0 or len(self.pending) >= self.batch_max:
            return self.flush()
        return None

    def due(self, now: float) -> bool:
        """A batch is waiting and its time is up."""
        return bool(self.pending) and now - self.pending_since >= self.batch_s

    def deadline(self) -> float | None:
        return self.pending_since + self.batch_s if self.pending else None

    def flush(self) -> bytes | None:
        """The payload of the frames collected so far (None if there are none)."""
        if not self.pending:
            return None
        data = encode(self.origin, self.seq, self.pending)
        self.seq = (self.seq + 1) % SEQ_MOD
        self.counts["to_zenoh_frames"] += len(self.pending)
        self.counts["to_zenoh_puts"] += 1
        self.pending = []
        return data

    # zenoh -> bus
    def receive(self, data: bytes, now: float) -> list[can.Message]:
        """One payload from zenoh: the frames to send to the bus (others counted and dropped)."""
        try:
            batch = decode(data)
        except PayloadError:
            self.counts["payload_errors"] += 1
            return []
        if batch.origin == self.origin:
            self.counts["own_origin"] += 1
            return []
        missed, reordered = self.per_origin.setdefault(batch.origin, SeqTracker()).feed(batch.seq)
        if missed:
            self.counts["gaps"] += 1
            self.counts["missed"] += missed
        if reordered:
            self.counts["reorders"] += 1
        self.counts["from_zenoh_puts"] += 1
        out = []
        for f in batch.frames:
            if not self.from_zenoh(f.arbitration_id):
                self.counts["filtered_from_zenoh"] += 1
                continue
            out.append(f.to_message())
        with self.lock:
            self._expire(now)
            for msg in out:
                key = (msg.arbitration_id, bytes(msg.data))
                self.injected.append((now, key))
                self.injected_count[key] += 1
        return out

    def sent(self, ok: bool) -> None:
        """The bus took (or refused) one frame of ``receive``."""
        self.counts["from_zenoh_frames" if ok else "bus_send_failed"] += 1

    def _expire(self, now: float) -> None:
        while self.injected and self.injected[0][0] < now - ECHO_WINDOW_S:
            _, key = self.injected.popleft()
            if self.injected_count[key] > 0:
                self.injected_count[key] -= 1
            if self.injected_count[key] == 0:
                del self.injected_count[key]

    def statistics(self) -> dict[str, Any]:
        return {"name": f"gateway-{self.segment}", "segment": self.segment,
                "origin": self.origin, **dict(self.counts)}  # fmt: skip


def segment_of(url: str) -> str:
    """A default segment name: the bus URL's channel, made a valid key chunk."""
    channel = url.partition(":")[2].partition("?")[0].rsplit("/", 1)[-1]
    return re.sub(r"[^A-Za-z0-9_.-]", "_", channel) or "bus"


def main(args: argparse.Namespace) -> int:
    """``canflock gateway``: run until SIGINT or SIGTERM."""
    import zenoh

    from canflock.cli.common import UsageError, fail_usage, load_rig_or_default
    from canflock.nodes.runfolder import save_outputs
    from canflock.nodes.shell import open_node_bus, realtime_clock
    from canflock.nodes.zsession import Mode, ZenohSetupError, open_session, rig_key

    try:
        segment = args.segment or segment_of(args.bus)
        if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", segment):
            raise UsageError(f"--segment {segment!r}: letters, digits, _ . - only")
        if not 0 <= args.batch_us <= 1_000_000 or not 1 <= args.batch_max <= MAX_BATCH:
            raise UsageError(f"--batch-us in 0..1e6, --batch-max in 1..{MAX_BATCH}")
        try:
            gw = Gateway(segment, parse_filter(args.to_zenoh), parse_filter(args.from_zenoh),
                         args.batch_us * 1e-6, args.batch_max)  # fmt: skip
        except FilterError as exc:
            raise UsageError(str(exc)) from None
        rig = load_rig_or_default(args.scenario)
        frames_key = rig_key(args.rig, "can", segment, "frames")
        mode: Mode = "peer" if args.listen else "client"
        if not args.connect and not args.listen and not args.zenoh_config:
            args.connect = ["tcp/127.0.0.1:7447"]
        session = open_session(mode, args.connect, args.listen, args.zenoh_config)
    except UsageError as exc:
        return fail_usage(exc)
    except ZenohSetupError as exc:
        return fail_usage(UsageError(str(exc)))
    try:
        bus = open_node_bus(args.bus, f"gateway-{segment}", rig)
        filters = gw.to_zenoh.can_filters()
        if filters is not None and len(filters) <= 64:
            bus.set_filters(filters)  # type: ignore[arg-type]
    except UsageError as exc:
        session.close()
        return fail_usage(exc)
    clock = realtime_clock(bus)
    stopping = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stopping.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    cc, rel = zenoh.CongestionControl, zenoh.Reliability
    pub = session.declare_publisher(
        frames_key,
        congestion_control=cc.DROP if args.drop else cc.BLOCK,
        reliability=rel.BEST_EFFORT if args.best_effort else rel.RELIABLE,
        express=args.express,
        priority=zenoh.Priority.REAL_TIME if args.express else zenoh.Priority.DATA,
    )
    stats_pub = session.declare_publisher(rig_key(args.rig, "gateway", segment, "stats"))
    send_lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        if str(sample.key_expr) == frames_key:
            gw.counts["own_origin"] += 1
            return
        for msg in gw.receive(sample.payload.to_bytes(), clock.now()):
            try:
                with send_lock:
                    bus.send(msg, timeout=SEND_TIMEOUT_S)
                gw.sent(True)
            except (can.CanError, ValueError):
                gw.sent(False)

    sub = session.declare_subscriber(  # its own puts are not delivered back to it
        rig_key(args.rig, "can", "*", "frames"), on_sample, allowed_origin=zenoh.Locality.REMOTE
    )
    token = session.liveliness().declare_token(rig_key(args.rig, "nodes", f"gateway-{segment}"))
    next_stats = time.monotonic() + STATS_PERIOD_S
    put: Callable[[bytes], None] = pub.put
    try:
        while not stopping.is_set():
            wait = min(0.05, max(0.0, next_stats - time.monotonic()))
            deadline = gw.deadline()
            if deadline is not None:
                wait = min(wait, max(0.0, deadline - clock.now()))
            try:
                msg = bus.recv(wait)
            except can.CanError as exc:
                print(f"gateway: lost the bus: {exc}", file=sys.stderr)
                break
            now = clock.now()
            if msg is not None:
                data = gw.take(msg, now)
                if data is not None:
                    put(data)
            if gw.due(now):
                data = gw.flush()
                if data is not None:
                    put(data)
            if time.monotonic() >= next_stats:
                stats_pub.put(json.dumps(gw.statistics()).encode())
                next_stats += STATS_PERIOD_S
        data = gw.flush()
        if data is not None:
            put(data)
    finally:
        sub.undeclare()
        token.undeclare()
        with send_lock:
            bus.shutdown()
        session.close()
    stats = gw.statistics()
    wrote = save_outputs(args.out, f"gateway-{segment}", stats, {})
    print(json.dumps(stats), file=sys.stderr)
    return 0 if wrote else 1
