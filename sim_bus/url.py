"""One bus URL everywhere: ``socketcan:<ifname>``, ``virtual:<name>``, ``simbus:<name|path>``.

A URL names a bus and carries its options as a query, e.g.
``socketcan:vcan0?fd=1&receive_own_messages=yes`` or ``simbus:rig1?name=leader`` (a simbus
``bitrate`` or ``data_bitrate`` must be the segment's own: its broker sets them, others fail).
``parse_url`` checks it (``BusUrlError``, one sentence: what is wrong and what to do),
``open_bus`` opens it through python-can and turns the usual failures (no SocketCAN in the
kernel, interface missing or down, no broker behind a simbus name) into
``BusUnavailableError`` with the same kind of sentence and the original error as
``__cause__``.

python-can's configuration files and ``CAN_*`` environment variables are ignored on purpose
(``ignore_config=True``): the URL is the whole configuration of a bus.
"""

from __future__ import annotations

import errno
import math
import os
import re
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, cast, get_args

import can

from canflock.sim_bus.vcan import interface_exists, interface_is_up

Scheme = Literal["socketcan", "virtual", "simbus"]
OptionValue = bool | int | float | str

SCHEMES: Final[tuple[str, ...]] = get_args(Scheme)
USAGE: Final = "use socketcan:<ifname>, virtual:<name> or simbus:<name>"

_OptionType = type[bool] | type[int] | type[float] | type[str]
_COMMON: Final[dict[str, _OptionType]] = {
    "receive_own_messages": bool,
    "fd": bool,
    "bitrate": int,
    "data_bitrate": int,
}
#: The query options each scheme understands and their types (unknown options are errors).
OPTIONS: Final[Mapping[str, Mapping[str, _OptionType]]] = {
    "socketcan": _COMMON | {"local_loopback": bool, "ignore_rx_error_frames": bool},
    "virtual": _COMMON | {"preserve_timestamps": bool, "rx_queue_size": int},
    # canflock.sim_bus.client.SimBus: the node's name on the segment, seconds to wait for
    # the broker to accept and for a frame to be taken
    "simbus": _COMMON | {"name": str, "connect_timeout": float, "send_timeout": float},
}
_TRUE: Final = frozenset({"1", "true", "yes"})
_FALSE: Final = frozenset({"0", "false", "no"})

NAME_RE: Final = re.compile(r"[A-Za-z0-9_.-]{1,64}")
IFNAME_RE: Final = re.compile(r"[A-Za-z0-9_.-]{1,15}")
SUN_PATH_MAX: Final = 107  # bytes of a Unix socket path (sun_path[108] with its NUL)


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


@dataclass(frozen=True)
class BusUrl:
    """A parsed bus URL. ``str()`` gives its canonical form (options sorted, bools as 1/0)."""

    scheme: Scheme
    channel: str
    options: dict[str, OptionValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise BusUrlError(f"unknown bus scheme {self.scheme!r}: {USAGE}")
        text = f"{self.scheme}:{self.channel}"
        _check_channel(self.scheme, self.channel, text)
        known = OPTIONS[self.scheme]
        for key, value in self.options.items():
            kind = known.get(key)
            if kind is None:
                names = ", ".join(sorted(known))
                raise BusUrlError(
                    f"unknown option {key!r} for {self.scheme} in {text!r}: the options are {names}"
                )
            fits = (type(value) is kind) or (kind is float and type(value) is int)
            if not fits:
                raise BusUrlError(
                    f"option {key}={value!r} for {text!r} must be of type {kind.__name__}: "
                    "pass a value of that type"
                )

    def __hash__(self) -> int:
        return hash((self.scheme, self.channel, tuple(sorted(self.options.items()))))

    def __str__(self) -> str:
        text = f"{self.scheme}:{urllib.parse.quote(self.channel, safe='/')}"
        if self.options:
            query = {k: int(v) if isinstance(v, bool) else v for k, v in self.options.items()}
            text += "?" + urllib.parse.urlencode(sorted(query.items()))
        return text


def parse_url(url: str) -> BusUrl:
    """The bus named by ``url``, or ``BusUrlError`` saying what is wrong and what to do."""
    scheme, colon, rest = url.strip().partition(":")
    if not colon:
        raise BusUrlError(f"bus URL {url!r} has no scheme: {USAGE} (e.g. socketcan:vcan0)")
    scheme = scheme.lower()
    if scheme not in SCHEMES:
        raise BusUrlError(f"unknown bus scheme {scheme!r} in {url!r}: {USAGE}")
    raw_channel, _, query = rest.partition("?")
    if "#" in raw_channel or "#" in query:
        raise BusUrlError(f"bus URL {url!r} has a '#' fragment: remove it ({USAGE})")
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
    return BusUrl(cast(Scheme, scheme), channel, options)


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
    if bus_url.scheme == "virtual" and "fd" in options:
        fd = bool(options.pop("fd"))
        options.setdefault("protocol", can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20)
    try:
        bus = can.Bus(
            interface=bus_url.scheme, channel=bus_url.channel, ignore_config=True, **options
        )
    except BusUnavailableError:
        raise
    except (can.CanError, OSError, NotImplementedError) as exc:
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


def _example(scheme: str) -> str:
    return {"socketcan": "vcan0", "virtual": "test", "simbus": "rig1"}[scheme]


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
    else:
        try:
            simbus_socket_path(channel, environ={})
        except BusUrlError as exc:
            raise BusUrlError(f"{exc} (in {url!r})") from None


def _parse_query(scheme: str, query: str, url: str) -> dict[str, OptionValue]:
    known = OPTIONS[scheme]
    options: dict[str, OptionValue] = {}
    if not query:
        return options
    for part in query.split("&"):
        key, eq, raw = part.partition("=")
        key = urllib.parse.unquote_plus(key)
        value = urllib.parse.unquote_plus(raw)
        if key not in known:
            names = ", ".join(sorted(known))
            raise BusUrlError(
                f"unknown option {key!r} for {scheme} in {url!r}: the options are {names}"
            )
        if key in options:
            raise BusUrlError(f"option {key!r} appears twice in {url!r}: give it once")
        if not eq or not value:
            raise BusUrlError(f"option {key!r} in {url!r} has no value: write {key}=<value>")
        options[key] = _typed(key, value, known[key], url)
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
    return f"cannot open {url}: {_one_line(exc)}"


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
