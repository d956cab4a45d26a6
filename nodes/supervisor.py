"""The supervisor: the rig's own node on the bus (heartbeats, emergencies, commands).

``Supervisor`` is the node ``canflock demo`` (``canflock.nodes.demo``) and ``canflock
supervise`` (``canflock.nodes.supervise``) share: it sends the start and stop commands and its
heartbeat, and keeps every node's latest heartbeat and every emergency. ``join_bus`` puts it on
the bus, trying again while the bus is not there yet.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import can

from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.node import NodeBase
from canflock.protocol import ids
from canflock.protocol.e2e import Accepted
from canflock.rig.rig import Rig

JOIN_RETRY_S = 0.05  # a bus that is not there yet is tried again this often
JOIN_TIMEOUT_S = 20.0  # the demo's supervisor gives its broker this long to start


class Supervisor(NodeBase):
    """The supervisor's own node on the bus: heartbeats, emergencies, commands."""

    def __init__(self, bus: can.BusABC, rig: Rig) -> None:
        super().__init__("supervisor", ids.SUPERVISOR_NODE, bus, rig.network.heartbeat_ms / 1000)
        self.seen: dict[int, tuple[float, int, int]] = {}  # node -> (time, nmt, status)
        self.emergencies: list[dict[str, Any]] = []
        self.writer: can.Listener | None = None

    def command(self, command: int, target: int = ids.TARGET_ALL) -> None:
        self.send_protected(
            ids.COMMAND_ID,
            {"command": int(command), "target": target, "argument": 0, "argument2": 0},
        )

    def listen(self, now: float) -> None:
        for msg, result in self.poll(now):
            if self.writer is not None:
                self.writer.on_message_received(msg)
            if not isinstance(result, Accepted):
                continue
            kind, node = ids.classify(msg.arbitration_id)
            if kind == ids.FrameKind.HEARTBEAT and node is not None:
                self.seen[node] = (msg.timestamp, result.value.nmt_state, result.value.status)
            elif kind == ids.FrameKind.EMCY and node is not None:
                v = result.value
                self.emergencies.append(
                    {
                        "node": node,
                        "time": msg.timestamp,
                        "code": v.error_code,
                        "reason": v.reason,
                        "detail": v.detail,
                    }
                )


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
