"""Bus URLs of any python-can interface: the grammar, values cast as python-can casts them,
one sentence for every way such a bus fails to open, and real buses of three interfaces that
run here: socketcand (against tests/sim_bus/socketcand.py), serial on pyserial's loop:// and
slcan over a pty with a small slcan device on the other end."""

from __future__ import annotations

import os
import pty
import select
import sys
import threading
import tty
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from canflock.sim_bus.url import (
    BusUnavailableError,
    BusUrl,
    check_interface,
    open_bus,
    parse_url,
)
from tests.sim_bus.socketcand import SocketcandHub
from tests.sim_bus.test_url import no_leaked_buses  # noqa: F401 (an autouse fixture)

try:
    import serial  # noqa: F401 (pyserial: the serial and slcan interfaces)

    HAVE_SERIAL = True
except ImportError:
    HAVE_SERIAL = False
needs_pyserial = pytest.mark.skipif(not HAVE_SERIAL, reason="pyserial is not installed")


# --- the grammar -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("slcan:/dev/ttyACM0", BusUrl("slcan", "/dev/ttyACM0")),
        ("SLCAN:/dev/ttyACM0@115200", BusUrl("slcan", "/dev/ttyACM0@115200")),
        ("serial:loop://", BusUrl("serial", "loop://")),
        ("serial:socket://127.0.0.1:7777", BusUrl("serial", "socket://127.0.0.1:7777")),
        ("vector:0,1?app_name=CANalyzer", BusUrl("vector", "0,1", {"app_name": "CANalyzer"})),
        ("kvaser:0", BusUrl("kvaser", "0")),
        ("pcan:PCAN_USBBUS1?bitrate=1000000", BusUrl("pcan", "PCAN_USBBUS1", {"bitrate": 1000000})),
        (
            "slcan:/dev/ttyACM0?bitrate=500000&tty_baudrate=115200&sleep_after_open=0",
            BusUrl(
                "slcan",
                "/dev/ttyACM0",
                {"bitrate": 500000, "tty_baudrate": 115200, "sleep_after_open": 0},
            ),
        ),
        (
            "socketcand:can0?host=127.0.0.1&port=29536&tcp_tune=True",
            BusUrl("socketcand", "can0", {"host": "127.0.0.1", "port": 29536, "tcp_tune": True}),
        ),
        (
            "udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173?hop_limit=1",
            BusUrl("udp_multicast", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", {"hop_limit": 1}),
        ),
        ("neovi:1?fd=yes&timeout=0.5", BusUrl("neovi", "1", {"fd": True, "timeout": 0.5})),
        ("gs_usb:0?index=-1", BusUrl("gs_usb", "0", {"index": -1})),
        ("serial:/dev/my%20port%3F", BusUrl("serial", "/dev/my port?")),
        ("nosuch:x?config=1", BusUrl("nosuch", "x", {"config": True})),
    ],
)
def test_any_interface_parses_with_its_channel_and_options(text: str, expected: BusUrl) -> None:
    parsed = parse_url(text)
    assert parsed == expected
    assert parse_url(str(parsed)) == parsed
    assert not parsed.checked


def test_values_are_cast_as_python_can_casts_them() -> None:
    options = parse_url("pcan:x?a=12&b=-3&c=0.25&d=true&e=False&f=0x10&g=1e5&h=yes").options
    assert options == {"a": 12, "b": -3, "c": 0.25, "d": True, "e": False}.__or__(
        {"f": "0x10", "g": "1e5", "h": "yes"}
    )
    assert [type(options[k]) for k in "abcde"] == [int, int, float, bool, bool]


@given(
    st.dictionaries(
        st.from_regex(r"[a-z_][a-z0-9_]{0,10}", fullmatch=True).filter(
            lambda k: (
                k not in {"fd", "receive_own_messages", "bitrate", "data_bitrate"}
                and k not in {"config", "config_context", "interface", "channel", "context"}
                and k not in {"ignore_config", "bustype"}
            )
        ),
        st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False),
        max_size=4,
    ),
    st.from_regex(r"[ -~]{1,30}", fullmatch=True).filter(lambda c: not c.startswith("//")),
)
def test_a_passed_through_url_round_trips(options: dict[str, Any], channel: str) -> None:
    url = BusUrl("slcan", channel, options)
    assert parse_url(str(url)) == url


