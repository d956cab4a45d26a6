"""Bus URLs: parsing, socket paths, and open_bus on virtual, socketcan and simbus."""

from __future__ import annotations

import errno
import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from canflock.sim_bus import url as url_module
from canflock.sim_bus.url import (
    BusUnavailableError,
    BusUrl,
    BusUrlError,
    open_bus,
    parse_url,
    simbus_run_dir,
    simbus_socket_path,
)
from canflock.sim_bus.vcan import socketcan_available

NAMES = st.from_regex(r"[A-Za-z0-9_.-]{1,64}", fullmatch=True)
IFNAMES = st.from_regex(r"[A-Za-z0-9_.-]{1,15}", fullmatch=True).filter(
    lambda s: s not in {".", ".."}
)


@pytest.fixture(autouse=True)
def no_leaked_buses(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[can.BusABC]]:
    """Fail a test that leaves a bus open (every bus here is made through ``can.Bus``)."""
    opened: list[can.BusABC] = []
    real_bus = can.Bus

    def tracking_bus(*args: Any, **kwargs: Any) -> can.BusABC:
        bus = real_bus(*args, **kwargs)
        opened.append(bus)
        return bus

    monkeypatch.setattr(can, "Bus", tracking_bus)
    yield opened
    leaked = [bus for bus in opened if not bus._is_shutdown]
    for bus in leaked:
        bus.shutdown()
    if leaked:
        pytest.fail(f"the test left {len(leaked)} bus(es) open: {leaked}")


@pytest.fixture
def run_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("CANFLOCK_RUN_DIR", str(tmp_path))
    return tmp_path


# --- parse_url ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("socketcan:vcan0", BusUrl("socketcan", "vcan0")),
        ("SocketCAN:can1", BusUrl("socketcan", "can1")),
        ("virtual:test", BusUrl("virtual", "test")),
        ("simbus:rig1", BusUrl("simbus", "rig1")),
        (
            "simbus:/run/user/1000/canflock/rig1.sock",
            BusUrl("simbus", "/run/user/1000/canflock/rig1.sock"),
        ),
        ("simbus:/tmp/my%20dir/x.sock", BusUrl("simbus", "/tmp/my dir/x.sock")),
        (
            "socketcan:vcan0?receive_own_messages=1&fd=1&bitrate=500000",
            BusUrl(
                "socketcan", "vcan0", {"receive_own_messages": True, "fd": True, "bitrate": 500000}
            ),
        ),
        (
            "simbus:rig1?name=motor1&connect_timeout=0.5&fd=no",
            BusUrl("simbus", "rig1", {"name": "motor1", "connect_timeout": 0.5, "fd": False}),
        ),
        (
            "virtual:a?rx_queue_size=10&preserve_timestamps=TRUE",
            BusUrl("virtual", "a", {"rx_queue_size": 10, "preserve_timestamps": True}),
        ),
    ],
)
def test_parse_good_urls(text: str, expected: BusUrl) -> None:
    assert parse_url(text) == expected


@pytest.mark.parametrize(
    ("value", "expected"),
    [("1", True), ("0", False), ("true", True), ("False", False), ("yes", True), ("NO", False)],
)
def test_bool_options(value: str, expected: bool) -> None:
    options = parse_url(f"socketcan:vcan0?fd={value}").options
    assert options == {"fd": expected}
    assert type(options["fd"]) is bool


