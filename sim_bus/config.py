"""Configuration of a bus segment: bit timing and the fault model of the simulated segment.

Plain frozen dataclasses (validated on construction, ``ValueError`` naming the key), read from
the ``[bus]`` table of a scenario file. The same configuration drives the real-time broker
(``canflock bus serve``) and the virtual-time bus used inside the lockstep simulator.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from canflock.sim_bus.url import BusUrlError, parse_url

STRICT_DATA = {"extra": "forbid", "allow_inf_nan": False}
Stuffing = Literal["worst", "exact", "none"]
DelayKind = Literal["none", "fixed", "uniform", "normal", "histogram"]


class BusConfigError(ValueError):
    """A bus setting that cannot be used: ``key: reason``."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def _nonneg(key: str, value: float) -> None:
    if not math.isfinite(value) or value < 0:
        raise BusConfigError(key, f"must be a finite number >= 0 (got {value})")


def _prob(key: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise BusConfigError(key, f"must be a probability in [0, 1] (got {value})")


@dataclass(frozen=True)
class Delay:
    """Added delivery delay per frame and receiver (on top of the modelled wire time).

    kind: none | fixed (value_s) | uniform (low_s..high_s) | normal (mean_s, std_s, truncated
    at 0) | histogram (bin edges edges_s, one weight per bin, uniform inside a bin).
    Delivery order per receiver is kept (a frame never overtakes an earlier one).
    """

    kind: DelayKind = "none"
    value_s: float = 0.0
    low_s: float = 0.0
    high_s: float = 0.0
    mean_s: float = 0.0
    std_s: float = 0.0
    edges_s: tuple[float, ...] = ()
    weights: tuple[float, ...] = ()

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if self.kind not in ("none", "fixed", "uniform", "normal", "histogram"):
            raise BusConfigError("kind", f"unknown delay kind {self.kind!r}")
        for key in ("value_s", "low_s", "high_s", "mean_s", "std_s"):
            _nonneg(key, getattr(self, key))
        if self.kind == "uniform" and self.high_s < self.low_s:
            raise BusConfigError("high_s", "must be >= low_s")
        if self.kind == "histogram":
            if len(self.edges_s) < 2 or len(self.weights) != len(self.edges_s) - 1:
                raise BusConfigError("weights", "a histogram needs n+1 edges and n weights")
            if any(b <= a for a, b in zip(self.edges_s, self.edges_s[1:], strict=False)):
                raise BusConfigError("edges_s", "must be strictly increasing")
            for e in self.edges_s:
                _nonneg("edges_s", e)
            if any(w < 0 for w in self.weights) or sum(self.weights) <= 0:
                raise BusConfigError("weights", "must be >= 0 with a positive sum")

    def sample(self, rng: random.Random) -> float:
        """One delay in s."""
        if self.kind == "none":
            return 0.0
        if self.kind == "fixed":
            return self.value_s
        if self.kind == "uniform":
            return rng.uniform(self.low_s, self.high_s)
        if self.kind == "normal":
            return max(0.0, rng.gauss(self.mean_s, self.std_s))
        k = rng.choices(range(len(self.weights)), weights=self.weights)[0]
        return rng.uniform(self.edges_s[k], self.edges_s[k + 1])

    @property
    def max_s(self) -> float:
        """An upper bound of the delay (inf for the normal distribution)."""
        return {
            "none": 0.0,
            "fixed": self.value_s,
            "uniform": self.high_s,
            "normal": math.inf if self.std_s > 0 else self.mean_s,
            "histogram": self.edges_s[-1] if self.edges_s else 0.0,
        }[self.kind]


@dataclass(frozen=True)
class Interference:
    """Traffic from a node outside the rig: a babbling node or interfering load.

    Sends ``arbitration_id`` with ``dlc`` bytes every ``period_s``, or often enough to take
    ``share`` of the bandwidth (0 < share <= 1; share 1 with a low id is a babbling idiot),
    between start_s and stop_s (None: to the end).

    name: the interfering node's name.
    """

    arbitration_id: int
    dlc: int = 8
    period_s: float | None = None
    share: float | None = None
    start_s: float = 0.0
    stop_s: float | None = None
    name: str = "interference"

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if not 0 <= self.arbitration_id <= 0x7FF:
            raise BusConfigError("arbitration_id", "must be a standard 11-bit identifier")
        if not 0 <= self.dlc <= 8:
            raise BusConfigError("dlc", "must be 0..8")
        if (self.period_s is None) == (self.share is None):
            raise BusConfigError("period_s", "give exactly one of period_s or share")
        if self.period_s is not None and not self.period_s > 0:
            raise BusConfigError("period_s", "must be > 0")
        if self.share is not None and not 0 < self.share <= 1:
            raise BusConfigError("share", "must be in (0, 1]")
        _nonneg("start_s", self.start_s)
        if self.stop_s is not None and self.stop_s < self.start_s:
            raise BusConfigError("stop_s", "must be >= start_s")


@dataclass(frozen=True)
class BusOff:
    """Force node ``node`` (its client name) into bus-off at ``at_s``.

    recover_after_s: None for automatic recovery (128 occurrences of 11 recessive bits, as
    ISO 11898-1) or a time after which the node rejoins.
    """

    node: str
    at_s: float
    recover_after_s: float | None = None

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _nonneg("at_s", self.at_s)
        if self.recover_after_s is not None:
            _nonneg("recover_after_s", self.recover_after_s)


@dataclass(frozen=True)
class Faults:
    """Faults of the simulated segment.

    loss: probability that a frame is lost for every receiver (the sender sees success);
    error_rate: probability that a transmission attempt is destroyed by an error frame, which
    every node sees, followed by automatic retransmission (TEC +8 for the sender, REC +1 for
    the receivers; bus-off past TEC 255); error_ids: restrict error frames to these ids (empty:
    all); seed: of every random draw of the segment.
    """

    delay: Delay = field(default_factory=Delay)
    loss: float = 0.0
    error_rate: float = 0.0
    error_ids: tuple[int, ...] = ()
    bus_off: tuple[BusOff, ...] = ()
    interference: tuple[Interference, ...] = ()
    seed: int = 0

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        _prob("loss", self.loss)
        _prob("error_rate", self.error_rate)
        if self.error_rate >= 1.0:
            raise BusConfigError("error_rate", "must be < 1 (every frame would be destroyed)")
        if self.seed < 0:
            raise BusConfigError("seed", "must be >= 0")


@dataclass(frozen=True)
class BusConfig:
    """A bus: its URL, bit timing and (for simbus) the fault model.

    url: the bus, socketcan:<ifname>, virtual:<name>, simbus:<name> or any python-can
    interface as <interface>:<channel>[?key=value&...] (``sim_bus.url``);
    bitrate: nominal (arbitration) bit rate in bit/s (classic CAN stops at 1 Mbit/s; higher
    values model a faster segment, e.g. for broker throughput tests); data_bitrate: CAN FD data
    phase;
    fd: the rig uses the CAN FD state layout; stuffing: worst-case, exact or no dynamic bit
    stuffing in the frame length; tx_queue: frames a node may have pending before its sends
    fail (counted as overflow).
    """

    url: str = "simbus:canflock"
    bitrate: int = 1_000_000
    data_bitrate: int = 2_000_000
    fd: bool = False
    stuffing: Stuffing = "worst"
    tx_queue: int = 1024
    faults: Faults = field(default_factory=Faults)

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        try:
            parse_url(self.url)
        except BusUrlError as exc:
            raise BusConfigError("url", str(exc)) from None
        if not 10_000 <= self.bitrate <= 100_000_000:
            raise BusConfigError("bitrate", f"must be 10 kbit/s .. 100 Mbit/s (got {self.bitrate})")
        if not self.bitrate <= self.data_bitrate <= 100_000_000:
            raise BusConfigError("data_bitrate", "must be between bitrate and 100 Mbit/s")
        if self.stuffing not in ("worst", "exact", "none"):
            raise BusConfigError("stuffing", "must be worst, exact or none")
        if self.tx_queue < 1:
            raise BusConfigError("tx_queue", "must be >= 1")


def faults_from_dict(data: Any) -> Faults:
    """Faults from plain data (a control request or a parsed table), validated."""
    if not isinstance(data, dict):
        raise BusConfigError("faults", "must be a table")
    unknown = set(data) - set(Faults.__dataclass_fields__)
    if unknown:
        raise BusConfigError(sorted(unknown)[0], "unknown fault setting")
    kw: dict[str, Any] = dict(data)
    if isinstance(kw.get("delay"), dict):
        delay: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in kw["delay"].items()
        }
        kw["delay"] = Delay(**delay)
    if "error_ids" in kw:
        kw["error_ids"] = tuple(kw["error_ids"])
    if "bus_off" in kw:
        kw["bus_off"] = tuple(BusOff(**b) for b in kw["bus_off"])
    if "interference" in kw:
        kw["interference"] = tuple(Interference(**b) for b in kw["interference"])
    return Faults(**kw)
