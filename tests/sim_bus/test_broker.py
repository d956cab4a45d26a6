"""The broker as a real process, python-can clients on it, and clients that misbehave."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from canflock.nodes.launch import NodeProcess
from canflock.sim_bus.client import SimBus
from tests.waiting import wait_for

CLI = [sys.executable, "-m", "canflock.cli"]


def join(name: str, **kw: object) -> SimBus:
    return can.Bus(interface="simbus", channel="rig", name=name, **kw)  # type: ignore[return-value]


def test_frames_cross_with_wire_timing_and_the_log_decodes(
    broker: NodeProcess, run_dir: Path
) -> None:
    a, b = join("a", receive_own_messages=True), join("b")
    try:
        for k in range(5):
            a.send(can.Message(arbitration_id=0x100 + k, data=bytes([k] * 8), is_extended_id=False))
        got = [b.recv(2.0) for _ in range(5)]
        assert [m.arbitration_id for m in got if m] == [0x100 + k for k in range(5)]
        gaps = [y.timestamp - x.timestamp for x, y in itertools.pairwise(got)]  # type: ignore[union-attr]
        assert all(g >= 135e-6 - 1e-6 for g in gaps)  # one 8-byte frame per 135 us (float epoch)
        own = a.recv(2.0)
        assert own is not None and not own.is_rx and own.arbitration_id == 0x100
        assert abs(got[0].timestamp - b.now()) < 5.0  # type: ignore[union-attr]
        stats = a.control({"op": "stats"})
        assert stats["bus"]["frames"] == 5
    finally:
        a.shutdown()
        b.shutdown()
    broker.send_signal(signal.SIGTERM)
    assert broker.wait(timeout=60) == 0  # a hang guard
    assert not (run_dir / "run" / "rig.sock").exists()
    logged = list(can.LogReader(run_dir / "bus.log"))
    assert [m.arbitration_id for m in logged] == [0x100 + k for k in range(5)]
    assert logged[2].data == bytes([2] * 8)
    assert json.loads((run_dir / "stats.json").read_text())["bus"]["frames"] == 5


def test_a_garbage_client_is_dropped_and_others_go_on(broker: NodeProcess, run_dir: Path) -> None:
    a, b = join("a"), join("b")
    try:
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        raw.connect(str(run_dir / "run" / "rig.sock"))
        raw.sendall(b"\xff\xff\xff\x7fGARBAGE" * 10)
        wait_for(lambda: a.control({"op": "stats"})["broker"]["clients_dropped_garbage"] == 1)
        raw.close()
        a.send(can.Message(arbitration_id=0x10, data=b"ok", is_extended_id=False))
        m = b.recv(2.0)
        assert m is not None and m.data == b"ok"
    finally:
        a.shutdown()
        b.shutdown()


def test_a_client_killed_mid_stream_is_removed(broker: NodeProcess) -> None:
    code = (
        "import can, time\n"
        "bus = can.Bus(interface='simbus', channel='rig', name='victim')\n"
        "print('up', flush=True)\n"
        "while True:\n"
        "    bus.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))\n"
        "    time.sleep(0.001)\n"
    )
    victim = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=os.environ.copy()
    )
    observer = join("observer")
    try:
        assert victim.stdout is not None and victim.stdout.readline().strip() == "up"
        assert observer.recv(60.0) is not None  # the victim's frames flow
        victim.kill()
        victim.wait(timeout=60)
        wait_for(lambda: observer.control({"op": "stats"})["broker"]["clients_gone"] >= 1)
        names = observer.control({"op": "stats"})["clients"]
        assert "victim" not in names
        observer.send(can.Message(arbitration_id=0x11, data=b"", is_extended_id=False))
        assert observer.control({"op": "ping"})["op"] == "pong"
    finally:
        observer.shutdown()
        if victim.poll() is None:
            victim.kill()


def test_frames_a_client_sent_before_closing_all_go_out(broker: NodeProcess) -> None:
    """As with a SocketCAN socket, a frame accepted by send() is on the bus even when its
    sender closes right after: the broker keeps the leaving node until its queue is empty."""
    observer = join("observer")
    sender = join("sender")
    try:
        sent = [
            can.Message(arbitration_id=0x300 + k, data=bytes([k] * 8), is_extended_id=False)
            for k in range(50)
        ]
        for m in sent:
            sender.send(m)
        sender.shutdown()
        got: list[can.Message] = []
        while len(got) < len(sent) and (m := observer.recv(5.0)) is not None:  # 5 s: a hang guard
            got.append(m)
        assert [m.arbitration_id for m in got] == [m.arbitration_id for m in sent]
    finally:
        observer.shutdown()


def test_faults_and_bus_off_by_control_request(broker: NodeProcess) -> None:
    a, b = join("a"), join("b")
    try:
        assert a.control({"op": "faults", "faults": {"loss": 1.0}})["ok"]
        a.send(can.Message(arbitration_id=0x10, data=b"x", is_extended_id=False))
        assert b.recv(0.3) is None
        assert a.control({"op": "faults", "faults": {"loss": 2.0}})["op"] == "error"
        assert a.control({"op": "faults", "faults": {}})["ok"]
        assert a.control({"op": "bus_off", "node": "a", "recover_after_s": 0.2})["ok"]
        wait_for(lambda: a.state == can.BusState.ERROR)
        wait_for(lambda: a.state == can.BusState.ACTIVE)
    finally:
        a.shutdown()
        b.shutdown()


# python-can's own logger (can.logger.main), stopped by Ctrl-C (SIGINT) as a user stops it. The
# wrapper gives SIGINT Python's default handler first: a test run started in the background of
# a shell without job control inherits SIGINT ignored, and so would the logger (it installs no
# handler of its own); faulthandler says where it is if it ever hangs
LOGGER = (
    "import faulthandler, signal, sys, can.logger\n"
    "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
    "faulthandler.register(signal.SIGUSR1, all_threads=True)\n"
    "sys.argv = ['can.logger', *sys.argv[1:]]\n"
    "can.logger.main()\n"
)


def test_python_can_logger_and_stats_command(broker: NodeProcess, run_dir: Path) -> None:
    out = run_dir / "captured.log"
    logger = subprocess.Popen(
        [sys.executable, "-u", "-c", LOGGER, "-i", "simbus", "-c", "rig", "-f", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    a = join("a")
    try:
        # the logger prints this line just before its receive loop: frames sent after it are
        # logged, whatever the host load
        assert logger.stdout is not None
        started = [logger.stdout.readline() for _ in range(2)]
        assert "Can Logger" in started[-1], (started, logger.stderr.read() if logger.stderr else "")
        wait_for(lambda: len(a.control({"op": "stats"})["clients"]) >= 2)
        for k in range(3):
            a.send(can.Message(arbitration_id=0x300 + k, data=bytes(4), is_extended_id=False))
        time.sleep(0.3)
        done = subprocess.run(
            [*CLI, "bus", "stats", "rig"],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
            env=os.environ.copy(),
        )
        assert done.returncode == 0 and "3 frames" in done.stdout
    finally:
        a.shutdown()
        logger.send_signal(signal.SIGINT)
        try:  # a hang guard, not a timing
            _, err = logger.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            state = Path(f"/proc/{logger.pid}/status").read_text().splitlines()[:3]
            logger.send_signal(signal.SIGUSR1)  # faulthandler: where every thread is
            time.sleep(1.0)
            logger.kill()
            raise AssertionError(
                f"can.logger did not stop: {state} {logger.communicate()}"
            ) from None
    assert [m.arbitration_id for m in can.LogReader(out)] == [0x300, 0x301, 0x302], err


def test_no_broker_gives_one_clear_sentence(run_dir: Path) -> None:
    with pytest.raises(can.CanInitializationError, match="canflock bus serve nobody"):
        can.Bus(interface="simbus", channel="nobody", connect_timeout=0.1)
    done = subprocess.run(
        [*CLI, "bus", "stats", "nobody"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
        env=os.environ.copy(),
    )
    assert done.returncode == 2 and "canflock bus serve nobody" in done.stderr
