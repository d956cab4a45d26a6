"""One bus URL everywhere: ``<interface>:<channel>[?<key>=<value>&...]``.

The grammar (python-can's interface, channel and keyword arguments in one string)::

    url       = interface ":" channel [ "?" option *( "&" option ) ]
    interface = a python-can interface name, case-insensitive: [A-Za-z][A-Za-z0-9_]*
    channel   = everything after the first ":" up to the first "?", percent-decoded; it may
                hold ":" , "/" , "@" and "," (slcan:/dev/ttyACM0, serial:loop://,
                slcan:/dev/ttyUSB0@115200, vector:0,1); write "?" "#" "%" and spaces as
                %3F %23 %25 %20; it must not start with "//"
    option    = key "=" value (both percent-decoded; a key is a Python identifier, once)

Three interfaces are checked here, their channel and options typed (``OPTIONS``):
``socketcan:<ifname>`` (e.g. ``socketcan:vcan0?fd=1&receive_own_messages=yes``),
``virtual:<name>`` and ``simbus:<name|path>`` (``simbus:rig1?name=leader``, our simulated
segment; a ``bitrate`` or ``data_bitrate`` there must be the segment's own: its broker sets
them, another is refused). Any other interface python-can knows here
(``can.interfaces.BACKENDS``: its built-ins and the ``can.interface`` entry points) is passed
through: the channel as a string and every option as a keyword argument, e.g.
``pcan:PCAN_USBBUS1?bitrate=1000000``, ``slcan:/dev/ttyACM0?bitrate=500000&tty_baudrate=115200``,
``socketcand:can0?host=127.0.0.1&port=29536``, ``serial:loop://``. Its values become what
python-can's own command line makes of them (``can.util.cast_from_string``): an integer, a
decimal number (with a dot), True/False, else the string; the options every interface shares
keep their types (fd and receive_own_messages: 1/0, true/false, yes/no; bitrate and
data_bitrate: positive integers), and a complete bit timing (f_clock, brp, tseg1, tseg2, sjw,
nof_samples, or the nom_/data_ set of CAN FD) becomes python-can's ``timing`` object.

``parse_url`` checks the form (``BusUrlError``, one sentence: what is wrong and what to do);
``check_interface`` says whether python-can knows the interface (a "did you mean" when not);
``open_bus`` opens the bus through python-can and turns every failure (an unknown interface, a
driver or Python package that is missing, a device that is absent, no SocketCAN in the
kernel, no broker behind a simbus name) into ``BusUnavailableError`` with the same kind of
sentence and the original error as ``__cause__``.

python-can's configuration files (``~/.canrc``, ``~/.can``, ``/etc/can.conf``, ``can.ini``)
and ``CAN_*`` environment variables are ignored by default (``ignore_config=True``): the URL is
the whole configuration of a bus. The option ``config=1`` reads them too, for any interface
(the URL's own values win), and ``config_context=<section>`` picks their section
(python-can's ``config_context``); neither is passed to the backend.
"""

from __future__ import annotations

import difflib
import errno
import math
import os
import re
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, get_args

import can
from can.util import cast_from_string

from canflock.sim_bus.vcan import interface_exists, interface_is_up

Scheme = Literal["socketcan", "virtual", "simbus"]
OptionValue = bool | int | float | str

