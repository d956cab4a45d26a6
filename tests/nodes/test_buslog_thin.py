"""Thinning a closed bus log segment (``thin_segment``): in every format BusLog writes, one in
``stride`` of each periodic identifier's frames (per channel and id) and every other frame,
read back with read_frames and can.LogReader exactly as the original's kept frames; a
leftover temporary that no reader picks up; a kill -9 before the rename; a segment that does
not read to its end (a cut gzip member, a cut line, a cut BLF container) left byte for byte."""

from __future__ import annotations

import errno
import os
import random
import signal
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from canflock.nodes import buslog
from canflock.nodes.buslog import (
    THIN_PREFIX,
    BusLog,
    BusLogError,
    ThinError,
    ThinResult,
    bus_log_files,
    read_frames,
    segment_path,
    thin_segment,
)
from canflock.protocol.ids import is_periodic

KINDS = [".log", ".log.gz", ".asc", ".asc.gz", ".blf", ".trc", ".csv"]
T0 = 1798205531.324277  # a bus time of the demo's: 16 digits, as the formats write them


def bus_frames(n: int = 300, seed: int = 1) -> list[can.Message]:
    """A rig's bus, small: the Reference and States at the tick, StateAux, StateFD (FD, some
    with bit-rate switch), and events: heartbeats, NMT, EMCY, SDO, error frames, a remote
    frame and an extended frame of a State's id, an unknown id."""
    rnd = random.Random(seed)
    t, out = T0, []
    for _ in range(n):
        t += rnd.choice([0.000125, 0.00025, 0.001])
        data = bytes(rnd.randrange(256) for _ in range(8))
        r, std = rnd.random(), {"timestamp": t, "is_extended_id": False}
        if r < 0.25:
            m = can.Message(arbitration_id=0x1C0, data=data, **std)
        elif r < 0.5:
            m = can.Message(arbitration_id=0x281 + rnd.randrange(3), data=data, **std)
        elif r < 0.6:
            fd = {"is_fd": True, "bitrate_switch": rnd.random() < 0.5}
            m = can.Message(arbitration_id=0x481 + rnd.randrange(2), data=data * 3, **fd, **std)
        elif r < 0.66:
            m = can.Message(arbitration_id=0x381, data=data, is_rx=False, **std)
        elif r < 0.72:
            m = can.Message(arbitration_id=0x701 + rnd.randrange(2), data=b"\x05", **std)
        elif r < 0.76:
            m = can.Message(timestamp=t, arbitration_id=0x20000004, is_error_frame=True, dlc=8)
        elif r < 0.8:
            m = can.Message(arbitration_id=0x281, is_remote_frame=True, dlc=8, **std)
        elif r < 0.84:
            m = can.Message(timestamp=t, arbitration_id=0x281, data=data[:2], is_extended_id=True)
        elif r < 0.88:
            m = can.Message(arbitration_id=0x581, data=data, **std)
        elif r < 0.92:
            m = can.Message(arbitration_id=0x081, data=data, **std)
        elif r < 0.96:
            m = can.Message(arbitration_id=0x000, data=b"\x01\x00", **std)
        else:
            m = can.Message(arbitration_id=0x123, data=data[:3], **std)
        out.append(m)
    return out


def write(path: Path, frames: list[can.Message], flush_s: float = 0.05) -> Path:
    """``frames`` as BusLog writes them (a write, and a gzip member, every 5 frames)."""
    now = [0.0]

    def clock() -> float:
        now[0] += 0.01
        return now[0]

    log = BusLog(path, "demo-4178-28464", flush_s=flush_s, clock=clock)
    for m in frames:
        log.on_message_received(m)
    log.stop()
    return path


def key(m: can.Message) -> tuple[Any, ...]:
    """Everything of a frame a format may hold."""
    return (
        m.timestamp, m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
        m.is_fd, m.bitrate_switch, m.error_state_indicator, m.dlc, bytes(m.data), m.channel,
        m.is_rx,
    )  # fmt: skip


