"""The records of a sweep's output folder: ``results.jsonl`` (one JSON line per finished run,
appended as it finishes, the last record of a run wins), the file names of the folder and the
bins of the latency histograms the records carry.

Below ``run`` (which appends), ``report`` and ``plots`` (which read).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = "results.jsonl"
PLAN = "plan.json"
LATENCY_EDGES_S = np.geomspace(1e-6, 1.0, 121)  # latency histogram bins (results.jsonl)


def read_records(out: Path) -> list[dict[str, Any]]:
    """Every complete record of out/results.jsonl (a torn last line is left out)."""
    path = out / RESULTS
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and {"sweep", "point", "mode", "rep"} <= set(rec):
            records.append(rec)
    return records


def append_record(out: Path, record: Mapping[str, Any]) -> None:
    """One line, flushed and fsynced (after a newline if a crash left a torn line)."""
    path = out / RESULTS
    line = json.dumps(record, sort_keys=True, allow_nan=False) + "\n"
    with path.open("ab") as fh:
        if fh.tell() > 0:
            with path.open("rb") as rd:
                rd.seek(-1, os.SEEK_END)
                if rd.read(1) != b"\n":
                    fh.write(b"\n")
        fh.write(line.encode())
        fh.flush()
        os.fsync(fh.fileno())


def done_keys(records: list[dict[str, Any]], sweep_hash: str) -> set[tuple[str, str, int]]:
    """(point, mode, rep) of the runs that finished ok under this sweep hash."""
    last: dict[tuple[str, str, int], str] = {}
    for rec in records:
        if rec["sweep"] == sweep_hash:
            last[(rec["point"], rec["mode"], int(rec["rep"]))] = rec.get("status", "ok")
    return {k for k, status in last.items() if status == "ok"}