#: the interfaces whose channel and options are checked here (any other is passed through)
SCHEMES: Final[tuple[str, ...]] = get_args(Scheme)
USAGE: Final = (
    "use <interface>:<channel>[?key=value&...], e.g. socketcan:vcan0, simbus:rig1, "
    "virtual:test or slcan:/dev/ttyACM0?bitrate=500000"
)
_OptionType = type[bool] | type[int] | type[float] | type[str]
_COMMON: Final[dict[str, _OptionType]] = {
    "receive_own_messages": bool,
    "fd": bool,
    "bitrate": int,
    "data_bitrate": int,
}
#: canflock's own options, valid on every interface and never passed to a backend
_OURS: Final[dict[str, _OptionType]] = {"config": bool, "config_context": str}
#: the query options each checked scheme understands and their types (unknown options are
#: errors); any other interface takes these (typed) and any other key (cast as python-can does)
OPTIONS: Final[Mapping[str, Mapping[str, _OptionType]]] = {
    "socketcan": _COMMON | _OURS | {"local_loopback": bool, "ignore_rx_error_frames": bool},
    "virtual": _COMMON | _OURS | {"preserve_timestamps": bool, "rx_queue_size": int},
    # canflock.sim_bus.client.SimBus: the node's name on the segment, seconds to wait for
    # the broker to accept and for a frame to be taken
    "simbus": _COMMON | _OURS | {"name": str, "connect_timeout": float, "send_timeout": float},
}
_PASS_THROUGH: Final = _COMMON | _OURS
_RESERVED: Final = frozenset({"interface", "channel", "ignore_config", "bustype", "context"})
_TRUE: Final = frozenset({"1", "true", "yes"})
_FALSE: Final = frozenset({"0", "false", "no"})

INTERFACE_RE: Final = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
KEY_RE: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
NAME_RE: Final = re.compile(r"[A-Za-z0-9_.-]{1,64}")
IFNAME_RE: Final = re.compile(r"[A-Za-z0-9_.-]{1,15}")
SUN_PATH_MAX: Final = 107  # bytes of a Unix socket path (sun_path[108] with its NUL)

#: what an interface needs besides python-can when it cannot be loaded or opened: the Python
#: package (python-can's extras) or the vendor's driver
NEEDS: Final[Mapping[str, str]] = {
    "serial": "the Python package pyserial (pip install 'python-can[serial]')",
    "slcan": "the Python package pyserial (pip install 'python-can[serial]')",
    "robotell": "the Python package pyserial (pip install 'python-can[serial]')",
    "seeedstudio": "the Python package pyserial (pip install 'python-can[seeedstudio]')",
    "udp_multicast": "the Python package msgpack (pip install 'python-can[multicast]')",
    "gs_usb": "the Python packages gs_usb and pyusb (pip install 'python-can[gs-usb]')",
    "neovi": "the Python package python-ics (pip install 'python-can[neovi]')",
    "canalystii": "the Python package canalystii (pip install 'python-can[canalystii]')",
    "cantact": "the Python package cantact (pip install 'python-can[cantact]')",
    "nixnet": "NI-XNET (Windows) and the Python package nixnet (python-can[nixnet])",
    "pcan": "PEAK's PCAN-Basic library (libpcanbasic; on Linux the PCAN-Basic API for Linux)",
    "kvaser": "Kvaser CANlib (on Linux: linuxcan from kvaser.com)",
    "vector": "the Vector XL Driver Library (Windows only)",
    "ixxat": "the IXXAT VCI driver",
    "nican": "the NI-CAN driver (Windows, 32-bit Python)",
    "iscan": "the isCAN driver (libiscan)",
    "systec": "the SYS TEC USB-CANmodul driver (Windows)",
    "etas": "ETAS BOA (Windows)",
    "neousys": "the Neousys WDT_DIO driver",
    "usb2can": "the 8devices USB2CAN driver (Windows)",
}


class BusUrlError(ValueError):
    """A bus URL that cannot be used; the message says what is wrong and what to do."""


class BusUnavailableError(can.CanInitializationError):
    """A well-formed bus URL whose bus cannot be opened here (one sentence, with a remedy).

    A ``can.CanInitializationError``, so callers may catch either; the python-can or OS
    error behind it is ``__cause__``.
    """

    def __init__(self, message: str, url: str = "") -> None:
        super().__init__(message)
        self.url = url


def interfaces() -> frozenset[str]:
    """Every interface name python-can knows here (built-ins and ``can.interface`` entry
    points), whether or not its package or driver is installed."""
    return frozenset(can.interfaces.BACKENDS)


