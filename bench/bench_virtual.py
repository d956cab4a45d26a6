"""Benchmark: the virtual mode of ``canflock experiment`` on a 100-point sweep, against the plain
lockstep simulator on the same scenarios (the baseline, measured in the same run).

Set A (APF+SMC, reading b1), 10 s, 1 kHz, 4 followers; 25 bus settings (added delay d x
uniform jitter w, d, w in 0, 0.5, 1, 2, 5 ms) x 4 controllers (APF, APF+SMC sgn, APF+SMC with
a boundary layer, master-slave PID), over a process pool (spawn) of ``--jobs`` workers. Points
go out bus-major in chunks of 4, so the 4 controllers of a bus setting share its schedule (the
bus run does not depend on the controller; ``--cold`` makes every point run its own). Prints
the median time per point, the sweep's total (pool start included), the ratio to real time
(10 s per point), the ratio to the lockstep simulator, what one point spends its time on, and
the issue's target (100 points <= 30 s).

    .venv/bin/python bench/bench_virtual.py [--jobs 2] [--points 100] [--cold] [--quick]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import pickle
import statistics
import sys
import time
from collections.abc import Callable

DELAYS_MS = (0.0, 0.5, 1.0, 2.0, 5.0)
JITTERS_MS = (0.0, 0.5, 1.0, 2.0, 5.0)
CONTROLLERS = {
    "apf": ["controller.kind='apf'", "controller.k=30.0"],
    "apf_smc": [],
    "apf_smc_sat": ["controller.switching='sat'"],
    "pid": ["controller.kind='pid'"],
}


def bus_overrides(d_ms: float, w_ms: float) -> list[str]:
    """Added delay d, uniform jitter w: every frame and receiver gets d + U(0, w)."""
    d, w = d_ms / 1000, w_ms / 1000
    if w > 0:
        return [
            "bus.faults.delay.kind='uniform'",
            f"bus.faults.delay.low_s={d}",
            f"bus.faults.delay.high_s={d + w}",
        ]
    if d > 0:
        return ["bus.faults.delay.kind='fixed'", f"bus.faults.delay.value_s={d}"]
    return []


def points(n: int, duration_s: float) -> list[tuple[str, str, list[str]]]:
    """(bus label, controller, overrides), bus-major."""
    out = []
    for d in DELAYS_MS:
        for w in JITTERS_MS:
            for name, ctrl in CONTROLLERS.items():
                over = [f"scenario.duration_s={duration_s}", *bus_overrides(d, w), *ctrl]
                out.append((f"d={d}ms w={w}ms", name, over))
    return out[:n]


def _warm() -> None:
    """Pool initializer: imports and the numba caches, before the first point."""
    from canflock.control.simulate import simulate
    from canflock.rig import scenario_file
    from canflock.studies.experiments.virtual import run_virtual

    rig = scenario_file.load_rig("set-a", ["scenario.duration_s=0.01"])
    run_virtual(rig)
    simulate(rig.scenario)


Result = tuple[float, float, bool]  # seconds, J, ran its own bus schedule


def virtual_point(args: tuple[list[str], bool]) -> Result:
    """One point in the virtual mode, scenario file included (the whole PointResult is made
    and pickled, as the experiment runner sends it back)."""
    over, cold = args
    from canflock.rig import scenario_file
    from canflock.studies.experiments import virtual as netsim

    if cold:
        netsim._cached_schedule.cache_clear()
    misses = netsim._cached_schedule.cache_info().misses
    t0 = time.perf_counter()
    res = netsim.run_virtual(scenario_file.load_rig("set-a", over))
    pickle.dumps(res)
    own = netsim._cached_schedule.cache_info().misses > misses
    return time.perf_counter() - t0, float(res.metrics["J"]), own


def lockstep_point(args: tuple[list[str], bool]) -> Result:
    """The same scenario in the plain lockstep simulator (no network), scenario file and
    summary included."""
    over, _ = args
    from canflock.control.simulate import simulate
    from canflock.rig import scenario_file

    t0 = time.perf_counter()
    summary = simulate(scenario_file.load_rig("set-a", over).scenario).summary()
    return time.perf_counter() - t0, summary.J, False


def sweep(
    fn: Callable[[tuple[list[str], bool]], Result], tasks: list[tuple[list[str], bool]], jobs: int
) -> tuple[float, float, list[Result]]:
    """(seconds to start the pool, seconds for the whole sweep incl. the start, results)."""
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(jobs, initializer=_warm) as pool:
        pool.apply(time.perf_counter)  # the pool is up (every worker warmed)
        started = time.perf_counter() - t0
        out = pool.map(fn, tasks, chunksize=4)
    return started, time.perf_counter() - t0, out


def breakdown(over: list[str]) -> dict[str, float]:
    """Where one cold point spends its time (this process, median of 3)."""
    from canflock.control.netsim import simulate_network
    from canflock.rig import scenario_file
    from canflock.studies.experiments import virtual as netsim

    rig = scenario_file.load_rig("set-a", over)
    parts: dict[str, list[float]] = {k: [] for k in ("schedule", "views", "kernel", "summary")}
    for _ in range(3):
        netsim._cached_schedule.cache_clear()
        t0 = time.perf_counter()
        traffic, sched, _ = netsim.rig_schedule(rig)
        t1 = time.perf_counter()
        views = netsim.network_views(rig, traffic, sched)
        t2 = time.perf_counter()
        run = simulate_network(rig.scenario, views.views, rig.network.stop_gain)
        t3 = time.perf_counter()
        run.trajectory.summary()
        t4 = time.perf_counter()
        for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            parts[k].append(dt)
    out = {k: statistics.median(v) for k, v in parts.items()}
    out["frames"] = float(sched.stats.frames)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--points", type=int, default=100, help="sweep points (<= 100)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per point")
    ap.add_argument("--cold", action="store_true", help="no schedule shared between points")
    ap.add_argument("--quick", action="store_true", help="20 points of 2 s")
    args = ap.parse_args()
    if args.quick:
        args.points, args.duration = 20, 2.0
    pts = points(args.points, args.duration)
    tasks = [(over, args.cold) for _, _, over in pts]

    _warm()
    parts = breakdown(pts[4][2])  # d = 0, w = 0.5 ms, APF+SMC: a jittered bus
    v_start, v_total, v_out = sweep(virtual_point, tasks, args.jobs)
    l_start, l_total, l_out = sweep(lockstep_point, tasks, args.jobs)

    v_med = statistics.median(x[0] for x in v_out)
    l_med = statistics.median(x[0] for x in l_out)
    n = len(pts)
    real = args.duration * n
    print(
        f"virtual-mode benchmark: {n} points of set A, {args.duration:g} s, 1 kHz, 4 followers, "
        f"{args.jobs} workers (spawn), {'cold' if args.cold else 'schedules shared per bus'}"
    )
    print(
        f"one cold point, alone ({parts['frames']:.0f} frames on the bus): schedule "
        f"{parts['schedule'] * 1e3:.0f} ms ({parts['schedule'] / parts['frames'] * 1e6:.1f} us "
        f"per frame), views {parts['views'] * 1e3:.1f} ms, kernel {parts['kernel'] * 1e3:.1f} ms, "
        f"summary {parts['summary'] * 1e3:.1f} ms"
    )
    print(f"{'case (in the pool)':42s} {'median':>9s} {'min':>9s} {'max':>9s} {'points':>6s}")
    rows = (
        ("virtual, all points", [x[0] for x in v_out]),
        ("virtual, points running their schedule", [x[0] for x in v_out if x[2]]),
        ("virtual, points sharing one", [x[0] for x in v_out if not x[2]]),
        ("lockstep simulator (no network)", [x[0] for x in l_out]),
    )
    for name, times in rows:
        if times:
            print(
                f"{name:42s} {statistics.median(times) * 1e3:7.1f}ms {min(times) * 1e3:7.1f}ms "
                f"{max(times) * 1e3:7.1f}ms {len(times):6d}"
            )
    print(
        f"sweeps: virtual {v_total:.2f} s (pool start {v_start:.2f} s), lockstep {l_total:.2f} s "
        f"(pool start {l_start:.2f} s)"
    )
    print()
    print(
        f"virtual sweep: {v_total:.2f} s for {n} points = {real / v_total:.0f}x real time "
        f"({args.duration:g} s per point), {v_total / l_total:.1f}x the lockstep sweep; median "
        f"point {v_med * 1e3:.0f} ms vs {l_med * 1e3:.0f} ms in the lockstep simulator "
        f"({v_med / l_med:.1f}x)"
    )
    scale = 100 / n * (10.0 / args.duration)
    est = v_start + (v_total - v_start) * scale
    print(
        f"target: 100 points of 10 s <= 30 s: {est:.1f} s"
        f"{' (scaled)' if scale != 1 else ''}: {'met' if est <= 30.0 else 'MISSED'}"
    )
    by_ctrl = {
        c: [x[1] for (_, cc, _), x in zip(pts, v_out, strict=True) if cc == c] for c in CONTROLLERS
    }
    print("J over the bus settings (min / median / max): " + "; ".join(
        f"{c} {min(v):.4f} / {statistics.median(v):.4f} / {max(v):.4f}"
        for c, v in by_ctrl.items() if v
    ))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
