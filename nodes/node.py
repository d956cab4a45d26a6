"""What every canflock node process shares: its bus, E2E sender and receiver, its CANopen NMT
state and heartbeat, counters, its sample logs (streamed to the run folder in parts), and the
real-time and lockstep drivers.

Every node is a CANopen NMT slave (CiA 301): its first heartbeat is the boot-up message (one
byte 0x00), then it beats its NMT state (pre-operational until the NMT master starts it);
``nmt_command`` tells it which NMT commands are for it.

A node is an object with ``period_s``, ``origin_s`` (the origin of its tick grid, which moves
to the start command's time when the run starts), ``step(now)`` (one tick at time ``now``)
and ``done``. ``run_realtime`` drives it against a wall clock with the drift-free scheduler;
``run_lockstep`` drives several nodes on a stepped clock and a virtual-time segment, so the
same node code runs in tests and in use.
"""

from __future__ import annotations

import gc
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, Protocol

import can
import numpy as np

from canflock.nodes.clock import Clock, SteppedClock
from canflock.nodes.samples import SampleSink
from canflock.nodes.scheduler import LoopStats, Scheduler
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.protocol.e2e import Accepted, E2EReceiver, E2ESender, Rejected
from canflock.protocol.ids import NmtCommand, NmtState


class SampleLog:
    """Rows of floats appended one by one, kept in chunked numpy storage."""

    def __init__(self, columns: Sequence[str], chunk: int = 16384) -> None:
        self.columns = tuple(columns)
        self._chunk = chunk
        self._blocks: list[np.ndarray] = [np.empty((chunk, len(self.columns)))]
        self._n = 0

    def append(self, *row: float) -> None:
        block = self._blocks[-1]
        k = self._n % self._chunk
        if k == 0 and self._n:
            block = np.empty((self._chunk, len(self.columns)))
            self._blocks.append(block)
        block[k] = row
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        """Forget every row (the first block's memory is kept for the next ones)."""
        del self._blocks[1:]
        self._n = 0

    def array(self) -> np.ndarray:
        """(rows, columns) array of everything appended."""
        if not self._n:
            return np.empty((0, len(self.columns)))
        return np.concatenate(self._blocks)[: self._n]

    def as_dict(self) -> dict[str, np.ndarray]:
        a = self.array()
        return {c: a[:, k] for k, c in enumerate(self.columns)}


