"""``canflock simulate``: one scenario in the lockstep simulator, metrics on stdout."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.common import add_scenario_args

    p = sub.add_parser(
        "simulate",
        help="run a scenario in the lockstep simulator and print its metrics",
        description="Simulate a scenario (TOML file or preset) with the fixed-step RK4 plant and "
        "ZOH control, then print J, convergence times, chattering and the robustness check.",
    )
    add_scenario_args(p)
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--out", type=Path, help="also write trajectory.npz and metrics.json here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from canflock.cli.common import (
        UsageError,
        check_output_dir,
        fail_usage,
        load_scenario,
    )
    from canflock.control.simulate import robustness, simulate

    try:
        scenario = load_scenario(args)
        if args.out:
            check_output_dir(args.out, "--out")
    except UsageError as exc:
        return fail_usage(exc)
    traj = simulate(scenario)
    summary = traj.summary()
    rb = robustness(traj)
    result = {"scenario": scenario.name, "metrics": summary.as_dict(), "robustness": rb.as_dict()}
    if args.out:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(
                args.out / "trajectory.npz",
                t=traj.t,
                theta=traj.theta,
                omega=traj.omega,
                u=traj.u,
                current=traj.current,
                a=traj.a,
                b=traj.b,
            )
            (args.out / "metrics.json").write_text(json.dumps(result, indent=1))
        except OSError as exc:
            print(f"canflock: cannot write to {args.out}: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    _print(scenario.name, summary, rb)
    return 0


def _print(name: str, summary: object, rb: object) -> None:
    from rich.console import Console
    from rich.table import Table

    from canflock.control.metrics import Summary
    from canflock.control.robustness import Robustness

    assert isinstance(summary, Summary) and isinstance(rb, Robustness)

    def f(x: float) -> str:
        return f"{x:.4g}" if math.isfinite(x) else "never"

    console = Console()
    table = Table(
        title=f"{name}: J = {f(summary.J)} ({summary.sync_reading}, {summary.horizon_s:g} s)"
    )
    table.add_column("follower")
    for band in summary.bands_rad:
        table.add_column(f"in {band} rad after (s)")
    table.add_column("max |e| (rad)")
    table.add_column("steady |e| (rad)")
    table.add_column("TV(u) per s")
    for i in range(summary.max_abs.size):
        table.add_row(
            f"M{i + 1}",
            *(f(float(summary.t_track[b][i])) for b in summary.bands_rad),
            f(float(summary.max_abs[i])),
            f(float(summary.steady[i])),
            f(float(summary.chattering[i])),
        )
    console.print(table)
    console.print(
        "J by sync reading: " + ", ".join(f"{k} {f(v)}" for k, v in summary.J_by_reading.items())
    )
    if summary.diverged_at_s is not None:
        console.print(f"[red]diverged at t = {summary.diverged_at_s:.3f} s[/red]")
    for w in rb.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")
