"""The same bus model on a stepped clock, through python-can: nothing blocks, all is exact."""

from __future__ import annotations

import can
import pytest

from canflock.sim_bus.config import BusConfig, Faults
from canflock.sim_bus.timing import frame_bits
from canflock.sim_bus.virtual_time import VirtualSegment

T8 = frame_bits(8) / 1_000_000


def msg(ident: int) -> can.Message:
    return can.Message(arbitration_id=ident, data=bytes(8), is_extended_id=False)


def test_frames_arrive_when_the_clock_reaches_the_end_of_the_wire() -> None:
    seg = VirtualSegment()
    a, b = seg.connect("a"), seg.connect("b")
    a.send(msg(0x200))
    a.send(msg(0x100))
    assert b.recv(0) is None  # nothing happened yet: time has not moved
    seg.advance_to(T8 / 2)
    assert b.recv(0) is None  # first frame still on the wire
    seg.advance_to(T8)
    first = b.recv(0)  # a node's queue is first in, first out, as a SocketCAN socket's
    assert (
        first is not None and first.arbitration_id == 0x200 and first.timestamp == pytest.approx(T8)
    )
    seg.advance_to(10 * T8)
    second = b.recv(0)
    assert second is not None and second.arbitration_id == 0x100
    assert second.timestamp == pytest.approx(2 * T8)
    assert b.recv(0) is None
    a.shutdown()
    b.shutdown()


def test_same_seed_same_deliveries() -> None:
    def run(seed: int) -> list[float]:
        seg = VirtualSegment(BusConfig(faults=Faults(error_rate=0.2, loss=0.1, seed=seed)))
        a, b = seg.connect("a"), seg.connect("b")
        stamps = []
        for k in range(200):
            seg.advance_to(k * 1e-3)
            a.send(msg(0x180))
            while (m := b.recv(0)) is not None:
                stamps.append(m.timestamp)
        return stamps

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_a_closed_bus_refuses_and_leaves_the_segment() -> None:
    seg = VirtualSegment()
    a, b = seg.connect("a"), seg.connect("b")
    b.shutdown()
    a.send(msg(0x10))
    seg.advance_to(1.0)
    with pytest.raises(can.CanOperationError):
        b.send(msg(0x10))
    assert len(seg.model.nodes) == 1
    a.shutdown()


def test_time_never_goes_back() -> None:
    seg = VirtualSegment()
    seg.advance_to(1.0)
    with pytest.raises(ValueError, match="cannot go back"):
        seg.advance_to(0.5)