def test_int_and_float_options_are_typed() -> None:
    options = parse_url("simbus:rig1?bitrate=500000&data_bitrate=2000000&send_timeout=2").options
    assert options == {"bitrate": 500000, "data_bitrate": 2000000, "send_timeout": 2.0}
    assert type(options["bitrate"]) is int
    assert type(options["send_timeout"]) is float


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "vcan0",
            "bus URL 'vcan0' has no interface: use <interface>:<channel>[?key=value&...], "
            "e.g. socketcan:vcan0",
        ),
        ("", "bus URL '' has no interface"),
        ("1can:x", "invalid interface name '1can'"),
        ("pe-can:x", "invalid interface name 'pe-can'"),
        ("slcan:/dev/ttyACM0?bit-rate=1", "invalid option name 'bit-rate'"),
        ("slcan:/dev/ttyACM0?interface=pcan", "option 'interface' in"),
        ("pcan:PCAN_USBBUS1?channel=x", "is part of the URL itself"),
        ("slcan:/dev/ttyACM0?bitrate=fast", "is not a positive integer"),
        ("slcan:/dev/ttyACM0?fd=maybe", "is not a boolean"),
        ("slcan:/dev/ttyACM0?x=1&x=2", "option 'x' appears twice"),
        ("slcan:/dev/tty%0A", "holds control characters"),
        ("serial://dev/ttyS0", "write the channel right after the colon"),
        ("socketcan:", "bus URL 'socketcan:' has no channel: write socketcan:vcan0"),
        ("simbus:?fd=1", "has no channel: write simbus:rig1"),
        ("socketcan://vcan0", "write the channel right after the colon"),
        ("socketcan:vcan0#x", "'#' fragment"),
        (
            "socketcan:averyveryverylongname",
            "invalid network interface name 'averyveryverylongname'",
        ),
        ("socketcan:a/b", "invalid network interface name 'a/b'"),
        ("socketcan:..", "invalid network interface name '..'"),
        ("virtual:a b", "invalid virtual bus name 'a b'"),
        ("simbus:../etc", "invalid simulated bus name '../etc'"),
        ("simbus:rel/x.sock", "or an absolute path to its socket"),
        ("simbus:/" + "d" * 120 + "/x.sock", "more than the 107 a Unix socket allows"),
        (
            "socketcan:vcan0?fd=maybe",
            "option fd='maybe' in 'socketcan:vcan0?fd=maybe' is not a boolean: use 1/0, true/false or yes/no",
        ),
        ("socketcan:vcan0?bitrate=fast", "is not a positive integer: write e.g. bitrate=500000"),
        ("socketcan:vcan0?bitrate=0", "is not a positive integer"),
        ("socketcan:vcan0?bitrate=-5", "is not a positive integer"),
        ("simbus:rig1?connect_timeout=-1", "is not a number >= 0"),
        ("simbus:rig1?connect_timeout=nan", "is not a number >= 0"),
        (
            "socketcan:vcan0?speed=1",
            "unknown option 'speed' for socketcan in 'socketcan:vcan0?speed=1': the options are bitrate,",
        ),
        ("socketcan:vcan0?name=x", "unknown option 'name' for socketcan"),
        (
            "socketcan:vcan0?fd",
            "option 'fd' in 'socketcan:vcan0?fd' has no value: write fd=<value>",
        ),
        ("socketcan:vcan0?fd=", "has no value"),
        ("socketcan:vcan0?fd=1&fd=0", "option 'fd' appears twice"),
    ],
)
def test_bad_urls_say_what_is_wrong_and_what_to_do(text: str, message: str) -> None:
    with pytest.raises(BusUrlError) as info:
        parse_url(text)
    assert isinstance(info.value, ValueError)
    assert message in str(info.value)
    assert "\n" not in str(info.value)
    assert ": " in str(info.value)  # what is wrong: what to do


@given(NAMES)
def test_any_valid_name_parses_and_round_trips(name: str) -> None:
    for scheme in ("virtual", "simbus"):
        parsed = parse_url(f"{scheme}:{name}")
        assert parsed == BusUrl(scheme, name)
        assert parse_url(str(parsed)) == parsed


@given(IFNAMES)
def test_any_valid_ifname_parses(name: str) -> None:
    assert parse_url(f"socketcan:{name}").channel == name


@given(
    NAMES,
    st.fixed_dictionaries(
        {},
        optional={
            "fd": st.booleans(),
            "receive_own_messages": st.booleans(),
            "bitrate": st.integers(1, 10**9),
            "name": st.text(min_size=1, max_size=20),
            "connect_timeout": st.floats(0, 100, allow_nan=False),
        },
    ),
)
def test_canonical_form_round_trips(name: str, options: dict[str, Any]) -> None:
    parsed = BusUrl("simbus", name, options)
    assert parse_url(str(parsed)) == parsed
    assert hash(parse_url(str(parsed))) == hash(parsed)


@given(st.text(max_size=40))
def test_any_text_is_a_url_or_a_bus_url_error(text: str) -> None:
    try:
        parse_url(text)
    except BusUrlError as exc:
        assert "\n" not in str(exc)


@given(st.text(max_size=70).filter(lambda s: not s.startswith("/")))
def test_names_outside_the_pattern_are_refused(name: str) -> None:
    if url_module.NAME_RE.fullmatch(name):
        return
    with pytest.raises(BusUrlError, match="invalid simulated bus name"):
        simbus_socket_path(name)


# --- simbus_socket_path --------------------------------------------------------------------


def test_socket_path_from_canflock_run_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CANFLOCK_RUN_DIR", str(tmp_path / "run"))
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert simbus_socket_path("rig1") == tmp_path / "run" / "rig1.sock"


