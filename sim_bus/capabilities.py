"""What a bus offers beyond python-can's ``BusABC``, as declared interfaces (typing Protocols).

A node gets a ``can.BusABC`` from ``canflock.sim_bus.url.open_bus``; some buses can do more,
and a node asks for it by type, never by probing attributes:

=================  ==================================  =====================================
capability          members                             offered by
=================  ==================================  =====================================
``SharedClock``     ``now()``: the segment's clock, s   ``SimBus`` (epoch seconds, the same
                                                        in every process of the machine),
                                                        ``VirtualTimeBus`` (virtual time)
``MonotonicClock``  ``offset``: now() - monotonic(), s  ``SimBus``
``BrokerControl``   ``control(request, timeout)``       ``SimBus`` (stats, faults, bus_off,
                                                        ping; see ``canflock.sim_bus.broker``)
``ErrorCounters``   ``tec``, ``rec``                    ``SimBus`` (the node's transmit and
                                                        receive error counters)
=================  ==================================  =====================================

SocketCAN and python-can's ``virtual`` bus offer none of them: their frames carry the kernel's
(or the host's) epoch timestamps, which ``bus_time`` falls back to.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import can


@runtime_checkable
class SharedClock(Protocol):
    """A segment with one clock for all its nodes; frames are stamped on it."""

    def now(self) -> float:
        """The segment's clock, s (epoch seconds on a real-time segment)."""
        ...


@runtime_checkable
class MonotonicClock(Protocol):
    """A shared clock that is ``time.monotonic() + offset`` in this process."""

    offset: float


@runtime_checkable
class BrokerControl(Protocol):
    """A segment run by a broker that takes requests (``{"op": "stats"}``, ``"faults"``,
    ``"bus_off"``, ``"ping"``) and answers each with a JSON object."""

    def control(self, request: dict[str, Any], timeout: float = 2.0) -> dict[str, Any]:
        """The broker's answer to ``request``; ``can.CanOperationError`` when it does not answer
        within ``timeout`` s."""
        ...


@runtime_checkable
class ErrorCounters(Protocol):
    """A node's CAN fault-confinement counters (ISO 11898-1: TEC and REC)."""

    tec: int
    rec: int


def bus_time(bus: can.BusABC, fallback: float | None = None) -> float:
    """The bus's shared clock now: the segment's own on a ``SharedClock``, else ``fallback``
    (the caller's time, e.g. a lockstep tick) or the epoch wall clock (as SocketCAN stamps)."""
    if isinstance(bus, SharedClock):
        return float(bus.now())
    return time.time() if fallback is None else fallback


def monotonic_offset(bus: can.BusABC) -> float:
    """``bus_time(bus) - time.monotonic()``: the segment's offset on a ``MonotonicClock``,
    else the epoch's (SocketCAN's receive timestamps are epoch seconds)."""
    if isinstance(bus, MonotonicClock) and isinstance(bus.offset, float):
        return bus.offset
    return time.time() - time.monotonic()


def receive_errors(bus: can.BusABC) -> int:
    """The node's receive error counter (REC) where the bus has one, else 0."""
    return int(bus.rec) if isinstance(bus, ErrorCounters) else 0