def thinned(
    frames: list[can.Message], stride: int, periodic: Callable[[int], bool] = is_periodic
) -> list[can.Message]:
    """The frames thinning keeps, worked out: each periodic data frame's index among its
    (channel, id) a multiple of ``stride``, and every other frame."""
    seen: dict[tuple[Any, int], int] = {}
    out = []
    for m in frames:
        data = not (m.is_error_frame or m.is_remote_frame or m.is_extended_id)
        if data and periodic(m.arbitration_id):
            n = seen.get((m.channel, m.arbitration_id), 0)
            seen[(m.channel, m.arbitration_id)] = n + 1
            if n % stride:
                continue
        out.append(m)
    return out


def is_event(m: can.Message) -> bool:
    return (
        m.is_error_frame
        or m.is_remote_frame
        or m.is_extended_id
        or not is_periodic(m.arbitration_id)
    )


@pytest.mark.parametrize("stride", [3, 10])
@pytest.mark.parametrize("kind", KINDS)
def test_thinning_keeps_one_in_stride_of_each_periodic_id_and_every_event(
    tmp_path: Path, kind: str, stride: int
) -> None:
    path = write(tmp_path / f"bus-0000{kind}", bus_frames())
    before = {"rf": list(read_frames(path)), "lr": list(can.LogReader(path))}
    size = path.stat().st_size
    text = path.read_bytes() if kind == ".trc" else b""
    result = thin_segment(path, stride)
    for reader, frames in (("rf", list(read_frames(path))), ("lr", list(can.LogReader(path)))):
        assert [key(m) for m in frames] == [key(m) for m in thinned(before[reader], stride)]
        events = [key(m) for m in before[reader] if is_event(m)]
        assert [key(m) for m in frames if is_event(m)] == events and len(events) > 50
    assert result.frames_in == 300 and result.bytes_in == size
    assert result.bytes_out == path.stat().st_size < size
    if kind == ".trc":  # python-can's reader skips our ER records: thinning keeps them
        assert path.read_bytes().count(b" ER ") == text.count(b" ER ") > 0
    want = len(thinned(bus_frames(), stride))
    assert result.frames_kept == want
    assert not (tmp_path / f"{THIN_PREFIX}{path.name}").exists()


def test_the_headers_name_the_segment_and_its_time(tmp_path: Path) -> None:
    """.asc keeps its date line (when the segment was written, not thinned), .trc names the
    segment (not the temporary), .blf keeps its start."""
    for kind in (".asc", ".trc", ".blf"):
        path = write(tmp_path / f"bus-0003{kind}", bus_frames())
        head = path.read_bytes()[:200]
        start = next(iter(can.LogReader(path))).timestamp
        thin_segment(path, 3)
        if kind == ".asc":
            assert path.read_bytes().splitlines()[0] == head.splitlines()[0]
        if kind == ".trc":
            assert f"   {path}".encode() in path.read_bytes().splitlines()[4]
        assert next(iter(can.LogReader(path))).timestamp == start


def test_the_stride_counts_per_channel_and_id(tmp_path: Path) -> None:
    """A log of two buses (can.Logger keeps each frame's channel): 0x281 on both, alternating,
    keeps every stride-th of each bus, not of the two together."""
    frames = [
        can.Message(timestamp=T0 + k * 1e-3, arbitration_id=0x281, channel=f"can{k % 2}",
                    data=bytes([k]), is_extended_id=False)
        for k in range(40)
    ]  # fmt: skip
    for kind in (".log", ".asc", ".blf"):
        path = tmp_path / f"two{kind}"
        with can.Logger(path) as logger:
            for m in frames:
                logger.on_message_received(m)
        result = thin_segment(path, 4)
        got = [(m.channel, m.data[0]) for m in read_frames(path)]
        channels = ["can0", "can1"] if kind == ".log" else [0, 1]  # .asc, .blf: from 0
        assert got == [(channels[k % 2], k) for k in (0, 1, 8, 9, 16, 17, 24, 25, 32, 33)], kind
        assert (result.frames_in, result.frames_kept) == (40, 10)


def test_periodic_is_the_callers(tmp_path: Path) -> None:
    path = write(tmp_path / "bus.log", bus_frames())
    before = list(read_frames(path))

    def beats(i: int) -> bool:
        return i in (0x701, 0x702)

    thin_segment(path, 2, periodic=beats)
    assert [key(m) for m in read_frames(path)] == [key(m) for m in thinned(before, 2, beats)]


