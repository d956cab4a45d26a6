"""The bus log in every python-can format: a round trip per format (a data, an FD, a remote
and an error frame, read back with can.LogReader), the segment's name in the channel column,
what a kill -9 leaves, and a full disk for a text and a binary format."""

from __future__ import annotations

import errno
import importlib.util
import os
import shutil
from pathlib import Path

import can
import pytest

from canflock.nodes import buslog
from canflock.nodes.buslog import FORMATS, READABLE, BusLog, BusLogError, log_format, read_frames

HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None
KINDS = [k for k in FORMATS if k != ".mf4" or HAVE_ASAMMDF]

FRAMES = [
    can.Message(timestamp=1000.5, arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
    can.Message(
        timestamp=1000.6,
        arbitration_id=0x1ABCDEF0,
        data=bytes(range(12)),
        is_fd=True,
        bitrate_switch=True,
    ),
    can.Message(
        timestamp=1000.7, arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False
    ),
    can.Message(timestamp=1000.8, arbitration_id=0x20000004, is_error_frame=True, dlc=8),
]


def write(path: Path, frames: list[can.Message], channel: str = "rig1") -> BusLog:
    log = BusLog(path, channel, flush_s=0.0)
    for m in frames:
        log.on_message_received(m)
    log.stop()
    return log


@pytest.mark.parametrize("kind", [k for k in KINDS if k in READABLE])
def test_every_format_reads_back_with_can_log_reader(tmp_path: Path, kind: str) -> None:
    path = tmp_path / f"bus{kind}"
    st = write(path, FRAMES).stats()
    assert st == {
        "frames": 4,
        "not_logged": 0,
        "error": None,
        "segments": [{"name": path.name, "frames": 4, "bytes": path.stat().st_size}],
    }
    got = list(can.LogReader(path))
    base = kind.removesuffix(".gz")
    if base == ".trc":  # python-can's TRC reader skips error (ER) records: the line is there
        assert "ER" in _text(path).splitlines()[-1].split()
        got.append(can.Message(is_error_frame=True, timestamp=got[0].timestamp + 0.3))
    assert len(got) == 4
    t0 = got[0].timestamp
    for sent, m in zip(FRAMES, got, strict=True):
        assert abs((m.timestamp - t0) - (sent.timestamp - 1000.5)) < 1e-3
        assert m.is_error_frame == sent.is_error_frame
        if sent.is_error_frame:
            continue
        assert (m.arbitration_id, m.is_extended_id) == (sent.arbitration_id, sent.is_extended_id)
        assert m.is_remote_frame == sent.is_remote_frame
        assert bytes(m.data) == bytes(sent.data)
        assert m.is_fd == (sent.is_fd and base != ".csv")  # python-can's CSV has no FD column


def test_the_channel_column_is_the_segments_name(tmp_path: Path) -> None:
    write(tmp_path / "a.log", FRAMES[:1], channel="rig-a")
    write(tmp_path / "b.log", FRAMES[:1], channel="rig-b")
    assert _text(tmp_path / "a.log").split()[1] == "rig-a"
    assert _text(tmp_path / "b.log").split()[1] == "rig-b"
    frame = can.Message(arbitration_id=1, channel="simbus")
    write(tmp_path / "c.log", [frame], channel="seg7")
    assert frame.channel == "simbus"  # the frame is left as it was
    assert [m.channel for m in can.LogReader(tmp_path / "c.log")] == ["seg7"]
    write(tmp_path / "d.asc", [frame], channel="seg7")  # numbered: its digits, from 1 in .asc
    assert _text(tmp_path / "d.asc").splitlines()[-2].split()[1] == "8"
    assert [m.channel for m in can.LogReader(tmp_path / "d.asc")] == [7]


def test_the_printout_is_for_people(tmp_path: Path) -> None:
    write(tmp_path / "bus.txt", FRAMES)
    text = _text(tmp_path / "bus.txt")
    assert text.count("\n") == 4 and "Channel: rig1" in text
    with pytest.raises(BusLogError, match="cannot read the printout"):
        list(read_frames(tmp_path / "bus.txt"))


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("bus.db", "has .db: name it with one of .log, .asc, .trc, .csv, .txt, .blf, .mf4"),
        ("bus.xyz", "has .xyz"),
        ("bus", "has no suffix"),
        ("bus.gz", "has .gz"),
        ("bus.blf.gz", "has .blf.gz"),
        (".log", "has no suffix"),
    ],
)
def test_a_suffix_that_cannot_be_written_is_refused(name: str, message: str) -> None:
    with pytest.raises(BusLogError, match=message):
        log_format(Path("/x") / name)


