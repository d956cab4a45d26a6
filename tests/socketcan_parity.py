"""What python-can users see of SocketCAN, as checks over a bus factory: the same body runs on
the simulated segment (tests/sim_bus/test_parity.py, default suite) and on python-can's own
socketcan interface over vcan0 (tests/vcan/test_socketcan_parity.py, in the VM), so simbus
is held to what the kernel does, not to what we think it does.

Each check gets a ``Segment``: ``open(**kwargs)`` joins a new node (python-can keyword
arguments: fd, receive_own_messages, can_filters, ignore_rx_error_frames), and ``interface``
and ``channel`` name it for python-can's command-line tools. Every wait is a hang guard
(``RECV_S``), never a timing.
"""

from __future__ import annotations

import errno
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

RECV_S = 10.0  # a hang guard: the VM runs Python about 16x slower
CAN_ERR_BUSOFF = 0x40  # linux/can/error.h: an error class


@dataclass(frozen=True)
class Segment:
    """A bus python-can opens: ``open(**kwargs)`` joins a node."""

    interface: str
    channel: str
    open: Callable[..., can.BusABC]


@contextmanager
def nodes(segment: Segment, *kwargs: dict[str, Any]) -> Iterator[list[can.BusABC]]:
    """One node per keyword dict, all shut down at the end."""
    with ExitStack() as stack:
        buses = []
        for kw in kwargs:
            bus = segment.open(**kw)
            stack.callback(bus.shutdown)
            buses.append(bus)
        yield buses


def received(bus: can.BusABC, n: int) -> list[can.Message]:
    """The next n frames (fewer if the hang guard runs out)."""
    out = []
    while len(out) < n and (m := bus.recv(RECV_S)) is not None:
        out.append(m)
    return out


def std(ident: int, data: bytes = b"", **kw: Any) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False, **kw)


def check_remote_frame_keeps_its_dlc(segment: Segment) -> None:
    """A remote frame arrives with its DLC (and no data: python-can's Message drops a remote
    frame's), at a receiver and as its sender's own echo."""
    with nodes(segment, {"receive_own_messages": True}, {}) as (tx, rx):
        tx.send(std(0x123, is_remote_frame=True, dlc=4))
        tx.send(std(0x124, is_remote_frame=True, dlc=0))
        for got in (received(rx, 2), received(tx, 2)):
            assert [(m.arbitration_id, m.is_remote_frame, m.dlc) for m in got] == [
                (0x123, True, 4),
                (0x124, True, 0),
            ]
            assert [bytes(m.data) for m in got] == [b"", b""]
        assert not got[0].is_rx  # the echo


def check_error_frames_reach_who_asked(segment: Segment) -> None:
    """An error frame reaches every node that takes error frames (python-can's default),
    whatever its acceptance filters, but not one opened with ignore_rx_error_frames; an
    error frame of class 0 matches no error mask and reaches nobody."""
    only_0x10 = [{"can_id": 0x10, "can_mask": 0x7FF, "extended": False}]
    with nodes(segment, {}, {"can_filters": only_0x10}, {"ignore_rx_error_frames": True}) as (
        tx,
        filtered,
        quiet,
    ):
        payload = bytes([0, 0, 0, 0, 0, 0, 7, 9])
        tx.send(std(0, bytes(8), is_error_frame=True))
        tx.send(std(CAN_ERR_BUSOFF, payload, is_error_frame=True))
        tx.send(std(0x20, b"\x02"))
        tx.send(std(0x10, b"\x01"))
        got = received(filtered, 2)
        assert [(m.arbitration_id, m.is_error_frame) for m in got] == [
            (CAN_ERR_BUSOFF, True),
            (0x10, False),
        ]
        assert bytes(got[0].data) == payload and got[0].dlc == 8
        assert [(m.arbitration_id, m.is_error_frame) for m in received(quiet, 2)] == [
            (0x20, False),
            (0x10, False),
        ]


