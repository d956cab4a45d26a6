"""The frame codec, generated from canflock.dbc at first use.

Every signal of the DBC is byte-aligned, little-endian, integer, with offset 0, so a message is
one ``struct.Struct`` and a signal is ``physical = raw * scale``, ``raw = round(physical /
scale)``. ``codec()`` reads the packaged DBC once (cantools, strict), checks those assumptions
(``DbcError`` names the signal that breaks one) and generates, per message layout, small
straight-line encode/decode functions: no per-signal loops or dicts on the hot path. The source
of each is kept in ``MessageCodec.source``; cantools stays the reference the tests compare with.

Encoding is strict: a missing or unknown signal, a value that is not a number or lies outside
the DBC [min|max] range (NaN and inf included) raises a named ``EncodeError``. With
``clamp=True`` out-of-range values are clamped instead and, if the message has a ``flags``
signal, the matching StateFlags bits (``ids.CLAMP_FLAGS``) are set.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import json
import keyword
import linecache
import math
import numbers
import struct
import types
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, NamedTuple, TypeAlias

from canflock.protocol.ids import CLAMP_FLAGS, MAX_STANDARD_ID

# A decoded frame: a NamedTuple named after the message, fields = DBC signal names, physical
# units (int for scale-1 signals, float otherwise). Its type is made at run time from the DBC.
Decoded: TypeAlias = Any
Values: TypeAlias = Mapping[str, Any]
Buffer: TypeAlias = bytes | bytearray | memoryview

_STRUCT_CODES = {(1, False): "B", (1, True): "b", (2, False): "H", (2, True): "h",
                 (4, False): "I", (4, True): "i", (8, False): "Q", (8, True): "q"}  # fmt: skip
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class ProtocolError(Exception):
    """Base of the errors of canflock.protocol."""


class DbcError(ProtocolError):
    """The DBC breaks an assumption the generated codec relies on."""


class UnknownMessageError(ProtocolError, LookupError):
    """No message with that frame id or name in the DBC."""


class EncodeError(ProtocolError, ValueError):
    """Values that cannot be encoded as the message (missing, unknown or not a number)."""


class EncodeRangeError(EncodeError):
    """A physical value outside the DBC range of its signal (or NaN/inf)."""

    def __init__(
        self, message: str, signal: str, value: object, minimum: float, maximum: float
    ) -> None:
        what = "is not finite" if _not_finite(value) else "is outside"
        super().__init__(f"{message}.{signal}: {value!r} {what} [{minimum}, {maximum}]")
        self.message = message
        self.signal = signal
        self.value = value
        self.minimum = minimum
        self.maximum = maximum


class DecodeError(ProtocolError, ValueError):
    """Data that is not a frame of the message (wrong length), or out of range if asked."""


class Clamped(NamedTuple):
    """Encoded frame and the names of the signals that had to be clamped (empty if none)."""

    data: bytes
    clamped: tuple[str, ...]


@dataclass(frozen=True)
class SignalSpec:
    """One signal: bytes [offset, offset + size), two's complement if signed.

    ``minimum``/``maximum`` are the DBC range (physical); ``raw_min``/``raw_max`` the same range
    on the raw grid, which the receiver checks decoded frames against. ``lo``/``hi`` are the
    limits the encoder enforces: the DBC range, widened by float rounding at most, so that every
    decoded in-range value encodes again.
    """

    name: str
    offset: int
    size: int
    signed: bool
    scale: float
    minimum: float
    maximum: float
    raw_min: int
    raw_max: int
    lo: float
    hi: float
    unit: str

    @property
    def type_min(self) -> int:
        """Smallest raw value the bytes can hold."""
        return -(1 << (8 * self.size - 1)) if self.signed else 0

    @property
    def type_max(self) -> int:
        """Largest raw value the bytes can hold."""
        return (1 << (8 * self.size - (1 if self.signed else 0))) - 1


@dataclass(frozen=True)
class MessageCodec:
    """Encoder/decoder of one DBC message (made by ``codec()``; see the module docstring)."""

    frame_id: int
    name: str
    length: int
    is_fd: bool
    signals: tuple[SignalSpec, ...]
    signal_names: tuple[str, ...]
    value_type: type[tuple[Any, ...]]
    struct: struct.Struct
    source: str = field(repr=False)
    _encode_fast: Callable[[Values], bytes | None] = field(repr=False, compare=False)
    _decode: Callable[[Buffer], Decoded] = field(repr=False, compare=False)
    _decode_checked: Callable[[Buffer], Decoded | None] = field(repr=False, compare=False)

    @property
    def protected(self) -> bool:
        """True if the message carries the E2E crc (byte 0) and counter (byte 1)."""
        return self.signal_names[:2] == ("crc", "counter")

    def encode(self, values: Values, *, clamp: bool = False) -> bytes:
        """The frame of ``values`` (physical, one per signal, by DBC name)."""
        data = self._encode_fast(values)
        return data if data is not None else self.encode_slow(values, clamp=clamp).data

    def encode_clamped(self, values: Values) -> Clamped:
        """The frame with out-of-range values clamped, and which signals were."""
        data = self._encode_fast(values)
        return Clamped(data, ()) if data is not None else self.encode_slow(values, clamp=True)

    def encode_slow(self, values: Values, *, clamp: bool) -> Clamped:
        """The generic encoder: the reference for the generated one, and every error path."""
        if not isinstance(values, Mapping):
            raise EncodeError(f"{self.name}: values must be a mapping of signal name to value")
        unknown = sorted(str(k) for k in values if k not in self.signal_names)
        if unknown:
            raise EncodeError(
                f"{self.name}: unknown signal(s) {', '.join(unknown)} "
                f"(signals: {', '.join(self.signal_names)})"
            )
        raws: list[int] = []
        clamped: list[str] = []
        for s in self.signals:
            if s.name not in values:
                raise EncodeError(f"{self.name}: missing signal {s.name}")
            v: Any = values[s.name]
            if not _is_real(v):
                raise EncodeError(f"{self.name}.{s.name}: {v!r} is not a number")
            if not s.lo <= v <= s.hi:
                if not clamp or math.isnan(v):
                    raise EncodeRangeError(self.name, s.name, v, s.minimum, s.maximum)
                v = s.lo if v < s.lo else s.hi
                clamped.append(s.name)
            raw = round(v) if s.scale == 1 else round(v / s.scale)
            raws.append(min(max(raw, s.raw_min), s.raw_max))
        if clamped and "flags" in self.signal_names:
            bits = 0
            for name in clamped:
                bits |= CLAMP_FLAGS.get(name, 0)
            k = self.signal_names.index("flags")
            raws[k] |= bits
        return Clamped(self.struct.pack(*raws), tuple(clamped))

    def decode(self, data: Buffer, *, check_range: bool = False) -> Decoded:
        """The values of a frame; DecodeError if its length is not the DBC's (or, with
        ``check_range``, if a raw value lies outside its signal's range)."""
        if len(data) != self.length:
            raise DecodeError(f"{self.name}: expected {self.length} bytes, got {len(data)}")
        if not check_range:
            return self._decode(data)
        value = self._decode_checked(data)
        if value is None:
            raw = self.struct.unpack(data)
            bad = [
                s.name
                for s, r in zip(self.signals, raw, strict=True)
                if not s.raw_min <= r <= s.raw_max
            ]
            raise DecodeError(f"{self.name}: out of range: {', '.join(bad)}")
        return value


