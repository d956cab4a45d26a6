"""Metrics of synchronization over recorded trajectories (simulated or logged from a bus).

Arrays are time-last: angles ``theta`` are (..., n+1, T) with row 0 the leader reference,
``t`` is (T,). Leading dimensions (a batch of scenarios) are kept.

Tracking error e_i = theta_0 - theta_i (the controller's sign, eq. 13). Sync errors follow one
of four named readings of the paper (PAPER-NOTES):

=======  ==========================================================================
stop     E_i = theta_i - theta_{i+1}, i = 1..n-1 (Section V, dropping the undefined E_n)
wrap     stop, plus E_n = theta_n - theta_1
lead     stop, plus E_n = theta_n - theta_0
track    E_i = theta_i - theta_0, i = 1..n (eq. 6)
=======  ==========================================================================

J = w * integral_0^H sum_i |E_i| dt over a stated horizon H (the paper writes the integral to
infinity, which diverges whenever an error persists) with w = 0.25 in the paper (1/n).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from canflock.control.errors import ParamError, require_positive
from canflock.control.plants import STRICT_DATA

SyncReading = Literal["stop", "wrap", "lead", "track"]
SYNC_READINGS: tuple[SyncReading, ...] = ("stop", "wrap", "lead", "track")


@dataclass(frozen=True)
class MetricsConfig:
    """How a scenario is scored.

    sync_reading: which sync error J uses (default "stop", Section V's E_i = theta_i -
    theta_{i+1}); weight: w of J (None: 1/n, the paper's 0.25 for 4 followers); horizon_s:
    H of J and of every other metric (None: the whole run); bands_rad: convergence bands;
    steady_window_s: the final window of the steady-state error; eta: the margin of the
    sliding-mode reaching condition in the robustness check.
    """

    sync_reading: SyncReading = "stop"
    weight: float | None = None
    horizon_s: float | None = None
    bands_rad: tuple[float, ...] = (0.01, 0.05)
    steady_window_s: float = 1.0
    eta: float = 0.1

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if self.sync_reading not in SYNC_READINGS:
            raise ParamError(
                "sync_reading",
                f"unknown reading {self.sync_reading!r} (choose from {', '.join(SYNC_READINGS)})",
            )
        if self.weight is not None:
            require_positive("weight", self.weight)
        if self.horizon_s is not None:
            require_positive("horizon_s", self.horizon_s)
        if not self.bands_rad:
            raise ParamError("bands_rad", "needs at least one band")
        for k, band in enumerate(self.bands_rad):
            require_positive(f"bands_rad[{k}]", band)
        require_positive("steady_window_s", self.steady_window_s)
        require_positive("eta", self.eta)

    def weight_for(self, n: int) -> float:
        """w of J for n followers."""
        return self.weight if self.weight is not None else 1.0 / n


def tracking_errors(theta: np.ndarray) -> np.ndarray:
    """e_i = theta_0 - theta_i: (..., n+1, T) -> (..., n, T)."""
    return theta[..., :1, :] - theta[..., 1:, :]


def sync_errors(theta: np.ndarray, reading: SyncReading) -> np.ndarray:
    """Sync errors E in the named reading: (..., n+1, T) -> (..., m, T)."""
    f = theta[..., 1:, :]
    if reading == "track":
        return f - theta[..., :1, :]
    adjacent = f[..., :-1, :] - f[..., 1:, :]
    if reading == "stop":
        return adjacent
    if reading == "wrap":
        last = f[..., -1:, :] - f[..., :1, :]
    elif reading == "lead":
        last = f[..., -1:, :] - theta[..., :1, :]
    else:
        raise ParamError("sync_reading", f"unknown reading {reading!r}")
    return np.concatenate((adjacent, last), axis=-2)


def horizon_slice(t: np.ndarray, horizon_s: float | None) -> slice:
    """Samples with t <= t0 + horizon (all when None)."""
    if horizon_s is None:
        return slice(None)
    return slice(0, int(np.searchsorted(t, t[0] + horizon_s * (1 + 1e-12), side="right")))


def cost_J(E: np.ndarray, t: np.ndarray, weight: float) -> np.ndarray:
    """J = weight * integral sum_i |E_i| dt (trapezoid); inf where E holds non-finite values."""
    total = np.abs(E).sum(axis=-2)
    J = weight * np.trapezoid(total, t, axis=-1)
    return np.where(np.isfinite(J), J, np.inf)


def convergence_time(err: np.ndarray, t: np.ndarray, band: float) -> np.ndarray:
    """Time from which |err| stays within band to the end: (..., m, T) -> (..., m).

    0 if always within, inf if the last sample is out of band (or not finite).
    """
    outside = ~(np.abs(err) <= band)
    T = t.size
    # index of the last sample outside the band (-1 if none)
    rev = outside[..., ::-1]
    any_out = rev.any(axis=-1)
    last_out = T - 1 - rev.argmax(axis=-1)
    last_out = np.where(any_out, last_out, -1)
    idx = np.clip(last_out + 1, 0, T - 1)
    tc = np.where(last_out < 0, t[0], t[idx]) - t[0]
    return np.where(last_out >= T - 1, np.inf, tc)


def chattering(u: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Total variation of u per second: sum |u[k+1] - u[k]| / duration; (..., n, T) -> (..., n)."""
    duration = t[-1] - t[0]
    tv = np.abs(np.diff(u, axis=-1)).sum(axis=-1)
    return np.where(np.isfinite(tv), tv / duration, np.inf)


def steady_state_error(err: np.ndarray, t: np.ndarray, window_s: float) -> np.ndarray:
    """Mean |err| over the final window_s seconds: (..., m, T) -> (..., m)."""
    start = int(np.searchsorted(t, t[-1] - window_s, side="left"))
    tail = np.abs(err[..., start:])
    mean = tail.mean(axis=-1)
    return np.where(np.isfinite(mean), mean, np.inf)


def max_error(err: np.ndarray) -> np.ndarray:
    """max |err| over time, inf if any sample is not finite: (..., m, T) -> (..., m)."""
    finite = np.isfinite(err).all(axis=-1)
    return np.where(finite, np.abs(np.nan_to_num(err)).max(axis=-1), np.inf)


@dataclass(frozen=True)
class Summary:
    """The scores of one run (arrays per follower where it says so).

    J: in the configured reading; J_by_reading: every reading; t_track / t_sync: convergence
    time per band of the tracking errors (per follower) and of the sync errors (worst);
    chattering, steady, max_abs: per follower (tracking error); diverged_at_s: None or the time
    the state left the simulator's limit.
    """

    horizon_s: float
    sync_reading: SyncReading
    weight: float
    J: float
    J_by_reading: dict[str, float]
    bands_rad: tuple[float, ...]
    t_track: dict[float, np.ndarray]
    t_sync: dict[float, float]
    chattering: np.ndarray
    steady: np.ndarray
    max_abs: np.ndarray
    diverged_at_s: float | None = None

    def t_track_all(self, band: float) -> float:
        """Convergence time of the slowest follower for a band."""
        return float(np.max(self.t_track[band]))

    def as_dict(self) -> dict[str, object]:
        """JSON-ready plain values (inf becomes None)."""

        def clean(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {
            "horizon_s": self.horizon_s,
            "sync_reading": self.sync_reading,
            "weight": self.weight,
            "J": clean(self.J),
            "J_by_reading": {k: clean(v) for k, v in self.J_by_reading.items()},
            "t_track_s": {str(b): [clean(v) for v in self.t_track[b]] for b in self.bands_rad},
            "t_track_all_s": {str(b): clean(self.t_track_all(b)) for b in self.bands_rad},
            "t_sync_s": {str(b): clean(self.t_sync[b]) for b in self.bands_rad},
            "chattering_per_s": [clean(v) for v in self.chattering],
            "steady_state_error_rad": [clean(v) for v in self.steady],
            "max_error_rad": [clean(v) for v in self.max_abs],
            "diverged_at_s": self.diverged_at_s,
        }


def summarize(
    t: np.ndarray,
    theta: np.ndarray,
    u: np.ndarray,
    config: MetricsConfig,
    diverged_at_s: float | None = None,
) -> Summary:
    """Score one run: t (T,), theta (n+1, T) with row 0 the reference, u (n, T)."""
    n = theta.shape[-2] - 1
    sl = horizon_slice(t, config.horizon_s)
    t_h, th, u_h = t[sl], theta[..., sl], u[..., sl]
    e = tracking_errors(th)
    w = config.weight_for(n)
    J_all: dict[str, float] = {r: float(cost_J(sync_errors(th, r), t_h, w)) for r in SYNC_READINGS}
    E = sync_errors(th, config.sync_reading)
    return Summary(
        horizon_s=float(t_h[-1] - t_h[0]),
        sync_reading=config.sync_reading,
        weight=w,
        J=J_all[config.sync_reading],
        J_by_reading=J_all,
        bands_rad=config.bands_rad,
        t_track={b: convergence_time(e, t_h, b) for b in config.bands_rad},
        t_sync={
            b: float(np.max(convergence_time(E, t_h, b), initial=0.0)) for b in config.bands_rad
        },
        chattering=chattering(u_h, t_h),
        steady=steady_state_error(e, t_h, config.steady_window_s),
        max_abs=max_error(e),
        diverged_at_s=diverged_at_s,
    )


class SummaryStream:
    """``summarize`` of a run that arrives in consecutive pieces, in bounded memory.

    ``add(t, theta, u)`` takes the next samples (t increasing, continuing the previous piece);
    ``result()`` gives the Summary ``summarize`` would give for all of them at once, up to the
    rounding of sums taken piece by piece (J, chattering). Only the last sample and the final
    ``steady_window_s`` are kept between pieces.
    """

    def __init__(self, config: MetricsConfig) -> None:
        self.config = config
        self._t0: float | None = None
        self._t_end = -np.inf  # the last sample taken (within the horizon)
        self._done = False  # past the horizon
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None  # t, theta, u
        self._J: dict[str, float] = dict.fromkeys(SYNC_READINGS, 0.0)
        self._tv: np.ndarray | None = None
        self._max: np.ndarray | None = None
        self._finite: np.ndarray | None = None
        # per band: time of the sample after the last one outside (nan: none yet), and
        # whether the latest sample was outside
        self._after_out: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._sync_after_out: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._tail_t = np.empty(0)
        self._tail_e: np.ndarray | None = None
        self.n: int | None = None

    def add(self, t: np.ndarray, theta: np.ndarray, u: np.ndarray) -> None:
        """The next samples: t (T,), theta (n+1, T) with row 0 the reference, u (n, T)."""
        if self._done or t.size == 0:
            return
        if self._t0 is None:
            self._t0 = float(t[0])
            self.n = theta.shape[-2] - 1
        if self.config.horizon_s is not None:
            end = self._t0 + self.config.horizon_s * (1 + 1e-12)
            k = int(np.searchsorted(t, end, side="right"))
            if k < t.size:
                self._done = True
                t, theta, u = t[:k], theta[..., :k], u[..., :k]
            if t.size == 0:
                return
        n = theta.shape[-2] - 1
        w = self.config.weight_for(n)
        if self._last is not None:  # the interval joining the previous piece to this one
            lt, lth, lu = self._last
            t = np.concatenate(([lt], t))
            theta = np.concatenate((lth[:, None], theta), axis=1)
            u = np.concatenate((lu[:, None], u), axis=1)
            first = 1
        else:
            first = 0
        for r in SYNC_READINGS:
            self._J[r] += float(cost_J(sync_errors(theta, r), t, w)) if t.size > 1 else 0.0
        tv = np.abs(np.diff(u, axis=-1)).sum(axis=-1)
        self._tv = tv if self._tv is None else self._tv + tv
        e = tracking_errors(theta)[:, first:]
        E = sync_errors(theta, self.config.sync_reading)[:, first:]
        t_new = t[first:]
        finite = np.isfinite(e).all(axis=-1)
        peak = np.abs(np.nan_to_num(e)).max(axis=-1)
        self._finite = finite if self._finite is None else self._finite & finite
        self._max = peak if self._max is None else np.maximum(self._max, peak)
        for b in self.config.bands_rad:
            self._after_out[b] = _outside(self._after_out.get(b), e, t_new, b)
            self._sync_after_out[b] = _outside(self._sync_after_out.get(b), E, t_new, b)
        self._tail_t = np.concatenate((self._tail_t, t_new))
        self._tail_e = e if self._tail_e is None else np.concatenate((self._tail_e, e), axis=1)
        keep = int(np.searchsorted(self._tail_t, t_new[-1] - self.config.steady_window_s, "left"))
        self._tail_t, self._tail_e = self._tail_t[keep:], self._tail_e[:, keep:]
        self._last = (float(t[-1]), theta[:, -1].copy(), u[:, -1].copy())
        self._t_end = float(t[-1])

    @property
    def J_so_far(self) -> float:
        """J (in the configured reading) of what was added so far."""
        return self._J[self.config.sync_reading]

    def result(self, diverged_at_s: float | None = None) -> Summary:
        """The Summary of everything added (at least one sample)."""
        if self._t0 is None or self.n is None or self._tail_e is None:
            raise ValueError("no samples were added")
        assert self._tv is not None and self._max is not None and self._finite is not None
        duration = self._t_end - self._t0
        J = {r: float(v) if np.isfinite(v) else np.inf for r, v in self._J.items()}
        tv = self._tv
        start = int(np.searchsorted(self._tail_t, self._t_end - self.config.steady_window_s))
        mean = np.abs(self._tail_e[:, start:]).mean(axis=-1)
        return Summary(
            horizon_s=float(duration),
            sync_reading=self.config.sync_reading,
            weight=self.config.weight_for(self.n),
            J=J[self.config.sync_reading],
            J_by_reading=J,
            bands_rad=self.config.bands_rad,
            t_track={b: _settled(*self._after_out[b], self._t0) for b in self.config.bands_rad},
            t_sync={
                b: float(np.max(_settled(*self._sync_after_out[b], self._t0), initial=0.0))
                for b in self.config.bands_rad
            },
            chattering=np.where(np.isfinite(tv), tv / duration, np.inf),
            steady=np.where(np.isfinite(mean), mean, np.inf),
            max_abs=np.where(self._finite, self._max, np.inf),
            diverged_at_s=diverged_at_s,
        )


def _outside(
    state: tuple[np.ndarray, np.ndarray] | None, err: np.ndarray, t: np.ndarray, band: float
) -> tuple[np.ndarray, np.ndarray]:
    """``convergence_time``'s running state: per row, the time of the sample after the last
    one outside the band (NaN: none outside yet) and whether the latest sample is outside."""
    m = err.shape[0]
    after, pending = state if state is not None else (np.full(m, np.nan), np.zeros(m, bool))
    after, pending = after.copy(), pending.copy()
    outside = ~(np.abs(err) <= band)
    # a sample outside at the end of the previous piece: this piece's first sample follows it
    after[pending] = t[0]
    any_out = outside.any(axis=-1)
    last = t.size - 1 - outside[:, ::-1].argmax(axis=-1)
    inside_after = any_out & (last < t.size - 1)
    after[inside_after] = t[np.minimum(last[inside_after] + 1, t.size - 1)]
    pending = np.where(any_out, last == t.size - 1, False)
    return after, pending


def _settled(after: np.ndarray, pending: np.ndarray, t0: float) -> np.ndarray:
    """Convergence times from ``_outside``'s state: 0 if never outside, inf if the last
    sample is outside."""
    tc = np.where(np.isnan(after), 0.0, after - t0)
    return np.where(pending, np.inf, tc)