def test_the_segment_is_the_channel_or_the_socket_name() -> None:
    assert parse_url("simbus:rig1").segment == "rig1"
    assert parse_url("simbus:/run/x/b.sock").segment == "b"
    assert parse_url("socketcan:vcan0?fd=1").segment == "vcan0"
    assert parse_url("serial:/dev/my%20port").segment == "/dev/my_port"


# --- the errors ------------------------------------------------------------------------------


def test_an_unknown_interface_names_the_closest() -> None:
    assert check_interface("SocketCAND:can0?host=127.0.0.1&port=1").scheme == "socketcand"
    with pytest.raises(BusUnavailableError, match=r"has no interface 'udp' here: did you mean"):
        check_interface("udp:x")
    with pytest.raises(BusUnavailableError) as info:
        open_bus("slcann:/dev/ttyACM0")
    message = str(info.value)
    assert message.startswith("python-can has no interface 'slcann' here: did you mean slcan")
    assert "\n" not in message and "socketcan" in message
    assert isinstance(info.value.__cause__, NotImplementedError)


def test_a_missing_python_package_names_it() -> None:
    with pytest.raises(BusUnavailableError) as info:
        open_bus("canalystii:0")
    assert str(info.value) == (
        "the python-can interface 'canalystii' cannot be used here (Cannot import module "
        "can.interfaces.canalystii for CAN interface 'canalystii': No module named "
        "'canalystii'): install the Python package canalystii "
        "(pip install 'python-can[canalystii]')"
    )
    assert isinstance(info.value.__cause__, can.CanInterfaceNotImplementedError)


def test_slcan_without_pyserial_says_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    def slcan_modules() -> list[str]:
        return [m for m in sys.modules if m.startswith("can.interfaces.slcan")]

    saved = {m: sys.modules.pop(m) for m in slcan_modules()}
    monkeypatch.setitem(sys.modules, "serial", None)  # as if pyserial were not installed
    try:
        with pytest.raises(BusUnavailableError, match=r"install the Python package pyserial"):
            open_bus("slcan:/dev/ttyACM0?sleep_after_open=0")
    finally:  # python-can's slcan as it was (imported with pyserial), for the other tests
        for m in slcan_modules():
            del sys.modules[m]
        sys.modules.update(saved)


def test_a_missing_vendor_library_or_device_names_the_driver() -> None:
    with pytest.raises(BusUnavailableError) as info:
        open_bus("pcan:PCAN_USBBUS1?bitrate=1000000")
    message = str(info.value)
    assert message.startswith("cannot open pcan:PCAN_USBBUS1?bitrate=1000000 (")
    assert "PCAN-Basic" in message and "device is connected" in message
    assert info.value.__cause__ is not None


def test_a_missing_argument_is_explained() -> None:
    with pytest.raises(BusUnavailableError) as info:
        open_bus("socketcand:can0")  # no host, no port: nothing is connected
    assert "does not take the options of socketcand:can0" in str(info.value)
    assert isinstance(info.value.__cause__, TypeError)


@needs_pyserial
def test_an_absent_serial_device_is_explained(tmp_path: Any) -> None:
    with pytest.raises(BusUnavailableError) as info:
        open_bus(f"slcan:{tmp_path}/ttyNOPE?sleep_after_open=0")
    assert str(info.value).startswith(f"cannot open slcan:{tmp_path}/ttyNOPE?sleep_after_open=0")
    assert "check that the device is connected" in str(info.value)