@dataclass(frozen=True)
class Codec:
    """Every message of the DBC, by frame id and by name."""

    messages: tuple[MessageCodec, ...]
    _by_id: Mapping[int, MessageCodec] = field(repr=False, compare=False)
    _by_name: Mapping[str, MessageCodec] = field(repr=False, compare=False)

    def __iter__(self) -> Iterator[MessageCodec]:
        return iter(self.messages)

    def __len__(self) -> int:
        return len(self.messages)

    def get(self, frame_id: int) -> MessageCodec | None:
        """The message with this frame id, or None."""
        return self._by_id.get(frame_id)

    def by_id(self, frame_id: int) -> MessageCodec:
        """The message with this frame id (UnknownMessageError if none)."""
        msg = self._by_id.get(frame_id)
        if msg is None:
            raise UnknownMessageError(f"no message with frame id {frame_id:#05x} in the DBC")
        return msg

    def by_name(self, name: str) -> MessageCodec:
        """The message with this DBC name (UnknownMessageError if none)."""
        msg = self._by_name.get(name)
        if msg is None:
            raise UnknownMessageError(f"no message named {name!r} in the DBC")
        return msg


DBC = "canflock.dbc"
#: the DBC as cantools parsed it, as plain data (``dbc_table``): a node reads this instead of
#: parsing the DBC (cantools' import and parse cost most of a second); it names the DBC's
#: SHA-256 and is used only when that matches, so the DBC stays the one source of truth
DBC_CACHE = "canflock.dbc.json"
#: what the codec reads of a cantools Message and Signal: all the parse cache keeps
MESSAGE_FIELDS = ("name", "frame_id", "is_extended_frame", "is_container", "length", "is_fd")
SIGNAL_FIELDS = (
    "name", "byte_order", "start", "length", "is_float", "offset", "multiplexer_ids",
    "is_multiplexer", "scale", "is_signed", "minimum", "maximum", "unit",
)  # fmt: skip