def test_socket_path_from_xdg_runtime_dir(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CANFLOCK_RUN_DIR", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert simbus_socket_path("rig1") == Path("/run/user/1000/canflock/rig1.sock")


def test_socket_path_fallback_is_per_user_tmp(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CANFLOCK_RUN_DIR", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    assert simbus_socket_path("rig1") == Path(f"/tmp/canflock-{os.getuid()}/rig1.sock")
    assert simbus_run_dir() == Path(f"/tmp/canflock-{os.getuid()}")


def test_empty_env_vars_count_as_unset() -> None:
    env = {"CANFLOCK_RUN_DIR": "", "XDG_RUNTIME_DIR": "/x"}
    assert simbus_socket_path("a", environ=env) == Path("/x/canflock/a.sock")


def test_absolute_path_is_used_as_is(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CANFLOCK_RUN_DIR", "/elsewhere")
    assert simbus_socket_path("/srv/bus/rig.sock") == Path("/srv/bus/rig.sock")


def test_too_long_socket_path_names_the_fix() -> None:
    with pytest.raises(BusUrlError, match="set CANFLOCK_RUN_DIR to a shorter directory"):
        simbus_socket_path("rig1", environ={"CANFLOCK_RUN_DIR": "/" + "x" * 110})


# --- open_bus: virtual ---------------------------------------------------------------------


def test_two_virtual_buses_on_one_channel_exchange_a_frame() -> None:
    channel = f"test-{uuid.uuid4().hex[:12]}"
    with open_bus(f"virtual:{channel}") as a, open_bus(f"virtual:{channel}") as b:
        sent = can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False)
        a.send(sent)
        got = b.recv(timeout=1.0)
        assert got is not None
        assert got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02\x03"
        assert a.recv(timeout=0) is None  # no own messages unless asked for


def test_virtual_options_reach_the_bus() -> None:
    channel = f"test-{uuid.uuid4().hex[:12]}"
    with open_bus(f"virtual:{channel}?receive_own_messages=1&fd=1") as bus:
        assert bus.protocol == can.CanProtocol.CAN_FD
        bus.send(can.Message(arbitration_id=1, data=b"\x00" * 12, is_fd=True))
        own = bus.recv(timeout=1.0)
        assert own is not None and len(own.data) == 12


def test_keyword_arguments_win_over_url_options() -> None:
    channel = f"test-{uuid.uuid4().hex[:12]}"
    with open_bus(
        parse_url(f"virtual:{channel}?receive_own_messages=1"), receive_own_messages=False
    ) as bus:
        bus.send(can.Message(arbitration_id=1))
        assert bus.recv(timeout=0.05) is None


def test_open_bus_ignores_python_can_config(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can9")
    with open_bus(f"virtual:test-{uuid.uuid4().hex[:12]}") as bus:
        assert bus.channel_info.startswith("Virtual bus channel test-")


def test_bad_url_in_open_bus_is_a_bus_url_error() -> None:
    with pytest.raises(BusUrlError):
        open_bus("udp_multicast:x?no-such=1")


# --- open_bus: socketcan -------------------------------------------------------------------


@pytest.mark.skipif(socketcan_available(), reason="this kernel has SocketCAN")
def test_socketcan_without_kernel_support_says_so() -> None:
    with pytest.raises(BusUnavailableError) as info:
        open_bus("socketcan:vcan0")
    message = str(info.value)
    assert message == (
        "this kernel has no SocketCAN (CAN support not built in): use simbus:<name>, "
        "or run inside the VM runner `canflock vcan-vm`"
    )
    assert isinstance(info.value, can.CanInitializationError)
    assert isinstance(info.value.__cause__, OSError)
    assert info.value.__cause__.errno == errno.EAFNOSUPPORT
    assert info.value.url == "socketcan:vcan0"


def _failing_bus(exc: BaseException) -> Any:
    def bus(*_args: Any, **_kwargs: Any) -> can.BusABC:
        raise exc

    return bus


@pytest.mark.parametrize(
    ("ifname", "error", "message"),
    [
        (
            "vcan0",
            OSError(errno.ENODEV, "No such device"),
            "vcan0 does not exist: run `sudo canflock vcan up vcan0`, or use simbus:<name>",
        ),
        (
            "can0",
            OSError(errno.ENODEV, "No such device"),
            "can0 does not exist (see `ip -br link`)",
        ),
        (
            "vcan1",
            OSError(errno.ENETDOWN, "Network is down"),
            "vcan1 is down: run `sudo ip link set up vcan1`",
        ),
        ("lo", OSError(errno.EPERM, "Operation not permitted"), "permission denied opening lo"),
        ("lo", OSError(errno.EPROTONOSUPPORT, "Protocol not supported"), "sudo modprobe can-raw"),
        ("lo", OSError(errno.EIO, "I/O error"), "cannot open socketcan:lo: [Errno 5] I/O error"),
        (
            "vcan0",
            can.CanInterfaceNotImplementedError("no socketcan here"),
            "this kernel has no SocketCAN",
        ),
    ],
)
def test_socketcan_failures_are_explained(
    monkeypatch: pytest.MonkeyPatch, ifname: str, error: BaseException, message: str
) -> None:
    monkeypatch.setattr(can, "Bus", _failing_bus(error))
    with pytest.raises(BusUnavailableError) as info:
        open_bus(f"socketcan:{ifname}")
    assert message in str(info.value)
    assert info.value.__cause__ is error


def test_socketcan_interface_down_closes_the_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[can.BusABC] = []

    def bus(*_args: Any, **_kwargs: Any) -> can.BusABC:
        made.append(can.interface.Bus(interface="virtual", channel=uuid.uuid4().hex))
        return made[-1]

    monkeypatch.setattr(can, "Bus", bus)
    monkeypatch.setattr(url_module, "interface_exists", lambda _name: True)
    monkeypatch.setattr(url_module, "interface_is_up", lambda _name: False)
    with pytest.raises(
        BusUnavailableError, match=r"vcan0 is down: run `sudo ip link set up vcan0`"
    ):
        open_bus("socketcan:vcan0")
    assert made and made[0]._is_shutdown


# --- open_bus: simbus ----------------------------------------------------------------------


def test_simbus_without_broker_says_how_to_start_it(run_dir: Path) -> None:
    with pytest.raises(BusUnavailableError) as info:
        open_bus("simbus:rig1?connect_timeout=0")
    assert str(info.value) == (
        f"no simulated bus 'rig1' is running at {run_dir / 'rig1.sock'}: "
        "start it with `canflock bus serve rig1`"
    )
    assert isinstance(info.value, can.CanInitializationError)
    assert info.value.__cause__ is not None


def test_simbus_path_without_broker(tmp_path: Path) -> None:
    path = tmp_path / "seg.sock"
    with pytest.raises(
        BusUnavailableError, match=f"no simulated bus is running at {path}: start it"
    ):
        open_bus(f"simbus:{path}?connect_timeout=0")


def test_simbus_stale_socket_file_counts_as_not_running(run_dir: Path) -> None:
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(run_dir / "rig2.sock"))
    stale.close()  # the file stays, nobody listens: connect is refused
    with pytest.raises(BusUnavailableError, match="no simulated bus 'rig2' is running at"):
        open_bus("simbus:rig2?connect_timeout=0")


def test_simbus_interface_that_cannot_load_is_explained(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (run_dir / "rig3.sock").touch()
    error = can.CanInterfaceNotImplementedError("Cannot import module canflock.sim_bus.client")
    monkeypatch.setattr(can, "Bus", _failing_bus(error))
    with pytest.raises(
        BusUnavailableError,
        match=r"simbus interface of python-can cannot be loaded .*pip install -e \.",
    ) as info:
        open_bus("simbus:rig3")
    assert info.value.__cause__ is error


def test_simbus_permission_denied_is_explained(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (run_dir / "rig4.sock").touch()
    error = can.CanInitializationError("cannot join")
    error.__cause__ = PermissionError(errno.EACCES, "Permission denied")
    monkeypatch.setattr(can, "Bus", _failing_bus(error))
    with pytest.raises(
        BusUnavailableError, match="permission denied connecting to the simulated bus"
    ):
        open_bus("simbus:rig4")


def test_bus_unavailable_from_a_backend_passes_through(monkeypatch: pytest.MonkeyPatch) -> None:
    error = BusUnavailableError("already explained", "simbus:x")
    monkeypatch.setattr(can, "Bus", _failing_bus(error))
    with pytest.raises(BusUnavailableError) as info:
        open_bus("simbus:x")
    assert info.value is error


@pytest.mark.parametrize(
    ("scheme", "channel", "options", "message"),
    [
        ("1udp", "x", {}, "invalid interface name '1udp'"),
        ("pcan", "x", {"channel": "y"}, "is part of the URL itself"),
        ("pcan", "x", {"bitrate": "fast"}, "must be of type int"),
        ("simbus", "../x", {}, "invalid simulated bus name"),
        ("socketcan", "vcan0", {"fd": 1}, "option fd=1 for 'socketcan:vcan0' must be of type bool"),
        ("socketcan", "vcan0", {"bitrate": True}, "must be of type int"),
        ("virtual", "a", {"nope": 1}, "unknown option 'nope' for virtual"),
    ],
)
def test_bus_url_checks_itself(
    scheme: str, channel: str, options: dict[str, Any], message: str
) -> None:
    with pytest.raises(BusUrlError, match=message):
        BusUrl(scheme, channel, options)  # type: ignore[arg-type]
