"""The simulated CAN segment as a discrete-event model: arbitration, bit timing and faults.

Pure: no sockets, no clock. Whoever drives it (the real-time broker, or the virtual-time bus
inside the lockstep simulator) calls ``enqueue(node, frame, t)`` when a node hands a frame to
its controller and ``advance(t)`` to let the bus run up to time t; ``advance`` returns the
deliveries it decided, each with the time the receiver gets the frame.

The model:

- every node has a first-in first-out transmit queue, as a SocketCAN socket has (its frames
  leave in the order it sent them, whatever their identifiers);
- at every bus-idle instant the lowest identifier among the queue heads pending at that
  instant wins arbitration (CAN is non-preemptive: a frame that arrives during a transmission
  waits for the next idle instant); a node competes with the head of its queue only, so a
  high-priority frame queued behind a low-priority one of the same node waits for it;
- a node's error frame (SocketCAN's ``CAN_ERR_FLAG``, sent by the node's software) is taken
  at the next bus-idle instant ahead of any arbitration and occupies the bus for an error
  frame's bits; it reaches the nodes whose error mask shares a bit with its error class (its
  identifier), and is counted in ``error_frames`` (and ``error_frames_sent``);
- a node that cannot take CAN FD frames (a classic SocketCAN socket) does not receive them;
- a frame occupies the bus for its length in bits (``timing.frame_bits``, worst-case, exact or
  no stuffing, with the 3-bit intermission) at the nominal bit rate (and the data bit rate for
  CAN FD with bit-rate switch), and reaches every other node at its end, plus a sampled
  delivery delay; a receiver never sees frames out of order;
- faults: per-frame loss (no receiver gets it), error frames (the attempt is destroyed, the
  bus carries an error frame, every node counts it, the sender retransmits: TEC +8 / REC +1,
  success TEC -1 / REC -1, error passive from 128, bus-off past 255 with the queue flushed
  and recovery after 128 x 11 recessive bits), forced bus-off of a node, and interfering or
  babbling traffic from a node outside the rig;
- statistics: bus load as can-utils' canbusload computes it (bits on the wire over bit rate),
  over the whole time since start (``load``) and from the first frame to the last
  (``load_active``), frames, errors, losses, queueing delay (enqueue to start of
  transmission). Queueing delay is the model's own: a frame offered to a saturated bus
  (``load_active`` near 1, offered utilization above 1) waits as long as higher-priority
  frames keep coming, for a whole run if they never stop: fixed-priority arbitration
  starves the lowest identifiers, as ``analysis`` bounds (R = inf where hep(m) >= 1).
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field

from canflock.sim_bus.config import BusConfig, Faults, Interference
from canflock.sim_bus.timing import exact_classic_bits, fd_phase_bits, frame_bits

ERROR_FRAME_BITS = 17  # 6 flag + 8 delimiter + 3 intermission (superposed flags overlap)
BUS_OFF_RECOVERY_BITS = 128 * 11
ACTIVE, PASSIVE, BUS_OFF = "error_active", "error_passive", "bus_off"
ERR_MASK = 0x1FFFFFFF  # every error class: a node that takes all error frames


@dataclass
class Frame:
    """A frame handed to a node's CAN controller."""

    arbitration_id: int
    data: bytes
    is_extended: bool = False
    is_fd: bool = False
    bitrate_switch: bool = False
    is_remote: bool = False
    sender: int = -1
    enqueued_s: float = 0.0
    seq: int = 0
    attempts: int = 0
    #: the DLC (python-can's ``Message.dlc``): -1 is len(data); a remote frame's own (0..8)
    dlc: int = -1
    error_state_indicator: bool = False
    is_error: bool = False  # an error frame: the identifier is its error class

    @property
    def data_length_code(self) -> int:
        """The DLC field: the requested length of a remote frame, else the data's length."""
        return len(self.data) if self.dlc < 0 else self.dlc


@dataclass(frozen=True)
class Delivery:
    """A frame reaching a node: at ``deliver_s``; it was on the wire from start_s to end_s.
    ``own`` is the sender's own echo (receive_own_messages)."""

    frame: Frame
    receiver: int
    deliver_s: float
    start_s: float
    end_s: float
    own: bool = False


@dataclass(slots=True)
class Transmission:
    """A frame that completed on the wire from start_s to end_s, and who got it when:
    ``receivers`` holds (node index, delivery time, own echo) triples (empty if lost)."""

    frame: Frame
    start_s: float
    end_s: float
    lost: bool
    receivers: list[tuple[int, float, bool]]

    def deliveries(self) -> list[Delivery]:
        """The same as one Delivery per receiver."""
        return [
            Delivery(self.frame, r, when, self.start_s, self.end_s, own)
            for r, when, own in self.receivers
        ]


