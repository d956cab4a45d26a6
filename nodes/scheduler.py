"""A drift-free periodic scheduler for the node loops, and the statistics of its timing.

Deadlines are absolute and on a fixed grid, t_k = start_s + k * period_s, each computed from k
(never by adding periods up, which drifts by the rounding of every addition). ``wait()`` sleeps
until the next deadline and returns a ``Tick``. A wake-up later than one or more of the
following deadlines skips them (they are counted as overruns): the loop never runs a burst of
catch-up ticks, and the next tick lands on the grid again::

    sched = Scheduler(WallClock(), 1e-3)
    while not stop.is_set():
        tick = sched.wait()      # tick.index, tick.deadline, tick.lateness, tick.skipped
        ...                      # the node's work for control instant tick.deadline
        sched.tick_done()        # optional: records the work time
    print(sched.stats.format())
"""

from __future__ import annotations

import math
import random
from array import array
from dataclasses import dataclass
from typing import Any

import numpy as np

from canflock.nodes.clock import Clock

#: Samples kept exactly before the statistics switch to a uniform reservoir of this size
#: (65 s at 1 kHz; 512 KiB each for lateness and work time, so a day-long loop stays flat)
CAPACITY = 65_536


@dataclass(frozen=True, slots=True)
class Tick:
    """One period of a loop.

    index: k of the deadline; deadline: start_s + k * period_s (s); woke: clock time when the
    wait returned (s); lateness: woke - deadline (s); skipped: deadlines missed since the
    previous tick (index - previous index - 1; 0 on the first tick).
    """

    index: int
    deadline: float
    woke: float
    lateness: float
    skipped: int


class _Samples:
    """Values kept exactly up to ``capacity``, then a uniform reservoir of that size
    (Vitter's algorithm R); count, mean and max stay exact over all values."""

    def __init__(self, capacity: int, seed: int) -> None:
        self.capacity = capacity
        self.count = 0
        self.total = 0.0
        self.max = -math.inf
        self._kept = array("d")
        self._rng = random.Random(seed)

    def add(self, x: float) -> None:
        self.count += 1
        self.total += x
        self.max = max(self.max, x)
        if len(self._kept) < self.capacity:
            self._kept.append(x)
        else:
            j = self._rng.randrange(self.count)
            if j < self.capacity:
                self._kept[j] = x

    def values(self) -> np.ndarray:
        return np.array(self._kept, dtype=float)

    def quantiles(self, qs: tuple[float, ...]) -> list[float]:
        if not self._kept:
            return [math.nan] * len(qs)
        return [float(v) for v in np.quantile(self.values(), qs)]

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan


