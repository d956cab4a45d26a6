"""A node's samples streamed in parts: bounded memory, whole parts after a kill -9, counted
failures, and readers (the summary included) that take the parts as one run."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from canflock.control.simulate import simulate
from canflock.nodes import runfolder, samples
from canflock.nodes.node import NodeBase, SampleLog
from canflock.nodes.samples import SampleSink, iter_parts, part_files, read_samples
from canflock.nodes.summary import LiveSummary, summarize_run
from canflock.rig import scenario_file as sf


class Logger(NodeBase):
    """A node with two tables, as the motor has (one row per tick, some per frame)."""

    def __init__(self) -> None:
        super().__init__("logger", 1, can.Bus(interface="virtual", channel="samples"), 1.0)
        self.ticks = SampleLog(("t", "x"), chunk=4)
        self.rx = SampleLog(("counter",), chunk=4)
        self.t0 = 0.5

    def sample_logs(self) -> dict[str, SampleLog]:
        return {"sample": self.ticks, "rx": self.rx}

    def sample_constants(self) -> dict[str, np.ndarray]:
        return {"t0": np.array([self.t0])}

    def step(self, k: int) -> None:
        self.ticks.append(k * 1e-3, float(k))
        if k % 3 == 0:
            self.rx.append(float(k))
        self.cut_samples()


@pytest.fixture
def node() -> Logger:
    n = Logger()
    yield n
    n.bus.shutdown()


def test_parts_hold_every_row_once_in_order_and_memory_is_reused(
    tmp_path: Path, node: Logger
) -> None:
    sink = SampleSink(tmp_path, "logger", rows=5)
    node.stream_samples(sink)
    for k in range(23):
        node.step(k)
        assert len(node.ticks) < 5 and len(node.ticks._blocks) <= 2  # never more than a part
    node.cut_samples(final=True)
    sink.close()
    files = part_files(tmp_path, "logger")
    assert [p.name for p in files] == [f"part-{i:06d}.npz" for i in range(5)]
    sizes = [next(iter(p.values())).size for p in iter_parts(tmp_path, "logger")]
    assert sizes == [5, 5, 5, 5, 3]
    got = read_samples(tmp_path, "logger")
    assert got is not None
    np.testing.assert_array_equal(got["sample_x"], np.arange(23.0))
    np.testing.assert_array_equal(got["rx_counter"], np.arange(0.0, 23.0, 3.0))
    assert got["t0"].tolist() == [0.5]  # a constant, not appended
    assert sink.stats() | {"bytes": 0} == {
        "folder": "logger", "rows_per_part": 5, "parts": 5, "bytes": 0, "failed": 0,
        "dropped": 0, "dropped_rows": 0,
    }  # fmt: skip


def test_a_node_that_never_ticked_leaves_one_empty_part(tmp_path: Path, node: Logger) -> None:
    sink = SampleSink(tmp_path, "logger")
    node.stream_samples(sink)
    node.cut_samples(final=True)
    node.cut_samples(final=True)  # nothing held and a part exists: no second empty part
    sink.close()
    got = read_samples(tmp_path, "logger")
    assert (
        got is not None and got["sample_t"].size == 0 and len(part_files(tmp_path, "logger")) == 1
    )


def test_without_a_sink_the_node_keeps_everything_as_before(node: Logger) -> None:
    for k in range(10):
        node.step(k)
    assert node.arrays()["sample_x"].tolist() == list(map(float, range(10)))


def test_a_run_folder_from_before_the_parts_reads_the_same(tmp_path: Path) -> None:
    np.savez(tmp_path / "motor-1.npz", sample_t=np.arange(3.0), t0=np.array([1.0]))
    got = read_samples(tmp_path, "motor-1")
    assert got is not None and got["sample_t"].tolist() == [0, 1, 2]
    assert samples.sample_names(tmp_path) == ["motor-1"]
    assert read_samples(tmp_path, "motor-2") is None


def test_a_part_that_cannot_be_written_is_counted_and_said_once(
    tmp_path: Path, node: Logger, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "logger").write_text("a file where the folder should be")
    sink = SampleSink(tmp_path, "logger", rows=2)
    node.stream_samples(sink)
    for k in range(7):
        node.step(k)  # never raises into the node
    node.cut_samples(final=True)
    sink.close()
    assert sink.failed == 4 and sink.written == 0
    assert capsys.readouterr().err.count("logger: cannot write") == 1


def test_a_stalled_disk_drops_parts_counted_instead_of_blocking_the_node(
    tmp_path: Path, node: Logger, monkeypatch: pytest.MonkeyPatch
) -> None:
    release = threading.Event()
    real = runfolder.save_npz

    def stalled(path: Path, arrays: dict[str, np.ndarray], sync: bool = True) -> None:
        release.wait()
        real(path, arrays, sync)

    monkeypatch.setattr(runfolder, "save_npz", stalled)
    sink = SampleSink(tmp_path, "logger", rows=1)
    node.stream_samples(sink)
    for k in range(samples.QUEUE_PARTS + 4):
        node.step(k)
    release.set()
    sink.close()
    assert sink.dropped >= 3 and sink.dropped_rows >= 3
    assert sink.written + sink.dropped == samples.QUEUE_PARTS + 4


CHILD = """
import sys, time
import numpy as np
from pathlib import Path
from canflock.nodes.samples import SampleSink
sink = SampleSink(Path(sys.argv[1]), "node", rows=1000)
k = 0
while True:
    while sink.parts - sink.written > 2:  # keep within the queue: a drop is another test's
        time.sleep(0.001)
    sink.submit({"sample_k": np.arange(k, k + 1000, dtype=float), "t0": np.array([0.0])})
    k += 1000
    time.sleep(0.002)
