"""`canflock experiment`: sweep files, expansion, resume, tables, report, flags, CLI.

The runs here use fake mode functions (deterministic, no clock): the real modes are tested in
test_experiment_modes.py.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from canflock.cli.main import main
from canflock.rig.sweep import SweepError, shipped_names, toml_literal
from canflock.sim_bus.config import Delay
from canflock.studies.experiments import modes as em
from canflock.studies.experiments import report as report_module
from canflock.studies.experiments import run as er
from canflock.studies.experiments.modes import RunRequest
from canflock.studies.experiments.plan import Plan, bound_of, delay_q99, load_plan
from canflock.studies.experiments.point import PointResult
from canflock.studies.experiments.report import write_report
from canflock.studies.experiments.results import RESULTS, read_records
from canflock.studies.experiments.run import run_sweep

SMALL = """
name = "small"
base = "set-a"
repetitions = 2
seed = 5
duration_s = 1.0

[set]
rates.control_hz = 500.0

[[axis]]
kind = "delay"
values = [0.0, 0.002]

[[axis]]
kind = "loss"
values = [0.0, 0.1]
"""


#: the tests that look at the plots; the others check tables and text and skip drawing them
#: (about a second a PNG)
DRAWS_PLOTS = {
    "test_report_is_recreated_from_results_jsonl",
    "test_several_modes_are_compared_per_point",
}


@pytest.fixture(autouse=True)
def _plots_only_where_looked_at(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    if request.node.originalname not in DRAWS_PLOTS:
        monkeypatch.setattr(report_module, "write_plots", lambda out, plan, records: [])


def sweep_file(tmp_path: Path, text: str = SMALL, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _delay_s(req: RunRequest) -> float:
    d = req.rig.bus.faults.delay
    return {"fixed": d.value_s, "uniform": (d.low_s + d.high_s) / 2}.get(d.kind, 0.0)


def fake_mode(req: RunRequest) -> PointResult:
    """Deterministic in (point, seed): J grows with the delay, latency = 100 us + delay."""
    rng = np.random.default_rng([req.seed, int(req.point, 16)])
    delay = _delay_s(req)
    n = req.rig.scenario.n
    J = 0.01 + 10 * delay + 1e-4 * rng.random()
    metrics = {
        "J": J,
        "J_by_reading": {"stop": J, "mean": 2 * J},
        "t_track_all_s": {"0.01": 0.4 + delay, "0.05": 0.1 + delay},
        "t_sync_s": {"0.01": 0.3, "0.05": None},
        "steady_state_error_rad": [1e-4 * (i + 1) for i in range(n)],
        "max_error_rad": [0.4] * n,
        "chattering_per_s": [0.0] * n,
        "diverged_at_s": None,
    }
    latency = {i: 1e-4 + delay + 1e-6 * rng.random(40) for i in range(1, n + 1)}
    return PointResult(
        mode=req.mode,
        metrics=metrics,
        reference_latency_s=latency,
        loop_lateness_s=None,
        bus_load=0.1 * n,
        frames_lost=int(1000 * req.rig.bus.faults.loss),
        frames_rejected=0,
        safe_stops=0,
        extra={"note": "fake"},
    )


def late_mode(req: RunRequest) -> PointResult:
    """Every reference frame 50 ms late: beyond any bound of set A."""
    r = fake_mode(req)
    r.reference_latency_s = {i: x + 0.05 for i, x in r.reference_latency_s.items()}
    return r


class Counting:
    """Records the runs it is asked for; raises KeyboardInterrupt at call ``interrupt_at``."""

    def __init__(self, interrupt_at: int | None = None, fail: str | None = None) -> None:
        self.calls: list[tuple[str, str, int]] = []
        self.interrupt_at = interrupt_at
        self.fail = fail

    def __call__(self, req: RunRequest) -> PointResult:
        self.calls.append((req.point, req.mode, req.rep))
        if self.interrupt_at is not None and len(self.calls) == self.interrupt_at:
            raise KeyboardInterrupt
        if self.fail is not None and req.label == self.fail:
            raise RuntimeError("the rig fell over")
        return fake_mode(req)


def small_plan(tmp_path: Path, text: str = SMALL) -> Plan:
    return load_plan(str(sweep_file(tmp_path, text)))


# --- parsing and validation ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('base = "set-a"\ncolour = 1\n', "sweep.toml: colour: unknown key"),
        ('mode = "virtual"\n', "sweep.toml: base: missing"),
        ('base = "nope.toml"\n', "sweep.toml: base 'nope.toml': "),
        ('base = "set-a"\nmode = "fast"\n', "sweep.toml: mode: unknown mode 'fast'"),
        ('base = "set-a"\nrepetitions = 0\n', "sweep.toml: repetitions: must be >= 1"),
        ('base = "set-a"\n[[axis]]\nvalues = [1]\n', "sweep.toml: axis 1: needs key = ..."),
        (
            'base = "set-a"\n[[axis]]\nkey = "bus.faults.loss"\nvalues = []\n',
            "sweep.toml: axis 1 key 'bus.faults.loss' values: must be a non-empty array",
        ),
        (
            'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = [0.1]\nrange = {start = 0, '
            "stop = 1, num = 2}\n",
            "sweep.toml: axis 1 (loss): give values = [...] or range",
        ),
        (
            'base = "set-a"\nzip = true\n[[axis]]\nkind = "loss"\nvalues = [0.0, 0.1]\n'
            '[[axis]]\nkind = "delay"\nvalues = [0.0]\n',
            "sweep.toml: zip: zipped axes need equal lengths (axis 1: 2, axis 2: 1)",
        ),
        (
            'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = [0.0]\n[[axis]]\n'
            'key = "bus.faults.loss"\nlabel = "loss"\nvalues = [0.1]\n',
            "sweep.toml: axis 2: label 'loss' is used by axis 1",
        ),
        (
            'base = "set-a"\n[[axis]]\nkind = "loss"\nlabel = "J"\nvalues = [0.1]\n',
            "sweep.toml: axis 1: label 'J' names a result column",
        ),
        (
            'base = "set-a"\n[[axis]]\nkind = "followers"\nvalues = [2, 0]\n',
            "sweep.toml: axis 1 (followers) values[1]: must be an integer >= 1",
        ),
        (
            'base = "set-a"\n[[axis]]\nkind = "interference"\nvalues = [0.1]\n',
            "sweep.toml: axis 1 (interference) id: needs the interfering frame's id",
        ),
        (
            'base = "set-a"\n[[axis]]\nkind = "wobble"\nvalues = [0.1]\n',
            "sweep.toml: axis 1 kind: unknown kind 'wobble'",
        ),
    ],
)
def test_structural_errors_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = sweep_file(tmp_path, text)
    with pytest.raises(SweepError) as err:
        load_plan(str(path))
    assert str(err.value).startswith(message.replace("sweep.toml", str(path), 1)), str(err.value)


@pytest.mark.parametrize(
    ("axes", "message"),
    [
        (
            '[[axis]]\nkind = "loss"\nvalues = [0.0]\n[[axis]]\nkey = "x"\nvalues = [1]\n',
            "sweep.toml: axis 2 key 'x': unknown section",
        ),
        (
            '[[axis]]\nkind = "loss"\nvalues = [0.0, 2.0]\n',
            "sweep.toml: axis 1 (loss) key 'bus.faults.loss': must be a probability in [0, 1]",
        ),
        (
            '[[axis]]\nkind = "controller"\nvalues = [{name = "a", kq = 1.0}]\n',
            "sweep.toml: axis 1 (controller) key 'controller.kq': unknown key",
        ),
        (
            "[set]\nrates.control_hz = -1.0\n",
            "sweep.toml: [set] key 'rates.control_hz': must be > 0",
        ),
        (
            '[[axis]]\nkind = "followers"\nvalues = [4, 20]\n',
            "sweep.toml: axis 1 (followers) key 'motors': the DBC has identifiers for 16 motors",
        ),
        (
            '[[axis]]\nkind = "interference"\nid = 0x1C0\nvalues = [0.1]\n',
            "sweep.toml: axis 1 (interference): frames 'Reference' and 'interference[0]' share",
        ),
        (
            '[[axis]]\nkey = "network.layout"\nvalues = ["fd"]\n',
            "sweep.toml: axis 1 key 'network.layout': the fd layout needs bus.fd = true",
        ),
        (
            'mode = "vcan"\n[[axis]]\nkind = "loss"\nvalues = [0.1]\n',
            "sweep.toml: mode vcan: point loss=0.1 sets bus.faults",
        ),
    ],
)
def test_every_point_is_built_before_anything_runs(tmp_path: Path, axes: str, message: str) -> None:
    path = sweep_file(tmp_path, f'base = "set-a"\n{axes}')
    with pytest.raises(SweepError) as err:
        load_plan(str(path))
    assert str(err.value).startswith(message.replace("sweep.toml", str(path), 1)), str(err.value)


def test_base_is_resolved_against_the_sweep_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "rig.toml").write_text('extends = "set-a"\n[rates]\ncontrol_hz = 250.0\n')
    path = sweep_file(tmp_path / "sub", 'base = "rig.toml"\n')
    plan = load_plan(str(path))
    assert plan.points[0].rig.scenario.rates.control_hz == 250.0
    assert plan.sweep.name == "sweep"


@pytest.mark.parametrize(
    "value", [0.25, 3, 'a "quoted" name', True, [1, 2.5], {"kind": "fixed", "value_s": 1e-3}]
)
def test_toml_literal_round_trips(value: Any) -> None:
    assert tomllib.loads(f"v = {toml_literal(value)}")["v"] == value


# --- expansion ---------------------------------------------------------------------------------


def test_cartesian_product_in_axis_order(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    assert [p.axes for p in plan.points] == [
        {"delay_s": 0.0, "loss": 0.0},
        {"delay_s": 0.0, "loss": 0.1},
        {"delay_s": 0.002, "loss": 0.0},
        {"delay_s": 0.002, "loss": 0.1},
    ]
    rigs = [p.rig for p in plan.points]
    assert [r.bus.faults.loss for r in rigs] == [0.0, 0.1, 0.0, 0.1]
    assert [r.bus.faults.delay.kind for r in rigs] == ["none", "none", "fixed", "fixed"]
    assert all(r.scenario.rates.control_hz == 500.0 and r.scenario.duration_s == 1.0 for r in rigs)
    assert all(r.bus.faults.seed == 5 and r.scenario.seed == 5 for r in rigs)
    assert len(set(p.id for p in plan.points)) == 4
    assert len(list(plan.runs())) == 4 * 2
    assert plan.points[1].run_data(7)["bus"]["faults"]["seed"] == 7


def test_zip_pairs_the_axes(tmp_path: Path) -> None:
    text = SMALL.replace("duration_s = 1.0", "duration_s = 1.0\nzip = true")
    plan = small_plan(tmp_path, text)
    assert [p.axes for p in plan.points] == [
        {"delay_s": 0.0, "loss": 0.0},
        {"delay_s": 0.002, "loss": 0.1},
    ]


def test_range_includes_both_ends(tmp_path: Path) -> None:
    text = 'base = "set-a"\n[[axis]]\nkind = "loss"\nrange = {start = 0.0, stop = 0.2, num = 5}\n'
    plan = small_plan(tmp_path, text)
    assert [p.axes["loss"] for p in plan.points] == [0.0, 0.05, 0.1, 0.15, 0.2]


def test_point_ids_are_stable(tmp_path: Path) -> None:
    a = small_plan(tmp_path)
    reordered = SMALL.replace("repetitions = 2", "repetitions = 4")
    b = load_plan(str(sweep_file(tmp_path, reordered, "other.toml")))
    assert [p.id for p in a.points] == [p.id for p in b.points]
    assert a.sweep.hash == b.sweep.hash  # repetitions are not part of a run's inputs
    c = load_plan(str(sweep_file(tmp_path, SMALL.replace("seed = 5", "seed = 6"), "c.toml")))
    assert c.sweep.hash != a.sweep.hash
    d = load_plan(str(sweep_file(tmp_path, SMALL.replace("500.0", "250.0"), "d.toml")))
    assert not {p.id for p in d.points} & {p.id for p in a.points}


def test_delay_and_jitter_shorthands(tmp_path: Path) -> None:
    text = """