class LoopStats:
    """Lateness of every tick, overruns (skipped deadlines) and optionally work time.

    Memory is bounded: up to ``capacity`` samples of each are kept exactly, beyond that a
    uniform reservoir of ``capacity`` samples (percentiles then are estimates; count, overruns,
    mean and max stay exact). period_s, when given, turns work time into a share of the period.
    """

    def __init__(
        self, period_s: float | None = None, capacity: int = CAPACITY, seed: int = 0
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1 (got {capacity})")
        if period_s is not None and not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: must be > 0 (got {period_s})")
        self.period_s = period_s
        self.overruns = 0
        self._lateness = _Samples(capacity, seed)
        self._work = _Samples(capacity, seed + 1)

    @property
    def count(self) -> int:
        """Ticks recorded."""
        return self._lateness.count

    def record(self, lateness_s: float, skipped: int = 0) -> None:
        """One tick's lateness (s) and the deadlines it made the loop skip."""
        self._lateness.add(lateness_s)
        self.overruns += skipped

    def record_work(self, busy_s: float) -> None:
        """The time one tick's work took (s)."""
        self._work.add(busy_s)

    def lateness(self) -> np.ndarray:
        """The lateness samples kept (all of them up to the capacity), s."""
        return self._lateness.values()

    def work(self) -> np.ndarray:
        """The work-time samples kept, s."""
        return self._work.values()

    def summary(self) -> dict[str, Any]:
        """count, overruns, overrun_share (of the periods elapsed), lateness_{p50,p99,p999,max,
        mean}_s; with work recorded also work_{p50,p99,max,mean}_s and, with a period,
        work_share_{p50,p99,mean} (fraction of the period busy). NaN where nothing was recorded.
        """
        late = self._lateness
        p50, p99, p999 = late.quantiles((0.5, 0.99, 0.999))
        periods = late.count + self.overruns
        out: dict[str, Any] = {
            "count": late.count,
            "overruns": self.overruns,
            "overrun_share": self.overruns / periods if periods else math.nan,
            "lateness_p50_s": p50,
            "lateness_p99_s": p99,
            "lateness_p999_s": p999,
            "lateness_max_s": late.max if late.count else math.nan,
            "lateness_mean_s": late.mean,
        }
        work = self._work
        if work.count:
            w50, w99 = work.quantiles((0.5, 0.99))
            out |= {
                "work_count": work.count,
                "work_p50_s": w50,
                "work_p99_s": w99,
                "work_max_s": work.max,
                "work_mean_s": work.mean,
            }
            if self.period_s is not None:
                out |= {
                    "work_share_p50": w50 / self.period_s,
                    "work_share_p99": w99 / self.period_s,
                    "work_share_mean": work.mean / self.period_s,
                }
        return out

    def format(self) -> str:
        """One line for a report: ticks, overruns, lateness percentiles and work."""
        s = self.summary()
        share = s["overrun_share"]
        text = (
            f"{s['count']} ticks, {s['overruns']} overruns"
            f" ({0.0 if math.isnan(share) else 100 * share:.2f} %); lateness"
            f" p50 {duration(s['lateness_p50_s'])}, p99 {duration(s['lateness_p99_s'])},"
            f" p99.9 {duration(s['lateness_p999_s'])}, max {duration(s['lateness_max_s'])},"
            f" mean {duration(s['lateness_mean_s'])}"
        )
        if "work_p50_s" in s:
            text += f"; work p50 {duration(s['work_p50_s'])}, p99 {duration(s['work_p99_s'])}"
            if "work_share_mean" in s:
                text += (
                    f" ({100 * s['work_share_mean']:.1f} % of the period on average,"
                    f" {100 * s['work_share_p99']:.1f} % at p99)"
                )
        return text


def loop_line(stats: LoopStats | None) -> str:
    """``stats.format()``, or a note that the node kept no loop statistics."""
    return stats.format() if stats is not None else "no loop statistics"


def duration(seconds: float) -> str:
    """A duration in us, ms or s to three significant digits ("180 us", "1.20 ms")."""
    if math.isnan(seconds):
        return "n/a"
    mag = abs(seconds)
    value, unit = (
        (seconds * 1e6, "us")
        if mag < 1e-3
        else (seconds * 1e3, "ms")
        if mag < 1
        else (seconds, "s")
    )
    if value == 0:
        return f"0 {unit}"
    decimals = max(0, 2 - math.floor(math.log10(abs(value))))
    return f"{value:.{decimals}f} {unit}"


class Scheduler:
    """Absolute periodic deadlines t_k = start_s + k * period_s on ``clock``.

    start_s: the grid's origin (None: the clock's time at construction). Ticks begin with the
    first deadline not before construction, so two schedulers on a shared clock with the same
    start_s and period_s give the same index to the same deadline. ``stats`` (a LoopStats)
    records every tick's lateness, the skipped deadlines and, through ``tick_done()``, the time
    the work took.
    """

    def __init__(
        self,
        clock: Clock,
        period_s: float,
        start_s: float | None = None,
        stats: LoopStats | None = None,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: must be a finite number > 0 (got {period_s})")
        now = clock.now()
        if start_s is not None and not math.isfinite(start_s):
            raise ValueError(f"start_s: must be a finite number (got {start_s})")
        self.clock = clock
        self.period_s = float(period_s)
        self.start_s = now if start_s is None else float(start_s)
        self.stats = LoopStats(self.period_s) if stats is None else stats
        self._next = self.index_at(now)
        self._last: Tick | None = None
        self._skipped = 0  # deadlines skipped by the last wake-up, reported on the next tick
        self._working = False

    def deadline(self, k: int) -> float:
        """t_k = start_s + k * period_s, s (from k, so no drift however large k grows)."""
        return self.start_s + k * self.period_s

    def index_at(self, t: float) -> int:
        """The smallest k >= 0 with deadline(k) >= t."""
        x = (t - self.start_s) / self.period_s
        if x <= 0:
            return 0
        k = math.ceil(x)
        while k > 0 and self.deadline(k - 1) >= t:  # correct the rounding of the division
            k -= 1
        while self.deadline(k) < t:
            k += 1
        return k

    @property
    def next_deadline(self) -> float:
        """The deadline the next wait() sleeps until, s."""
        return self.deadline(self._next)

    @property
    def last(self) -> Tick | None:
        """The tick the last wait() returned (None before the first)."""
        return self._last

    def wait(self) -> Tick:
        """Sleep until the next deadline; the Tick of it.

        Deadlines that passed before the wake-up (woke > t_{k+1}, ...) are skipped: counted in
        stats.overruns at once and reported as ``skipped`` by the next tick, which is the first
        deadline not before the wake-up.
        """
        k = self._next
        deadline = self.deadline(k)
        self.clock.sleep_until(deadline)
        woke = self.clock.now()
        nxt = k + 1 if woke <= self.deadline(k + 1) else self.index_at(woke)
        missed = nxt - k - 1
        tick = Tick(k, deadline, woke, woke - deadline, self._skipped)
        self.stats.record(tick.lateness, missed)
        self._next, self._skipped, self._last, self._working = nxt, missed, tick, True
        return tick

    def tick_done(self) -> float:
        """Mark the end of the current tick's work; the time it took (clock time since the
        wake-up, s), recorded in stats. Once per tick, after wait()."""
        if self._last is None or not self._working:
            raise RuntimeError("tick_done() needs a tick: call wait() first, once per tick")
        self._working = False
        busy = self.clock.now() - self._last.woke
        self.stats.record_work(busy)
        return busy
