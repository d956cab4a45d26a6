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

Payload layout: ``canflock.protocol.gateway``.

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
import logging
import re
import threading
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can

from canflock.nodes.clock import Clock
from canflock.nodes.errors import SetupError, fail
from canflock.nodes.scheduler import LoopStats
from canflock.nodes.shell import Process, ZenohSession, run_node
from canflock.nodes.stop import Stop
from canflock.protocol.gateway import (
    ENCODING,
    ID_MASK,
    MAX_BATCH,
    SEQ_MOD,
    Frame,
    PayloadError,
    decode,
    encode,
    segment_id,
)
from canflock.protocol.sequence import SequenceTracker

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from canflock.nodes.zsession import Mode

ECHO_WINDOW_S = 0.5
STATS_PERIOD_S = 1.0
SEND_TIMEOUT_S = 1.0  # a frame the bus does not take within this is dropped and counted
POLL_S = 0.05  # the loop reads the bus at least this often (stats, batches, the stop)
SEGMENT = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class FilterError(ValueError):
    """An identifier filter that cannot be parsed."""


def frame_of(msg: can.Message) -> Frame:
    """A python-can frame as the gateway carries it."""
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


def message_of(f: Frame) -> can.Message:
    """A carried frame as python-can sends it (its original receive timestamp kept)."""
    return can.Message(
        timestamp=f.timestamp,
        arbitration_id=f.arbitration_id,
        data=None if f.remote else f.data,
        is_extended_id=f.extended,
        is_fd=f.fd,
        bitrate_switch=f.brs,
        is_error_frame=f.error,
        is_remote_frame=f.remote,
        dlc=f.dlc if f.remote else None,
        check=False,
    )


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
    """``ID[-ID][/MASK],...`` in hex (``0x1C0,0x180-0x18F,0x700/0x780``); '' or None: all."""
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
    "wrong_encoding",
    "gaps",
    "missed",
    "reorders",
)
STATS_ENCODING = "application/json"  # the statistics on canflock/<rig>/gateway/<segment>/stats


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
        self.per_origin: dict[int, SequenceTracker] = {}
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
        self.pending.append(frame_of(msg))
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
        verdict, missed = self.per_origin.setdefault(batch.origin, SequenceTracker()).feed(
            batch.seq
        )
        if missed:
            self.counts["gaps"] += 1
            self.counts["missed"] += missed
        if not verdict.accepted:  # the same put again or an older one: out of order
            self.counts["reorders"] += 1
        self.counts["from_zenoh_puts"] += 1
        out = []
        for f in batch.frames:
            if not self.from_zenoh(f.arbitration_id):
                self.counts["filtered_from_zenoh"] += 1
                continue
            out.append(message_of(f))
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


