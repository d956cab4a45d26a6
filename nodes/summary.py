"""The summary of a demo run, from the files its nodes left in the run folder.

Every node writes ``nodes/<name>.json`` (statistics) when it stops and its samples in parts
while it runs (``canflock.nodes.samples``). From them: the synchronization metrics of the
control core on the followers' sampled angles (J, convergence, chattering), the reference
latency of every frame (the leader's send time joined with each follower's receive time by
sequence number), loop lateness, frames lost and rejected, and the bus's own statistics;
beside them the lockstep simulator's J for the same scenario and horizon.

A run of up to ``WINDOW_S`` is read whole. A longer one is read window by window, each
window ``FOLD_ROWS`` grid samples at a time, in bounded memory whatever its length (of each
node a fold's rows and a part at most): the metrics through ``SummaryStream`` (the same
figures up to the rounding of sums), the latencies into log-spaced histograms (percentiles
to 0.1 %, the maximum exact). Beside the whole run's metrics the summary gives J per
window, the demo's and the lockstep simulator's; the lockstep run covers at most
``LOCKSTEP_MAX_S`` (its memory grows with its length), and the J ratio compares the demo
over the same span.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from canflock.control.metrics import (
    MetricsConfig,
    Summary,
    SummaryStream,
    cost_J,
    summarize,
    sync_errors,
)
from canflock.nodes.samples import PartReader, has_samples, part_files, read_samples
from canflock.rig.rig import Rig

if TYPE_CHECKING:
    from canflock.control.simulate import Trajectory

#: the summary reads a run in windows of this many seconds (and gives J per window)
WINDOW_S = 300.0
#: a window is folded this many grid samples at a time (16 s at 1 kHz): what the summary
#: holds of each node, whatever the window
FOLD_ROWS = 16384
#: the longest lockstep run the summary compares with
LOCKSTEP_MAX_S = 1800.0


def _stats(folder: Path, name: str) -> dict[str, Any] | None:
    js = folder / f"{name}.json"
    return json.loads(js.read_text()) if js.exists() else None


def join_latency(
    leader: Mapping[str, np.ndarray], rx: Mapping[str, np.ndarray], aligned: bool = False
) -> np.ndarray:
    """Per received reference frame: receive time - the leader's send time of that frame
    (aligned: one per receive, NaN where no send matches; else only the matched ones).

    Frames carry an 8-bit counter: a frame received at time r with counter c is the leader's
    latest frame with counter c sent at or before r.
    """
    sent, counters = leader["ref_sent_at"], leader["ref_counter"].astype(np.int64)
    rc, rt = rx["rx_counter"].astype(np.int64), rx["rx_rx_timestamp"]
    out = np.full(rt.size, np.nan)
    for c in np.unique(rc):
        times = sent[counters == c]  # in send order, increasing
        sel = np.flatnonzero(rc == c)
        k = np.searchsorted(times, rt[sel], side="right") - 1
        ok = k >= 0
        out[sel[ok]] = rt[sel[ok]] - times[k[ok]]
    return out if aligned else out[np.isfinite(out)]


def _hold(t: np.ndarray, ts: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples (ts, v) at times t: the control held between ticks."""
    k = np.clip(np.searchsorted(ts, t + 1e-9, side="right") - 1, 0, v.size - 1)
    return v[k]


def _pct(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
        "n": int(x.size),
    }


