"""The simulated segment in virtual time: the same ``BusModel``, driven by a stepped clock.

A ``VirtualSegment`` holds the model and the virtual clock; ``segment.connect(name)`` gives a
python-can ``BusABC`` for one node, so node code written against python-can runs unchanged in
lockstep tests and experiments. Nothing blocks and nothing sleeps: ``send`` enqueues at the
current virtual time, ``recv`` returns what has been delivered by then, and the driver moves
time with ``segment.advance_to(t)``.
"""

from __future__ import annotations

import heapq
from typing import Any

import can
from can import BusABC, CanOperationError, Message

from canflock.sim_bus.config import BusConfig
from canflock.sim_bus.model import BusModel, Delivery, Frame


class VirtualSegment:
    """A simulated CAN segment on a virtual clock that starts at ``start_s``."""

    def __init__(self, config: BusConfig | None = None, start_s: float = 0.0) -> None:
        self.config = config or BusConfig()
        self.model = BusModel(self.config, start_s)
        self.now_s = start_s
        self._inbox: dict[int, list[tuple[float, int, Delivery]]] = {}
        self._order = 0

    def connect(self, name: str, receive_own_messages: bool = False) -> VirtualTimeBus:
        """A python-can bus for a new node called ``name``."""
        return VirtualTimeBus(self, name, receive_own_messages)

    def attach(self, name: str, receive_own: bool) -> int:
        index = self.model.add_node(name, receive_own)
        self._inbox[index] = []
        return index

    def detach(self, index: int) -> None:
        self.model.remove_node(index)
        self._inbox.pop(index, None)

    def advance_to(self, t: float) -> None:
        """Let the bus run to virtual time t (never backwards)."""
        if t < self.now_s:
            raise ValueError(f"virtual time cannot go back ({t} < {self.now_s})")
        self.now_s = t
        self._route(self.model.advance(t))

    def _route(self, deliveries: list[Delivery]) -> None:
        for d in deliveries:
            box = self._inbox.get(d.receiver)
            if box is not None:
                self._order += 1
                heapq.heappush(box, (d.deliver_s, self._order, d))

    def next_event_s(self) -> float | None:
        """When the bus next decides something (for drivers that jump from event to event)."""
        return self.model.next_event_s()

    def pop_due(self, index: int) -> Delivery | None:
        """The next delivery to node ``index`` due by now, if any (frames sent since the last
        ``advance_to`` arbitrate at the next one: nothing they carry is due before it)."""
        box = self._inbox.get(index)
        if box and box[0][0] <= self.now_s:
            return heapq.heappop(box)[2]
        return None


class VirtualTimeBus(BusABC):
    """A node on a ``VirtualSegment`` (python-can interface; never blocks)."""

    def __init__(
        self, segment: VirtualSegment, name: str, receive_own_messages: bool = False, **kwargs: Any
    ) -> None:
        super().__init__(channel=name, receive_own_messages=receive_own_messages, **kwargs)
        self.segment = segment
        self.name = name
        self.channel_info = f"virtual-time segment node {name}"
        self.index = segment.attach(name, receive_own_messages)
        self._open = True

    def now(self) -> float:
        """The segment's virtual clock."""
        return self.segment.now_s

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        remote = msg.is_remote_frame
        frame = Frame(
            msg.arbitration_id,
            b"" if remote else bytes(msg.data),
            msg.is_extended_id,
            msg.is_fd,
            msg.is_fd and msg.bitrate_switch,
            remote,
            dlc=msg.dlc if remote else -1,
            error_state_indicator=msg.is_fd and msg.error_state_indicator,
            is_error=msg.is_error_frame,
        )
        if not self.segment.model.enqueue(self.index, frame, self.segment.now_s):
            raise CanOperationError(f"{self.name}: transmit queue full or bus-off")

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Filters act like a controller's acceptance filters: frames that do not match are
        dropped before ``recv`` sees them (so recv(0) never returns early on one)."""
        self._filters = list(filters or [])

    def _matches(self, f: Frame) -> bool:
        if not self._filters:
            return True
        for flt in self._filters:
            mask = flt["can_mask"]
            if (f.arbitration_id & mask) == (flt["can_id"] & mask) and (
                "extended" not in flt or flt["extended"] == f.is_extended
            ):
                return True
        return False

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        while True:
            d = self.segment.pop_due(self.index)
            if d is None:
                return None, True
            if d.frame.is_error or self._matches(d.frame):
                break
        f = d.frame
        msg = Message(
            timestamp=d.deliver_s,
            arbitration_id=f.arbitration_id,
            data=f.data,
            is_extended_id=f.is_extended,
            is_fd=f.is_fd,
            bitrate_switch=f.bitrate_switch,
            error_state_indicator=f.error_state_indicator,
            is_remote_frame=f.is_remote,
            is_error_frame=f.is_error,
            dlc=f.data_length_code,
            is_rx=not d.own,
            channel=self.name,
            check=False,
        )
        return msg, True

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            self.segment.detach(self.index)
