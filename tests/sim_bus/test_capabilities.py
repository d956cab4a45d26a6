"""What a bus offers beyond BusABC is declared (sim_bus.capabilities), and each bus declares
what it has: the simulated segment all four, the virtual-time segment its clock, python-can's
own buses none."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from canflock.sim_bus.broker import Broker
from canflock.sim_bus.capabilities import (
    BrokerControl,
    ErrorCounters,
    MonotonicClock,
    SharedClock,
    bus_time,
    monotonic_offset,
    receive_errors,
)
from canflock.sim_bus.client import SimBus
from canflock.sim_bus.config import BusConfig
from canflock.sim_bus.virtual_time import VirtualSegment


@pytest.fixture
def segment(tmp_path: Path) -> Iterator[Path]:
    path = tmp_path / "seg.sock"
    broker = Broker(path, BusConfig())
    stop = threading.Event()
    thread = threading.Thread(target=broker.serve, args=(stop.is_set, 0.01), daemon=True)
    thread.start()
    yield path
    stop.set()
    thread.join(10)
    broker.close()


def test_the_simulated_segment_offers_every_capability(segment: Path) -> None:
    bus = SimBus(channel=str(segment), name="probe")
    try:
        for cap in (SharedClock, MonotonicClock, BrokerControl, ErrorCounters):
            assert isinstance(bus, cap), cap.__name__
        assert abs(bus_time(bus) - (time.monotonic() + bus.offset)) < 1.0
        assert monotonic_offset(bus) == bus.offset
        assert isinstance(bus, BrokerControl) and bus.control({"op": "stats"})["op"] == "stats"
        assert receive_errors(bus) == 0
    finally:
        bus.shutdown()


def test_virtual_time_offers_its_clock_only() -> None:
    seg = VirtualSegment(start_s=12.5)
    bus = seg.connect("probe")
    try:
        assert isinstance(bus, SharedClock)
        assert not isinstance(bus, BrokerControl | ErrorCounters | MonotonicClock)
        assert bus_time(bus, fallback=99.0) == 12.5  # its clock, not the fallback
    finally:
        bus.shutdown()


def test_python_cans_own_bus_offers_none() -> None:
    bus = can.Bus(interface="virtual", channel="capabilities-test")
    try:
        for cap in (SharedClock, MonotonicClock, BrokerControl, ErrorCounters):
            assert not isinstance(bus, cap), cap.__name__
        assert bus_time(bus, fallback=3.0) == 3.0
        assert abs(bus_time(bus) - time.time()) < 1.0  # epoch seconds, as SocketCAN stamps
        assert abs(monotonic_offset(bus) - (time.time() - time.monotonic())) < 1.0
        assert receive_errors(bus) == 0
    finally:
        bus.shutdown()