@given(
    ids=st.lists(st.sampled_from([0x1C0, 0x281, 0x282, 0x481, 0x701, 0x080 + 1]), max_size=60),
    stride=st.integers(1, 12),
)
def test_any_sequence_thins_to_its_worked_out_subset(
    tmp_path_factory: pytest.TempPathFactory, ids: list[int], stride: int
) -> None:
    path = tmp_path_factory.mktemp("prop") / "bus.log"
    frames = [
        can.Message(timestamp=T0 + k * 1e-4, arbitration_id=i, data=bytes([k]),
                    is_extended_id=False, is_fd=i == 0x481)
        for k, i in enumerate(ids)
    ]  # fmt: skip
    write(path, frames)
    result = thin_segment(path, stride)
    want = thinned(frames, stride)
    assert [(m.arbitration_id, m.data[0]) for m in read_frames(path)] == [
        (m.arbitration_id, m.data[0]) for m in want
    ]
    assert (result.frames_in, result.frames_kept) == (len(frames), len(want))


def test_stride_1_and_a_segment_that_would_not_shrink_are_left_as_they_are(
    tmp_path: Path,
) -> None:
    path = write(tmp_path / "bus.log.gz", bus_frames())
    events = write(tmp_path / "events.log.gz", [m for m in bus_frames() if is_event(m)])
    for p, stride, n in ((path, 1, 300), (events, 10, len(list(read_frames(events))))):
        data, st_before = p.read_bytes(), p.stat()
        assert thin_segment(p, stride) == ThinResult(n, n, len(data), len(data))
        assert p.read_bytes() == data and p.stat().st_mtime_ns == st_before.st_mtime_ns
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    assert thin_segment(empty, 10) == ThinResult(0, 0, 0, 0)


@pytest.mark.parametrize("stride", [0, -1, 1.5, True, "3"])
def test_a_stride_below_1_is_refused(tmp_path: Path, stride: Any) -> None:
    path = write(tmp_path / "bus.log", bus_frames(20))
    with pytest.raises(ValueError, match="stride must be an integer >= 1"):
        thin_segment(path, stride)


def test_a_printout_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path / "bus.txt", bus_frames(20))
    with pytest.raises(BusLogError, match="cannot read the printout"):
        thin_segment(path, 3)


def test_the_thinned_segment_keeps_its_mode_and_times(tmp_path: Path) -> None:
    path = write(tmp_path / "bus-0001.log.gz", bus_frames())
    os.chmod(path, 0o640)
    os.utime(path, ns=(1_000_000_000_000_000_000, 1_700_000_000_123_456_789))
    thin_segment(path, 3)
    assert (path.stat().st_mode & 0o777, path.stat().st_mtime_ns) == (
        0o640,
        1_700_000_000_123_456_789,
    )


# -- atomicity -------------------------------------------------------------------------------


def rotated(folder: Path, segments: int = 3) -> list[Path]:
    frames = bus_frames(90)
    for n in range(segments):
        write(segment_path(folder / "bus.log.gz", n), frames[n * 30 : (n + 1) * 30])
    return bus_log_files(folder)


def test_a_leftover_temporary_is_passed_by_and_removed_by_the_next_thinning(
    tmp_path: Path,
) -> None:
    files = rotated(tmp_path)
    frames = [key(m) for m in read_frames(tmp_path)]
    leftover = tmp_path / f"{THIN_PREFIX}{files[1].name}"
    leftover.write_bytes(files[1].read_bytes()[:-9])  # half a thinned copy, as a kill leaves
    assert bus_log_files(tmp_path) == files
    assert [key(m) for m in read_frames(tmp_path)] == frames
    thin_segment(files[1], 3)
    assert not leftover.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [p.name for p in files]


