"""The telemetry canflock publishes over zenoh: a numeric array with its bus time and sequence.

Layout of one payload (little endian)::

    u8 version (1) | u8 kind | u16 rows | u16 cols | u32 seq | f64 bus_time | rows*cols f64

``bus_time`` is the time of the bridge's computation on the bus's shared clock (epoch
seconds); ``seq`` counts the samples of one key (``canflock.protocol.sequence``), so a
subscriber sees gaps. ``kind`` names the content (``Kind``). Arrays are row-major float64; a
vector has rows = 1.

``SCHEMA`` is the one list of what is published: each key under ``canflock/<rig>/`` with its
kind, its shape for a rig of n followers and m sync errors, and its columns. The bridge
publishes from it, the recorder checks and routes from it, and the docs' table
(``markdown_table``, in docs/architecture.md) is made from it. ``canflock/<rig>/config`` (a
queryable of the bridge) answers with the scenario TOML, and ``canflock/<rig>/nodes/<name>``
are the nodes' liveliness tokens.
"""

from __future__ import annotations

import enum
import re
import struct
from dataclasses import dataclass

import numpy as np

VERSION = 1
HEADER = struct.Struct("<BBHHId")
#: the zenoh encoding every telemetry payload is put with (type/subtype;schema): subscribers
#: count a sample of another encoding as a rejection
ENCODING = f"application/octet-stream;canflock-telemetry-v{VERSION}"
MAX_ELEMENTS = 65536


class Kind(enum.IntEnum):
    """What a payload carries (see ``SCHEMA``)."""

    MATRIX = 1
    GRAPH = 2
    SYNC = 3
    TRACKING = 4
    COST = 5
    LEADER = 6
    MOTOR = 7
    BUS = 8


@dataclass(frozen=True)
class Channel:
    """One published key: ``key`` under ``canflock/<rig>/`` (``{i}`` is a follower 1..n),
    its ``kind``, its ``shape`` (dimensions written with n followers and m sync errors: "n+1",
    "m", "3", "5+n"), and what its values are."""

    key: str
    kind: Kind
    shape: tuple[str, ...]
    content: str
    columns: tuple[str, ...] = ()  # names of the leading values of a vector, in order

    @property
    def per_follower(self) -> bool:
        return "{i}" in self.key

    def keys(self, n: int) -> list[str]:
        """The concrete keys of a rig of n followers."""
        if self.per_follower:
            return [self.key.format(i=i) for i in range(1, n + 1)]
        return [self.key]

    def dims(self, n: int, m: int) -> tuple[int, ...]:
        """The array shape for n followers and m sync errors."""
        return tuple(size(d, n, m) for d in self.shape)

    def column(self, name: str) -> int:
        """The index of the named value (``columns``)."""
        return self.columns.index(name)


SCHEMA: tuple[Channel, ...] = (
    Channel("sync/matrix", Kind.MATRIX, ("n+1", "n+1"), "D, D_ij = theta_i - theta_j (eq. 4)"),
    Channel("sync/graph_error", Kind.GRAPH, ("n+1",),
            "E = (A o D) 1 (eq. 5) for the rig's topology"),
    Channel("sync/errors", Kind.SYNC, ("m",), "the sync errors E_i in the scenario's reading"),
    Channel("sync/tracking", Kind.TRACKING, ("n",), "e_i = theta_0 - theta_i"),
    Channel("sync/J", Kind.COST, ("3",), "[J so far, time since the start (s), J weight]",
            ("J", "since_s", "weight")),
    Channel("leader/state", Kind.LEADER, ("2",), "[theta_0, omega_0]", ("theta", "omega")),
    Channel("motor/{i}/state", Kind.MOTOR, ("4",),
            "[theta_i, omega_i, u_i, age of the state (s)]", ("theta", "omega", "u", "age_s")),
    Channel("bus/stats", Kind.BUS, ("5+n",),
            "[load, frames/s, rejected, lost, reference frames/s, then per follower the "
            "reference age at use p50 (s)]",
            ("load", "frames_per_s", "rejected", "lost", "references_per_s")),
)  # fmt: skip
BY_KIND: dict[Kind, Channel] = {c.kind: c for c in SCHEMA}
#: the key of every kind that has one key (all but MOTOR)
KEYS: dict[Kind, str] = {c.kind: c.key for c in SCHEMA if not c.per_follower}

_DIM = re.compile(r"^(?:(\d+)|([nm])|([nm])\+(\d+)|(\d+)\+([nm]))$")


def size(dim: str, n: int, m: int) -> int:
    """One dimension of ``Channel.shape`` for n followers and m sync errors."""
    match = _DIM.match(dim)
    if match is None:
        raise ValueError(f"not a dimension: {dim!r}")
    const, var, var_a, const_a, const_b, var_b = match.groups()
    values = {"n": n, "m": m}
    if const is not None:
        return int(const)
    if var is not None:
        return values[var]
    if var_a is not None:
        return values[var_a] + int(const_a)
    return int(const_b) + values[var_b]


def motor_key(i: int) -> str:
    """The key of follower i's state."""
    return BY_KIND[Kind.MOTOR].key.format(i=i)


def markdown_table() -> str:
    """``SCHEMA`` as the markdown table of the docs."""
    lines = ["| key | kind | shape | values |", "|---|---|---|---|"]
    for c in SCHEMA:
        shape = " x ".join(c.shape)
        lines.append(f"| `{c.key}` | {c.kind.name} | {shape} | {c.content} |")
    return "\n".join(lines) + "\n"


class PayloadError(ValueError):
    """Bytes that are not a canflock payload."""


@dataclass(frozen=True)
class Payload:
    """A decoded payload."""

    kind: Kind
    seq: int
    bus_time: float
    array: np.ndarray


def encode(kind: Kind, seq: int, bus_time: float, array: np.ndarray) -> bytes:
    """The bytes of a payload; a vector is sent as one row."""
    a = np.asarray(array, dtype="<f8")
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.size > MAX_ELEMENTS:
        raise PayloadError(f"payload must be a vector or a matrix of at most {MAX_ELEMENTS} values")
    return (
        HEADER.pack(VERSION, int(kind), a.shape[0], a.shape[1], seq & 0xFFFFFFFF, bus_time)
        + np.ascontiguousarray(a).tobytes()
    )


def decode(data: bytes) -> Payload:
    """A payload from its bytes; PayloadError if they are not one."""
    if len(data) < HEADER.size:
        raise PayloadError(f"{len(data)} bytes is shorter than the header")
    version, kind, rows, cols, seq, bus_time = HEADER.unpack_from(data)
    if version != VERSION:
        raise PayloadError(f"unknown payload version {version}")
    try:
        k = Kind(kind)
    except ValueError:
        raise PayloadError(f"unknown payload kind {kind}") from None
    if len(data) != HEADER.size + 8 * rows * cols:
        raise PayloadError(f"{rows}x{cols} values need {HEADER.size + 8 * rows * cols} bytes")
    a = np.frombuffer(data, dtype="<f8", offset=HEADER.size).reshape(rows, cols)
    return Payload(k, seq, bus_time, a[0] if rows == 1 else a)