def _packaged(name: str) -> str:
    """A text file of this package (the DBC or its parse cache)."""
    return resources.files("canflock.protocol").joinpath(name).read_text("utf-8")


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def dbc_text() -> str:
    """The packaged canflock.dbc."""
    return _packaged(DBC)


@functools.cache
def database() -> Any:
    """The packaged canflock.dbc as a cantools Database (strict), read once."""
    import cantools  # lazily: importing canflock.protocol stays cheap

    return cantools.database.load_string(dbc_text(), database_format="dbc", strict=True)


def dbc_table(db: Any, text: str) -> dict[str, Any]:
    """What the codec reads of a cantools Database parsed from ``text``, as JSON-ready data
    (the content of DBC_CACHE)."""
    return {
        "dbc_sha256": _sha256(text),
        "messages": [
            {
                **{f: getattr(m, f) for f in MESSAGE_FIELDS},
                "signals": [{f: getattr(s, f) for f in SIGNAL_FIELDS} for s in m.signals],
            }
            for m in db.messages
        ],
    }


def cached_table() -> dict[str, Any] | None:
    """The packaged parse cache when it was made from the packaged DBC, else None."""
    try:
        table: dict[str, Any] = json.loads(_packaged(DBC_CACHE))
    except (OSError, ValueError):
        return None
    return table if table.get("dbc_sha256") == _sha256(dbc_text()) else None


@functools.cache
def codec() -> Codec:
    """The generated codec of the packaged DBC, built once (from the parse cache when it is
    current, else from cantools)."""
    table = cached_table()
    if table is None:
        return build_codec(database())
    messages = [
        types.SimpleNamespace(
            **{k: v for k, v in m.items() if k != "signals"},
            signals=[types.SimpleNamespace(**s) for s in m["signals"]],
        )
        for m in table["messages"]
    ]
    return _codec_of(messages)


def build_codec(db: Any) -> Codec:
    """A Codec for a cantools Database (DbcError if a message does not fit the assumptions)."""
    return _codec_of(db.messages)


def _codec_of(dbc_messages: Any) -> Codec:
    messages = tuple(_build_message(m) for m in sorted(dbc_messages, key=lambda m: m.frame_id))
    by_id = {m.frame_id: m for m in messages}
    by_name = {m.name: m for m in messages}
    if len(by_id) != len(messages) or len(by_name) != len(messages):
        raise DbcError("frame ids and message names must be unique")
    return Codec(messages, by_id, by_name)


# -- building blocks of the generated code (the E2E layer uses them too) ----------------------