class GatewayNode:
    """One gateway process: the pure ``Gateway`` between its bus and its zenoh session.

    ``step(now, wait)`` is one pass of its loop: a frame from the bus (waiting at most
    ``wait`` s), a batch whose time is up, the statistics when due; the zenoh side arrives on
    zenoh's own thread (``on_sample``). ``run`` loops until stopped or the bus is lost."""

    def __init__(self, gw: Gateway, proc: Process, args: argparse.Namespace) -> None:
        import zenoh

        from canflock.nodes.zsession import rig_key

        self.name = f"gateway-{gw.segment}"
        self.gw, self.bus, self.clock = gw, proc.bus, proc.clock
        self.frames_key = rig_key(args.rig, "can", gw.segment, "frames")
        filters = gw.to_zenoh.can_filters()
        if filters is not None and len(filters) <= 64:
            self.bus.set_filters(filters)  # type: ignore[arg-type]
        session = proc.session
        cc, rel = zenoh.CongestionControl, zenoh.Reliability
        self.pub = session.declare_publisher(
            self.frames_key,
            congestion_control=cc.DROP if args.drop else cc.BLOCK,
            reliability=rel.BEST_EFFORT if args.best_effort else rel.RELIABLE,
            express=args.express,
            priority=zenoh.Priority.REAL_TIME if args.express else zenoh.Priority.DATA,
            encoding=ENCODING,
        )
        self.stats_pub = session.declare_publisher(
            rig_key(args.rig, "gateway", gw.segment, "stats"), encoding=STATS_ENCODING
        )
        self.send_lock = threading.Lock()
        self.sub = session.declare_subscriber(  # its own puts are not delivered back to it
            rig_key(args.rig, "can", "*", "frames"),
            self.on_sample,
            allowed_origin=zenoh.Locality.REMOTE,
        )
        self.next_stats = self.clock.now() + STATS_PERIOD_S
        self.lost_bus = False
        proc.on_close = self.close

    def on_sample(self, sample: Any) -> None:
        """A put from zenoh (zenoh's thread): its frames onto the bus."""
        if str(sample.key_expr) == self.frames_key:
            self.gw.counts["own_origin"] += 1
            return
        if str(sample.encoding) != ENCODING:  # not a batch of ours: rejected unread
            self.gw.counts["wrong_encoding"] += 1
            return
        for msg in self.gw.receive(sample.payload.to_bytes(), self.clock.now()):
            try:
                with self.send_lock:
                    self.bus.send(msg, timeout=SEND_TIMEOUT_S)
                self.gw.sent(True)
            except (can.CanError, ValueError):
                self.gw.sent(False)

    def wait_s(self, now: float) -> float:
        """How long the next bus read may wait: until the statistics or a batch are due."""
        wait = min(POLL_S, max(0.0, self.next_stats - now))
        deadline = self.gw.deadline()
        return wait if deadline is None else min(wait, max(0.0, deadline - now))

    def step(self, now: float, wait: float = 0.0) -> None:
        """One pass: a frame from the bus, a due batch, the statistics."""
        try:
            msg = self.bus.recv(wait)
        except can.CanError as exc:
            log.error("lost the bus: %s", exc)
            self.lost_bus = True
            return
        now = self.clock.now()
        if msg is not None:
            self._put(self.gw.take(msg, now))
        if self.gw.due(now):
            self._put(self.gw.flush())
        if now >= self.next_stats:
            self.stats_pub.put(json.dumps(self.gw.statistics()).encode())
            self.next_stats += STATS_PERIOD_S

    def run(self, clock: Clock, stop: Stop) -> None:
        """Pass after pass until stopped or the bus is lost; then the last batch."""
        while not stop() and not self.lost_bus:
            self.step(clock.now(), self.wait_s(clock.now()))
        self._put(self.gw.flush())

    @staticmethod
    def loop(node: GatewayNode, proc: Process) -> None:
        """The shell's run step: ``run`` on the process's clock and stop."""
        node.run(proc.clock, proc.stop)

    def _put(self, data: bytes | None) -> None:
        if data is not None:
            self.pub.put(data)

    def close(self) -> None:
        """Stop taking puts from zenoh, then close the bus (never during a send)."""
        self.sub.undeclare()
        with self.send_lock:
            self.bus.shutdown()

    def statistics(self, _loop: dict[str, Any] | None) -> dict[str, Any]:
        return self.gw.statistics()

    def arrays(self) -> dict[str, Any]:
        return {}

    def report(self, _loop: LoopStats | None) -> str:
        return json.dumps(self.gw.statistics())


def _gateway(args: argparse.Namespace) -> Gateway:
    """The pure gateway of the options, or SetupError."""
    segment = args.segment or segment_of(args.bus)
    if not SEGMENT.fullmatch(segment):
        raise SetupError(f"--segment {segment!r}: letters, digits, _ . - only")
    if not 0 <= args.batch_us <= 1_000_000 or not 1 <= args.batch_max <= MAX_BATCH:
        raise SetupError(f"--batch-us in 0..1e6, --batch-max in 1..{MAX_BATCH}")
    try:
        to_zenoh, from_zenoh = parse_filter(args.to_zenoh), parse_filter(args.from_zenoh)
    except FilterError as exc:
        raise SetupError(str(exc)) from None
    return Gateway(segment, to_zenoh, from_zenoh, args.batch_us * 1e-6, args.batch_max)


def main(args: argparse.Namespace) -> int:
    """``canflock gateway``: run until SIGINT or SIGTERM."""
    from canflock.nodes.zsession import ZenohSetupError, rig_key
    from canflock.rig.scenario_file import load_rig

    try:
        gw = _gateway(args)
        rig_key(args.rig)
    except (SetupError, ZenohSetupError) as exc:
        return fail(exc)
    connect = args.connect
    if not args.connect and not args.listen and not args.zenoh_config:
        connect = ["tcp/127.0.0.1:7447"]
    mode: Mode = "peer" if args.listen else "client"
    return run_node(
        args,
        f"gateway-{gw.segment}",
        lambda proc: GatewayNode(gw, proc, args),
        GatewayNode.loop,
        rig=lambda: load_rig(args.scenario or "set-a"),
        session=ZenohSession(mode, connect, args.listen, args.zenoh_config),
        bus_url=args.bus,
    )
