"""Reading a recording back (canflock.recording.read): a round trip through the rig's recorder,
a file without footer, one cut inside a message, one whose recorder was killed, bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from canflock.recording import layout
from canflock.recording.read import (
    FILE_HEADER_SIZE,
    MESSAGE_HEADER,
    Recording,
    RecordingError,
    last_whole_message,
    read,
    read_rrd,
)
from tests.recording import rig

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_read")

ROOT = Path(__file__).resolve().parents[2]
TICKS = 120


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "full.rrd"
    rig.record(path, TICKS)
    return path


def expected_ns(ticks: int) -> np.ndarray:
    t = np.array([rig.bus_time(k) for k in range(ticks)])
    return layout.bus_time_ns(t).astype(np.int64)


def assert_rig_values(rec: Recording, ticks: int) -> None:
    """Every entity holds the first ``ticks`` ticks of the fake rig, exactly."""
    th = np.array([rig.angles(k) for k in range(ticks)])
    e = rec.entities
    for i in range(rig.N + 1):
        theta = e[f"/angles/theta_{i}"]
        np.testing.assert_array_equal(theta.bus_time_ns, expected_ns(ticks))
        assert theta.scalars is not None
        np.testing.assert_array_equal(theta.scalars[:, 0], th[:, i])
    u = e["/effort/u_3"].scalars
    assert u is not None
    np.testing.assert_array_equal(u[:, 0], [rig.effort(k, 3) for k in range(ticks)])
    tracking = e["/tracking/e"].scalars
    assert tracking is not None and tracking.shape == (ticks, rig.N)
    np.testing.assert_array_equal(tracking, th[:, :1] - th[:, 1:])
    D = e["/matrix/D"]
    assert D.frames is not None and D.frames.shape == (ticks, rig.N + 1, rig.N + 1)
    assert D.frames.dtype == np.float64 and D.scalars is None
    np.testing.assert_array_equal(D.frames, th[:, :, None] - th[:, None, :])
    np.testing.assert_array_equal(D.bus_time_ns, expected_ns(ticks))


def test_round_trip_through_the_recorder(full: Path) -> None:
    rec = read(full)
    assert (rec.application_id, rec.name) == (layout.APPLICATION_ID, f"canflock rig {rig.RIG}")
    assert rec.complete and rec.dropped_bytes == 0
    assert_rig_values(rec, TICKS)
    e = rec.entities
    assert e["/sync/E"].names == tuple(layout.reading_names(rig.READING, rig.N))
    assert e["/angles/theta_0"].names == ("theta_0 (leader)",)
    assert e["/matrix/D"].depth_range == (-0.5, 0.5)
    reference_age = e["/bus/reference_age"].scalars
    assert reference_age is not None
    np.testing.assert_array_equal(reference_age[-1], 0.001 * np.arange(1, rig.N + 1))
    stats = e["/recorder/stats"]
    assert stats.text is not None and stats.bus_time_ns.size == 0
    match = re.search(r"```json\n(.*)\n```", stats.text, re.S)
    assert match and json.loads(match.group(1))["logged"] > 0
    assert [x.path for x in rec.under("/angles")] == [f"/angles/theta_{i}" for i in range(5)]
    assert rec.under("/bus/load") == [e["/bus/load"]]  # an entity is under itself
    assert "/__properties" not in e
    assert rec.first_ns == int(expected_ns(1)[0])


def test_read_rrd_has_the_same_values_as_rerun_columns(full: Path) -> None:
    raw = read_rrd(full)
    rec = read(full)
    theta = raw["/angles/theta_2"]
    assert theta["bus_time"] == rec.entities["/angles/theta_2"].bus_time_ns.tolist()
    assert theta["Scalars:scalars"] == [[v] for v in [rig.angles(k)[2] for k in range(TICKS)]]
    assert raw["/sync/E"]["static:SeriesLines:names"][0] == layout.reading_names("stop", rig.N)
    assert raw["/matrix/D"]["static:DepthImage:depth_range"] == [[[-0.5, 0.5]]]
    D = np.frombuffer(bytes(raw["/matrix/D"]["DepthImage:buffer"][-1][0]), dtype="<f8")
    frames = rec.entities["/matrix/D"].frames
    assert frames is not None
    np.testing.assert_array_equal(D.reshape(5, 5), frames[-1])


def test_a_recording_without_footer_is_complete_by_its_closing_document(tmp_path: Path) -> None:
    """The recorder writes no footer: a file it closed ends with its statistics (complete),
    one it has not closed (yet, or ever: killed) reads as far as it goes (not complete)."""
    path = tmp_path / "nofooter.rrd"
    rig.record(path, 50, write_footer=False)
    rec = read(path)
    assert rec.complete and rec.dropped_bytes == 0
    assert_rig_values(rec, 50)
    assert rec.entities[layout.CLOSING].text
    assert len(read_rrd(path)["/angles/theta_0"]["bus_time"]) == 50
    still_open = tmp_path / "open.rrd"
    r = rig.record(still_open, 30, write_footer=False, close=False)
    try:
        rec = read(still_open)
        assert not rec.complete and rec.dropped_bytes == 0
        assert_rig_values(rec, 30)
        with pytest.raises(RecordingError, match="not closed"):
            read_rrd(still_open)  # the tests' reader insists on a finished recording by default
        assert len(read_rrd(still_open, complete=False)["/angles/theta_0"]["bus_time"]) == 30
    finally:
        r.close()


def message_ends(path: Path) -> list[int]:
    """The offset after each message, up to (not with) the footer."""
    data = path.read_bytes()
    ends, offset = [], FILE_HEADER_SIZE
    while offset + MESSAGE_HEADER.size <= len(data):
        kind, length = MESSAGE_HEADER.unpack_from(data, offset)
        if kind == 0:
            break
        offset += MESSAGE_HEADER.size + length
        ends.append(offset)
    return ends


def test_a_recording_cut_inside_a_message_reads_up_to_the_cut(full: Path, tmp_path: Path) -> None:
    ends = message_ends(full)
    assert last_whole_message(full) == ends[-1]  # before the footer
    whole = read(full)
    # 7 bytes into the next message's header (rerun reads up to it), 30 into its payload
    # (rerun refuses the file: read() reads a copy of the whole messages)
    for end, into in [(ends[len(ends) // 2], 7), (ends[len(ends) // 2], 30), (ends[-1], 30)]:
        cut = tmp_path / f"cut{end}-{into}.rrd"
        cut.write_bytes(full.read_bytes()[: end + into])
        assert last_whole_message(cut) == end
        rec = read(cut)
        assert not rec.complete and rec.dropped_bytes == into
        assert rec.entities, "nothing read"
        for path, e in rec.entities.items():  # a prefix of each entity's rows, exact values
            k = e.bus_time_ns.size
            full_e = whole.entities[path]
            np.testing.assert_array_equal(e.bus_time_ns, full_e.bus_time_ns[:k])
            if e.scalars is not None and full_e.scalars is not None:
                np.testing.assert_array_equal(e.scalars, full_e.scalars[:k])
        with pytest.raises(RecordingError, match="not closed"):
            read_rrd(cut)


@pytest.mark.slow
def test_a_recording_whose_recorder_was_killed_reads(tmp_path: Path) -> None:
    path = tmp_path / "killed.rrd"
    done = subprocess.run(
        [sys.executable, "-m", "tests.recording.rig", str(path), "60"],
        cwd=ROOT, capture_output=True, text=True, check=False, timeout=120,
    )  # fmt: skip
    assert done.returncode == -9, done.stderr
    rec = read(path)
    assert not rec.complete and rec.dropped_bytes == 0
    assert_rig_values(rec, 60)  # every row sent before the kill is there
    assert "/recorder/stats" not in rec.entities  # logged at close, which never came


def test_a_bare_file_header_has_no_recording(tmp_path: Path, full: Path) -> None:
    path = tmp_path / "header.rrd"
    path.write_bytes(full.read_bytes()[:FILE_HEADER_SIZE])
    with pytest.raises(RecordingError, match="no recording"):
        read(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no such recording"),
        (b"", "empty"),
        (b"RRF", "cut inside its file header"),
        (b"PK\x03\x04 a zip file, not a recording", "not a rerun recording"),
    ],
    ids=["missing", "empty", "short", "other"],
)
def test_bad_input_is_one_recording_error(
    tmp_path: Path, content: bytes | None, message: str
) -> None:
    path = tmp_path / "x.rrd"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RecordingError, match=message):
        read(path)


def test_a_corrupt_message_makes_the_recording_unreadable(full: Path, tmp_path: Path) -> None:
    data = bytearray(full.read_bytes())
    _, length = MESSAGE_HEADER.unpack_from(data, FILE_HEADER_SIZE)
    start = FILE_HEADER_SIZE + MESSAGE_HEADER.size
    data[start : start + length] = bytes(b ^ 0x5A for b in data[start : start + length])
    path = tmp_path / "corrupt.rrd"
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="unreadable recording"):
        read(path)


def test_a_folder_without_a_recording_is_one_recording_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"no recording \(.rrd\) in the folder"):
        read(tmp_path)
    (tmp_path / "a.rrd").write_bytes(b"")
    (tmp_path / "b-0000.rrd").write_bytes(b"")
    with pytest.raises(RecordingError, match="2 recordings in the folder"):
        read(tmp_path)