def test_a_complete_bit_timing_becomes_python_cans_timing(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, Any] = {}

    def bus(**kwargs: Any) -> can.BusABC:
        seen.update(kwargs)
        return can.interface.Bus(interface="virtual", channel=uuid.uuid4().hex)

    monkeypatch.setattr(can, "Bus", bus)
    url = "pcan:x?f_clock=8000000&brp=1&tseg1=5&tseg2=2&sjw=1&nof_samples=1&x=1"
    open_bus(url).shutdown()
    assert isinstance(seen["timing"], can.BitTiming) and seen["timing"].bitrate == 1_000_000
    assert seen["x"] == 1 and "brp" not in seen and seen["ignore_config"] is True


def test_config_1_reads_python_cans_configuration(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')
    channel = f"test-{uuid.uuid4().hex[:12]}"
    with open_bus(f"virtual:{channel}") as bus:  # off by default
        bus.send(can.Message(arbitration_id=1))
        assert bus.recv(timeout=0.05) is None
    with open_bus(f"virtual:{channel}?config=1") as bus:
        bus.send(can.Message(arbitration_id=1))
        assert bus.recv(timeout=1.0) is not None


# --- real buses ------------------------------------------------------------------------------


def test_socketcand_buses_share_a_segment() -> None:
    with (
        SocketcandHub() as hub,
        open_bus(hub.url()) as a,
        open_bus(hub.url()) as b,
        open_bus(hub.url("can1")) as c,
    ):
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\xff", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))
        got = [b.recv(timeout=5.0), b.recv(timeout=5.0)]
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got if m] == [
            (0x123, False, b"\x01\x02\xff"),
            (0x1ABCDE, True, b""),
        ]
        assert c.recv(timeout=0.05) is None  # another bus of the server


@needs_pyserial
def test_serial_loop_gives_back_what_it_sends() -> None:
    with open_bus("serial:loop://?baudrate=115200") as bus:
        sent = can.Message(arbitration_id=0x1F0, data=b"\x10\x20", is_extended_id=True)
        bus.send(sent)
        got = bus.recv(timeout=5.0)
        assert got is not None and got.arbitration_id == 0x1F0 and bytes(got.data) == b"\x10\x20"


class SlcanDevice:
    """An slcan adapter on the master side of a pty: it records the commands, answers each
    with CR (BEL for what it does not know) and puts ``frames`` on the wire to the host."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.commands: list[str] = []
        self.got_frame = threading.Event()
        self.closed = threading.Event()  # a C after a frame: the host shut the bus down
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\r" in buf:
                line, _, buf = buf.partition(b"\r")
                command = line.decode("ascii")
                self.commands.append(command)
                known = command[:1] in ("S", "O", "C", "t", "T", "r", "R")
                os.write(self.master, b"\r" if known else b"\a")
                if command[:1] in ("t", "T"):
                    self.got_frame.set()
                if command == "C" and self.got_frame.is_set():
                    self.closed.set()

    def frame(self, line: str) -> None:
        os.write(self.master, line.encode("ascii") + b"\r")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def slcan_device() -> Iterator[SlcanDevice]:
    device = SlcanDevice()
    yield device
    device.close()


@needs_pyserial
def test_slcan_over_a_pty_sets_the_bitrate_and_exchanges_frames(
    slcan_device: SlcanDevice,
) -> None:
    url = f"slcan:{slcan_device.path}?bitrate=500000&tty_baudrate=115200&sleep_after_open=0"
    with open_bus(url) as bus:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False))
        assert slcan_device.got_frame.wait(5.0)
        slcan_device.frame("T1ABCDEF02AABB")
        got = None
        for _ in range(100):  # CR answers come first; each recv reads one line
            got = bus.recv(timeout=0.1)
            if got is not None:
                break
        assert got is not None
        assert (got.arbitration_id, got.is_extended_id, bytes(got.data)) == (
            0x1ABCDEF0,
            True,
            b"\xaa\xbb",
        )
    assert slcan_device.closed.wait(5.0)
    commands = [c for c in slcan_device.commands if c]  # python-can sends a bare CR too
    assert commands[:3] == ["C", "S6", "O"]  # closed, 500 kbit/s, open
    assert "t1233010203" in commands and commands[-1] == "C"