def on_one_grid(
    dt: float, leader: Mapping[str, np.ndarray], motors: Sequence[Mapping[str, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """(t, theta) of a run's leader and motors on one grid of step dt up to the end of the
    shortest motor series: nodes skip the ticks they miss, so by time, not index; theta row 0
    the leader's reference."""
    end = min(float(a["sample_t"][-1]) for a in motors)
    t = np.arange(round(end / dt) + 1) * dt
    theta = np.empty((len(motors) + 1, t.size))
    theta[0] = np.interp(t, leader["ref_t"], leader["ref_theta"])
    for i, a in enumerate(motors):
        theta[i + 1] = np.interp(t, a["sample_t"], a["sample_theta"])
    return t, theta


def summarize_run(
    run: Path,
    rig: Rig,
    dead: dict[str, str],
    duration_s: float,
    window_s: float = WINDOW_S,
    progress: Callable[[int, int], object] | None = None,
    live: LiveSummary | None = None,
) -> dict[str, Any]:
    """The summary of the run folder ``run`` (see the module docstring); ``window_s``: how
    much of it is read at a time; ``progress(done, windows)`` after each window of a run
    read in windows; ``live``: what was folded of it while it ran (its window_s is used)."""
    nodes = run / "nodes"
    s = rig.scenario
    names = [f"motor-{i}" for i in range(1, s.n + 1)]
    out: dict[str, Any] = {
        "scenario": s.name,
        "followers": s.n,
        "dead": dead,
        "duration_s": duration_s,
    }
    ends = {name: _end(nodes, name) for name in ("leader", *names)}
    per_window = live.per_window if live is not None else max(1, round(window_s / s.dt))
    span = max((e for e in ends.values() if e is not None), default=0.0)
    if round(span / s.dt) + 1 <= per_window:
        metrics, latency = _whole(nodes, names, rig)
    else:
        motor_ends = [ends[name] for name in names]
        common = None if None in motor_ends or ends["leader"] is None else min(motor_ends)  # type: ignore[type-var]
        steps = round(common / s.dt) + 1 if common is not None else 0
        live = live or LiveSummary(nodes, rig, window_s)
        metrics, latency = live.finish(steps, progress)
    out["metrics"] = metrics
    out["latency_s"] = latency
    out["nodes"] = {name: _stats(nodes, name) for name in ("leader", *names)}
    bus = json.loads((run / "bus.json").read_text()) if (run / "bus.json").exists() else None
    out["bus"] = bus["bus"] if bus else None
    return out


def _end(nodes: Path, name: str) -> float | None:
    """The time of the node's last sample (its last parts only), None without samples."""
    key = "ref_t" if name == "leader" else "sample_t"
    for part in _last_parts(nodes, name):
        if part[key].size:
            return float(part[key][-1])
    return None


def _last_parts(nodes: Path, name: str) -> list[dict[str, np.ndarray]]:
    """The node's parts from the last one back (only as many as it takes to find rows: the
    last part of a node stopped right after one was cut may be empty)."""
    files = part_files(nodes, name)
    if not files:
        whole = read_samples(nodes, name)
        return [whole] if whole is not None else []
    out = []
    for p in reversed(files):
        with np.load(p) as z:
            out.append({k: z[k] for k in z.files})
        if any(v.size for k, v in out[-1].items() if k in ("ref_t", "sample_t")):
            break
    return out


def _lockstep(rig: Rig, horizon: float, cfg: MetricsConfig) -> Trajectory:
    from canflock.control.simulate import simulate  # numba: only for the end of a run

    s = rig.scenario
    return simulate(s.replace(duration_s=max(horizon, s.dt), metrics=cfg))


def _whole(nodes: Path, names: list[str], rig: Rig) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """Metrics and latencies of a run read whole."""
    s = rig.scenario
    leader = read_samples(nodes, "leader")
    motors = [read_samples(nodes, name) for name in names]
    have = [a for a in motors if a is not None and a["sample_t"].size]
    metrics = None
    if leader is not None and len(have) == s.n and leader["ref_t"].size:
        t, theta = on_one_grid(s.dt, leader, have)
        u = np.vstack([_hold(t, a["sample_t"], a["sample_u"]) for a in have])
        horizon = min(float(t[-1]), s.metrics.horizon_s or math.inf)
        cfg = replace(s.metrics, horizon_s=horizon)
        m = summarize(t, theta, u, cfg)
        lock = _lockstep(rig, horizon, cfg)
        k1 = int(np.searchsorted(t, horizon * (1 + 1e-12), side="right")) - 1
        metrics = _metrics(m, lock.summary(), m.J, [_window(0, k1, s.dt, m.J, lock, cfg)])
    latency: dict[str, Any] = {}
    for name, arrays in zip(names, motors, strict=True):
        if arrays is None or leader is None:
            continue
        lat = join_latency(leader, arrays)
        age = arrays["sample_ref_age"][np.isfinite(arrays["sample_ref_age"])]
        latency[name] = {"reference": _pct(lat), "age_at_use": _pct(age)}
    return metrics, latency


def _metrics(
    demo: Summary, lock: Summary, demo_J_compared: float, windows: list[dict[str, Any]]
) -> dict[str, Any]:
    return {
        "demo": demo.as_dict(),
        "lockstep": lock.as_dict(),
        "J_ratio": demo_J_compared / lock.J if lock.J > 0 else None,
        "windows": windows,
    }


def _window(
    k0: int, k1: int, dt: float, J: float, lock: Trajectory | None, cfg: MetricsConfig
) -> dict[str, Any]:
    """The J of the grid samples k0..k1 (and the interval joining k0 - 1 to k0): the demo's,
    and where the lockstep run covers it the lockstep's."""
    lock_J = None
    if lock is not None and k1 < lock.t.size:
        sl = slice(max(0, k0 - 1), k1 + 1)
        E = sync_errors(lock.theta[:, sl], cfg.sync_reading)
        lock_J = float(cost_J(E, lock.t[sl], cfg.weight_for(lock.scenario.n)))
    return {
        "t0_s": max(0, k0 - 1) * dt,
        "t1_s": k1 * dt,
        "J": J if math.isfinite(J) else None,
        "J_lockstep": lock_J,
        "J_ratio": J / lock_J if lock_J and math.isfinite(J) else None,
    }


class _Series:
    """One node's samples part by part, as windows of its rows around given times."""

    def __init__(self, reader: PartReader, t_key: str, keys: tuple[str, ...]) -> None:
        self.reader = reader
        self.t_key, self.keys = t_key, keys
        self.t = np.empty(0)
        self.cols = {k: np.empty(0) for k in keys}

    def covering(self, t_hi: float, final: bool = True) -> bool:
        """Read on until a row held lies beyond ``t_hi``: True then, or when the parts end
        (``final``: the run is over); False when a live run's parts so far end before."""
        while not self.t.size or self.t[-1] <= t_hi:
            part = self.reader.next()
            if part is None:
                return final
            self.t = np.concatenate((self.t, part[self.t_key]))
            for k in self.keys:
                self.cols[k] = np.concatenate((self.cols[k], part[k]))
        return True

    def forget_before(self, t_lo: float) -> None:
        """Drop the rows before ``t_lo``, keeping the last one at or before it (for holds
        and interpolation)."""
        k = max(0, int(np.searchsorted(self.t, t_lo, side="right")) - 1)
        self.t = self.t[k:]
        self.cols = {c: v[k:] for c, v in self.cols.items()}


class LiveSummary:
    """The summary of a run read window by window, in bounded memory, while it runs or after.

    ``advance()`` folds every window of ``window_s`` that all the nodes' parts so far cover,
    and every motor part whose leader frames have landed into the latency histograms; the
    demo calls it as the run goes on (``canflock.nodes.retention``), so that a part can be
    thinned once read. ``finish(steps)`` folds the rest once the run is over: the result is
    the one of reading the finished run window by window (``summarize_run``). ``consumed``
    says which parts every reader has read."""

    def __init__(
        self, nodes: Path, rig: Rig, window_s: float = WINDOW_S, fold_rows: int = FOLD_ROWS
    ) -> None:
        s = rig.scenario
        self.nodes, self.rig = nodes, rig
        self.fold_rows = max(1, fold_rows)
        self.names = [f"motor-{i}" for i in range(1, s.n + 1)]
        self.per_window = max(1, round(window_s / s.dt))
        self.readers: dict[str, list[PartReader]] = {}
        self.leader = _Series(self._reader("leader"), "ref_t", ("ref_theta",))
        self.motors = [
            _Series(self._reader(name), "sample_t", ("sample_theta", "sample_u"))
            for name in self.names
        ]
        self.latency = {
            name: _LatencyStream(self._reader(name), self._reader("leader")) for name in self.names
        }
        cap = s.metrics.horizon_s
        self.whole = SummaryStream(replace(s.metrics, horizon_s=cap))
        self.part = SummaryStream(
            replace(s.metrics, horizon_s=min(cap or math.inf, LOCKSTEP_MAX_S))
        )
        self.windows: list[tuple[int, int, float]] = []  # grid k0, k1 and the demo's J
        self.k0 = 0  # the next grid sample to fold
        self.w0, self._window_J = 0, 0.0  # the window it is in: its first sample, J so far
        self.folded_s = -math.inf  # the time of the last grid sample folded
        self._ended: dict[str, float] = {}  # nodes that stopped: the time of their last row

    def _reader(self, name: str) -> PartReader:
        reader = PartReader(self.nodes, name)
        self.readers.setdefault(name, []).append(reader)
        return reader

    def ended(self, name: str) -> None:
        """Node ``name`` stopped: its parts end where they end (the run goes on)."""
        end = _end(self.nodes, name)
        self._ended[name] = end if end is not None else -math.inf

    def consumed(self, name: str) -> list[tuple[Path, float]]:
        """The parts of ``name`` every reader has read: (file, time of its last row)."""
        readers = self.readers.get(name, [])
        if not readers:
            return []
        n = min(r.loaded for r in readers)
        return list(zip(readers[0].paths[:n], readers[0].ends[:n], strict=True))

    def advance(
        self,
        final: bool = False,
        last: int | None = None,
        progress: Callable[[], object] | None = None,
    ) -> None:
        """Fold the windows the parts so far cover (``final``: up to grid sample ``last``)
        and the latencies of the motor parts so far."""
        s = self.rig.scenario
        cap = s.metrics.horizon_s
        if last is not None:
            limit: float = last
        else:
            limit = math.floor(cap / s.dt * (1 + 1e-12)) if cap else math.inf
            for name, end in self._ended.items():  # the run's common end is before
                if name != "leader":
                    limit = min(limit, round(end / s.dt) if math.isfinite(end) else -1)
        series = (self.leader, *self.motors)
        while self.k0 <= limit:
            w1 = self.w0 + self.per_window - 1  # the window's last grid sample
            k1 = int(min(limit, w1, self.k0 + self.fold_rows - 1))
            if not final and k1 < min(w1, self.k0 + self.fold_rows - 1):
                break  # cut by the horizon: the end of the run folds it
            t = np.arange(self.k0, k1 + 1) * s.dt
            ends = self._ended
            if not all([x.covering(t[-1], final or x.reader.name in ends) for x in series]):
                break
            self._window_J += self._fold(t)
            self.k0, self.folded_s = k1 + 1, float(t[-1])
            if k1 == w1:
                self._close_window(progress)
        if final and self.k0 > self.w0:  # the last window, cut by the end of the run
            self._close_window(progress)
        for name, stream in self.latency.items():
            stream.advance(final or name in self._ended or "leader" in self._ended)

    def _close_window(self, progress: Callable[[], object] | None) -> None:
        self.windows.append((self.w0, self.k0 - 1, self._window_J))
        self.w0, self._window_J = self.k0, 0.0
        if progress is not None:
            progress()

    def _fold(self, t: np.ndarray) -> float:
        """Fold the grid samples at ``t``; the demo's J over them."""
        n = self.rig.scenario.n
        theta, u = np.empty((n + 1, t.size)), np.empty((n, t.size))
        theta[0] = np.interp(t, self.leader.t, self.leader.cols["ref_theta"])
        for i, m in enumerate(self.motors, start=1):
            theta[i] = np.interp(t, m.t, m.cols["sample_theta"])
            u[i - 1] = _hold(t, m.t, m.cols["sample_u"])
        before = self.whole.J_so_far
        self.whole.add(t, theta, u)
        self.part.add(t, theta, u)
        for x in (self.leader, *self.motors):
            x.forget_before(float(t[-1]))
        return self.whole.J_so_far - before

    def finish(
        self, steps: int, progress: Callable[[int, int], object] | None = None
    ) -> tuple[dict[str, Any] | None, dict[str, Any]]:
        """Metrics and latencies of the finished run; ``steps``: the common grid's length
        (0: a node left no samples, no metrics)."""
        s, nodes = self.rig.scenario, self.nodes
        latency: dict[str, Any] = {}
        if has_samples(nodes, "leader"):
            for name, stream in self.latency.items():
                stream.advance(final=True)
                if has_samples(nodes, name):
                    latency[name] = stream.result()
        if not steps:
            return None, latency
        horizon = min((steps - 1) * s.dt, s.metrics.horizon_s or math.inf)
        last = math.floor(horizon / s.dt * (1 + 1e-12))  # the last grid sample within it
        cfg = replace(s.metrics, horizon_s=horizon)
        compared = replace(cfg, horizon_s=min(horizon, LOCKSTEP_MAX_S))
        lock = _lockstep(self.rig, compared.horizon_s or horizon, compared)
        total = -(-(last + 1) // self.per_window)
        tick = None if progress is None else (lambda: progress(len(self.windows), total))
        self.advance(final=True, last=last, progress=tick)
        windows = [_window(k0, k1, s.dt, J, lock, cfg) for k0, k1, J in self.windows]
        return _metrics(self.whole.result(), lock.summary(), self.part.result().J, windows), latency


class Histogram:
    """Counts of positive durations in log-spaced bins (ratio 1.001: 0.1 %) from 100 ns to
    100 s, the minimum and maximum exact; percentiles read from the bins."""

    EDGES: Final = np.geomspace(1e-7, 100.0, int(np.log(1e9) / np.log(1.001)) + 1)

    def __init__(self) -> None:
        self.counts = np.zeros(self.EDGES.size + 1, dtype=np.int64)
        self.n = 0
        self.max = -math.inf

    def add(self, x: np.ndarray) -> None:
        x = x[np.isfinite(x)]
        if not x.size:
            return
        self.counts += np.bincount(np.searchsorted(self.EDGES, x), minlength=self.counts.size)
        self.n += int(x.size)
        self.max = max(self.max, float(x.max()))

    def percentile(self, q: float) -> float:
        """The q-th percentile: the geometric middle of its bin."""
        rank = q / 100 * (self.n - 1)
        k = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        lo = self.EDGES[k - 1] if k > 0 else 0.0
        hi = self.EDGES[k] if k < self.EDGES.size else self.max
        return float(min(math.sqrt(lo * hi) if lo > 0 else hi / 2, self.max))

    def summary(self) -> dict[str, float | None]:
        if not self.n:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        return {
            "p50": self.percentile(50),
            "p99": self.percentile(99),
            "max": self.max,
            "n": self.n,
        }


class _LatencyStream:
    """A motor's reference latency and age at use, its parts and the leader's streamed: the
    leader's frames are held from the motor's latest receive on, with the latest send time
    of each counter before them (which is all ``join_latency`` needs of them)."""

    def __init__(self, motor: PartReader, leader: PartReader) -> None:
        self.lat, self.age = Histogram(), Histogram()
        self.motor = motor
        self.leader = _Series(leader, "ref_sent_at", ("ref_counter",))
        self.before = np.full(256, np.nan)  # per 8-bit counter: its latest send before
        self._pending: dict[str, np.ndarray] | None = None  # read, its leader frames not in

    def advance(self, final: bool) -> None:
        """Join the motor's parts so far (``final``: all of them)."""
        while True:
            part = self._pending if self._pending is not None else self.motor.next()
            if part is None:
                return
            rt = part["rx_rx_timestamp"]
            if rt.size and not self.leader.covering(float(rt[-1]), final):
                self._pending = part
                return
            self._pending = None
            self.age.add(part["sample_ref_age"])
            if rt.size:
                self._join(part, rt)

    def _join(self, part: dict[str, np.ndarray], rt: np.ndarray) -> None:
        st, sc = self.leader.t, self.leader.cols["ref_counter"]
        got = join_latency({"ref_sent_at": st, "ref_counter": sc}, part, True)
        miss = ~np.isfinite(got)
        sent = self.before[part["rx_counter"][miss].astype(np.int64) & 0xFF]
        got[miss] = np.where(sent <= rt[miss], rt[miss] - sent, np.nan)
        self.lat.add(got)
        k = max(0, int(np.searchsorted(st, rt[-1], side="right")) - 1)
        np.fmax.at(self.before, sc[:k].astype(np.int64) & 0xFF, st[:k])
        self.leader.forget_before(float(rt[-1]))

    def result(self) -> dict[str, Any]:
        return {
            "reference": self.lat.summary(),
            "age_at_use": self.age.summary(),
            "resolution": "0.1 %",
        }
