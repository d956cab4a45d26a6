"""The supervisor: the rig's own node on the bus, its CANopen NMT master and heartbeat consumer.

``Supervisor`` is the node ``canflock demo`` (``canflock.nodes.demo``) and ``canflock
supervise`` (``canflock.nodes.supervise``) share: it sends the NMT commands (start, stop,
pre-operational) and its heartbeat, consumes every node's heartbeat (the latest NMT state and
its time, boot-ups counted; ``canflock.nodes.supervise`` reports a node silent for longer than
its consumer time) and keeps every emergency, with each node's error state (CiA 301: an EMCY with a
non-zero error register sets it, the error reset 0x0000 clears it). ``join_bus`` puts it on the
bus, trying again while the bus is not there yet.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import can

from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.node import NodeBase
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.protocol.e2e import Accepted
from canflock.protocol.ids import NmtCommand
from canflock.rig.rig import Rig

JOIN_RETRY_S = 0.05  # a bus that is not there yet is tried again this often
JOIN_TIMEOUT_S = 20.0  # the demo's supervisor gives its broker this long to start


#: the newest emergencies a supervisor keeps (it counts them all)
EMCY_KEPT = 1000


class EmcyLog:
    """The emergencies a supervisor saw: the newest ``keep`` of them, and how many in all
    (bounded for any duration). ``since(k)``: those after the first k (the ones still kept)."""

    def __init__(self, keep: int = EMCY_KEPT) -> None:
        self._kept: deque[dict[str, Any]] = deque(maxlen=keep)
        self.total = 0

    def append(self, e: dict[str, Any]) -> None:
        self._kept.append(e)
        self.total += 1

    def since(self, k: int) -> list[dict[str, Any]]:
        new = min(self.total - k, len(self._kept))
        return list(self._kept)[len(self._kept) - new :] if new > 0 else []

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self._kept)

    def __len__(self) -> int:
        """The emergencies seen in all (not only those kept)."""
        return self.total


class Supervisor(NodeBase):
    """The supervisor's own node on the bus: heartbeats, emergencies, commands."""

    def __init__(self, bus: can.BusABC, rig: Rig) -> None:
        super().__init__("supervisor", ids.SUPERVISOR_NODE, bus, rig.network.heartbeat_ms / 1000)
        self.seen: dict[int, tuple[float, int]] = {}  # node -> (time, NMT state) of its beat
        self.boot_ups: dict[int, int] = {}  # node -> boot-up messages seen
        self.in_error: dict[int, bool] = {}  # node -> its last EMCY's error register was set
        self.emergencies = EmcyLog()
        self.writer: can.Listener | None = None

    def errors(self, nodes: Sequence[int]) -> int:
        """How many of ``nodes`` are in error (a motor in its safe stop): their last EMCY."""
        return sum(1 for n in nodes if self.in_error.get(n, False))

    def nmt(self, command: NmtCommand, node: int = ids.NMT_ALL) -> None:
        """Send an NMT command (CiA 301 module control) to ``node`` (0: every node)."""
        self.send(ids.NMT_ID, nmt_data(command, node))

    def listen(self, now: float) -> None:
        for msg, result in self.poll(now):
            if self.writer is not None:
                self.writer.on_message_received(msg)
            if not isinstance(result, Accepted):
                continue
            kind, node = ids.classify(msg.arbitration_id)
            if kind == ids.FrameKind.HEARTBEAT and node is not None:
                state = result.value.nmt_state
                self.seen[node] = (msg.timestamp, state)
                if state == 0:  # boot-up
                    self.boot_ups[node] = self.boot_ups.get(node, 0) + 1
            elif kind == ids.FrameKind.EMCY and node is not None:
                v = result.value
                self.in_error[node] = v.error_register != 0
                self.emergencies.append(
                    {
                        "node": node,
                        "time": msg.timestamp,
                        "code": v.error_code,
                        "register": v.error_register,
                        "reason": v.reason,
                        "detail": v.detail,
                    }
                )


def nmt_data(command: NmtCommand, node: int = ids.NMT_ALL) -> bytes:
    """The NMT frame's two bytes: the command specifier and the node id (0: every node)."""
    return codec().by_id(ids.NMT_ID).encode({"command_specifier": int(command), "node_id": node})


def send_nmt(url: str, command: NmtCommand, node: int = ids.NMT_ALL) -> None:
    """One NMT command on the bus ``url`` (``canflock nmt``: a master's command by hand, as
    ``cansend can0 000#0100`` would); the bus's errors as ``open_bus`` raises them."""
    from canflock.sim_bus.url import open_bus

    data = nmt_data(command, node)
    bus = open_bus(url)
    try:
        bus.send(can.Message(arbitration_id=ids.NMT_ID, data=data, is_extended_id=False))
    finally:
        bus.shutdown()


def join_bus(
    url: str,
    rig: Rig,
    *,
    filtered: bool,
    clock: Clock | None = None,
    timeout_s: float = JOIN_TIMEOUT_S,
    alive: Callable[[], bool] | None = None,
    say: Callable[[str], None] | None = None,
) -> can.BusABC:
    """The supervisor's bus, tried again until ``timeout_s`` (on ``clock``) has passed; the
    last error after it, RuntimeError at once when ``alive()`` (the broker we started) says it
    died. ``filtered``: heartbeats and emergencies only (the broker's log has every frame);
    ``say``: told of each failed try."""
    from canflock.nodes.shell import open_node_bus

    clock = clock or WallClock(spin_s=0.0)
    deadline = clock.now() + timeout_s
    while True:
        try:
            bus = open_node_bus(url, "supervisor", rig)
            break
        except Exception as exc:
            if alive is not None and not alive():
                raise RuntimeError("the simulated bus broker did not start") from None
            if clock.now() >= deadline:
                raise
            if say is not None:
                say(f"no bus {url} yet ({exc}); retrying")
            clock.sleep_until(clock.now() + JOIN_RETRY_S)
    if filtered:  # heartbeats and emergencies only
        filters: list[can.typechecking.CanFilter] = [
            {"can_id": 0x700, "can_mask": 0x780, "extended": False}
        ]
        filters += [
            {"can_id": ids.emcy_id(n), "can_mask": 0x7FF, "extended": False} for n in ids.EMCY_NODES
        ]
        bus.set_filters(filters)
    return bus


def zenoh_alive(session: Any, rig: str, names: Sequence[str]) -> bool:
    """True when every node of ``names`` holds its presence token (no session: True)."""
    if session is None:
        return True
    from canflock.nodes.zsession import rig_key

    try:
        replies = session.liveliness().get(rig_key(rig, "nodes", "*"), timeout=1.0)
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
    except Exception:
        return False
    return all(n in alive for n in names)
