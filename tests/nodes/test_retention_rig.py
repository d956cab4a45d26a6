"""The retention on the real rig: a demo longer than the span it keeps whole thins its older
sample parts, bus log segments and recording parts while it runs, and the run stays whole:
every file reads, the newest span is every tick, the summary saw every tick.

A minute of the rig (marker ``long``: ``./dev test-long``, which CI runs; the default suite
does not)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from canflock.nodes.buslog import bus_log_files, read_frames
from canflock.nodes.samples import iter_parts, part_files, read_samples
from canflock.protocol import ids
from tests.nodes.test_demo import RIG, finish, start_demo

pytestmark = pytest.mark.long

FULL_S = 15.0


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("retention") / "run"
    proc = start_demo(
        out, "--duration", "60", *RIG, "--keep-full", f"{FULL_S:g}s", "--thin", "10",
        "--bus-log-rotate", "5s", "--part-rows", "500",
    )  # fmt: skip
    code, text = finish(proc, timeout=300)
    assert code == 0, text
    assert "retention: the newest 15 s whole, 1 in 10 before" in text, text
    return out


def test_the_old_parts_are_thinned_and_the_newest_span_is_whole(run: Path) -> None:
    kept = json.loads((run / "retention.json").read_text())
    assert kept["error"] is None
    for kind in ("samples", "bus_log", "recording"):
        assert kept[kind]["files"] > 0 and kept[kind]["failed"] == 0, (kind, kept[kind])
        assert kept[kind]["bytes_after"] < kept[kind]["bytes_before"] / 2, (kind, kept[kind])
    assert json.loads((run / "summary.json").read_text())["retention"]["samples"] == kept["samples"]
    for name in ("leader", "motor-1", "motor-2", "motor-3", "motor-4"):
        strides = [
            int(p["stride"]) if "stride" in p else 1 for p in iter_parts(run / "nodes", name)
        ]
        assert strides[0] == 10 and strides[-1] == 1, (name, strides)
        assert strides == sorted(strides, reverse=True)  # the oldest thinned, in order
        got = read_samples(run / "nodes", name)
        assert got is not None
        t = got["ref_t" if name == "leader" else "sample_t"]
        recent = t[t >= t[-1] - FULL_S]
        assert np.median(np.diff(recent)) == pytest.approx(1 / 250, rel=1e-6)  # every tick
        assert len(part_files(run / "nodes", name)) > 10


def test_every_thinned_file_reads_and_keeps_every_event(run: Path) -> None:
    segments = bus_log_files(run)
    assert len(segments) >= 10
    refs, beats = [], []
    for seg in segments:
        frames = list(read_frames(seg))
        refs.append(sum(f.arbitration_id == ids.REFERENCE_ID for f in frames))
        beats.append(sum(ids.HEARTBEAT_BASE < f.arbitration_id <= 0x77F for f in frames))
    assert min(refs[:2]) < max(refs[-3:]) / 5  # thinned: about one in ten
    assert min(beats[:-1]) > 0 and max(beats[:2]) >= 0.8 * np.median(beats[2:-1])  # all kept
    from canflock.recording.read import read

    rec = read(run)
    assert rec.complete and len(rec.parts) >= 10
    t = rec.entities["/angles/theta_1"].bus_time_ns / 1e9
    assert t.size and np.all(np.diff(t) >= 0)
    gaps = np.diff(t)  # 100 Hz in the newest span, 10 Hz in the oldest
    assert np.median(gaps[: gaps.size // 10]) > 5 * np.median(gaps[-gaps.size // 10 :])


def test_the_summary_saw_every_tick(run: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    m = summary["metrics"]
    assert m is not None and math.isfinite(m["demo"]["J"]) and len(m["windows"]) >= 3
    assert sum(w["J"] for w in m["windows"]) == pytest.approx(m["demo"]["J"], rel=1e-9)
    for lat in summary["latency_s"].values():  # every reference received, thinned or not
        assert lat["reference"]["n"] >= 0.9 * 250 * 60
