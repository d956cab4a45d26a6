"""``canflock faults``: the fault campaign (see ``canflock.studies.faults.campaign``, played by
``canflock.studies.faults.run``)."""

from __future__ import annotations

import argparse
import datetime
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from canflock.cli.options import deprecated_alias

    p = sub.add_parser(
        "faults",
        help="the fault campaign: one demo run per fault, detection and outcome checked",
        description="Run the demo once per fault (kill -9 of every node and service, a frozen "
        "leader and follower, bus loss bursts, error-frame storms, a babbling node, bus-off, "
        "the zenoh router and the bridge restarted, a full disk), record what detects each "
        "fault and how fast (against its design bound, in heartbeat periods), check the "
        "outcome (who stops, who recovers, every file of the run folder reads back) and what "
        "data was lost. Writes faults.md (the table), faults.json and one run folder per fault. "
        "Exits 0 when every fault had its expected outcome, 1 otherwise, 2 on bad usage. "
        "The disk-full fault mounts a small tmpfs and needs root (--only to leave it out).",
    )
    p.add_argument(
        "scenario",
        nargs="?",
        default="set-a",
        metavar="SCENARIO",
        help="scenario file or preset (default: set-a)",
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (repeatable)")  # fmt: skip
    p.add_argument("--followers", type=int, default=2, metavar="N",
                   help="followers in the rig (default: 2)")  # fmt: skip
    deprecated_alias(p, "--motors", "followers")
    p.add_argument("--rate", type=float, default=RATE_HZ, metavar="HZ",
                   help=f"control and reference rate (default: {RATE_HZ:g} Hz, half the demo's: "
                   "a shared 2-core host keeps real time; no fault depends on it)")  # fmt: skip
    p.add_argument("--only", action="append", metavar="FAULT",
                   help="run only this fault (repeatable; see --list)")  # fmt: skip
    p.add_argument("--list", action="store_true", help="list the faults and exit")
    p.add_argument("--out", type=Path, help="campaign folder (default: runs/faults-<timestamp>)")
    p.set_defaults(func=_run)


RATE_HZ = 500.0


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, fail_usage
    from canflock.cli.extras import require
    from canflock.rig import scenario_file
    from canflock.studies.faults.campaign import campaign, probe_tmpfs, select
    from canflock.studies.faults.run import run_campaign, write_results

    try:
        if not 1 <= args.followers <= 8:
            raise UsageError(f"--followers: 1..8 (got {args.followers})")
        if not 50 <= args.rate <= 2000:
            raise UsageError(f"--rate: 50..2000 Hz (got {args.rate:g})")
        label, data = scenario_file.load_raw(args.scenario)
        overrides = [f"rates.control_hz={args.rate:g}", *args.overrides]
        data = scenario_file.apply_overrides(data, overrides)
        data = scenario_file.scale_followers(data, args.followers)
        rig = scenario_file.rig_from_dict(data, label)
        if rig.network.gateway_hop:
            raise UsageError("network.gateway_hop: the campaign runs the one-segment rig")
        faults = select(campaign(rig.scenario.n), args.only)
    except scenario_file.ScenarioFileError as exc:
        return fail_usage(UsageError(str(exc)))
    except UsageError as exc:
        return fail_usage(exc)
    except ValueError as exc:
        return fail_usage(UsageError(str(exc)))
    if args.list:
        for f in faults:
            print(f"{f.name:18s} {f.title}")
        return 0
    try:  # every fault's run has the bridge and the recorder
        require("faults", "zenoh", "rerun")
    except UsageError as exc:
        return fail_usage(exc)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = args.out or Path("runs") / f"faults-{stamp}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        if any(f.tmpfs_bytes for f in faults):  # fail now, not after the other faults ran
            probe_tmpfs(out)
    except OSError as exc:
        return fail_usage(UsageError(f"cannot create the campaign folder {out}: {exc}"))
    except RuntimeError as exc:
        return fail_usage(UsageError(f"{exc} (or leave it out: --only ...)"))
    rows = run_campaign(faults, rig, data, out, say=_say)
    print(write_results(out, rows, rig))
    failed = [r.name for r in rows if not r.ok]
    (log.warning if failed else log.info)(
        "%d/%d faults had their expected outcome%s; %s/faults.md", len(rows) - len(failed),
        len(rows), "; failed: " + ", ".join(failed) if failed else "", out,
    )  # fmt: skip
    return 1 if failed else 0


def _say(line: str) -> None:
    """A progress line of the campaign (the log: ``canflock faults: ...``)."""
    log.info("%s", line)