"""


def test_after_a_kill_9_every_part_is_whole_and_none_is_missing_before_the_last(
    tmp_path: Path,
) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], env=env)
    try:
        deadline = time.monotonic() + 60
        while len(part_files(tmp_path, "node")) < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    files = part_files(tmp_path, "node")
    assert len(files) >= 20
    got = read_samples(tmp_path, "node")  # every part np.load-s whole
    assert got is not None
    np.testing.assert_array_equal(got["sample_k"], np.arange(got["sample_k"].size, dtype=float))
    assert [p.name for p in files] == [f"part-{i:06d}.npz" for i in range(len(files))]


# --- the summary reads parts as one run, window by window ------------------------------------


def fake_run(tmp_path: Path, rows: int) -> tuple[Path, object]:
    """A run folder as a demo leaves it, from the lockstep simulator's trajectory sampled
    with jitter, each node's rows in parts of ``rows``; its rig."""
    rig = sf.load_rig("set-a", ["scenario.duration_s=3.0"])
    s = rig.scenario
    traj = simulate(s)
    rng = np.random.default_rng(7)
    run = tmp_path / "run"
    nodes = run / "nodes"
    base = 1.7e9
    k = np.arange(traj.t.size)
    sent_at = base + traj.t + rng.uniform(0, 50e-6, k.size)
    counter = (k % 256).astype(float)
    tables = {
        "leader": {
            "ref_t": traj.t, "ref_counter": counter, "ref_sent_at": sent_at,
            "ref_theta": traj.theta[0], "ref_omega": traj.omega[0], "ref_target": traj.theta[0],
        },
    }  # fmt: skip
    for i in range(1, s.n + 1):
        keep = rng.random(k.size) > 0.01  # a few ticks missed
        got = rng.random(k.size) > 0.02  # a few frames lost
        rx_t = sent_at[got] + rng.uniform(100e-6, 900e-6, got.sum())
        tables[f"motor-{i}"] = {
            "sample_t": traj.t[keep], "sample_theta": traj.theta[i][keep],
            "sample_omega": traj.omega[i][keep], "sample_u": traj.u[i - 1][keep],
            "sample_current": traj.current[i - 1][keep], "sample_status": np.zeros(keep.sum()),
            "sample_ref_theta": traj.theta[0][keep],
            "sample_ref_age": rng.uniform(0, 2e-3, keep.sum()),
            "rx_counter": counter[got], "rx_rx_timestamp": rx_t, "rx_used_at": rx_t + 1e-4,
        }  # fmt: skip
    for name, table in tables.items():
        sink = SampleSink(nodes, name, rows)
        n_main = next(iter(table.values())).size
        prefix = "ref" if name == "leader" else "sample"
        cuts = [*list(range(0, n_main, rows)), n_main]
        rx_cuts = np.linspace(0, table.get("rx_counter", np.empty(0)).size, len(cuts)).astype(int)
        for j, (a, b) in enumerate(itertools.pairwise(cuts)):
            part = {c: v[a:b] for c, v in table.items() if c.startswith(prefix)}
            if name != "leader":
                r0, r1 = rx_cuts[j], rx_cuts[j + 1]
                part |= {c: v[r0:r1] for c, v in table.items() if c.startswith("rx_")}
            while sink.parts - sink.written > 2:  # a fast writer, not a stalled disk
                time.sleep(0.001)
            sink.submit(part | {"t0": np.array([base])})
        sink.close()
        (nodes / f"{name}.json").write_text(json.dumps({"name": name}))
    return run, rig


