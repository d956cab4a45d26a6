"""Worst-case response times of periodic CAN frames.

The revised analysis of Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
schedulability analysis: Refuted, revisited and revised", Real-Time Systems 35 (2007) 239-272,
for fixed-priority non-preemptive arbitration (lower identifier first). Frame m has
transmission time C_m, period T_m, queuing jitter J_m, deadline D_m; tau_bit = 1 / bitrate;
hp(m), lp(m) and hep(m) are the frames of higher, lower and higher-or-equal priority.

    B_m = max_{k in lp(m)} C_k                                      blocking
    t_m = B_m + sum_{k in hep(m)} ceil((t_m + J_k) / T_k) C_k       busy period, from t = C_m
    Q_m = ceil((t_m + J_m) / T_m)                                    instances in it
    w_m(q) = B_m + q C_m + sum_{k in hp(m)} ceil((w_m(q) + J_k + tau_bit) / T_k) C_k
    R_m = max_{q = 0 .. Q_m - 1} J_m + w_m(q) - q T_m + C_m

The fixed points are found by iteration from t = C_m and w = B_m + q C_m, in exact rational
arithmetic (every float input taken as the decimal it prints as, so 0.0025 s is 1/400 s and
ceil() does not round up on a boundary). The busy period converges when the utilization of
hep(m) is below 1; a frame whose hep(m) utilization is >= 1 has no bound (R = inf). Frames of
higher priority than the overload keep their finite bounds, since lower-priority traffic only
blocks them once.

The simulated segment shows the same: its queueing delay (``BusModel.snapshot()``) stays below
these bounds while hep(m) < 1, and grows without bound for the frames beyond the overload. The
8-follower demo at 1 kHz (9 eight-byte frames of 135 bits per ms: 1.2 ms of wire time per ms
at 1 Mbit/s) is such a set: its heartbeats and lower-priority frames wait for the whole run
(seen: queueing p99 5.5 s, max 9.9 s in a 10 s run), while its ``load``, averaged over the
start-up and stop of the rig, read 0.59; ``load_active`` (first frame to last) reads 1.0.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass
from fractions import Fraction

from canflock.sim_bus.config import Stuffing
from canflock.sim_bus.timing import check_data_len, fd_phase_bits, frame_bits


def _q(x: float) -> Fraction:
    """x as an exact fraction, floats read as the decimal they print as."""
    return Fraction(x) if isinstance(x, int) else Fraction(repr(float(x)))


@dataclass(frozen=True)
class FrameSpec:
    """A periodic (or sporadic, period = minimum interarrival) frame. Times in s.

    jitter_s: queuing jitter J (release to queued); deadline_s: None for the period.
    """

    name: str
    arbitration_id: int
    data_len: int
    period_s: float
    jitter_s: float = 0.0
    deadline_s: float | None = None
    extended: bool = False
    fd: bool = False

    def __post_init__(self) -> None:
        top = 0x1FFFFFFF if self.extended else 0x7FF
        if not 0 <= self.arbitration_id <= top:
            raise ValueError(f"{self.name}: arbitration_id {self.arbitration_id:#x} out of range")
        check_data_len(self.data_len, self.fd)
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"{self.name}: period_s must be finite and > 0")
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            raise ValueError(f"{self.name}: jitter_s must be finite and >= 0")
        d = self.deadline_s
        if d is not None and not (math.isfinite(d) and d > 0):
            raise ValueError(f"{self.name}: deadline_s must be finite and > 0")

    @property
    def D_s(self) -> float:
        """The deadline D in s (the period if none was given)."""
        return self.period_s if self.deadline_s is None else self.deadline_s

    @property
    def priority_key(self) -> int:
        """Smaller wins arbitration: the arbitration bits as one number.

        SFF: base ID, RTR (0); EFF: base ID, SRR (1), ID ext; so an SFF frame beats an EFF frame
        with the same base ID.
        """
        if self.extended:
            return (self.arbitration_id >> 18) << 19 | 1 << 18 | self.arbitration_id & 0x3FFFF
        return self.arbitration_id << 19


@dataclass(frozen=True)
class FrameBound:
    """The analysis of one frame. C_s, R_s, blocking_s (B), busy_period_s (t) in s.

    instances: Q, the instances of the frame in its priority-level busy period (0 if none).
    """

    spec: FrameSpec
    C_s: float
    R_s: float
    schedulable: bool
    instances: int
    blocking_s: float
    busy_period_s: float


@dataclass(frozen=True)
class Analysis:
    """The analysis of a frame set, frames in priority order (highest first).

    utilization: sum C / T of all frames; busy_period_s: the longest priority-level busy period.
    """

    bitrate: float
    utilization: float
    frames: list[FrameBound]
    schedulable: bool
    busy_period_s: float


def _ceil(x: Fraction) -> int:
    return -(-x.numerator // x.denominator)


def _transmission_time(
    spec: FrameSpec, bitrate: Fraction, data_bitrate: Fraction | None, stuffing: Stuffing
) -> Fraction:
    if spec.fd and data_bitrate is not None:
        nominal, fast = fd_phase_bits(spec.data_len, extended=spec.extended, stuffing=stuffing)
        return nominal / bitrate + fast / data_bitrate
    bits = frame_bits(spec.data_len, extended=spec.extended, fd=spec.fd, stuffing=stuffing)
    return bits / bitrate


def _bound(
    m: int, C: list[Fraction], T: list[Fraction], J: list[Fraction], tau: Fraction
) -> tuple[Fraction, int, Fraction] | None:
    """(R_m, Q_m, t_m) of the m-th frame in priority order, None if hep(m) saturates the bus."""
    if sum(C[k] / T[k] for k in range(m + 1)) >= 1:
        return None
    B = max(C[m + 1 :], default=Fraction(0))
    t = C[m]
    while True:
        t_next = B + sum(_ceil((t + J[k]) / T[k]) * C[k] for k in range(m + 1))
        if t_next == t:
            break
        t = t_next
    Q = _ceil((t + J[m]) / T[m])
    R = Fraction(0)
    for q in range(Q):
        w = B + q * C[m]
        while True:
            hp = sum(_ceil((w + J[k] + tau) / T[k]) * C[k] for k in range(m))
            w_next = B + q * C[m] + hp
            if w_next == w:
                break
            w = w_next
        R = max(R, J[m] + w - q * T[m] + C[m])
    return R, Q, t


def analyze(
    frames: Iterable[FrameSpec],
    bitrate: float,
    *,
    data_bitrate: float | None = None,
    stuffing: Stuffing = "worst",
) -> Analysis:
    """Worst-case response times (Davis et al. 2007, revised analysis). Rates in bit/s.

    C from timing.frame_bits (intermission included, as the paper's 13 bits include it); CAN
    FD frames switch to data_bitrate if given. stuffing "exact" is taken as "worst" (a bound
    over all payloads); "none" gives optimistic times, not a safe bound.
    Raises ValueError for two frames with the same arbitration bits.
    """
    if not bitrate > 0:
        raise ValueError(f"bitrate: must be > 0 (got {bitrate})")
    if data_bitrate is not None and not data_bitrate >= bitrate:
        raise ValueError(f"data_bitrate: must be >= bitrate (got {data_bitrate})")
    specs = sorted(frames, key=lambda f: f.priority_key)
    for a, b in itertools.pairwise(specs):
        if a.priority_key == b.priority_key:
            raise ValueError(
                f"frames {a.name!r} and {b.name!r} share identifier {a.arbitration_id:#x}"
            )
    mode: Stuffing = "worst" if stuffing == "exact" else stuffing
    rate = _q(bitrate)
    fast = None if data_bitrate is None else _q(data_bitrate)
    C = [_transmission_time(f, rate, fast, mode) for f in specs]
    T = [_q(f.period_s) for f in specs]
    J = [_q(f.jitter_s) for f in specs]
    tau = 1 / rate
    bounds = []
    for m, spec in enumerate(specs):
        blocking = float(max(C[m + 1 :], default=0))
        result = _bound(m, C, T, J, tau)
        if result is None:
            bound = FrameBound(spec, float(C[m]), math.inf, False, 0, blocking, math.inf)
        else:
            R, Q, t = result
            deadline = _q(spec.D_s)
            ok = deadline >= R
            bound = FrameBound(spec, float(C[m]), float(R), ok, Q, blocking, float(t))
        bounds.append(bound)
    return Analysis(
        bitrate=bitrate,
        utilization=float(sum((c / p for c, p in zip(C, T, strict=True)), Fraction(0))),
        frames=bounds,
        schedulable=all(b.schedulable for b in bounds),
        busy_period_s=max((b.busy_period_s for b in bounds), default=0.0),
    )
