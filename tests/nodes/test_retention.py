"""A long run's retention: the summary folded while the parts land is the finished run's,
and thinning the parts once read changes none of it."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from canflock.nodes.retention import Keeper, Retention, parse_keep_full
from canflock.nodes.samples import part_files, read_samples
from canflock.nodes.summary import LiveSummary, summarize_run
from tests.nodes.test_samples import fake_run

NODES = ("leader", "motor-1", "motor-2", "motor-3", "motor-4")


def _landing(staging: Path, run: Path, order: list[str] | None = None):  # type: ignore[no-untyped-def]
    """Copy the staged run's parts into ``run`` in rounds (part j of every node, in
    ``order``), yielding after each node's part; then its statistics."""
    src, dst = staging / "nodes", run / "nodes"
    dst.mkdir(parents=True, exist_ok=True)
    parts = {name: part_files(src, name) for name in NODES}
    for j in range(max(len(p) for p in parts.values())):
        for name in order or NODES:
            if j < len(parts[name]):
                (dst / name).mkdir(exist_ok=True)
                shutil.copy(parts[name][j], dst / name / parts[name][j].name)
                yield name, j
    for js in src.glob("*.json"):
        shutil.copy(js, dst / js.name)


def _same(a: dict, b: dict) -> None:  # type: ignore[type-arg]
    assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


@pytest.mark.parametrize("order", [list(NODES), list(reversed(NODES))])
def test_a_summary_folded_while_the_parts_land_is_the_summary_of_the_finished_run(
    tmp_path: Path, order: list[str]
) -> None:
    staging, rig = fake_run(tmp_path / "staging", rows=300)
    run = tmp_path / "run"
    live = LiveSummary(run / "nodes", rig, window_s=0.4)
    folded_before_the_end = 0
    for _ in _landing(staging, run, order):
        live.advance()
        folded_before_the_end = len(live.windows)
    assert folded_before_the_end >= 5  # of 8: it read the run as it went
    got = summarize_run(run, rig, {}, 3.0, live=live)
    _same(got, summarize_run(staging, rig, {}, 3.0, window_s=0.4))


def test_thinning_the_parts_read_leaves_the_summary_as_it_was_and_the_newest_whole(
    tmp_path: Path,
) -> None:
    staging, rig = fake_run(tmp_path / "staging", rows=300)
    run = tmp_path / "run"
    keeper = Keeper(run, rig, Retention(full_s=1.0, stride=10), window_s=0.4, recording=None)
    for _ in _landing(staging, run):
        keeper.step()
    keeper.stop()
    _same(
        summarize_run(run, rig, {}, 3.0, live=keeper.live),
        summarize_run(staging, rig, {}, 3.0, window_s=0.4),
    )
    samples = keeper.kinds["samples"]
    assert samples.files > 10 and samples.bytes_after < samples.bytes_before / 3
    for name in NODES:
        whole, thinned = read_samples(staging / "nodes", name), read_samples(run / "nodes", name)
        assert whole is not None and thinned is not None
        key = "ref_t" if name == "leader" else "sample_t"
        t = thinned[key]
        old = t < whole[key][-1] - 1.0 - 0.3  # older than the span kept whole, by a part
        assert 0 < old.sum() < 0.2 * (whole[key] < whole[key][-1] - 1.3).sum()
        recent = whole[key] >= whole[key][-1] - 1.0
        np.testing.assert_array_equal(t[t >= whole[key][-1] - 1.0], whole[key][recent])
        for p in part_files(run / "nodes", name):
            with np.load(p) as z:
                assert "stride" not in z.files or int(z["stride"]) == 10
    report = json.loads((run / "retention.json").read_text())
    assert report["samples"]["files"] == samples.files and report["error"] is None
    assert report["stride"] == 10 and report["full_s"] == 1.0


def test_a_node_that_stops_early_does_not_hold_the_summary_or_the_thinning_back(
    tmp_path: Path,
) -> None:
    staging, rig = fake_run(tmp_path / "staging", rows=300)
    for p in part_files(staging / "nodes", "motor-2")[4:]:  # it died after 1.2 s
        p.unlink()
    run = tmp_path / "run"
    keeper = Keeper(run, rig, Retention(full_s=1.0, stride=10), window_s=0.4)
    told = False
    for name, j in _landing(staging, run):
        if not told and name == "motor-3" and j == 5:
            keeper.ended("motor-2")
            told = True
        keeper.step()
    keeper.stop()
    _same(
        summarize_run(run, rig, {"motor-2": "killed"}, 3.0, live=keeper.live),
        summarize_run(staging, rig, {"motor-2": "killed"}, 3.0, window_s=0.4),
    )
    assert keeper.kinds["samples"].files > 0


