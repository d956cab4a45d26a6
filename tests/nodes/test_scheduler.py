"""Clocks and the periodic scheduler, driven by a stepped clock (no wall-clock assertions)."""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import pytest

from canflock.nodes import clock as clock_mod
from canflock.nodes.clock import (
    Clock,
    SteppedClock,
    WallClock,
    reduce_timer_slack,
    timer_slack_ns,
)
from canflock.nodes.scheduler import LoopStats, Scheduler, Tick, duration

P = 1e-3


class OversleepingClock(SteppedClock):
    """A stepped clock whose next sleep wakes ``late`` seconds after its target."""

    def __init__(self, start: float = 0.0) -> None:
        super().__init__(start)
        self.late = 0.0

    def sleep_until(self, t: float) -> None:
        super().sleep_until(t)
        self.advance(self.late)
        self.late = 0.0


# --- clocks --------------------------------------------------------------------------------


def test_stepped_clock_moves_only_forward() -> None:
    c = SteppedClock(2.0)
    assert c.now() == 2.0
    c.sleep_until(3.5)
    assert c.now() == 3.5
    c.sleep_until(1.0)  # the past: no change
    assert c.now() == 3.5
    c.advance(0.25)
    assert c.now() == 3.75
    with pytest.raises(ValueError, match="dt"):
        c.advance(-1.0)


def test_clocks_satisfy_the_protocol() -> None:
    clocks: list[Clock] = [SteppedClock(), WallClock()]
    for c in clocks:
        assert isinstance(c.now(), float)


class FakeTime:
    """A time source that moves by ``step`` per read and by the requested amount per sleep."""

    def __init__(self, t: float, step: float) -> None:
        self.t, self.step, self.sleeps = t, step, []

    def __call__(self) -> float:
        self.t += self.step
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s