@dataclass(frozen=True)
class BusUrl:
    """A parsed bus URL. ``str()`` gives its canonical form (options sorted, the typed bools
    as 1/0, passed-through ones as True/False)."""

    scheme: str
    channel: str
    options: dict[str, OptionValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.scheme, str) or not INTERFACE_RE.fullmatch(self.scheme):
            raise BusUrlError(f"invalid interface name {self.scheme!r}: {USAGE}")
        text = f"{self.scheme}:{self.channel}"
        _check_channel(self.scheme, self.channel, text)
        known = OPTIONS.get(self.scheme, _PASS_THROUGH)
        for key, value in self.options.items():
            _check_key(self.scheme, key, text)
            kind = known.get(key)
            if kind is None and self.checked:
                names = ", ".join(sorted(known))
                raise BusUrlError(
                    f"unknown option {key!r} for {self.scheme} in {text!r}: the options are {names}"
                )
            if kind is None:
                kind = type(value) if type(value) in (bool, int, float, str) else str
            fits = (type(value) is kind) or (kind is float and type(value) is int)
            if not fits:
                raise BusUrlError(
                    f"option {key}={value!r} for {text!r} must be of type {kind.__name__}: "
                    "pass a value of that type"
                )

    @property
    def checked(self) -> bool:
        """Whether canflock checks this interface's channel and options (socketcan, virtual,
        simbus) rather than passing them through to python-can."""
        return self.scheme in SCHEMES

    @property
    def segment(self) -> str:
        """The bus's name in a log's channel column: the channel (a simbus socket path's file
        name without .sock), whitespace made "_"."""
        name = self.channel
        if self.scheme == "simbus" and name.startswith("/"):
            name = Path(name).name.removesuffix(".sock") or name
        return "_".join(name.split()) or self.scheme

    def __hash__(self) -> int:
        return hash((self.scheme, self.channel, tuple(sorted(self.options.items()))))

    def __str__(self) -> str:
        text = f"{self.scheme}:{urllib.parse.quote(self.channel, safe='/:@,')}"
        if self.options:
            typed = OPTIONS.get(self.scheme, _PASS_THROUGH)
            query = {k: _canonical(v, k in typed) for k, v in self.options.items()}
            text += "?" + urllib.parse.urlencode(sorted(query.items()))
        return text


def parse_url(url: str) -> BusUrl:
    """The bus named by ``url``, or ``BusUrlError`` saying what is wrong and what to do."""
    scheme, colon, rest = url.strip().partition(":")
    if not colon:
        raise BusUrlError(f"bus URL {url!r} has no interface: {USAGE}")
    if not INTERFACE_RE.fullmatch(scheme):
        raise BusUrlError(
            f"invalid interface name {scheme!r} in {url!r}: {USAGE} "
            "(an interface is a python-can name such as socketcan, slcan or pcan)"
        )
    scheme = _known_spelling(scheme)
    raw_channel, _, query = rest.partition("?")
    if "#" in raw_channel or "#" in query:
        raise BusUrlError(f"bus URL {url!r} has a '#' fragment: remove it, or write '#' as %23")
    if raw_channel.startswith("//"):
        raise BusUrlError(
            f"bus URL {url!r} has an authority ('//'): write the channel right after the "
            f"colon, e.g. {scheme}:{_example(scheme)} or simbus:/abs/path.sock"
        )
    channel = urllib.parse.unquote(raw_channel)
    if not channel:
        raise BusUrlError(f"bus URL {url!r} has no channel: write {scheme}:{_example(scheme)}")
    _check_channel(scheme, channel, url)
    options = _parse_query(scheme, query, url)
    return BusUrl(scheme, channel, options)


def check_interface(url: str | BusUrl) -> BusUrl:
    """The parsed URL if python-can knows its interface, else ``BusUnavailableError`` with
    the closest known names (nothing is imported or opened)."""
    bus_url = url if isinstance(url, BusUrl) else parse_url(url)
    if bus_url.scheme not in interfaces():
        raise BusUnavailableError(_unknown(bus_url.scheme), str(bus_url))
    return bus_url


def simbus_run_dir(environ: Mapping[str, str] | None = None) -> Path:
    """The directory of the simulated buses' sockets.

    ``$CANFLOCK_RUN_DIR`` if set, else ``$XDG_RUNTIME_DIR/canflock``, else
    ``/tmp/canflock-<uid>``. Nothing is created.
    """
    env = os.environ if environ is None else environ
    if env.get("CANFLOCK_RUN_DIR"):
        return Path(env["CANFLOCK_RUN_DIR"])
    if env.get("XDG_RUNTIME_DIR"):
        return Path(env["XDG_RUNTIME_DIR"]) / "canflock"
    return Path(f"/tmp/canflock-{os.getuid()}")


