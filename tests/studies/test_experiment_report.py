"""A sweep's report.md from synthetic plans and records: every section of the template (several
modes, measured modes, flagged points, failed runs, points not run, plots, an unfinished
sweep) against the text the report had before it was a template (``report_fixtures/``)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from canflock.studies.experiments.report import markdown

FIXTURES = Path(__file__).parent / "report_fixtures"
OUT = Path("/sweeps/synthetic")


def _point(pid: str, label: str, skipped: str | None = None, bound: Any = "default") -> Any:
    if bound == "default":
        bound = {"limit_s": 0.00027, "utilization": 0.73275, "delay_q99_s": 0.0}
    return {"id": pid, "label": label, "skipped": skipped, "bound": bound}


def _ok(pid: str, mode: str, rep: int, **row: Any) -> dict[str, Any]:
    base = {
        "J": 0.0085572575,
        "t_track_all_s_0.05": 0.1361,
        "latency_worst_p99_s": 0.000155,
        "bus_load": 0.73279,
        "safe_stops": 0,
        "flagged": False,
        "loop_lateness_p99_s": None,
        "status": "ok",
    }
    return {"point": pid, "mode": mode, "rep": rep, "status": "ok", "row": {**base, **row}}


def _failed(pid: str, mode: str, rep: int, **extra: Any) -> dict[str, Any]:
    return {"point": pid, "mode": mode, "rep": rep, "status": "failed", **extra}


def several_modes() -> tuple[dict[str, Any], list[dict[str, Any]], list[tuple[str, Path]]]:
    """Three modes (two measured), flagged and failed runs, a point not run, an unfinished
    sweep, a J of zero (no ratio), a point without the first mode, a point without a bound."""
    plan = {
        "name": "modes",
        "description": "",
        "base": "set-a",
        "modes": ["virtual", "realtime", "vcan"],
        "repetitions": 2,
        "seed": 3,
        "duration_s": None,
        "hash": "0123456789ab",
        "axes": [
            {"label": "delay", "kind": "delay", "values": [0.0, 0.002]},
            {"label": "layout", "kind": "key", "values": ["star", "ring"]},
            {"label": "zip", "kind": "key", "values": [True, 3]},
        ],
        "points": [
            _point("aa01", "delay=0 layout=star"),
            _point("bb02", "delay=0.002 layout=star", bound=None),
            _point("cc03", "delay=0 layout=ring", skipped="utilization 1.2 > 1.0"),
            _point("dd04", "delay=0.002 layout=ring", bound={"limit_s": math.nan}),
        ],
    }
    records = [
        _ok("aa01", "virtual", 0, label="delay=0 layout=star", flagged=True, J=0.0101),
        _ok("aa01", "virtual", 1, label="delay=0 layout=star", J=0.0123),
        _ok("bb02", "virtual", 0, label="delay=0.002 layout=star", J=0.0, bus_load=None),
        _failed("bb02", "virtual", 1, row={}),
        _failed("dd04", "virtual", 0, row={"label": "delay=0.002 layout=ring"}, error="E: y"),
        _ok(
            "aa01",
            "realtime",
            0,
            label="delay=0 layout=star",
            J=0.0202,
            loop_lateness_p99_s=0.00031,
            flagged=True,
        ),
        _failed("aa01", "realtime", 1, row={"label": "delay=0 layout=star"}, error="boom: x"),
        _ok(
            "bb02",
            "realtime",
            0,
            label="delay=0.002 layout=star",
            J=0.0311,
            **{"t_track_all_s_0.05": None},
        ),
        _ok("dd04", "realtime", 0, label="delay=0.002 layout=ring", J=123456.7),
        _ok("aa01", "vcan", 0, label="delay=0 layout=star", J=0.0199, safe_stops=2.5),
        _ok(
            "dd04",
            "vcan",
            1,
            label="delay=0.002 layout=ring",
            J=1.5e-7,
            latency_worst_p99_s=math.inf,
        ),
    ]
    plots = [
        ("J against delay", OUT / "plots" / "J-vs-delay.png"),
        ("reference latency (virtual)", OUT / "plots" / "latency-virtual.png"),
    ]
    return plan, records, plots


def one_mode() -> tuple[dict[str, Any], list[dict[str, Any]], list[tuple[str, Path]]]:
    """One virtual mode, every run ok, a description and a duration, no plots."""
    plan = {
        "name": "one",
        "description": "Two points, one mode",
        "base": "scenario.toml",
        "modes": ["virtual"],
        "repetitions": 1,
        "seed": 0,
        "duration_s": 5.0,
        "hash": "ffffffffffff",
        "axes": [{"label": "loss", "kind": "loss", "values": [0.0, 0.1]}],
        "points": [_point("p1", "loss=0"), _point("p2", "loss=0.1")],
    }
    records = [_ok("p1", "virtual", 0, label="loss=0"), _ok("p2", "virtual", 0, label="loss=0.1")]
    return plan, records, []


def nothing_run() -> tuple[dict[str, Any], list[dict[str, Any]], list[tuple[str, Path]]]:
    """A measured mode, no record yet, every point but one not run."""
    plan = {
        "name": "empty",
        "description": "Nothing ran",
        "base": "set-a",
        "modes": ["vcan"],
        "repetitions": 3,
        "seed": 10,
        "duration_s": 2,
        "hash": "abcdefabcdef",
        "axes": [],
        "points": [
            _point("e1", "bitrate=125000", skipped="not schedulable"),
            _point("e2", "bitrate=1000000"),
            _point("e3", "bitrate=50000", skipped="utilization 3.1 > 1.0"),
        ],
    }
    return plan, [], []


CASES = {"several-modes": several_modes, "one-mode": one_mode, "nothing-run": nothing_run}


@pytest.mark.parametrize("name", CASES)
def test_the_report_is_the_text_it_was(name: str) -> None:
    plan, records, plots = CASES[name]()
    expected = (FIXTURES / f"{name}.md").read_text(encoding="utf-8")
    assert markdown(OUT, plan, records, plots) == expected


def test_importing_the_report_and_its_plots_loads_no_matplotlib() -> None:
    """No backend is chosen at import time: the plots draw on Figures of their own."""
    code = (
        "import sys, canflock.studies.experiments.report, canflock.studies.experiments.plots\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