def test_suffixes_match_in_any_case() -> None:
    assert log_format("run/BUS.LOG") == ".log"
    assert log_format("run/bus.Asc.GZ") == ".asc.gz"


@pytest.mark.parametrize("kind", [k for k in KINDS if k in READABLE])
def test_a_kill_9_leaves_what_was_flushed(tmp_path: Path, kind: str) -> None:
    path = tmp_path / f"bus{kind}"
    log = BusLog(path, "rig1", flush_s=1e9)
    frames = [
        can.Message(timestamp=i * 1e-3, arbitration_id=0x100 + i % 50, data=bytes([i % 256] * 8))
        for i in range(3000)
    ]
    for m in frames:
        log.on_message_received(m)
    log.flush()
    log.on_message_received(frames[0])  # pending, not flushed: lost to the kill
    shutil.copy(path, tmp_path / f"killed{kind}")
    log.stop()
    n = sum(1 for _ in read_frames(tmp_path / f"killed{kind}"))
    if kind == ".mf4":
        assert n == 0  # written at the end only
    elif kind == ".blf":
        assert 0 < n < 3000  # the whole containers so far
    else:
        assert n == 3000
        if not kind.endswith(".gz"):
            assert (tmp_path / f"killed{kind}").read_bytes().endswith(b"\n")


@pytest.mark.parametrize("kind", [".log", ".asc.gz", ".trc"])
def test_a_full_disk_in_a_text_format_keeps_whole_records(
    tmp_path: Path,
    kind: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = tmp_path / f"bus{kind}"
    log = BusLog(path, "rig1", flush_s=0.0)
    for m in FRAMES[:2] * 5:
        log.on_message_received(m)

    def full(fd: int, data: bytes) -> None:
        os.write(fd, data[: len(data) // 2])  # half a record reaches the disk
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(buslog, "_write_all", full)
    for m in FRAMES * 5:
        log.on_message_received(m)  # never raises
    log.stop()
    monkeypatch.undo()
    st = log.stats()
    assert st["segments"] == [{"name": path.name, "frames": 10, "bytes": path.stat().st_size}]
    del st["segments"]
    assert st == {"frames": 10, "not_logged": 20, "error": "No space left on device"}
    assert len(list(read_frames(path))) == 10  # truncated back to the last whole write
    err = capsys.readouterr().err
    assert err.count("bus log") == 1 and "runs on" in err


def test_a_full_disk_in_blf_keeps_whole_containers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bus.blf"
    log = BusLog(path, "rig1", flush_s=0.0)
    frames = [can.Message(arbitration_id=i % 64, data=bytes([i % 256] * 8)) for i in range(9000)]
    for m in frames[:6000]:
        log.on_message_received(m)

    def full(fd: int, data: bytes) -> None:
        os.write(fd, data[: len(data) // 2])  # part of a container
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(buslog, "_write_all", full)
    for m in frames[6000:]:
        log.on_message_received(m)
    log.stop()
    monkeypatch.undo()
    st = log.stats()
    assert st["frames"] + st["not_logged"] == 9000 and st["error"] == "No space left on device"
    assert 0 < len(list(read_frames(path))) <= st["frames"]  # the whole containers
    assert capsys.readouterr().err.count("bus log") == 1


def _text(path: Path) -> str:
    import gzip

    data = path.read_bytes()
    return (gzip.decompress(data) if path.name.endswith(".gz") else data).decode()