def simbus_socket_path(name: str, environ: Mapping[str, str] | None = None) -> Path:
    """Where the simulated bus ``name`` listens: ``simbus_run_dir() / f"{name}.sock"``.

    An absolute path is used as-is. Names match ``[A-Za-z0-9_.-]{1,64}``; anything else, and
    a path too long for a Unix socket, is a ``BusUrlError``. Shared by broker and client.
    """
    if name.startswith("/"):
        path = Path(name)
    elif NAME_RE.fullmatch(name):
        path = simbus_run_dir(environ) / f"{name}.sock"
    else:
        raise BusUrlError(
            f"invalid simulated bus name {name!r}: use 1-64 of A-Z a-z 0-9 _ . - "
            "or an absolute path to its socket"
        )
    size = len(os.fsencode(path))
    if size > SUN_PATH_MAX:
        raise BusUrlError(
            f"the socket path {str(path)!r} is {size} bytes, more than the {SUN_PATH_MAX} a "
            "Unix socket allows: set CANFLOCK_RUN_DIR to a shorter directory"
        )
    return path


def open_bus(url: str | BusUrl, **kwargs: Any) -> can.BusABC:
    """Open the bus named by ``url`` through python-can.

    ``kwargs`` go to the backend after the URL's options and win over them (e.g.
    ``can_filters``). Raises ``BusUrlError`` for a bad URL and ``BusUnavailableError``
    (a ``can.CanInitializationError``) for a bus that cannot be opened here.
    """
    bus_url = url if isinstance(url, BusUrl) else parse_url(url)
    options: dict[str, Any] = {**bus_url.options, **kwargs}
    use_config = bool(options.pop("config", False)) or "config_context" in options
    context = options.pop("config_context", None)
    if bus_url.scheme == "virtual" and "fd" in options:
        fd = bool(options.pop("fd"))
        options.setdefault("protocol", can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20)
    if not bus_url.checked and "timing" not in options:
        options = _with_timing(options)
    caught = (can.CanError, OSError, NotImplementedError) if bus_url.checked else (Exception,)
    try:
        bus = can.Bus(
            interface=bus_url.scheme, channel=bus_url.channel, ignore_config=not use_config,
            config_context=context, **options,
        )  # fmt: skip
    except BusUnavailableError:
        raise
    except caught as exc:
        raise BusUnavailableError(_explain(bus_url, exc), str(bus_url)) from exc
    ifname = bus_url.channel
    if bus_url.scheme == "socketcan" and interface_exists(ifname) and not interface_is_up(ifname):
        bus.shutdown()
        raise BusUnavailableError(
            f"{ifname} is down: run `sudo ip link set up {ifname}` "
            f"(or `sudo canflock vcan up {ifname}` for a vcan)",
            str(bus_url),
        )
    return bus


def _known_spelling(name: str) -> str:
    """The interface as python-can spells it (names match case-insensitively)."""
    known = interfaces()
    if name in known:
        return name
    lower = {k.lower(): k for k in known}
    return lower.get(name.lower(), name.lower())


def _unknown(name: str) -> str:
    known = sorted(interfaces())
    close = [k for k in known if k.startswith(name)] + difflib.get_close_matches(
        name, known, n=3, cutoff=0.5
    )
    close = list(dict.fromkeys(close))[:3]
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    return (
        f"python-can has no interface {name!r} here: {hint}the interfaces are "
        f"{', '.join(known)} (one from another package needs that package installed)"
    )


def _with_timing(options: dict[str, Any]) -> dict[str, Any]:
    """The options with a complete bit timing (python-can's config keys) as ``timing``."""
    for kind, keys in (
        (can.BitTimingFd, can.typechecking.BitTimingFdDict.__annotations__),
        (can.BitTiming, can.typechecking.BitTimingDict.__annotations__),
    ):
        if set(keys) <= set(options):
            rest = {k: v for k, v in options.items() if k not in keys}
            return rest | {"timing": kind(**{k: int(options[k]) for k in keys}, strict=False)}
    return options