class NodeBase:
    """Bus, E2E, heartbeat and counters of a node (see the module docstring)."""

    def __init__(
        self,
        name: str,
        node_id: int,
        bus: can.BusABC,
        heartbeat_s: float,
        max_age_s: float | None = 0.05,
    ) -> None:
        self.name = name
        self.node_id = node_id
        self.bus = bus
        self.codec = codec()
        self.sender = E2ESender(self.codec)
        self.receiver = E2EReceiver(self.codec, max_age_s=max_age_s)
        self.heartbeat_s = heartbeat_s
        self._next_heartbeat = -math.inf
        self.booted = False  # the boot-up message went out (the first heartbeat)
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self.ignored_nmt = 0  # NMT commands for this node it does not act on
        self.error_register = 0  # CiA 301 object 0x1001: what the last EMCY said
        self.sent = 0
        self.send_failures = 0
        self.received = 0
        self.bus_errors = 0  # receive errors: the bus went away or sent garbage
        self.done = False
        self._messages: dict[int, can.Message] = {}
        self._handlers: dict[int, Callable[[can.Message, float], object]] = {}
        self.sample_sink: SampleSink | None = None

    # --- samples -----------------------------------------------------------------------------
    def sample_logs(self) -> Mapping[str, SampleLog]:
        """The node's sample tables by key prefix ("sample" -> its log); none by default."""
        return {}

    def sample_constants(self) -> dict[str, np.ndarray]:
        """What every part of the node's samples carries besides its rows (``t0``)."""
        return {}

    def arrays(self) -> dict[str, np.ndarray]:
        """The rows held (everything, or since the last part) and the constants, by key."""
        out = {
            f"{prefix}_{column}": values
            for prefix, log in self.sample_logs().items()
            for column, values in log.as_dict().items()
        }
        out.update(self.sample_constants())
        return out

    def stream_samples(self, sink: SampleSink) -> None:
        """From now on the node's rows go to ``sink`` in parts (``canflock.nodes.samples``)."""
        self.sample_sink = sink

    def cut_samples(self, final: bool = False) -> None:
        """Hand the rows held to the sink as one part when a table holds a part's worth (or,
        ``final``, whatever is left; an empty final part only when it would be the first)."""
        sink = self.sample_sink
        logs = self.sample_logs()
        if sink is None or not logs:
            return
        held = max(len(log) for log in logs.values())
        if (held < sink.rows and not final) or (final and not held and sink.parts):
            return
        sink.submit(self.arrays())
        for log in logs.values():
            log.clear()

    # --- sending ---------------------------------------------------------------------------
    def send(self, frame_id: int, data: bytes) -> bool:
        """Put a frame on the bus; a failure is counted, never raised."""
        msg = self._messages.get(frame_id)
        if msg is None:  # one Message per identifier, reused (the bus copies what it sends)
            m = self.codec.by_id(frame_id)
            msg = can.Message(
                arbitration_id=frame_id,
                is_extended_id=False,
                is_fd=m.is_fd,
                bitrate_switch=m.is_fd,
                check=False,
            )
            self._messages[frame_id] = msg
        msg.data = data  # type: ignore[assignment]
        msg.dlc = len(data)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.send_failures += 1
            return False
        self.sent += 1
        return True

    def send_protected(self, frame_id: int, values: Mapping[str, float]) -> bool:
        """E2E-protected frame (counter and CRC added) of payload values by signal name."""
        return self.send(frame_id, self.sender.frame(frame_id, values))

    def heartbeat(self, now: float, nmt: int | None = None) -> None:
        """Send the heartbeat when it is due: the boot-up message the first time, then the NMT
        state (``nmt``, default the node's own)."""
        if now >= self._next_heartbeat:
            state = int(self.nmt_state if nmt is None else nmt)
            if not self.booted:
                state, self.booted = int(NmtState.BOOT_UP), True
            hb = ids.heartbeat_id(self.node_id)
            self.send(hb, self.codec.by_id(hb).encode({"nmt_state": state}))
            self._next_heartbeat = now + self.heartbeat_s

    def beat_now(self, now: float) -> None:
        """Send the heartbeat at once (an NMT state change), then on its period again."""
        self._next_heartbeat = -math.inf
        self.heartbeat(now)

    def nmt_command(self, value: Any) -> NmtCommand | None:
        """The NMT command of a decoded NMT frame if it is for this node (its id or 0, every
        node) and one CiA 301 defines; None otherwise (an unknown one is counted)."""
        if value.node_id not in (ids.NMT_ALL, self.node_id):
            return None
        try:
            return NmtCommand(value.command_specifier)
        except ValueError:
            self.ignored_nmt += 1
            return None

    def handle_nmt(self, value: Any, at: float, now: float) -> NmtCommand | None:
        """CiA 301 NMT module control of a decoded NMT frame received at ``at``: start makes
        the node operational (the first start also starts the run: ``start(at)``); stop ends
        the run (a last heartbeat says stopped); pre-operational stops the PDOs until the next
        start; a reset sends the boot-up message again and waits pre-operational. A state
        change is beaten at once, but for the start: its heartbeat goes with the node's first
        tick after it (as the virtual network engine models the rig's traffic)."""
        command = self.nmt_command(value)
        if command is None:
            return None
        if command == NmtCommand.START:
            self.start(at)
            self.nmt_state = NmtState.OPERATIONAL
            self._next_heartbeat = -math.inf
            return command
        if command == NmtCommand.STOP:
            self.nmt_state = NmtState.STOPPED
            self.done = True
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt_state = NmtState.PRE_OPERATIONAL
        else:  # reset node / reset communication
            self.nmt_state, self.booted = NmtState.PRE_OPERATIONAL, False
        self.beat_now(now)
        return command

    def start(self, at: float) -> None:
        """What the node does on the first NMT start (at: the frame's time); nothing here."""

    def emcy(self, code: int, reason: int, detail: int = 0) -> None:
        """Send an emergency frame (CiA 301): the error code, the error register (bit 0 generic
        error with any error, bit 4 communication error with a 0x81xx/0x82xx code; 0 with the
        error reset 0x0000) and canflock's reason and detail in the manufacturer bytes."""
        code = int(code)
        if code == 0:
            self.error_register = 0
        else:
            self.error_register = 0x01 | (0x10 if code & 0xFF00 in (0x8100, 0x8200) else 0)
        eid = ids.emcy_id(self.node_id)
        values = {
            "error_code": code,
            "error_register": self.error_register,
            "reason": int(reason),
            "detail": int(detail) & 0xFFFFFFFF,
        }
        self.send(eid, self.codec.by_id(eid).encode(values))

    # --- receiving ---------------------------------------------------------------------------
    def handle(self, frame_id: int, handler: Callable[[can.Message, float], object]) -> None:
        """Frames of ``frame_id`` go to ``handler(msg, now)`` in ``poll`` (an SDO server's
        requests), not through the E2E receiver: they are not the DBC's."""
        self._handlers[frame_id] = handler

    def poll(self, now: float) -> Iterator[tuple[can.Message, Accepted | Rejected]]:
        """Every frame waiting on the bus, checked by the E2E receiver (those of an id given
        to ``handle`` are handed to its handler instead)."""
        handlers = self._handlers
        while True:
            try:
                msg = self.bus.recv(0.0)
            except can.CanError:
                self.bus_errors += 1
                return
            if msg is None:
                return
            self.received += 1
            handler = handlers.get(msg.arbitration_id) if handlers else None
            if handler is not None and not msg.is_extended_id:
                handler(msg, now)
                continue
            yield msg, self.receiver.feed_message(msg, now)

    def counters(self) -> dict[str, Any]:
        """Frame counters for the node's statistics."""
        return {
            "sent": self.sent,
            "send_failures": self.send_failures,
            "received": self.received,
            "bus_errors": self.bus_errors,
            "accepted": self.receiver.accepted,
            "lost": self.receiver.lost,
            "rejected": {r.value: n for r, n in self.receiver.rejections.items() if n},
            "ignored_nmt": self.ignored_nmt,
        }