def test_the_summary_of_a_run_read_in_windows_is_the_summary_of_it_read_whole(
    tmp_path: Path,
) -> None:
    run, rig = fake_run(tmp_path, rows=700)
    whole = summarize_run(run, rig, {}, 3.0)  # 3 s: read whole
    calls: list[tuple[int, int]] = []
    windowed = summarize_run(run, rig, {}, 3.0, 0.4, lambda k, n: calls.append((k, n)))
    assert calls == [(k, 8) for k in range(1, 9)]  # progress after each window
    w, v = whole["metrics"], windowed["metrics"]
    assert w is not None and v is not None
    for key in ("J", "horizon_s"):
        assert v["demo"][key] == pytest.approx(w["demo"][key], rel=1e-10)
    assert v["demo"]["t_track_s"] == w["demo"]["t_track_s"]
    assert v["demo"]["t_sync_s"] == w["demo"]["t_sync_s"]
    np.testing.assert_allclose(v["demo"]["chattering_per_s"], w["demo"]["chattering_per_s"])
    assert v["demo"]["steady_state_error_rad"] == w["demo"]["steady_state_error_rad"]
    assert v["demo"]["max_error_rad"] == w["demo"]["max_error_rad"]
    assert v["lockstep"]["J"] == pytest.approx(w["lockstep"]["J"], rel=1e-12)
    assert v["J_ratio"] == pytest.approx(w["J_ratio"], rel=1e-10)
    # J per window adds up to the whole run's, the demo's and the lockstep's
    assert len(v["windows"]) == 8 and len(w["windows"]) == 1
    assert sum(x["J"] for x in v["windows"]) == pytest.approx(w["demo"]["J"], rel=1e-10)
    assert sum(x["J_lockstep"] for x in v["windows"]) == pytest.approx(
        w["lockstep"]["J"], rel=1e-10
    )
    assert [x["t0_s"] for x in v["windows"][1:]] == [x["t1_s"] for x in v["windows"][:-1]]
    for name, lat in whole["latency_s"].items():
        for kind in ("reference", "age_at_use"):
            a, b = lat[kind], windowed["latency_s"][name][kind]
            assert a["n"] == b["n"] > 0 and a["max"] == b["max"]
            for q in ("p50", "p99"):
                assert b[q] == pytest.approx(a[q], rel=5e-3), (name, kind, q)


def test_a_window_folded_in_pieces_is_the_window_folded_at_once(tmp_path: Path) -> None:
    """The summary holds at most fold_rows grid samples of each node, whatever the window:
    the windows and the metrics are the same (up to the rounding of sums), the last window
    cut by the end of the run included."""
    run, rig = fake_run(tmp_path, rows=700)
    n = rig.scenario
    got = {}
    for fold in (10**6, 37):  # the window of 0.4 s at once; 37 rows at a time
        live = LiveSummary(run / "nodes", rig, 0.4, fold_rows=fold)
        for _ in range(3):  # while the run goes on: the parts have landed, the end is open
            live.advance()
        got[fold] = summarize_run(run, rig, {}, n.duration_s, live=live)["metrics"]
    once, pieces = got[10**6], got[37]
    assert [(w["t0_s"], w["t1_s"]) for w in pieces["windows"]] == [
        (w["t0_s"], w["t1_s"]) for w in once["windows"]
    ]
    assert len(once["windows"]) == 8
    for a, b in zip(once["windows"], pieces["windows"], strict=True):
        assert b["J"] == pytest.approx(a["J"], rel=1e-9)
        assert b["J_lockstep"] == pytest.approx(a["J_lockstep"], rel=1e-9)
    for key in ("J", "horizon_s"):
        assert pieces["demo"][key] == pytest.approx(once["demo"][key], rel=1e-10)
    assert pieces["demo"]["t_track_s"] == once["demo"]["t_track_s"]
    assert pieces["demo"]["max_error_rad"] == once["demo"]["max_error_rad"]
    assert pieces["demo"]["steady_state_error_rad"] == pytest.approx(
        once["demo"]["steady_state_error_rad"], rel=1e-12
    )


def test_the_windowed_summary_says_when_a_node_left_no_samples(tmp_path: Path) -> None:
    run, rig = fake_run(tmp_path, rows=700)
    for p in part_files(run / "nodes", "motor-2"):
        p.unlink()
    got = summarize_run(run, rig, {"motor-2": "killed"}, 3.0, window_s=0.4)
    assert got["metrics"] is None
    assert set(got["latency_s"]) == {"motor-1", "motor-3", "motor-4"}
    assert math.isfinite(got["latency_s"]["motor-1"]["reference"]["p50"])


def test_the_supervisors_emergencies_are_bounded_and_counted() -> None:
    from canflock.nodes.supervisor import EmcyLog

    log = EmcyLog(keep=3)
    for k in range(5):
        log.append({"k": k})
    assert len(log) == 5 and [e["k"] for e in log] == [2, 3, 4]
    assert [e["k"] for e in log.since(3)] == [3, 4]
    assert [e["k"] for e in log.since(0)] == [2, 3, 4]  # the older ones are no longer kept
    assert log.since(5) == []
