"""Benchmark: the lockstep simulator against a plain vectorized-numpy RK4 loop (the baseline).

One 10 s scenario of 4 followers at 1 kHz with 2 RK4 substeps (Experiment 2, set A, b1), and a
batch of 1000 such scenarios (random initial angles), each timed several times in this run;
prints medians, the ratio against the baseline measured in the same run, the ratio to real
time and the issue's targets (one scenario <= 10 ms, the batch <= 2 s).

    .venv/bin/python bench/bench_simulator.py [--repeat 5] [--batch 1000] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_loop import reference_loop

from canflock.control.scenario import Initial
from canflock.control.simulate import simulate, simulate_batch, summarize_batch
from canflock.rig import scenario_file


def timed(fn: Callable[[], object], repeat: int) -> list[float]:
    """Wall times of ``repeat`` calls."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs of the fast paths")
    ap.add_argument("--ref-repeat", type=int, default=3, help="timed runs of the baseline")
    ap.add_argument("--batch", type=int, default=1000, help="scenarios in the batch")
    ap.add_argument("--quick", action="store_true", help="small batch, one baseline run")
    args = ap.parse_args()
    if args.quick:
        args.batch, args.ref_repeat, args.repeat = 100, 1, 3

    base = scenario_file.load("set-a")
    rng = np.random.default_rng(0)
    theta0 = rng.uniform(-0.4, 0.0, size=(args.batch, 4))
    theta0[0] = base.initial.theta_rad
    scenarios = [base.replace(initial=Initial(tuple(map(float, row)))) for row in theta0]

    t0 = time.perf_counter()
    traj = simulate(base)  # compile (or load the numba cache) outside the timings
    warm = time.perf_counter() - t0

    ref_theta, _ = reference_loop(theta0[:1])
    diff = float(np.max(np.abs(ref_theta[0] - traj.theta[1:])))

    def batch_sim() -> None:
        for _ in simulate_batch(scenarios):
            pass

    results = {
        "one scenario, canflock": timed(lambda: simulate(base), args.repeat),
        "one scenario, numpy loop": timed(lambda: reference_loop(theta0[:1]), args.ref_repeat),
        f"batch of {args.batch}, canflock": timed(batch_sim, args.repeat),
        f"batch of {args.batch}, canflock + metrics": timed(
            lambda: summarize_batch(scenarios), max(1, args.repeat // 2)
        ),
        f"batch of {args.batch}, numpy loop": timed(lambda: reference_loop(theta0),
                                                    args.ref_repeat),
    }  # fmt: skip
    med = {k: statistics.median(v) for k, v in results.items()}
    one, one_ref = med["one scenario, canflock"], med["one scenario, numpy loop"]
    bat, bat_ref = (
        med[f"batch of {args.batch}, canflock"],
        med[f"batch of {args.batch}, numpy loop"],
    )
    sim_s = base.duration_s

    print(
        f"simulator benchmark: 10 s scenario, 4 followers, 1 kHz, 2 RK4 substeps "
        f"(first call incl. compile/cache load: {warm:.2f} s)"
    )
    print(f"kernel vs numpy loop on the same scenario: max |theta difference| = {diff:.2e} rad")
    print(f"{'case':42s} {'median':>10s} {'min':>10s} {'max':>10s}  runs")
    for name, vals in results.items():
        print(
            f"{name:42s} {med[name] * 1e3:8.2f}ms {min(vals) * 1e3:8.2f}ms "
            f"{max(vals) * 1e3:8.2f}ms  {len(vals)}"
        )
    print()
    print(
        f"one scenario: {one * 1e3:.2f} ms = {sim_s / one:.0f}x real time; "
        f"{one_ref / one:.0f}x faster than the numpy loop ({one_ref:.2f} s); "
        f"target <= 10 ms (1000x real time): {'met' if one <= 0.010 else 'MISSED'}"
    )
    scale = 1000 / args.batch
    print(
        f"batch of {args.batch}: {bat:.2f} s ({bat / args.batch * 1e3:.2f} ms per scenario); "
        f"{bat_ref / bat:.1f}x faster than the numpy loop ({bat_ref:.2f} s); target <= 2 s for "
        f"1000 (scaled: {bat * scale:.2f} s): {'met' if bat * scale <= 2.0 else 'MISSED'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