class Node(Protocol):
    """What the drivers need of a node."""

    name: str
    period_s: float
    origin_s: float
    done: bool

    def step(self, now: float) -> None: ...


def run_realtime(node: Node, clock: Clock, stop: Callable[[], bool]) -> LoopStats:
    """Tick ``node`` on its grid until it is done or ``stop()``; returns the loop statistics.

    The grid follows the node: when its origin moves (the start command), the scheduler is
    rebuilt on the new grid, keeping the statistics.
    """
    sched = Scheduler(clock, node.period_s, start_s=node.origin_s)
    stats = sched.stats
    origin = node.origin_s
    gc.collect()
    gc.freeze()  # what exists now is never scanned again; the loop creates no cycles
    gc.disable()  # so no collection pause lands in a tick
    try:
        while not node.done and not stop():
            tick = sched.wait()
            node.step(tick.deadline)
            sched.tick_done()
            if node.origin_s != origin:
                origin = node.origin_s
                sched = Scheduler(clock, node.period_s, start_s=origin, stats=stats)
    finally:
        gc.enable()
    return stats


class Lockstep:
    """Steps nodes at each of their deadlines in time order on a stepped clock (tests and
    virtual-time experiments); ``advance_bus(t)`` moves a virtual-time segment along."""

    def __init__(
        self,
        nodes: Iterable[Node],
        clock: SteppedClock,
        advance_bus: Callable[[float], None] | None = None,
    ) -> None:
        self.nodes = list(nodes)
        self.clock = clock
        self.advance_bus = advance_bus
        self._k = {id(n): 0 for n in self.nodes}
        self._origin = {id(n): n.origin_s for n in self.nodes}
        for n in self.nodes:  # first deadline at or after the clock
            self._regrid(n, clock.now() - 1e-12)

    def _deadline(self, n: Node) -> float:
        return self._origin[id(n)] + self._k[id(n)] * n.period_s

    def _regrid(self, n: Node, after: float) -> None:
        self._origin[id(n)] = n.origin_s
        k = max(0, math.ceil((after - n.origin_s) / n.period_s - 1e-9))
        while n.origin_s + k * n.period_s <= after:
            k += 1
        self._k[id(n)] = k

    def run_until(self, until: float) -> None:
        """Step every live node at each deadline up to ``until``; the clock ends at until."""
        while True:
            live = [n for n in self.nodes if not n.done]
            if not live:
                break
            nxt = min(live, key=self._deadline)
            t = self._deadline(nxt)
            if t < self.clock.now():  # missed deadlines (a node that was idle): skip them
                self._regrid(nxt, self.clock.now() - 1e-12)
                continue
            if t > until:
                break
            if t > self.clock.now():
                self.clock.sleep_until(t)
            if self.advance_bus is not None:
                self.advance_bus(t)
            nxt.step(t)
            self._k[id(nxt)] += 1
            if nxt.origin_s != self._origin[id(nxt)]:  # a new grid from now on
                self._regrid(nxt, t)
        if until > self.clock.now():
            self.clock.sleep_until(until)
        if self.advance_bus is not None:
            self.advance_bus(self.clock.now())