base = "set-a"
[[axis]]
kind = "delay"
values = [0.0, 0.001]
[[axis]]
kind = "jitter"
distribution = "normal"
values = [0.0, 0.0005]
"""
    delays = [p.rig.bus.faults.delay for p in small_plan(tmp_path, text).points]
    assert delays == [
        Delay(),
        Delay(kind="normal", mean_s=0.0, std_s=0.0005),
        Delay(kind="fixed", value_s=0.001),
        Delay(kind="normal", mean_s=0.001, std_s=0.0005),
    ]
    only_jitter = 'base = "set-a"\n[[axis]]\nkind = "jitter"\ndelay_s = 0.002\nvalues = [0.001]\n'
    (p,) = small_plan(tmp_path, only_jitter).points
    assert p.rig.bus.faults.delay == Delay(kind="uniform", low_s=0.002, high_s=0.003)
    assert delay_q99(p.rig.bus.faults.delay) == pytest.approx(0.002 + 0.99 * 0.001)


def test_controller_layout_followers_and_interference_axes(tmp_path: Path) -> None:
    text = """
base = "set-a"
[[axis]]
kind = "controller"
values = [
    { name = "apf", kind = "apf", k = 30.0, d = 0.45, d1 = 0.1125 },
    { name = "sat", switching = "sat", phi = 0.1 },
]
[[axis]]
kind = "layout"
values = ["classic", "fd"]
[[axis]]
kind = "followers"
values = [6]
[[axis]]
kind = "interference"
id = 0x010
values = [0.0, 0.3]
"""
    points = small_plan(tmp_path, text).points
    assert len(points) == 8
    apf, sat = points[0].rig.scenario.controller, points[-1].rig.scenario.controller
    assert apf.kind == "apf" and apf.k == 30.0  # type: ignore[union-attr]
    assert sat.kind == "apf_smc" and sat.switching == "sat" and sat.k1 == 30.0  # type: ignore[union-attr]
    assert [p.rig.network.layout for p in points[:4]] == ["classic", "classic", "fd", "fd"]
    assert all(p.rig.bus.fd == (p.rig.network.layout == "fd") for p in points)
    assert all(p.rig.scenario.n == 6 for p in points)
    quiet, busy = points[0], points[1]
    assert busy.rig.bus.faults.interference[0].share == 0.3
    assert busy.bound.utilization == pytest.approx(quiet.bound.utilization + 0.3)
    assert busy.bound.reference_s > quiet.bound.reference_s  # 0x010 wins over 0x1C0


def test_bound_of_set_a() -> None:
    from canflock.rig.scenario_file import load_rig

    b = bound_of(load_rig("set-a"))
    assert 0 < b.reference_s < b.state_s < 1e-3 and b.schedulable and b.delay_q99_s == 0
    slow = bound_of(load_rig("set-a", ["bus.bitrate=125000"]))
    assert math.isinf(slow.reference_s) and slow.utilization > 1 and not slow.schedulable


def test_max_utilization_lists_points_it_does_not_run(tmp_path: Path) -> None:
    text = 'base = "set-a"\nmax_utilization = 1.0\n[[axis]]\nkind = "bitrate"\n'
    text += "values = [125000, 1000000]\n"
    plan = small_plan(tmp_path, text)
    assert [p.skipped is not None for p in plan.points] == [True, False]
    assert [p.axes["bitrate"] for p, _, _ in plan.runs()] == [1000000]


def test_shipped_sweeps_plan() -> None:
    assert set(shipped_names()) >= {
        "delay-controllers", "followers-bitrate", "loss", "virtual-vs-realtime",
    }  # fmt: skip
    plans = {name: load_plan(name) for name in shipped_names()}
    s1 = plans["delay-controllers"]
    assert {p.axes["controller"] for p in s1.points} == {"apf", "apf_smc_sgn", "apf_smc_sat", "pid"}
    assert max(p.axes["delay_s"] for p in s1.points) == 0.005
    s2 = plans["followers-bitrate"]
    assert {p.rig.bus.bitrate for p in s2.points} == {125_000, 250_000, 500_000, 1_000_000}
    assert {p.rig.network.layout for p in s2.points} == {"classic", "fd"}
    run = [p for p in s2.points if p.skipped is None]
    assert run and all(p.bound.utilization <= 2.5 for p in run)
    # every bit rate has a saturated point that runs, or is saturated from the first follower
    for rate in (250_000, 500_000, 1_000_000):
        assert any(p.bound.utilization > 1 for p in run if p.rig.bus.bitrate == rate)
    s3 = plans["loss"]
    assert max(p.rig.bus.faults.loss for p in s3.points) == 0.2
    s4 = plans["virtual-vs-realtime"]
    assert s4.sweep.modes == ("virtual", "realtime")
    assert "nominal" in {p.axes["case"] for p in s4.points}


# --- running, resuming, tables ------------------------------------------------------------


def test_resume_after_an_interrupted_run_completes_exactly_the_missing_runs(
    tmp_path: Path,
) -> None:
    plan = small_plan(tmp_path)
    out = tmp_path / "out"
    first = Counting(interrupt_at=3)
    outcome = run_sweep(plan, out, modes={"virtual": first})
    assert outcome.interrupted and outcome.ran == 2 and outcome.total == 8
    assert len(read_records(out)) == 2
    assert len(json.loads((out / "results.json").read_text())) == 2  # a consistent folder
    second = Counting()
    outcome = run_sweep(plan, out, modes={"virtual": second})
    assert not outcome.interrupted and outcome.ran == 6 and outcome.already == 2
    everything = [(p.id, m, r) for p, m, r in plan.runs()]
    assert sorted(second.calls) == sorted(everything[2:])
    assert len(set(first.calls[:2]) | set(second.calls)) == 8
    third = Counting()
    assert run_sweep(plan, out, modes={"virtual": third}).ran == 0 and third.calls == []
    rows = json.loads((out / "results.json").read_text())
    assert [(r["point"], r["mode"], r["rep"]) for r in rows] == everything
    again = Counting()
    assert run_sweep(plan, out, modes={"virtual": again}, fresh=True).ran == 8
    assert len(read_records(out)) == 8


def test_a_torn_last_line_is_ignored_and_repaired(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    out = tmp_path / "out"
    run_sweep(plan, out, modes={"virtual": Counting(interrupt_at=2)}, report=False)
    with (out / RESULTS).open("a") as fh:
        fh.write('{"sweep": "abc", "point"')  # a crash in the middle of a write
    counting = Counting()
    run_sweep(plan, out, modes={"virtual": counting}, report=False)
    assert len(counting.calls) == 7 and len(read_records(out)) == 8


def test_failed_runs_are_recorded_and_run_again(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    out = tmp_path / "out"
    broken = Counting(fail="delay_s=0.002 loss=0")
    outcome = run_sweep(plan, out, modes={"virtual": broken})
    assert outcome.failed == 2 and outcome.ran == 8
    rows = json.loads((out / "results.json").read_text())
    bad = [r for r in rows if r["status"] != "ok"]
    assert len(bad) == 2 and all("RuntimeError: the rig fell over" in r["error"] for r in bad)
    assert "## Failed runs" in (out / "report.md").read_text()
    fixed = Counting()
    run_sweep(plan, out, modes={"virtual": fixed})
    assert len(fixed.calls) == 2
    assert all(r["status"] == "ok" for r in json.loads((out / "results.json").read_text()))


def test_identical_seeds_give_identical_tables(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    run_sweep(plan, a, modes={"virtual": fake_mode})
    run_sweep(plan, b, modes={"virtual": fake_mode})
    run_sweep(plan, c, modes={"virtual": fake_mode}, jobs=2)  # spawned workers, any order
    csv = (a / "results.csv").read_text()
    assert csv == (b / "results.csv").read_text() == (c / "results.csv").read_text()
    assert (a / "results.json").read_text() == (c / "results.json").read_text()
    other = load_plan(str(sweep_file(tmp_path, SMALL.replace("seed = 5", "seed = 9"), "o.toml")))
    run_sweep(other, tmp_path / "d", modes={"virtual": fake_mode})
    assert (tmp_path / "d" / "results.csv").read_text() != csv


def test_one_row_per_run_with_inputs_metrics_and_bound(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    out = tmp_path / "out"
    run_sweep(plan, out, modes={"virtual": fake_mode})
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 8
    r = rows[-1]
    assert (r["delay_s"], r["loss"], r["rep"], r["seed"], r["mode"]) == (
        0.002,
        0.1,
        1,
        6,
        "virtual",
    )
    assert r["followers"] == 4 and r["control_hz"] == 500.0 and r["bitrate"] == 1_000_000
    for key in (
        "J", "J_stop", "J_mean", "t_track_all_s_0.01", "t_track_all_s_0.05", "t_sync_s_0.01",
        "steady_error_max_rad", "max_error_max_rad", "safe_stops", "frames_lost",
        "frames_rejected", "bus_load", "latency_p50_s", "latency_p99_s", "latency_max_s",
        "latency_p99_s_f1", "latency_p99_s_f4", "bound_reference_s", "bound_state_s",
        "bound_utilization", "bound_limit_s", "flagged",
    ):  # fmt: skip
        assert key in r, key
    assert r["t_sync_s_0.05"] is None and r["steady_error_max_rad"] == pytest.approx(4e-4)
    assert r["latency_p50_s"] == pytest.approx(0.0021, abs=2e-6)
    assert r["bound_limit_s"] == pytest.approx(r["bound_reference_s"] + 0.002)
    assert r["loop_lateness_p99_s"] is None and r["note"] == "fake"
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:9] == [
        "point",
        "label",
        "mode",
        "rep",
        "seed",
        "status",
        "error",
        "delay_s",
        "loss",
    ]
    assert set(header) == set(r)


def test_report_is_recreated_from_results_jsonl(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    out = tmp_path / "out"
    run_sweep(plan, out, modes={"virtual": fake_mode})
    csv = (out / "results.csv").read_text()
    report = (out / "report.md").read_text()
    for name in ("results.csv", "results.json", "report.md"):
        (out / name).unlink()
    for png in (out / "plots").glob("*.png"):
        png.unlink()
    files = write_report(out)
    assert (out / "results.csv").read_text() == csv
    assert (out / "report.md").read_text() == report
    assert {p.name for p in files} >= {
        "J-vs-delay_s.png", "J-vs-loss.png", "t_track-vs-delay_s.png", "latency-virtual.png",
    }  # fmt: skip
    for link in [line for line in report.splitlines() if line.startswith("![")]:
        assert (out / link.rsplit("(", 1)[1].rstrip(")")).exists()
    assert "## Medians per point" in report and "delay_s=0.002 loss=0.1" in report


def test_flagged_when_measured_latency_exceeds_the_bound(tmp_path: Path) -> None:
    plan = small_plan(tmp_path)
    ok, late = tmp_path / "ok", tmp_path / "late"
    run_sweep(plan, ok, modes={"virtual": fake_mode})
    run_sweep(plan, late, modes={"virtual": late_mode})
    good = json.loads((ok / "results.json").read_text())
    bad = json.loads((late / "results.json").read_text())
    assert not any(r["flagged"] for r in good)  # 100 us + delay: within R + delay p99
    assert all(r["flagged"] and "> bound" in r["flag"] for r in bad)
    report = (late / "report.md").read_text()
    flags = report.split("## Flagged points")[1].split("##")[0]
    assert "delay_s=0.002 loss=0.1 (virtual)" in flags
    assert "None." in (ok / "report.md").read_text().split("## Flagged points")[1].split("##")[0]


def test_several_modes_are_compared_per_point(tmp_path: Path) -> None:
    text = SMALL.replace("repetitions = 2", 'repetitions = 1\nmodes = ["virtual", "realtime"]')
    plan = small_plan(tmp_path, text)
    out = tmp_path / "out"
    calls = Counting()
    run_sweep(plan, out, modes={"virtual": fake_mode, "realtime": calls})
    assert len(calls.calls) == 4 and all(m == "realtime" for _, m, _ in calls.calls)
    report = (out / "report.md").read_text()
    assert "## Modes against virtual" in report and "modes-J.png" in report
    rows = json.loads((out / "results.json").read_text())
    assert [r["mode"] for r in rows] == ["virtual"] * 4 + ["realtime"] * 4


def test_measured_result_from_a_run_folder(tmp_path: Path) -> None:
    from canflock.rig.scenario_file import load_rig

    nodes = tmp_path / "nodes"
    nodes.mkdir()
    np.savez(
        nodes / "leader.npz", ref_counter=np.array([0, 1, 2]), ref_sent_at=np.array([0, 1e-3, 2e-3])
    )
    rx = {"rx_counter": np.array([0, 2]), "rx_rx_timestamp": np.array([3e-4, 2.4e-3])}
    np.savez(nodes / "motor-1.npz", **rx)
    loop = {
        "lateness_p50_s": 1e-5,
        "lateness_p99_s": 8e-5,
        "lateness_max_s": 1e-4,
        "overrun_share": 0.01,
    }
    summary = {
        "nodes": {
            "leader": None,
            "motor-1": {
                "loop": loop,
                "safe_stops": 1,
                "frames": {"rejected": {"crc": 2}, "lost": 1},
            },
        },
        "bus": {"load": 0.5, "lost_frames": 4},
        "metrics": {"demo": {"J": 0.1}, "lockstep": {"J": 0.09}, "J_ratio": 1.1},
    }
    rig = load_rig(
        "set-a",
        [
            'motors=[{name="M1", R_ohm=1.2, km_nm_a=0.05, ce_v_s=0.05, J_kgm2=1e-4, ku=1.0}]',
            "initial.theta_rad=[-0.1]",
        ],
    )
    r = em.measured_result("realtime", tmp_path, rig, summary)
    np.testing.assert_allclose(r.reference_latency_s[1], [3e-4, 4e-4])
    assert r.loop_lateness_s is None and r.extra["loop_lateness"][1]["p99"] == 8e-5
    assert (r.bus_load, r.frames_lost, r.frames_rejected, r.safe_stops) == (0.5, 4, 2, 1)
    assert r.extra["J_ratio"] == 1.1 and r.extra["overrun_share_max"] == 0.01
    row, _ = er.to_row({}, {"limit_s": 1e-3}, r)
    assert row["loop_lateness_p99_s"] == 8e-5 and row["J_ratio"] == 1.1 and not row["flagged"]


# --- the command -------------------------------------------------------------------------------


def test_cli_exit_codes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = sweep_file(tmp_path)
    out = tmp_path / "out"
    monkeypatch.setitem(em.MODE_FUNCTIONS, "virtual", fake_mode)
    assert main(["experiment", str(path), "--out", str(out)]) == 0
    assert "8 of 8 runs" in capsys.readouterr().out
    assert main(["experiment", str(path), "--out", str(out)]) == 0  # all done: nothing runs
    assert "resuming: 8 of 8" in capsys.readouterr().err
    assert main(["experiment", "report", str(out)]) == 0
    monkeypatch.setitem(em.MODE_FUNCTIONS, "virtual", Counting(interrupt_at=1))
    assert main(["experiment", str(path), "--out", str(out), "--fresh"]) == 130
    monkeypatch.setitem(em.MODE_FUNCTIONS, "virtual", Counting(fail="delay_s=0 loss=0"))
    assert main(["experiment", str(path), "--out", str(out)]) == 1
    capsys.readouterr()

    bad = sweep_file(tmp_path, 'base = "set-a"\n[[axis]]\nkey = "x"\nvalues = [1]\n', "bad.toml")
    for argv in (
        ["experiment", str(bad)],
        ["experiment", "report"],
        ["experiment", "report", str(tmp_path / "nothing")],
        ["experiment", str(path), "--jobs", "0"],
        ["experiment", "list", "extra"],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("canflock: "), err
    assert main(["experiment", str(bad)]) == 2
    assert (
        capsys.readouterr().err.strip()
        == f"canflock: {bad}: axis 1 key 'x': unknown section "
        + (
            "(known: scenario, plant, motors, variation, load, reference, topology, controller, "
            "rates, initial, metrics, bus, network, leader)"
        )
    )


def test_cli_vcan_without_socketcan_points_to_the_vm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from canflock.sim_bus import vcan

    monkeypatch.setattr(vcan, "socketcan_available", lambda: False)
    path = sweep_file(tmp_path, 'base = "set-a"\nmode = "vcan"\n')
    out = tmp_path / "out"
    assert main(["experiment", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (
        f"no SocketCAN vcan0 here: run the sweep in the VM: canflock vcan-vm --rwdir {out} -- "
        f"canflock experiment {path} --out {out}"
    ) in err
    assert not (out / RESULTS).exists()


def test_cli_list_and_dry_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "list"]) == 0
    listed = capsys.readouterr().out
    for name in ("delay-controllers", "followers-bitrate", "loss", "virtual-vs-realtime"):
        assert name in listed
    assert main(["experiment", "loss", "--dry-run", "--repetitions", "1"]) == 0
    text = capsys.readouterr().out
    assert "loss: 12 points, 12 runs (virtual)" in text


def test_cli_help_explains_the_forms(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    text = capsys.readouterr().out
    assert "canflock experiment report DIR" in text and "resume" in text and "--jobs" in text