def test_the_retention_options_read_and_say_what_they_keep() -> None:
    assert parse_keep_full("15min") == 900.0 and parse_keep_full("all") == math.inf
    assert parse_keep_full("90") == 90.0
    for bad in ("0", "-1min", "soon"):
        with pytest.raises(ValueError):
            parse_keep_full(bad)
    r = Retention()
    assert r.thins and r.thins_run(math.inf) and r.thins_run(901.0) and not r.thins_run(900.0)
    assert r.describe() == "the newest 15 min whole, 1 in 10 before"
    assert not Retention.KEEP_ALL.thins and not Retention(900.0, 1).thins_run(1e9)
    with pytest.raises(ValueError):
        Retention(stride=0)


def test_a_run_that_thins_rotates_its_bus_log_and_recording_every_five_minutes(
    tmp_path: Path,
) -> None:
    from canflock.nodes.buslog import LONG_RUN_S, NEVER, Rotation
    from canflock.nodes.demo import plan_demo
    from canflock.nodes.retention import ROTATE_S
    from canflock.rig import scenario_file as sf

    rig = sf.load_rig("set-a", [])

    def plan(duration: float, retention: Retention | None = None):  # type: ignore[no-untyped-def]
        p = plan_demo(rig, tmp_path, None, duration, True, None, retention=retention)
        return p.bus_log_rotate, p.split_s, p.thins

    assert plan(600.0) == (NEVER, 0.0, False)  # within the span kept whole: as always
    assert plan(901.0) == (Rotation(every_s=ROTATE_S), ROTATE_S, True)
    assert plan(math.inf) == (Rotation(every_s=ROTATE_S), ROTATE_S, True)
    keep = Retention.KEEP_ALL
    assert plan(7200.0, keep) == (Rotation(every_s=LONG_RUN_S), LONG_RUN_S, False)
    assert plan(1800.0, keep) == (NEVER, 0.0, False)


def _segment(path: Path, t0: float, n: int) -> None:
    import can

    from canflock.protocol import ids

    with can.Logger(str(path)) as log:  # type: ignore[attr-defined]
        for k in range(n):
            t = t0 + k * 1e-3
            ref = can.Message(
                timestamp=t, arbitration_id=ids.REFERENCE_ID, data=bytes(8), is_extended_id=False
            )
            log(ref)
            if k % 100 == 0:
                beat = can.Message(
                    timestamp=t, arbitration_id=0x701, data=b"\x05", is_extended_id=False
                )
                log(beat)


def test_the_closed_segments_older_than_the_span_are_thinned_in_a_subprocess(
    tmp_path: Path,
) -> None:
    import os

    from canflock.nodes.buslog import read_frames
    from canflock.protocol import ids

    _, rig = fake_run(tmp_path / "staging", rows=300)
    run = tmp_path / "run"
    run.mkdir()
    now = 1e9
    for k in range(4):  # the newest is still being written
        seg = run / f"bus-{k:04d}.log.gz"
        _segment(seg, 100.0 * k, 1000)
        os.utime(seg, (now - 200 + 60 * k, now - 200 + 60 * k))  # 200, 140, 80, 20 s ago
    cut = run / "bus-0001.log.gz"
    cut.write_bytes(cut.read_bytes()[:-7])  # a killed writer's, say
    os.utime(cut, (now - 140, now - 140))
    keeper = Keeper(run, rig, Retention(full_s=100.0, stride=10), wall=lambda: now)
    keeper.step()
    keeper.stop()
    bus = keeper.kinds["bus_log"]
    assert (bus.files, bus.failed) == (1, 1), bus  # 0 thinned, 1 cut short, 2 and 3 too new
    assert "bus-0001.log.gz" in bus.errors[0]
    frames = list(read_frames(run / "bus-0000.log.gz"))
    assert sum(f.arbitration_id == ids.REFERENCE_ID for f in frames) == 100
    assert sum(f.arbitration_id == 0x701 for f in frames) == 10  # the heartbeats all kept
    assert len(list(read_frames(run / "bus-0002.log.gz"))) == 1010
    report = json.loads((run / "retention.json").read_text())
    assert report["bus_log"]["files"] == 1 and report["bus_log"]["failed"] == 1
