"""``canflock experiment``: run a sweep into tables, plots and a report; list; re-report."""

from __future__ import annotations

import argparse
import logging
import signal
from pathlib import Path

log = logging.getLogger(__name__)

DESCRIPTION = """\
Run every point of a sweep file (a base scenario and the axes to vary: delay, jitter, loss,
error frames, bit rate, interference, reference and control rates, followers, controller and
gains) for its repetitions, in virtual time (the bus model with the network lockstep), as the
multi-process demo on the simulated bus (realtime) or on SocketCAN vcan0 (vcan). The sweep
file's format is described in canflock.rig.sweep; see the shipped ones with
`canflock experiment list` (their files are in canflock/rig/sweeps/).
"""

EPILOG = """\
forms:
  canflock experiment SWEEP [options]   run a sweep (a TOML file or a shipped sweep's name)
  canflock experiment list              the shipped sweeps
  canflock experiment report DIR        write the tables, plots and report of DIR again

Every finished run is appended to DIR/results.jsonl at once: run the same command again to
resume an interrupted sweep (--fresh starts over). Ctrl-C stops after the run in progress
(a realtime or vcan run in progress is dropped: the signal reaches its processes too);
twice stops at once. The folder then holds results.csv and results.json (one row per run:
every input and metric, the response-time bound of the bus analysis and a flag where a
measured latency exceeds it), plots/ and report.md.

exit codes: 0 every run ok, 1 some run failed, 2 a bad sweep or option (nothing ran),
130 interrupted (resume by running it again).
"""


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.rig.sweep import MODES

    p = sub.add_parser(
        "experiment",
        help="run a sweep of points (virtual time, real processes or vcan) into tables, "
        "plots and a report",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sweep", metavar="SWEEP", help="sweep file or shipped sweep; or list, report")
    p.add_argument("folder", nargs="?", metavar="DIR", help="(report) the sweep's output folder")
    p.add_argument(
        "--out", type=Path, help="output folder (default: runs/experiments/<sweep name>)"
    )
    p.add_argument("--mode", choices=MODES, help="run every point in this mode (not the file's)")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="virtual runs in N processes (realtime and vcan runs are always one at a time)",
    )
    p.add_argument("--fresh", action="store_true", help="forget the folder's earlier runs")
    p.add_argument("--repetitions", type=int, metavar="R", help="repetitions (not the file's)")
    p.add_argument(
        "--rrd", dest="rrd_per_point", action="store_true",
        help="one .rrd recording per point (rep 0)",
    )  # fmt: skip
    p.add_argument(
        "--dry-run", action="store_true", help="check the sweep and list its points; run nothing"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, fail_usage

    try:
        if args.sweep == "list":
            _no_folder(args)
            return _list()
        if args.sweep == "report":
            if args.folder is None:
                raise UsageError("experiment report: give the sweep's output folder (DIR)")
            return _report(Path(args.folder))
        _no_folder(args)
        return _run(args)
    except UsageError as exc:
        return fail_usage(exc)


def _no_folder(args: argparse.Namespace) -> None:
    from canflock.cli.common import UsageError

    if args.folder is not None:
        raise UsageError(f"experiment: unexpected argument {args.folder!r}")


def _list() -> int:
    from canflock.rig.sweep import SweepError, load_sweep, shipped_names

    for name in shipped_names():
        try:
            s = load_sweep(name)
        except SweepError as exc:
            print(f"{name:22s} (broken: {exc})")
            continue
        axes = ", ".join(a.label for a in s.axes)
        print(
            f"{name:22s} {'+'.join(s.modes):17s} {s.n_points:3d} points x {s.repetitions} "
            f"({axes}): {s.description}"
        )
    return 0


def _report(out: Path) -> int:
    from canflock.cli.common import UsageError
    from canflock.studies.experiments.report import ReportError, write_report

    try:
        files = write_report(out)
    except ReportError as exc:
        raise UsageError(str(exc)) from None
    print(f"canflock experiment report: {len(files)} files in {out}; see {out / 'report.md'}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, check_output_dir, progress_bar
    from canflock.cli.extras import require
    from canflock.nodes.stop import Stop
    from canflock.rig.sweep import SweepError
    from canflock.studies.experiments.modes import NO_VCAN, ModeUnavailable
    from canflock.studies.experiments.plan import load_plan
    from canflock.studies.experiments.results import done_keys, read_records
    from canflock.studies.experiments.run import run_sweep

    if args.jobs < 1:
        raise UsageError(f"--jobs: must be >= 1 (got {args.jobs})")
    if args.repetitions is not None and args.repetitions < 1:
        raise UsageError(f"--repetitions: must be >= 1 (got {args.repetitions})")
    try:
        plan = load_plan(
            args.sweep,
            modes=(args.mode,) if args.mode else None,
            repetitions=args.repetitions,
        )
    except SweepError as exc:
        raise UsageError(str(exc)) from None
    sweep = plan.sweep
    out: Path = args.out or Path("runs") / "experiments" / sweep.name
    runs = list(plan.runs())
    if args.dry_run:
        for p in plan.points:
            why = f"  (not run: {p.skipped})" if p.skipped else ""
            print(f"{p.id}  {p.label}{why}")
        print(
            f"{sweep.name}: {len(plan.points)} points, {len(runs)} runs ({', '.join(sweep.modes)})"
        )
        return 0
    require("experiment's plots", "plot")
    if args.rrd_per_point:
        require("experiment --rrd", "rerun")
    check_output_dir(out, "--out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot be created: {exc.strerror or exc}") from None
    done = set() if args.fresh else done_keys(read_records(out), sweep.hash)
    todo = sum(1 for p, m, r in runs if (p.id, m, r) not in done)
    if done:
        log.info("resuming: %d of %d runs done", len(runs) - todo, len(runs))

    def notice() -> None:
        log.warning("stopping after this run (Ctrl-C again: now)")

    stop = Stop((signal.SIGINT,), escalate=True, notice=notice)
    try:
        with stop.installed(), progress_bar(todo, sweep.name) as advance:
            outcome = run_sweep(
                plan,
                out,
                jobs=args.jobs,
                fresh=args.fresh,
                rrd=True if args.rrd_per_point else None,
                progress=advance,  # type: ignore[arg-type]
                stop=stop,
            )
    except ModeUnavailable as exc:
        text = str(exc)
        if text == NO_VCAN:
            text = text.replace("SWEEP", args.sweep).replace("OUT", str(out))
        raise UsageError(text) from None
    return _summary(out, outcome)


def _summary(out: Path, outcome: object) -> int:
    from canflock.studies.experiments.report import load
    from canflock.studies.experiments.run import Outcome

    assert isinstance(outcome, Outcome)
    plan, records = load(out)
    failed = sum(r.get("status") != "ok" for r in records)
    flagged = sum(bool(r["row"].get("flagged")) for r in records if r.get("status") == "ok")
    print(
        f"canflock experiment: {plan['name']}: {len(records)} of {outcome.total} runs in the "
        f"tables ({outcome.ran} now, {outcome.already} before), {failed} failed, "
        f"{flagged} flagged"
    )
    print(f"  report:  {out / 'report.md'}")
    print(f"  results: {out / 'results.csv'}, {out / 'results.json'}")
    if outcome.interrupted:
        log.warning("interrupted; run the same command again to resume")
        return 130
    return 1 if failed else 0