@pytest.mark.parametrize("where", ["writing", "renaming"])
def test_a_kill_9_while_thinning_leaves_the_segment_whole(tmp_path: Path, where: str) -> None:
    """A child thinning a segment is killed (SIGKILL, by itself: at a known point) in the
    middle of writing the temporary or just before the rename: the segment is as it was,
    the run folder reads as before, and the next thinning goes through."""
    files = rotated(tmp_path)
    data = files[0].read_bytes()
    pid = os.fork()
    if pid == 0:  # the child: killed where asked, whatever happens
        try:
            if where == "writing":
                buslog._write_all = _half_then_kill  # type: ignore[assignment]
            else:
                os.replace = lambda *_: os.kill(os.getpid(), signal.SIGKILL)  # type: ignore[assignment]
            thin_segment(files[0], 3)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    assert files[0].read_bytes() == data
    assert (tmp_path / f"{THIN_PREFIX}{files[0].name}").exists()
    assert bus_log_files(tmp_path) == files
    assert sum(1 for _ in read_frames(tmp_path)) == 90
    assert thin_segment(files[0], 3).bytes_out < len(data)
    assert bus_log_files(tmp_path) == files and len(list(tmp_path.iterdir())) == 3


def _half_then_kill(fd: int, data: bytes) -> None:
    os.write(fd, data[: len(data) // 2])
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_full_disk_leaves_the_segment_and_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write(tmp_path / "bus.log.gz", bus_frames())
    data = path.read_bytes()

    def full(fd: int, chunk: bytes) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(buslog, "_write_all", full)
    with pytest.raises(ThinError, match="No space left on device") as caught:
        thin_segment(path, 3)
    assert caught.value.path == path
    assert path.read_bytes() == data and os.listdir(tmp_path) == [path.name]


def test_a_segment_that_changes_while_it_is_thinned_is_left(tmp_path: Path) -> None:
    path = write(tmp_path / "bus.log", bus_frames())
    written: list[int] = []

    def still_written(i: int) -> bool:
        if not written:
            with path.open("ab") as f:  # a BusLog still writing it
                written.append(f.write(b"(1798205532.000000) demo-4178-28464 701#05 R\n"))
        return is_periodic(i)

    with pytest.raises(ThinError, match="changed while it was thinned"):
        thin_segment(path, 3, periodic=still_written)
    assert len(list(read_frames(path))) > 300 and os.listdir(tmp_path) == [path.name]


# -- segments that do not read to their end --------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "reason"),
    [
        (".log.gz", "EOFError: Compressed file ended before the end-of-stream marker"),
        (".asc.gz", "EOFError"),
        (".log", "its last line is cut"),
        (".trc", "its last line is cut|does not read to its end"),
        (".blf", "its last object is cut"),
    ],
)
def test_a_segment_cut_short_is_left_byte_for_byte(tmp_path: Path, kind: str, reason: str) -> None:
    """Cut 5 bytes before its end: in the last gzip member (its compressed data and
    trailer), in the last line, in the last BLF container. read_frames reads what is whole;
    thinning would lose the rest, so it raises and leaves the file."""
    path = write(tmp_path / f"bus-0007{kind}", bus_frames())
    data = path.read_bytes()[:-5]
    path.write_bytes(data)
    assert 0 < sum(1 for _ in read_frames(path)) <= 300
    with pytest.raises(ThinError, match=reason) as caught:
        thin_segment(path, 3)
    assert (caught.value.path, path.read_bytes()) == (path, data)
    assert str(path) in str(caught.value) and "left as it was" in str(caught.value)
    assert os.listdir(tmp_path) == [path.name]


def test_a_gzip_segment_cut_at_a_member_boundary_is_whole(tmp_path: Path) -> None:
    """A .log.gz that a kill -9 ended between two members (BusLog writes each whole) reads
    to its end cleanly: it is thinned."""
    path = write(tmp_path / "bus-0008.log.gz", bus_frames())
    data, ends = path.read_bytes(), []
    while len(data) > sum(ends):  # each member's length
        member = zlib.decompressobj(31)
        member.decompress(data[sum(ends) :])
        ends.append(len(data) - sum(ends) - len(member.unused_data))
    assert len(ends) > 10
    path.write_bytes(data[: sum(ends[:-3])])
    n = sum(1 for _ in read_frames(path))
    assert 200 < n < 300 and thin_segment(path, 3).frames_in == n