@dataclass
class NodeStats:
    """Counters of one node."""

    tx_frames: int = 0
    rx_frames: int = 0
    tx_errors: int = 0
    tx_overflow: int = 0
    flushed_bus_off: int = 0
    bus_off_count: int = 0
    tx_error_frames: int = 0  # error frames the node sent (not counted in tx_frames)


@dataclass
class Node:
    """A CAN controller on the segment."""

    name: str
    index: int
    receive_own: bool = False
    queue: deque[Frame] = field(default_factory=deque)  # first in, first out
    fd: bool = True  # takes CAN FD frames
    err_mask: int = ERR_MASK  # error classes it receives (0: no error frames)
    tec: int = 0
    rec: int = 0
    bus_off_until: float | None = None
    last_deliver_s: float = -math.inf
    stats: NodeStats = field(default_factory=NodeStats)
    external: bool = False  # interference source, not a client
    next_s: float = math.inf  # interference sources: time of the next frame

    @property
    def state(self) -> str:
        """error_active, error_passive or bus_off (ISO 11898-1 fault confinement)."""
        if self.bus_off_until is not None:
            return BUS_OFF
        return PASSIVE if self.tec >= 128 or self.rec >= 128 else ACTIVE


@dataclass
class BusStats:
    """Counters of the segment; ``load`` is busy bits over elapsed bit times."""

    frames: int = 0
    bits: int = 0
    busy_s: float = 0.0
    error_frames: int = 0  # on the wire: destroyed attempts (faults) and nodes' own
    error_frames_sent: int = 0  # of those, sent by a node (not counted in frames)
    lost_frames: int = 0
    max_queueing_s: float = 0.0
    sum_queueing_s: float = 0.0
    first_start_s: float | None = None  # the first frame's start on the wire
    last_end_s: float | None = None  # the last frame's end
    queueing_samples: list[float] = field(default_factory=list)


