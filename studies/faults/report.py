"""The campaign's faults.md: ``faults.md.j2`` filled from the table rows (``check.Row``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from canflock.studies.report import render

if TYPE_CHECKING:
    from canflock.studies.faults.check import Row

PACKAGE = __package__ or "canflock.studies.faults"


def markdown(rows: Sequence[Row], scenario: str, n: int, hb_s: float) -> str:
    """faults.md of a campaign on scenario ``scenario`` with ``n`` followers and a heartbeat
    period of ``hb_s``: a header and the table (times in ms and heartbeat periods)."""
    return render(PACKAGE, "faults.md.j2", rows=rows, scenario=scenario, n=n, hb_s=hb_s)