def _canonical(value: OptionValue, typed: bool) -> OptionValue:
    if isinstance(value, bool):
        return int(value) if typed else str(value)
    if isinstance(value, float) and not typed:
        text = repr(value)  # cast_from_string reads a float only with a dot
        return text.replace("e", ".0e") if "e" in text and "." not in text else text
    return value


def _example(scheme: str) -> str:
    return {"socketcan": "vcan0", "virtual": "test", "simbus": "rig1"}.get(scheme, "<channel>")


def _check_channel(scheme: str, channel: str, url: str) -> None:
    if scheme == "socketcan":
        if not IFNAME_RE.fullmatch(channel) or channel in {".", ".."}:
            raise BusUrlError(
                f"invalid network interface name {channel!r} in {url!r}: use 1-15 of "
                "A-Z a-z 0-9 _ . - (e.g. socketcan:vcan0)"
            )
    elif scheme == "virtual":
        if not NAME_RE.fullmatch(channel):
            raise BusUrlError(
                f"invalid virtual bus name {channel!r} in {url!r}: use 1-64 of A-Z a-z 0-9 _ . -"
            )
    elif scheme == "simbus":
        try:
            simbus_socket_path(channel, environ={})
        except BusUrlError as exc:
            raise BusUrlError(f"{exc} (in {url!r})") from None
    elif not channel or not channel.isprintable():
        raise BusUrlError(
            f"the channel {channel!r} in {url!r} is empty or holds control characters: "
            f"write {scheme}:<channel> with a printable channel"
        )


def _check_key(scheme: str, key: str, url: str) -> None:
    if not isinstance(key, str) or not KEY_RE.fullmatch(key):
        raise BusUrlError(
            f"invalid option name {key!r} in {url!r}: an option is a python-can keyword "
            "argument (letters, digits, _)"
        )
    if key in _RESERVED:
        raise BusUrlError(
            f"option {key!r} in {url!r} is part of the URL itself: write "
            f"{scheme}:<channel>, and config=1 to read python-can's config files"
        )


def _parse_query(scheme: str, query: str, url: str) -> dict[str, OptionValue]:
    checked = scheme in SCHEMES
    known = OPTIONS.get(scheme, _PASS_THROUGH)
    options: dict[str, OptionValue] = {}
    if not query:
        return options
    for part in query.split("&"):
        key, eq, raw = part.partition("=")
        key = urllib.parse.unquote_plus(key)
        value = urllib.parse.unquote_plus(raw)
        if checked and key not in known:
            names = ", ".join(sorted(known))
            raise BusUrlError(
                f"unknown option {key!r} for {scheme} in {url!r}: the options are {names}"
            )
        _check_key(scheme, key, url)
        if key in options:
            raise BusUrlError(f"option {key!r} appears twice in {url!r}: give it once")
        if not eq or not value:
            raise BusUrlError(f"option {key!r} in {url!r} has no value: write {key}=<value>")
        kind = known.get(key)
        options[key] = cast_from_string(value) if kind is None else _typed(key, value, kind, url)
    return options


def _typed(key: str, value: str, kind: _OptionType, url: str) -> OptionValue:
    if kind is bool:
        if value.lower() in _TRUE:
            return True
        if value.lower() in _FALSE:
            return False
        raise BusUrlError(
            f"option {key}={value!r} in {url!r} is not a boolean: use 1/0, true/false or yes/no"
        )
    if kind is int:
        if not value.isascii() or not value.isdigit() or int(value) <= 0:
            raise BusUrlError(
                f"option {key}={value!r} in {url!r} is not a positive integer: "
                f"write e.g. {key}=500000"
            )
        return int(value)
    if kind is float:
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number) or number < 0:
            raise BusUrlError(
                f"option {key}={value!r} in {url!r} is not a number >= 0: "
                f"write e.g. {key}=0.5 (seconds)"
            )
        return number
    return value


