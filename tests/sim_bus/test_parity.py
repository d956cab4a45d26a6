"""simbus behaves as SocketCAN where python-can users notice: the checks of
tests/socketcan_parity.py on a simulated segment (the VM runs the same ones on vcan0, in
tests/vcan/test_socketcan_parity.py), and what only the simulated segment has (its rates, its
statistics, its bus log)."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from canflock.sim_bus import wire
from canflock.sim_bus.broker import Broker
from canflock.sim_bus.client import BitrateMismatchError, SimBus
from canflock.sim_bus.config import BusConfig
from canflock.sim_bus.url import open_bus
from tests import socketcan_parity as parity
from tests.sim_bus.brokers import ThreadBroker


@pytest.fixture
def logged() -> list[can.Message]:
    return []


@pytest.fixture
def segment(
    run_dir: Path, logged: list[can.Message]
) -> Iterator[tuple[ThreadBroker, parity.Segment]]:
    """A segment "rig" in the run directory, its broker in a thread logging to ``logged``."""
    tb = ThreadBroker(run_dir / "run" / "rig.sock", on_frame=logged.append)

    def join(**kw: Any) -> can.BusABC:
        return can.Bus(interface="simbus", channel="rig", **kw)

    yield tb, parity.Segment("simbus", "rig", join)
    assert tb.alive(), tb.errors
    tb.close()


@pytest.mark.parametrize("check", parity.CHECKS, ids=lambda c: c.__name__.removeprefix("check_"))
def test_simbus_as_socketcan(
    segment: tuple[ThreadBroker, parity.Segment], check: Callable[[parity.Segment], None]
) -> None:
    check(segment[1])


def test_python_can_player_on_simbus(
    segment: tuple[ThreadBroker, parity.Segment], tmp_path: Path
) -> None:
    parity.check_python_can_player_replays_a_log(segment[1], tmp_path)


# --- only on the simulated segment ------------------------------------------------------------


def test_a_bitrate_other_than_the_segments_is_refused_naming_both(
    segment: tuple[ThreadBroker, parity.Segment],
) -> None:
    _, seg = segment
    with seg.open(bitrate=1_000_000, data_bitrate=2_000_000) as same:  # the segment's: joins
        assert isinstance(same, SimBus) and same.bitrate == 1_000_000
    with pytest.raises(
        BitrateMismatchError, match="rig runs at 1000000 bit/s; this node asked for 500000"
    ):
        seg.open(bitrate=500_000)
    with pytest.raises(BitrateMismatchError, match="5000000"):
        seg.open(fd=True, data_bitrate=5_000_000)
    with pytest.raises(can.CanInitializationError, match="asked for 500000") as url:
        open_bus("simbus:rig?bitrate=500000")
    assert isinstance(url.value.__cause__, BitrateMismatchError)
    open_bus("simbus:rig?bitrate=1000000").shutdown()


def test_error_frames_are_logged_and_counted(
    segment: tuple[ThreadBroker, parity.Segment], logged: list[can.Message]
) -> None:
    _, seg = segment
    with seg.open() as tx, seg.open() as rx:
        tx.send(parity.std(parity.CAN_ERR_BUSOFF, bytes(8), is_error_frame=True))
        tx.send(parity.std(0x10, b"\x01"))
        assert len(parity.received(rx, 2)) == 2
        stats = rx.control({"op": "stats"})["bus"]  # type: ignore[attr-defined]
    assert [(m.arbitration_id, m.is_error_frame) for m in logged] == [
        (parity.CAN_ERR_BUSOFF, True),
        (0x10, False),
    ]
    assert (stats["frames"], stats["error_frames"], stats["error_frames_sent"]) == (1, 1, 1)
    assert [n["tx_error_frames"] for n in stats["nodes"].values()] == [1, 0]


def test_a_client_closing_with_unread_input_loses_none_of_its_frames(tmp_path: Path) -> None:
    """The broker's send to a client that closed with input it never read fails (ECONNRESET)
    before the broker reads what the client sent last: those frames still go out."""
    t = [0.0]
    broker = Broker(tmp_path / "b.sock", BusConfig(), clock=lambda: t[0])
    socks = []
    try:
        for name in ("closing", "chatter"):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(broker.path))
            s.sendall(wire.hello(name, False, False))
            socks.append(s)
        closing, chatter = socks
        for _ in range(3):
            broker.step(0.0)  # accepted, welcomed (the closing client never reads its welcome)
        chatter.sendall(wire.tx(0x700, bytes(8), 0))
        broker.step(0.0)
        closing.sendall(b"".join(wire.tx(0x100 + k, bytes(8), 0) for k in range(5)))
        closing.close()
        t[0] = 1.0  # the chatter's frame is decided: output for the closed client, sent first
        for _ in range(3):
            broker.step(0.0)
        t[0] = 2.0
        broker.step(0.0)
        assert broker.model.stats.frames == 6
    finally:
        for s in socks:
            s.close()
        broker.close()