class BusModel:
    """The segment. Times are seconds on the driver's clock (real or virtual)."""

    QUEUEING_SAMPLES = 100_000  # kept for percentiles (a reservoir beyond that)

    def __init__(self, config: BusConfig, start_s: float = 0.0) -> None:
        self.config = config
        self.start_s = start_s
        self.now_s = start_s
        self.bus_free_s = start_s
        self.nodes: dict[int, Node] = {}
        self.stats = BusStats()
        self._next_index = 0
        self._seq = 0
        self._rng = random.Random(config.faults.seed)
        self._bus_off_count = 0  # nodes in bus-off now
        self._durations: dict[tuple[int, bool, bool, bool, bool], tuple[float, int]] = {}
        self._interference: list[tuple[float, Node, Interference]] = []
        self._pending_bus_off = sorted(config.faults.bus_off, key=lambda b: b.at_s)
        self.set_faults(config.faults)

    # --- configuration -----------------------------------------------------------------------
    def set_faults(self, faults: Faults) -> None:
        """Replace the fault model (interference sources restart now)."""
        self.faults = faults
        for node in [n for n in self.nodes.values() if n.external]:
            self.remove_node(node.index)
        self._interference = []
        for spec in faults.interference:
            node = self._new_node(spec.name, external=True)
            period = spec.period_s or self.frame_time(spec.arbitration_id, bytes(spec.dlc)) / (
                spec.share or 1.0
            )
            self._interference.append((period, node, spec))
            node.next_s = max(self.now_s, self.start_s + spec.start_s)

    # --- nodes -------------------------------------------------------------------------------
    def _new_node(self, name: str, receive_own: bool = False, external: bool = False) -> Node:
        node = Node(name=name, index=self._next_index, receive_own=receive_own, external=external)
        self._next_index += 1
        self.nodes[node.index] = node
        return node

    def add_node(
        self, name: str, receive_own: bool = False, fd: bool = True, err_mask: int = ERR_MASK
    ) -> int:
        """Attach a node; returns its index. fd: it takes CAN FD frames; err_mask: the error
        classes of the error frames it receives (0: none)."""
        node = self._new_node(name, receive_own)
        node.fd, node.err_mask = fd, err_mask
        return node.index

    def remove_node(self, index: int) -> None:
        """Detach a node; its pending frames are discarded."""
        node = self.nodes.pop(index, None)
        if node is not None and node.bus_off_until is not None:
            self._bus_off_count -= 1

    def node_by_name(self, name: str) -> Node | None:
        """The first node with that name."""
        return next((n for n in self.nodes.values() if n.name == name), None)

    # --- timing ------------------------------------------------------------------------------
    def frame_bits_of(self, frame: Frame) -> tuple[int, int]:
        """(nominal-rate bits, data-rate bits) of a frame, intermission included."""
        n = len(frame.data)
        if frame.is_error:
            return ERROR_FRAME_BITS, 0
        if frame.is_fd:
            if frame.bitrate_switch:
                return fd_phase_bits(
                    n,
                    extended=frame.is_extended,
                    stuffing="none" if self.config.stuffing == "none" else "worst",
                )
            return frame_bits(
                n,
                extended=frame.is_extended,
                fd=True,
                stuffing="none" if self.config.stuffing == "none" else "worst",
            ), 0
        if self.config.stuffing == "exact":
            return exact_classic_bits(
                frame.arbitration_id, frame.data, extended=frame.is_extended
            ), 0
        data_len = 0 if frame.is_remote else n
        return frame_bits(data_len, extended=frame.is_extended, stuffing=self.config.stuffing), 0

    def frame_time(self, arbitration_id: int, data: bytes, **flags: bool) -> float:
        """Seconds on the wire of a frame (intermission included)."""
        nominal, fast = self.frame_bits_of(Frame(arbitration_id, data, **flags))
        return nominal / self.config.bitrate + fast / self.config.data_bitrate

    def _duration(self, frame: Frame) -> tuple[float, int]:
        """(seconds, bits) on the wire; memoized unless stuffing depends on the content."""
        key = (
            -1 if frame.is_error else len(frame.data),
            frame.is_extended,
            frame.is_fd,
            frame.bitrate_switch,
            frame.is_remote,
        )
        hit = self._durations.get(key)
        if hit is not None:
            return hit
        nominal, fast = self.frame_bits_of(frame)
        value = (nominal / self.config.bitrate + fast / self.config.data_bitrate, nominal + fast)
        if self.config.stuffing != "exact" or frame.is_error:
            self._durations[key] = value
        return value

    # --- frames in -----------------------------------------------------------------------------
    def enqueue(self, index: int, frame: Frame, t: float) -> bool:
        """Hand a frame to node ``index`` at time t. False (and counted) if its transmit queue is
        full or it is bus-off."""
        node = self.nodes.get(index)
        if node is None:
            return False
        if node.state == BUS_OFF:
            node.stats.flushed_bus_off += 1
            return False
        if len(node.queue) >= self.config.tx_queue:
            node.stats.tx_overflow += 1
            return False
        self._seq += 1
        frame.sender, frame.enqueued_s, frame.seq = index, max(t, self.now_s), self._seq
        node.queue.append(frame)
        return True

    # --- the bus -------------------------------------------------------------------------------
    def _feed_interference(self, until: float) -> None:
        for period, node, spec in self._interference:
            stop = math.inf if spec.stop_s is None else self.start_s + spec.stop_s
            nxt = node.next_s
            # the source offers at most two frames at a time; later ones wait (never dropped)
            while nxt <= until and nxt < stop and len(node.queue) < 2:
                self._seq += 1
                f = Frame(
                    spec.arbitration_id,
                    bytes(spec.dlc),
                    sender=node.index,
                    enqueued_s=nxt,
                    seq=self._seq,
                )
                node.queue.append(f)
                nxt += period
            node.next_s = nxt if nxt < stop else math.inf

    def _apply_bus_off_events(self, until: float) -> None:
        while self._pending_bus_off and self.start_s + self._pending_bus_off[0].at_s <= until:
            ev = self._pending_bus_off.pop(0)
            node = self.node_by_name(ev.node)
            if node is not None:
                at = self.start_s + ev.at_s
                recover = (
                    at + ev.recover_after_s
                    if ev.recover_after_s is not None
                    else at + BUS_OFF_RECOVERY_BITS / self.config.bitrate
                )
                self._go_bus_off(node, at, recover)

    def force_bus_off(self, name: str, recover_after_s: float | None = None) -> bool:
        """Put a node into bus-off now (fault injection); False if there is no such node."""
        node = self.node_by_name(name)
        if node is None:
            return False
        recover = (
            self.now_s + recover_after_s
            if recover_after_s is not None
            else self.now_s + BUS_OFF_RECOVERY_BITS / self.config.bitrate
        )
        self._go_bus_off(node, self.now_s, recover)
        return True

    def _go_bus_off(self, node: Node, at: float, recover: float) -> None:
        if node.bus_off_until is None:
            self._bus_off_count += 1
        node.stats.bus_off_count += 1
        node.stats.flushed_bus_off += len(node.queue)
        node.queue.clear()
        node.bus_off_until = recover

    @property
    def _any_bus_off(self) -> bool:
        return self._bus_off_count > 0

    def _recover(self, until: float) -> None:
        for node in self.nodes.values():
            if node.bus_off_until is not None and node.bus_off_until <= until:
                node.bus_off_until = None
                node.tec = node.rec = 0
                self._bus_off_count -= 1

    def next_event_s(self) -> float | None:
        """When the model next has something to decide (None: nothing until a new frame)."""
        times = [self._arbitration_instant()]
        times += [n.bus_off_until for n in self.nodes.values() if n.bus_off_until is not None]
        times += [node.next_s for _, node, _ in self._interference]
        if self._pending_bus_off:
            times.append(self.start_s + self._pending_bus_off[0].at_s)
        real = [t for t in times if t is not None]
        return min(real) if real else None

    def _arbitration_instant(self) -> float | None:
        first = math.inf
        for n in self.nodes.values():
            q = n.queue
            if q and q[0].enqueued_s < first:
                first = q[0].enqueued_s
        if first == math.inf:
            return None
        return first if first > self.bus_free_s else self.bus_free_s

    def _timed_events(self, until: float) -> None:
        """Interference frames, scheduled bus-off and recoveries due by ``until``."""
        if self._interference:
            self._feed_interference(until)
        if self._pending_bus_off:
            self._apply_bus_off_events(until)
        if self._any_bus_off:
            self._recover(until)

    def advance(self, t: float) -> list[Delivery]:
        """Run the bus up to time t; one Delivery per receiver of every frame decided."""
        return [d for tr in self.advance_frames(t) for d in tr.deliveries()]

    def advance_frames(self, t: float) -> list[Transmission]:
        """Run the bus up to time t; the frames decided on the way, in wire order."""
        out: list[Transmission] = []
        while True:
            instant = self._arbitration_instant()
            self._timed_events(t if instant is None else min(instant, t))
            instant = self._arbitration_instant()
            if instant is None or instant > t:
                break
            tr = self._transmit(instant)
            if tr is not None:
                out.append(tr)
        self._timed_events(t)
        self.now_s = max(self.now_s, t)
        return out

    def _transmit(self, instant: float) -> Transmission | None:
        """Arbitrate at ``instant`` and put the winner on the wire (None: destroyed by an error)."""
        winner: Node | None = None
        best: tuple[int, int] | None = None
        for n in self.nodes.values():
            if n.queue:
                f = n.queue[0]
                key = (-1 if f.is_error else f.arbitration_id, f.seq)  # an error frame first
                if f.enqueued_s <= instant and (best is None or key < best):
                    best, winner = key, n
        assert winner is not None
        frame = winner.queue[0]
        duration, bits = self._duration(frame)
        if frame.is_error:
            return self._send_error_frame(winner, frame, instant, duration, bits)
        frame.attempts += 1
        faults = self.faults
        if (
            faults.error_rate > 0
            and (not faults.error_ids or frame.arbitration_id in faults.error_ids)
            and self._rng.random() < faults.error_rate
        ):
            self._error_frame(winner, instant, duration)
            return None
        winner.queue.popleft()
        end = instant + duration
        self.bus_free_s = end
        st = self.stats
        if st.first_start_s is None:
            st.first_start_s = instant
        st.last_end_s = end
        st.frames += 1
        st.bits += bits
        st.busy_s += duration
        q = instant - frame.enqueued_s
        st.sum_queueing_s += q
        st.max_queueing_s = max(st.max_queueing_s, q)
        if len(st.queueing_samples) < self.QUEUEING_SAMPLES:
            st.queueing_samples.append(q)
        else:
            k = self._rng.randrange(st.frames)
            if k < self.QUEUEING_SAMPLES:
                st.queueing_samples[k] = q
        winner.tec = max(0, winner.tec - 1)
        winner.stats.tx_frames += 1
        lost = faults.loss > 0 and self._rng.random() < faults.loss
        if lost:
            st.lost_frames += 1
        receivers: list[tuple[int, float, bool]] = []
        delay = faults.delay if faults.delay.kind != "none" else None
        fd = frame.is_fd
        for node in self.nodes.values():
            if node.external or node.bus_off_until is not None or (fd and not node.fd):
                continue
            own = node is winner
            if own:
                if not node.receive_own:
                    continue
                when = end
            else:
                if lost:
                    continue
                if node.rec:
                    node.rec -= 1
                when = end if delay is None else end + delay.sample(self._rng)
                when = max(when, node.last_deliver_s)
                node.last_deliver_s = when
            node.stats.rx_frames += 1
            receivers.append((node.index, when, own))
        return Transmission(frame, instant, end, lost, receivers)

    def _send_error_frame(
        self, winner: Node, frame: Frame, instant: float, duration: float, bits: int
    ) -> Transmission:
        """A node's own error frame: on the wire for its bits, to every node whose error mask
        shares a bit with its class (the sender too, if it receives its own messages); no
        loss, no fault confinement (the node's software sent it, the bus had no error)."""
        winner.queue.popleft()
        end = instant + duration
        self.bus_free_s = end
        st = self.stats
        st.bits += bits
        st.busy_s += duration
        st.error_frames += 1
        st.error_frames_sent += 1
        winner.stats.tx_error_frames += 1
        error_class = frame.arbitration_id & ERR_MASK
        receivers: list[tuple[int, float, bool]] = []
        delay = self.faults.delay if self.faults.delay.kind != "none" else None
        for node in self.nodes.values():
            if node.external or node.bus_off_until is not None or not node.err_mask & error_class:
                continue
            own = node is winner
            if own and not node.receive_own:
                continue
            when = end if own or delay is None else end + delay.sample(self._rng)
            if not own:
                when = max(when, node.last_deliver_s)
                node.last_deliver_s = when
            node.stats.rx_frames += 1
            receivers.append((node.index, when, own))
        return Transmission(frame, instant, end, False, receivers)

    def _error_frame(self, winner: Node, instant: float, duration: float) -> None:
        """The attempt is destroyed after a random part of the frame; an error frame follows."""
        busy = self._rng.random() * duration + ERROR_FRAME_BITS / self.config.bitrate
        self.bus_free_s = instant + busy
        self.stats.busy_s += busy
        self.stats.bits += round(busy * self.config.bitrate)
        self.stats.error_frames += 1
        winner.stats.tx_errors += 1
        winner.tec += 8
        for node in self.nodes.values():
            if node is not winner and node.state != BUS_OFF and not node.external:
                node.rec = min(node.rec + 1, 255)
        if winner.tec > 255:
            self._go_bus_off(
                winner,
                self.bus_free_s,
                self.bus_free_s + BUS_OFF_RECOVERY_BITS / self.config.bitrate,
            )

    # --- statistics ----------------------------------------------------------------------------
    def load(self, since_s: float | None = None) -> float:
        """Fraction of the time since ``since_s`` (default: start) the bus carried bits."""
        start = self.start_s if since_s is None else since_s
        span = self.now_s - start
        return self.stats.busy_s / span if span > 0 else 0.0

    def load_active(self) -> float | None:
        """Fraction of the time from the first frame's start to the last one's end the bus
        carried bits (None before a frame): ``load`` counts the time before and after the
        traffic too (a rig's start-up and stop), so a saturated run can show ``load`` 0.6 and
        ``load_active`` 1.0, with queueing delays that grow for the whole run."""
        st = self.stats
        if st.first_start_s is None or st.last_end_s is None:
            return None
        span = st.last_end_s - st.first_start_s
        return min(1.0, st.busy_s / span) if span > 0 else None

    def snapshot(self) -> dict[str, object]:
        """Statistics as plain values (JSON-ready)."""
        qs = sorted(self.stats.queueing_samples)

        def pct(p: float) -> float | None:
            return qs[min(len(qs) - 1, int(p * len(qs)))] if qs else None

        return {
            "now_s": self.now_s,
            "elapsed_s": self.now_s - self.start_s,
            "bitrate": self.config.bitrate,
            "load": self.load(),
            "load_active": self.load_active(),
            "frames": self.stats.frames,
            "bits": self.stats.bits,
            "error_frames": self.stats.error_frames,
            "error_frames_sent": self.stats.error_frames_sent,
            "lost_frames": self.stats.lost_frames,
            "queueing_s": {
                "mean": (self.stats.sum_queueing_s / self.stats.frames)
                if self.stats.frames
                else None,
                "p50": pct(0.5),
                "p99": pct(0.99),
                "max": self.stats.max_queueing_s,
            },
            "nodes": {
                f"{n.index}:{n.name}": {
                    "state": n.state,
                    "tec": n.tec,
                    "rec": n.rec,
                    "queued": len(n.queue),
                    **vars(n.stats),
                }
                for n in self.nodes.values()
            },
        }