def _explain(url: BusUrl, exc: BaseException) -> str:
    """One sentence for a bus that failed to open: what is wrong and what to do."""
    if url.scheme == "socketcan":
        return _explain_socketcan(url.channel, exc)
    if url.scheme == "simbus":
        return _explain_simbus(url.channel, exc)
    if url.scheme == "virtual":
        return f"cannot open {url}: {_one_line(exc)}"
    return _explain_other(url, exc)


def _explain_other(url: BusUrl, exc: BaseException) -> str:
    """A passed-through interface: unknown, not loadable here, a bad option, or no device."""
    name, what = url.scheme, _one_line(exc)
    if name not in interfaces():
        return _unknown(name)
    needs = NEEDS.get(name)
    missing = re.search(r"No module named '([\w.]+)'", what)
    if isinstance(exc, (NotImplementedError, ImportError, NameError, AttributeError)):
        # CanInterfaceNotImplementedError is a NotImplementedError: python-can could not
        # import the backend, or the backend found no library or driver
        remedy = (
            f"install {needs}"
            if needs
            else f"install the Python package that provides {missing.group(1)}"
            if missing
            else "install the package or driver this interface needs (python-can's "
            f"documentation of {name!r})"
        )
        return f"the python-can interface {name!r} cannot be used here ({what}): {remedy}"
    if isinstance(exc, TypeError) and "argument" in what:
        return (
            f"the python-can interface {name!r} does not take the options of {url} ({what}): "
            "give the arguments python-can's documentation of it lists"
        )
    driver = f" and {needs} is installed" if needs and "Python package" not in needs else ""
    return (
        f"cannot open {url} ({what}): check that the device is connected{driver}, the "
        f"channel {url.channel!r} names it and the options suit it"
    )


def _explain_socketcan(ifname: str, exc: BaseException) -> str:
    code = exc.errno if isinstance(exc, OSError) else None
    if code == errno.EAFNOSUPPORT or isinstance(exc, NotImplementedError):
        return (
            "this kernel has no SocketCAN (CAN support not built in): use simbus:<name>, "
            "or run inside the VM runner `canflock vcan-vm`"
        )
    if code == errno.EPROTONOSUPPORT:
        return (
            "this kernel has SocketCAN but no raw CAN sockets (module can-raw missing): "
            "run `sudo modprobe can-raw`, or use simbus:<name>"
        )
    if code == errno.ENETDOWN:
        return f"{ifname} is down: run `sudo ip link set up {ifname}`"
    if code in (errno.EPERM, errno.EACCES):
        return (
            f"permission denied opening {ifname} ({_one_line(exc)}): run with CAP_NET_RAW "
            "or as root, or use simbus:<name>"
        )
    if code == errno.ENODEV or (code is not None and not interface_exists(ifname)):
        if ifname.startswith("vcan"):
            return (
                f"{ifname} does not exist: run `sudo canflock vcan up {ifname}`, "
                "or use simbus:<name>"
            )
        return (
            f"{ifname} does not exist (see `ip -br link`): check the interface name, "
            "or use simbus:<name>"
        )
    return f"cannot open socketcan:{ifname}: {_one_line(exc)}"


def _explain_simbus(channel: str, exc: BaseException) -> str:
    path = simbus_socket_path(channel)
    named = "" if channel.startswith("/") else f" {channel!r}"
    if not path.exists() or _caused_by(exc, ConnectionRefusedError, FileNotFoundError):
        return (
            f"no simulated bus{named} is running at {path}: start it with "
            f"`canflock bus serve {channel}`"
        )
    if _caused_by(exc, PermissionError):
        return (
            f"permission denied connecting to the simulated bus at {path}: run as the user "
            "who started the broker, or point CANFLOCK_RUN_DIR at a directory of yours"
        )
    if isinstance(exc, NotImplementedError):
        return (
            f"the simbus interface of python-can cannot be loaded ({_one_line(exc)}): "
            "reinstall canflock (`pip install -e .`) so its can.interface entry point is found"
        )
    return f"cannot open simbus:{channel}: {_one_line(exc)}"


def _caused_by(exc: BaseException, *kinds: type[BaseException]) -> bool:
    seen: BaseException | None = exc
    for _ in range(10):
        if seen is None:
            return False
        if isinstance(seen, kinds):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