def _struct_format(signals: tuple[SignalSpec, ...], start: int, end: int) -> str:
    """Little-endian struct format of bytes [start, end) holding ``signals`` (gaps padded)."""
    parts, pos = ["<"], start
    for s in signals:
        parts.append("x" * (s.offset - pos) + _STRUCT_CODES[s.size, s.signed])
        pos = s.offset + s.size
    parts.append("x" * (end - pos))
    return "".join(parts)


def _decode_parts(signals: tuple[SignalSpec, ...]) -> tuple[str, str | None, str]:
    """(statement unpacking ``d`` into x0, x1, ... with ``_unpack``, condition that is true
    when a raw value lies outside its signal's range (None if none can), expression of the
    decoded value ``_new(_V, (physical...))``) for the generated decoders."""
    xs = [f"x{k}" for k in range(len(signals))]
    bad = []
    for x, s in zip(xs, signals, strict=True):
        if s.raw_min > s.type_min:
            bad.append(f"{x} < {s.raw_min}")
        if s.raw_max < s.type_max:
            bad.append(f"{x} > {s.raw_max}")
    phys = [x if s.scale == 1 else f"{x} * {s.scale!r}" for x, s in zip(xs, signals, strict=True)]
    return (
        f"{', '.join(xs)}, = _unpack(d)",
        " or ".join(bad) or None,
        f"_new(_V, ({', '.join(phys)},))",
    )


def _encode_parts(signals: tuple[SignalSpec, ...]) -> tuple[list[str], str, list[str]]:
    """(statements reading each signal from mapping ``v``, the in-range condition, the raw
    expressions) for the generated encoders; the caller wraps them in try/except."""
    reads = [f"y{k} = v[{s.name!r}]" for k, s in enumerate(signals)]
    ok = " and ".join(f"{s.lo!r} <= y{k} <= {s.hi!r}" for k, s in enumerate(signals))
    raws = [
        f"round(y{k})" if s.scale == 1 else f"round(y{k} / {s.scale!r})"
        for k, s in enumerate(signals)
    ]
    return reads, ok or "True", raws


@functools.cache
def _compile_factory(source: str, label: str) -> Callable[..., Any]:
    """``_make`` of generated source, compiled once per distinct source (messages of the same
    layout share it) and registered with linecache so that tracebacks show the lines."""
    filename = f"<canflock.protocol generated: {label}>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    namespace: dict[str, Any] = {}
    exec(compile(source, filename, "exec"), namespace)
    make: Callable[..., Any] = namespace["_make"]
    return make


# -- one message ------------------------------------------------------------------------------

_namedtuple: Callable[..., type[tuple[Any, ...]]] = collections.namedtuple


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real)


def _not_finite(value: object) -> bool:
    return isinstance(value, float) and not math.isfinite(value)


def _signal(message: str, sig: Any) -> SignalSpec:
    where = f"{message}.{sig.name}"

    def fail(reason: str) -> DbcError:
        return DbcError(
            f"{where}: {reason} (the generated codec needs byte-aligned, "
            "little-endian integer signals with offset 0)"
        )

    if not sig.name.isidentifier() or keyword.iskeyword(sig.name) or sig.name.startswith("_"):
        raise DbcError(f"{where}: a signal name must be a Python identifier without a leading _")
    if sig.byte_order != "little_endian":
        raise fail("is big-endian")
    if sig.start % 8 or sig.length not in (8, 16, 32, 64):
        raise fail(f"is not byte-aligned (start bit {sig.start}, {sig.length} bits)")
    if sig.is_float:
        raise fail("is an IEEE float")
    if sig.offset != 0:
        raise fail(f"has offset {sig.offset}")
    if sig.multiplexer_ids or sig.is_multiplexer:
        raise fail("is multiplexed")
    scale = sig.scale
    if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
        raise fail(f"has scale {scale!r} (must be a finite number > 0)")
    size, signed = sig.length // 8, bool(sig.is_signed)
    type_min = -(1 << (8 * size - 1)) if signed else 0
    type_max = (1 << (8 * size - (1 if signed else 0))) - 1
    minimum = sig.minimum if sig.minimum is not None else type_min * scale
    maximum = sig.maximum if sig.maximum is not None else type_max * scale
    raw_min, raw_max = round(minimum / scale), round(maximum / scale)
    for name, phys, raw in (("minimum", minimum, raw_min), ("maximum", maximum, raw_max)):
        if abs(phys / scale - raw) > 1e-6:
            raise DbcError(f"{where}: {name} {phys} is not a multiple of the scale {scale}")
    if not type_min <= raw_min <= raw_max <= type_max:
        raise DbcError(
            f"{where}: range [{minimum}, {maximum}] does not fit "
            f"{'signed' if signed else 'unsigned'} {sig.length}-bit raw values"
        )
    return SignalSpec(
        name=sig.name,
        offset=sig.start // 8,
        size=size,
        signed=signed,
        scale=scale,
        minimum=minimum,
        maximum=maximum,
        raw_min=raw_min,
        raw_max=raw_max,
        lo=min(minimum, raw_min * scale),
        hi=max(maximum, raw_max * scale),
        unit=sig.unit or "",
    )