def check_error_state_indicator_arrives(segment: Segment) -> None:
    """ESI and BRS of a CAN FD frame arrive set; a classic frame carries neither."""
    with nodes(segment, {"fd": True}, {"fd": True}) as (tx, rx):
        tx.send(std(0x40, bytes(12), is_fd=True, bitrate_switch=True, error_state_indicator=True))
        tx.send(std(0x41, bytes(12), is_fd=True))
        tx.send(std(0x42, bytes(8), error_state_indicator=True, bitrate_switch=True))
        got = received(rx, 3)
        assert [(m.is_fd, m.bitrate_switch, m.error_state_indicator) for m in got] == [
            (True, True, True),
            (True, False, False),
            (False, False, False),
        ]


def check_a_classic_node_takes_no_can_fd(segment: Segment) -> None:
    """A node opened with fd=False gets no CAN FD frames, and sending one is refused with
    the kernel's EINVAL (python-can: CanOperationError)."""
    with nodes(segment, {"fd": True}, {"fd": False}) as (fd_node, classic):
        fd_node.send(std(0x30, bytes(16), is_fd=True))
        fd_node.send(std(0x31, b"\x01"))
        got = received(classic, 1)
        assert [(m.arbitration_id, m.is_fd) for m in got] == [(0x31, False)]
        with pytest.raises(can.CanOperationError) as refused:
            classic.send(std(0x32, bytes(12), is_fd=True))
        assert refused.value.error_code == errno.EINVAL
        classic.send(std(0x33, b"\x03"))  # the node goes on
        assert [m.arbitration_id for m in received(fd_node, 1)] == [0x33]


def check_a_sender_keeps_its_order(segment: Segment) -> None:
    """A node's frames leave in the order it sent them, whatever their identifiers."""
    ids = [0x300, 0x100, 0x200, 0x050, 0x7FF, 0x001]
    with nodes(segment, {}, {}) as (tx, rx):
        for k, ident in enumerate(ids):
            tx.send(std(ident, bytes([k])))
        assert [m.arbitration_id for m in received(rx, len(ids))] == ids


def check_frames_sent_before_shutdown_go_out(segment: Segment) -> None:
    """Frames a node sent just before its shutdown all arrive, in its order."""
    ids = [0x700 - 0x10 * k for k in range(40)]
    with nodes(segment, {}) as (rx,):
        tx = segment.open()
        for k, ident in enumerate(ids):
            tx.send(std(ident, bytes([k % 256] * 8)), timeout=RECV_S)
        tx.shutdown()
        got = received(rx, len(ids))
        assert [m.arbitration_id for m in got] == ids
        assert [m.data[0] for m in got] == [k % 256 for k in range(len(ids))]


def check_python_can_player_replays_a_log(segment: Segment, tmp_path: Path) -> None:
    """``python -m can.player`` sends every frame of a log, in its order, and exits."""
    frames = [std(0x100 + (7 * k) % 13, bytes([k]), timestamp=1.0 + k * 1e-3) for k in range(13)]
    log = tmp_path / "replay.log"
    with can.Logger(log) as writer:
        for m in frames:
            writer.on_message_received(m)
    with nodes(segment, {}) as (rx,):
        done = subprocess.run(
            [sys.executable, "-m", "can.player", "-i", segment.interface, "-c", segment.channel,
             str(log)],
            capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        got = received(rx, len(frames))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in frames
    ]


def check_detect_available_configs_lists_the_bus(segment: Segment) -> None:
    """python-can's detection lists the running bus."""
    found = can.detect_available_configs(interfaces=[segment.interface])
    assert {"interface": segment.interface, "channel": segment.channel} in found


CHECKS = [
    check_remote_frame_keeps_its_dlc,
    check_error_frames_reach_who_asked,
    check_error_state_indicator_arrives,
    check_a_classic_node_takes_no_can_fd,
    check_a_sender_keeps_its_order,
    check_frames_sent_before_shutdown_go_out,
    check_detect_available_configs_lists_the_bus,
]