def test_wall_clock_sleeps_then_spins(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeTime(100.0, 1e-6)
    monkeypatch.setattr(clock_mod.time, "sleep", fake.sleep)
    c = WallClock(spin_s=200e-6, base=fake, offset=5.0)
    assert c.now() == pytest.approx(105.0 + 1e-6)
    target = c.now() + 0.01
    c.sleep_until(target)
    assert len(fake.sleeps) == 1
    assert fake.sleeps[0] == pytest.approx(0.01 - 200e-6, abs=3e-6)
    assert c.now() >= target
    assert c.now() - target < 20e-6  # the spin stops within a few reads of the fake clock
    fake.sleeps.clear()
    c.sleep_until(c.now() - 1.0)  # the past returns at once
    assert fake.sleeps == []


def test_wall_clock_sleeps_again_when_woken_early(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeTime(0.0, 1e-7)
    monkeypatch.setattr(clock_mod.time, "sleep", lambda s: fake.sleep(s / 2))  # wakes early
    c = WallClock(spin_s=0.0, base=fake)
    c.sleep_until(1.0)
    assert len(fake.sleeps) > 3 and c.now() >= 1.0


def test_wall_clock_validates() -> None:
    with pytest.raises(ValueError, match="spin_s"):
        WallClock(spin_s=-1.0)
    with pytest.raises(ValueError, match="offset"):
        WallClock(offset=math.nan)


def test_reduce_timer_slack_sets_the_calling_thread_only() -> None:
    seen: dict[str, object] = {}

    def body() -> None:
        seen["before"] = timer_slack_ns()
        seen["ok"] = reduce_timer_slack(1000)
        seen["after"] = timer_slack_ns()

    main_before = timer_slack_ns()
    th = threading.Thread(target=body)
    th.start()
    th.join()
    assert isinstance(seen["ok"], bool)
    if seen["ok"]:
        assert seen["after"] == 1000
        assert timer_slack_ns() == main_before
    with pytest.raises(ValueError, match="ns"):
        reduce_timer_slack(-1)


def test_reduce_timer_slack_without_prctl_returns_false(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(clock_mod.sys, "platform", "darwin")
    assert reduce_timer_slack() is False
    assert timer_slack_ns() is None


# --- scheduler on a stepped clock ----------------------------------------------------------


@pytest.mark.slow
def test_deadlines_stay_on_the_grid_over_200_000_ticks() -> None:
    # 200 s at 1 kHz: the sum of the periods is already ~20 000 ulps off (1 M ticks: 150 000)
    n, start = 200_000, 12.345
    c = SteppedClock(start)
    sched = Scheduler(c, P)
    index, deadline, lateness, skipped = [], [], [], 0
    for _ in range(n):
        tick = sched.wait()
        index.append(tick.index)
        deadline.append(tick.deadline)
        lateness.append(tick.lateness)
        skipped += tick.skipped
    assert index == list(range(n)) and skipped == 0
    deadlines, late = np.array(deadline), np.array(lateness)
    exact = start + np.arange(n) / 1000  # k / 1000 correctly rounded, then one addition
    assert np.all(np.abs(deadlines - exact) <= 2 * np.spacing(exact))
    assert c.now() == deadlines[-1] == start + (n - 1) * P
    assert not late.any()
    # adding the period up instead would have drifted by many ulps
    acc = start
    for _ in range(n - 1):
        acc += P
    assert abs(acc - deadlines[-1]) > 100 * np.spacing(deadlines[-1])
    s = sched.stats.summary()
    assert (s["count"], s["overruns"], s["lateness_max_s"]) == (n, 0, 0.0)


def test_on_time_ticks_have_zero_lateness() -> None:
    c = SteppedClock(1.0)
    sched = Scheduler(c, 0.01, start_s=1.5)
    ticks = [sched.wait() for _ in range(5)]
    assert [t.index for t in ticks] == [0, 1, 2, 3, 4]
    assert [t.deadline for t in ticks] == [1.5 + k * 0.01 for k in range(5)]
    assert all(t.lateness == 0.0 and t.skipped == 0 and t.woke == t.deadline for t in ticks)


def test_late_wake_by_two_and_a_half_periods_skips_two_deadlines() -> None:
    c = OversleepingClock()
    sched = Scheduler(c, P)
    first = sched.wait()
    c.late = 2.5 * P
    late = sched.wait()
    assert late.index == 1 and late.lateness == pytest.approx(2.5 * P) and late.skipped == 0
    assert sched.stats.overruns == 2  # deadlines 2 and 3 passed during the late wake-up
    after = sched.wait()
    assert after.index == 4 and after.skipped == 2
    assert after.deadline == 4 * P and after.lateness == 0.0  # back on the grid
    assert sched.wait().index == 5
    assert first.index == 0 and sched.stats.count == 4


def test_work_overrun_skips_to_the_grid_without_a_burst() -> None:
    c = SteppedClock()
    sched = Scheduler(c, P)
    sched.wait()
    c.advance(3.5 * P)  # the work of tick 0 took 3.5 periods: deadlines 1, 2, 3 passed
    tick = sched.wait()
    assert tick.index == 1 and tick.lateness == pytest.approx(2.5 * P)
    nxt = sched.wait()
    assert (nxt.index, nxt.skipped, nxt.deadline, nxt.lateness) == (4, 2, 4 * P, 0.0)
    assert sched.stats.overruns == 2


def test_a_wake_exactly_on_the_next_deadline_skips_nothing() -> None:
    c = SteppedClock()
    sched = Scheduler(c, 0.25)
    sched.wait()
    c.advance(0.5)  # exactly on deadline 2 after waking for deadline 1
    assert sched.wait().index == 1
    tick = sched.wait()
    assert (tick.index, tick.skipped, tick.lateness) == (2, 0, 0.0)
    assert sched.stats.overruns == 0


def test_ticks_start_at_the_first_deadline_not_before_construction() -> None:
    c = SteppedClock(10.0)
    sched = Scheduler(c, 0.3, start_s=9.0)  # deadlines 9.0, 9.3, ..., 9.9, 10.2
    assert sched.next_deadline == pytest.approx(10.2)
    tick = sched.wait()
    assert tick.index == 4 and tick.skipped == 0 and sched.stats.overruns == 0
    on_grid = Scheduler(SteppedClock(10.0), 0.25, start_s=9.0)
    assert on_grid.wait().index == 4  # 9.0 + 4 * 0.25 == 10.0: due now, not skipped
    assert Scheduler(SteppedClock(10.0), 0.3, start_s=11.0).wait().deadline == 11.0


def test_index_at_inverts_deadline_under_rounding() -> None:
    sched = Scheduler(SteppedClock(), 0.1, start_s=0.0)
    for k in range(0, 5000, 7):
        t = sched.deadline(k)
        assert sched.index_at(t) == k
        assert sched.index_at(np.nextafter(t, math.inf)) == k + 1
    assert sched.index_at(-3.0) == 0


def test_tick_done_records_work() -> None:
    c = SteppedClock()
    sched = Scheduler(c, P)
    with pytest.raises(RuntimeError, match="wait"):
        sched.tick_done()
    for busy in (0.1e-3, 0.2e-3, 0.3e-3):
        sched.wait()
        c.advance(busy)
        assert sched.tick_done() == pytest.approx(busy)
    with pytest.raises(RuntimeError):
        sched.tick_done()
    s = sched.stats.summary()
    assert s["work_count"] == 3
    assert s["work_p50_s"] == pytest.approx(0.2e-3)
    assert s["work_max_s"] == pytest.approx(0.3e-3)
    assert s["work_share_mean"] == pytest.approx(0.2)
    assert s["work_share_p50"] == pytest.approx(0.2)
    assert "% of the period" in sched.stats.format()


def test_scheduler_validates() -> None:
    with pytest.raises(ValueError, match="period_s"):
        Scheduler(SteppedClock(), 0.0)
    with pytest.raises(ValueError, match="start_s"):
        Scheduler(SteppedClock(), 1.0, start_s=math.inf)


# --- statistics ----------------------------------------------------------------------------


def test_stats_percentiles_of_known_samples() -> None:
    stats = LoopStats(period_s=P)
    for k in range(1, 1001):
        stats.record(k * 1e-6, skipped=1 if k % 250 == 0 else 0)
    s = stats.summary()
    assert (s["count"], s["overruns"]) == (1000, 4)
    assert s["overrun_share"] == pytest.approx(4 / 1004)
    assert s["lateness_p50_s"] == pytest.approx(500.5e-6)
    assert s["lateness_p99_s"] == pytest.approx(990.01e-6)
    assert s["lateness_p999_s"] == pytest.approx(999.001e-6)
    assert s["lateness_max_s"] == pytest.approx(1000e-6)
    assert s["lateness_mean_s"] == pytest.approx(500.5e-6)
    assert "work_p50_s" not in s
    line = stats.format()
    assert "\n" not in line
    assert line.startswith("1000 ticks, 4 overruns (0.40 %)")
    assert "p99 990 us" in line and "max 1.00 ms" in line


def test_empty_stats_are_nan() -> None:
    s = LoopStats().summary()
    assert s["count"] == 0 and math.isnan(s["lateness_p99_s"]) and math.isnan(s["lateness_max_s"])
    assert "n/a" in LoopStats().format()


def test_reservoir_bounds_memory_and_keeps_exact_totals() -> None:
    rng = np.random.default_rng(1)
    values = rng.random(50_000)
    stats = LoopStats(capacity=1000)
    for v in values:
        stats.record(float(v))
    kept = stats.lateness()
    assert kept.size == 1000 and stats.count == 50_000
    assert np.isin(kept, values).all()
    s = stats.summary()
    assert s["lateness_max_s"] == values.max()
    assert s["lateness_mean_s"] == pytest.approx(values.mean(), rel=1e-12)
    assert s["lateness_p50_s"] == pytest.approx(0.5, abs=0.06)  # a uniform sample of U(0, 1)
    assert s["lateness_p99_s"] == pytest.approx(0.99, abs=0.02)
    # late samples are kept too (not only the first 1000)
    assert np.isin(kept, values[-10_000:]).sum() > 100


def test_stats_validate() -> None:
    with pytest.raises(ValueError, match="capacity"):
        LoopStats(capacity=0)
    with pytest.raises(ValueError, match="period_s"):
        LoopStats(period_s=-1.0)


def test_duration_format() -> None:
    assert duration(180e-6) == "180 us"
    assert duration(12.5e-6) == "12.5 us"
    assert duration(1.2e-3) == "1.20 ms"
    assert duration(2.5) == "2.50 s"
    assert duration(0.0) == "0 us"
    assert duration(0.5e-6) == "0.500 us"
    assert duration(math.nan) == "n/a"


# --- one smoke test on the wall clock (function only, no timing bounds) ---------------------


def test_wall_clock_scheduler_smoke() -> None:
    sched = Scheduler(WallClock(), P)
    ticks: list[Tick] = []
    for _ in range(5):
        ticks.append(sched.wait())
        sched.tick_done()
    assert all(t.lateness >= 0 for t in ticks)
    idx = [t.index for t in ticks]
    assert idx == sorted(set(idx))
    assert all(b.deadline > a.deadline and b.woke >= a.woke for a, b in itertools.pairwise(ticks))
    assert sched.stats.count == 5