def _build_message(msg: Any) -> MessageCodec:
    name = msg.name
    if not name.isidentifier() or keyword.iskeyword(name) or name.startswith("_"):
        raise DbcError(f"{name}: a message name must be a Python identifier")
    if msg.is_extended_frame or not 0 <= msg.frame_id <= MAX_STANDARD_ID:
        raise DbcError(f"{name}: only 11-bit identifiers are supported")
    if msg.is_container:
        raise DbcError(f"{name}: container messages are not supported")
    length = msg.length
    if length not in (_FD_LENGTHS if msg.is_fd else range(9)):
        raise DbcError(
            f"{name}: {length} bytes is not a valid {'CAN FD' if msg.is_fd else 'CAN'} frame length"
        )
    signals = tuple(sorted((_signal(name, s) for s in msg.signals), key=lambda s: s.offset))
    if not signals:
        raise DbcError(f"{name}: has no signals")
    pos = 0
    for s in signals:
        if s.offset < pos:
            raise DbcError(f"{name}.{s.name}: overlaps the signal before it")
        pos = s.offset + s.size
    if pos > length:
        raise DbcError(f"{name}: signals end at byte {pos}, past the {length}-byte frame")
    names = tuple(s.name for s in signals)
    if "flags" in names:
        flags = signals[names.index("flags")]
        bits = 0
        for bit in CLAMP_FLAGS.values():
            bits |= bit
        if flags.scale != 1 or flags.raw_min != 0 or bits > flags.raw_max:
            raise DbcError(f"{name}.flags: must be an unsigned bit field holding StateFlags")
    layout = struct.Struct(_struct_format(signals, 0, length))
    value_type = _namedtuple(name, names, module=__name__)
    reads, ok, raws = _encode_parts(signals)
    unpack, bad, value = _decode_parts(signals)
    source = "\n".join(
        [
            "def _make(_V, _new, _unpack, _pack):",
            "    def encode(v):",
            "        try:",
            f"            if len(v) == {len(signals)}:",
            *(f"                {line}" for line in reads),
            f"                if {ok}:",
            f"                    return _pack({', '.join(raws)})",
            "        except Exception:",
            "            pass",
            "        return None",
            "    def decode(d):",
            f"        {unpack}",
            f"        return {value}",
            "    def decode_checked(d):",
            f"        {unpack}",
            *([f"        if {bad}:", "            return None"] if bad else []),
            f"        return {value}",
            "    return encode, decode, decode_checked",
            "",
        ]
    )
    make = _compile_factory(source, "message layout " + layout.format)
    encode, decode, decode_checked = make(value_type, tuple.__new__, layout.unpack, layout.pack)
    return MessageCodec(
        frame_id=msg.frame_id,
        name=name,
        length=length,
        is_fd=bool(msg.is_fd),
        signals=signals,
        signal_names=names,
        value_type=value_type,
        struct=layout,
        source=source,
        _encode_fast=encode,
        _decode=decode,
        _decode_checked=decode_checked,
    )
