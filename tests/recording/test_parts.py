"""A recording split into parts by bus time (canflock.recording.writer, .parts, read): the
recorder driven with ingest and flush, no zenoh, no clock; the parts read alone and as one;
--keep; a recorder killed by SIGKILL while it writes parts."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from canflock.recording import layout, parts
from canflock.recording.read import RecordingError, last_whole_message, read, read_rrd
from tests.recording import rig

pytestmark = pytest.mark.xdist_group("test_parts")

ROOT = Path(__file__).resolve().parents[2]
DT = 0.1  # s of bus time per tick
TICKS = 1500  # 150 s: parts of 60 s are 0-60, 60-120, 120-150
SPLIT_S = 60.0


def ns(k: int | np.ndarray) -> np.ndarray:
    t = np.atleast_1d(np.asarray(rig.T0 + np.asarray(k) * DT, dtype=float))
    return layout.bus_time_ns(t).astype(np.int64)


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("split") / "run.rrd"
    r = rig.record(out, TICKS, write_footer=False, dt=DT, every=37, split_s=SPLIT_S, chunk_s=5.0)
    return out, r.stats()


def test_the_parts_are_named_by_index_and_split_by_bus_time(split: tuple[Path, dict]) -> None:
    out, stats = split
    files = parts.of_stem(out)
    assert [p.name for p in files] == ["run-0000.rrd", "run-0001.rrd", "run-0002.rrd"]
    assert not out.exists()  # the --out name itself is no file
    assert [p["name"] for p in stats["parts"]] == [p.name for p in files]
    assert all(p["complete"] for p in stats["parts"]) and stats["parts_deleted"] == 0
    for i, p in enumerate(files):  # each part: its period of bus time, and nothing else
        rec = read(p)
        theta = rec.entities["/angles/theta_1"].bus_time_ns
        first, last = round(SPLIT_S / DT) * i, min(round(SPLIT_S / DT) * (i + 1), TICKS) - 1
        np.testing.assert_array_equal(theta, ns(np.arange(first, last + 1)))
        info = stats["parts"][i]
        assert info["bytes"] == p.stat().st_size and info["rows"] > 0
        assert info["first_bus_time"] == pytest.approx(rig.T0 + first * DT, abs=1e-6)
        assert info["last_bus_time"] == pytest.approx(rig.T0 + last * DT, abs=1e-6)


def test_every_part_is_a_recording_of_its_own(split: tuple[Path, dict]) -> None:
    from rerun.chunk import RrdReader

    out, _ = split
    ids = set()
    for p in parts.of_stem(out):
        rec = read(p)
        assert rec.complete and rec.dropped_bytes == 0  # closed: its closing document is in it
        assert rec.name == f"canflock rig {rig.RIG}"
        e = rec.entities
        assert e["/sync/E"].names == tuple(layout.reading_names(rig.READING, rig.N))
        assert e["/matrix/D"].depth_range == (-0.5, 0.5)
        assert e["/angles/theta_0"].names == ("theta_0 (leader)",)
        text = e[layout.CLOSING].text
        assert text is not None and "# Recorder" in text
        assert RrdReader(p).blueprints(), f"{p.name} has no blueprint"
        ids.add(rec.recording_id)
    assert len(ids) == 1  # one recording in rerun's eyes: the parts merge when loaded together


def test_every_sample_is_in_exactly_one_part_and_the_folder_reads_as_one(
    split: tuple[Path, dict],
) -> None:
    out, stats = split
    files = parts.of_stem(out)
    per_part = [read(p).entities["/matrix/D"].bus_time_ns for p in files]
    together = np.concatenate(per_part)
    np.testing.assert_array_equal(together, ns(np.arange(TICKS)))  # each once, in order
    for whole in (read(out.parent), read(files)):
        assert whole.parts == tuple(files) and whole.complete
        assert whole.label == "run-0000..0002.rrd (3 parts)"
        th = np.array([rig.angles(k) for k in range(TICKS)])
        for i in range(rig.N + 1):
            e = whole.entities[f"/angles/theta_{i}"]
            np.testing.assert_array_equal(e.bus_time_ns, ns(np.arange(TICKS)))
            assert e.scalars is not None
            np.testing.assert_array_equal(e.scalars[:, 0], th[:, i])  # exact float64
        D = whole.entities["/matrix/D"].frames
        assert D is not None
        np.testing.assert_array_equal(D, th[:, :, None] - th[:, None, :])
        assert whole.entities["/sync/E"].names == tuple(layout.reading_names("stop", rig.N))
    text = read(files).entities[layout.CLOSING].text  # the newest part's: the whole run's
    assert text is not None
    match = re.search(r"```json\n(.*)\n```", text, re.S)
    assert match and json.loads(match.group(1))["logged"] == stats["logged"]
    raw = read_rrd(out.parent)
    assert len(raw["/angles/theta_3"]["bus_time"]) == TICKS


def test_the_first_part_or_the_out_name_stands_for_every_part(split: tuple[Path, dict]) -> None:
    out, _ = split
    files = parts.of_stem(out)
    assert parts.find(out) == files  # the name the recorder was given
    assert parts.find(files[0]) == files  # the first part
    assert parts.find(out.parent) == files  # the folder
    assert parts.find(files[1]) == [files[1]]  # another part: itself
    assert parts.recorded(out) and parts.recorded(files[1])
    assert not parts.recorded(out.with_name("other.rrd"))


def test_a_late_sample_goes_into_the_newest_part(tmp_path: Path) -> None:
    from canflock.protocol import telemetry
    from canflock.protocol.telemetry import Kind

    out = tmp_path / "late.rrd"
    r = rig.recorder(out, write_footer=False, split_s=10.0)
    key = f"canflock/{rig.RIG}/leader/state"
    for seq, t in enumerate([0.0, 5.0, 9.5, 12.0]):  # one flush: 9.5 in part 0, 12 in part 1
        r.ingest(key, telemetry.encode(Kind.LEADER, seq, rig.T0 + t, np.array([t, 0.0])))
    r.flush()
    r.ingest(key, telemetry.encode(Kind.LEADER, 4, rig.T0 + 13.0, np.array([13.0, 0.0])))
    motor = f"canflock/{rig.RIG}/motor/1/state"
    state = np.array([9.8, 0.0, 0.0, 0.0])
    r.ingest(motor, telemetry.encode(Kind.MOTOR, 0, rig.T0 + 9.8, state))  # older than part 1
    r.close()
    a, b = (read(p) for p in parts.of_stem(out))
    scalars = a.entities["/angles/theta_0"].scalars
    assert scalars is not None and scalars[:, 0].tolist() == [0.0, 5.0, 9.5]
    theta = b.entities["/angles/theta_0"].scalars
    assert theta is not None and theta[:, 0].tolist() == [12.0, 13.0]
    assert a.entities["/angles/theta_1"].bus_time_ns.size == 0  # its names only
    assert b.entities["/angles/theta_1"].bus_time_ns.tolist() == ns_of(9.8)


def ns_of(t: float) -> list[int]:
    return layout.bus_time_ns(np.array([rig.T0 + t])).astype(np.int64).tolist()


def test_keep_deletes_the_oldest_parts_and_a_restart_numbers_on(tmp_path: Path) -> None:
    out = tmp_path / "kept.rrd"
    r = rig.record(out, 500, write_footer=False, dt=DT, every=20, split_s=10.0, keep=2)
    s = r.stats()  # 50 s: 5 parts of 10 s, 3 deleted as parts 2, 3 and 4 began
    assert [p.name for p in parts.of_stem(out)] == ["kept-0003.rrd", "kept-0004.rrd"]
    assert s["parts_deleted"] == 3
    assert [p["name"] for p in s["parts"]] == ["kept-0003.rrd", "kept-0004.rrd"]
    np.testing.assert_array_equal(
        read(tmp_path).entities["/cost/J"].bus_time_ns, ns(np.arange(300, 500))
    )
    again = rig.record(out, 250, write_footer=False, dt=DT, every=20, split_s=10.0, keep=3)
    names = [p.name for p in parts.of_stem(out)]  # a restarted recorder never overwrites
    assert names == ["kept-0005.rrd", "kept-0006.rrd", "kept-0007.rrd"]
    assert again.stats()["parts_deleted"] == 2  # 0003 and 0004, an earlier recorder's
    assert again.writer.recording_id == r.writer.recording_id  # one recording for rerun


def test_split_arguments_are_checked() -> None:
    assert parts.parse_period("1h") == 3600.0
    assert parts.parse_period("10min") == parts.parse_period("10m") == 600.0
    assert parts.parse_period("90s") == parts.parse_period("90") == 90.0
    assert parts.parse_period("0") == 0.0 and parts.parse_period("1.5d") == 129600.0
    for bad in ("", "1 hour", "-1h", "h", "1e400"):
        with pytest.raises(ValueError):
            parts.parse_period(bad)
    assert [parts.format_period(s) for s in (3600, 600, 90, 0.5)] == ["1h", "10min", "90s", "0.5s"]


def test_the_newest_part_of_a_killed_recorder_reads_to_its_last_whole_message(
    tmp_path: Path,
) -> None:
    """A child records parts of 5 s of bus time (a tick per 0.1 s, flushed every 10) until it
    is killed by SIGKILL at some moment: every part before the newest was closed (whole and
    complete), the newest reads up to its last whole message, and the parts read as one."""
    out = tmp_path / "killed.rrd"
    child = subprocess.Popen(
        [sys.executable, "-m", "tests.recording.rig", str(out), "0", "5"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert child.stdout is not None
        for line in child.stdout:
            if line.strip() == "part 3":
                break
        time.sleep(0.3)  # somewhere in part 3 (or later): mid-write, or not
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(30)
    files = parts.of_stem(out)
    assert len(files) >= 4
    for p in files[:-1]:
        rec = read(p)
        assert rec.complete and rec.dropped_bytes == 0, p.name
        assert last_whole_message(p) == p.stat().st_size
    newest = read(files[-1])
    # the kill lands mid-part, or (rarely, on a loaded host) between closing a part and
    # opening the next: then the newest part is closed and whole too
    assert last_whole_message(files[-1]) == files[-1].stat().st_size - newest.dropped_bytes
    assert newest.complete == (newest.dropped_bytes == 0 and newest.complete)
    whole = read(tmp_path)
    assert whole.complete == newest.complete  # only the newest part may be cut
    t = whole.entities["/angles/theta_2"].bus_time_ns
    np.testing.assert_array_equal(t, ns(np.arange(t.size)))  # every tick up to the newest
    assert t.size >= 150  # the three closed parts at least


def test_a_torn_newest_part_reads_up_to_the_tear(split: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = split
    files = parts.of_stem(out)
    copies = []
    for p in files:
        copies.append(tmp_path / p.name)
        copies[-1].write_bytes(p.read_bytes())
    torn = copies[-1]
    end = last_whole_message(torn)
    assert end is not None
    torn.write_bytes(torn.read_bytes()[: end - 40])  # inside its closing document's message
    rec = read(copies)
    assert not rec.complete and rec.dropped_bytes > 0
    t = rec.entities["/angles/theta_0"].bus_time_ns
    np.testing.assert_array_equal(t, ns(np.arange(t.size)))
    assert t.size == TICKS  # only the closing document was lost
    with pytest.raises(RecordingError, match="not closed"):
        read_rrd(copies)


def test_rows_held_for_a_chunk_go_out_when_the_stream_stops(tmp_path: Path) -> None:
    out = tmp_path / "held.rrd"
    r = rig.recorder(out, write_footer=False, chunk_s=3600.0)
    part = r.writer.current
    assert part is not None and part.stream is not None
    for k in range(20):
        rig.tick(r, k)
    r.flush()
    part.stream.flush(timeout_sec=30.0)
    assert read(out).entities["/angles/theta_0"].bus_time_ns.size == 0  # held for a chunk
    r.flush()  # nothing new came: the stream stopped, so what is held is written
    part.stream.flush(timeout_sec=30.0)
    np.testing.assert_array_equal(
        read(out).entities["/angles/theta_0"].bus_time_ns,
        layout.bus_time_ns(np.array([rig.bus_time(k) for k in range(20)])).astype(np.int64),
    )
    r.close()
