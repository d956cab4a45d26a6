"""``canflock reproduce``: the paper's simulation section with figures, table and findings."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Experiments 1 and 2 under every reading (figures + report)",
        description="Run Experiment 1 (fixed parameters, APF) and Experiment 2 (varying "
        "parameters, APF+SMC against APF) for parameter sets A, B, C under the readings literal, "
        "b1, rel10 and km; write the paper's Figs. 4-12, results.json and report.md (the paper's "
        "claims beside the measured values, and what does not hold as printed).",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/reproduce"),
        help="output folder (default: runs/reproduce)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures (tables only)")
    p.add_argument(
        "--no-recording",
        action="store_true",
        help="skip recording.rrd (the headline run as the rig's rerun recording) and its "
        "screenshot figures/recording.png",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from canflock.cli.common import (
        UsageError,
        check_output_dir,
        fail_usage,
        progress_bar,
    )
    from canflock.cli.extras import require
    from canflock.studies.reproduce.runs import plan, reproduce

    out: Path = args.out
    try:
        if not args.no_figures:
            require("reproduce's figures", "plot", instead="or leave them out: --no-figures")
        if not args.no_recording:
            require("reproduce's recording", "rerun", instead="or leave it out: --no-recording")
        check_output_dir(out, "--out")
        out.mkdir(parents=True, exist_ok=True)
    except UsageError as exc:
        return fail_usage(exc)
    except OSError as exc:
        return fail_usage(UsageError(f"--out {out}: cannot be created: {exc.strerror or exc}"))
    n_runs = len(plan())
    n_figs = 0 if args.no_figures else 3 * (2 * 4 + 4 * 5) + 5
    n_rec = 0 if args.no_recording else 1
    start = time.perf_counter()
    with progress_bar(n_runs + n_figs + n_rec, "compiling") as advance:
        rep = reproduce(
            out,
            advance,  # type: ignore[arg-type]
            figures=not args.no_figures,
            recording=not args.no_recording,
        )
    took = time.perf_counter() - start
    print(f"canflock reproduce: {len(rep.runs)} runs, {len(rep.files)} files in {took:.1f} s")
    print(f"  report:  {out / 'report.md'}")
    print(f"  results: {out / 'results.json'}")
    if not args.no_figures:
        print(f"  figures: {out / 'figures'}")
    if rep.recording is not None:
        rec = rep.recording
        shot = "" if rec.png else f" (no screenshot: {rec.problem})"
        if rec.png and rec.renderer and "matplotlib" in rec.renderer:
            shot = f" (picture {rec.renderer})"
        print(f"  rerun:   {rec.rrd}{shot}")
    return 0
