"""Playing the whole campaign (``canflock faults``): one run per fault, judged; a fault that
failed on an overloaded host (a node that did not keep real time) runs once more; then the
campaign folder's faults.md (the table) and faults.json (every row with its figures).

Progress goes to a ``say`` callback, one line at a time (the command line prints it).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from canflock.rig.rig import Rig
from canflock.studies.faults.campaign import Fault, run_fault
from canflock.studies.faults.check import Row, judge
from canflock.studies.faults.report import markdown

OVERLOAD = 0.25  # a run in which a node overran this share of its periods did not keep real time


def overload(run: Path) -> str | None:
    """Which node of a run did not keep real time (overran > OVERLOAD of its periods)."""
    worst = None
    for p in sorted((run / "nodes").glob("*.json")):
        try:
            share = json.loads(p.read_text()).get("loop", {}).get("overrun_share") or 0.0
        except (ValueError, OSError, AttributeError):
            continue
        if share > OVERLOAD and (worst is None or share > worst[1]):
            worst = (p.stem, share)
    return None if worst is None else f"{worst[0]} overran {100 * worst[1]:.0f} % of its periods"


def run_campaign(
    faults: Sequence[Fault],
    rig: Rig,
    data: dict[str, Any],
    out: Path,
    say: Callable[[str], None] = lambda _line: None,
) -> list[Row]:
    """Run and judge every fault into ``out/<fault name>``; the table rows."""
    rows = []
    for k, fault in enumerate(faults, 1):
        say(f"[{k}/{len(faults)}] {fault.name}: {fault.title} ...")
        t0 = time.monotonic()
        fr = run_fault(fault, rig, data, out)
        row = judge(fr, rig)
        busy = overload(fr.run)
        if not row.ok and busy is not None:  # the host, not the rig, may have failed it: once more
            say(f"      failed on an overloaded host ({busy}): once more")
            fr = run_fault(fault, rig, data, out)
            row = judge(fr, rig)
            row.figures["rerun"] = f"the first run failed on an overloaded host ({busy})"
        rows.append(row)
        say(_done(row, time.monotonic() - t0))
    return rows


def _done(row: Row, seconds: float) -> str:
    """The progress line of a judged fault: the verdict, the time taken, the delays, the data
    lost."""
    verdict = "ok" if row.ok else "FAILED: " + "; ".join(row.failures)
    delays = ", ".join(
        f"{d.kind} {'-' if d.measured_s is None else f'{d.measured_s * 1e3:.0f} ms'}"
        for d in row.detections
    )
    return f"      {verdict} ({seconds:.0f} s) | {delays} | {row.data_lost}"


def write_results(out: Path, rows: Sequence[Row], rig: Rig) -> str:
    """faults.md and faults.json of the campaign in ``out``; the text of faults.md."""
    md = markdown(rows, rig.scenario.name, rig.scenario.n, rig.network.heartbeat_ms / 1000.0)
    (out / "faults.md").write_text(md)
    (out / "faults.json").write_text(json.dumps([r.as_dict() for r in rows], indent=1, default=str))
    return md
