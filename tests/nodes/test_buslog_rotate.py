"""The rotating bus log: segments by bus time and by size in every format (names, every frame
exactly once and in order across them, each segment a whole file can.LogReader reads alone),
the spec of --log-rotate, the readers that read a rotated log as one, a full disk at a
rollover, a real process killed with SIGKILL while it writes a rotating .log.gz, and the
option of ``bus serve``, ``supervise`` and ``demo`` reaching the log."""

from __future__ import annotations

import errno
import gzip
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.nodes import buslog
from canflock.nodes.buslog import (
    FORMATS,
    NEVER,
    READABLE,
    BusLog,
    BusLogError,
    Rotation,
    bus_log_files,
    find_bus_log,
    parse_rotation,
    read_frames,
    segment_path,
)
from canflock.nodes.retention import ROTATE_S, Retention

HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None
KINDS = [k for k in FORMATS if k != ".mf4" or HAVE_ASAMMDF]


def frame(i: int, t: float) -> can.Message:
    """Frame ``i`` at bus time ``t``: its number in its data, so order and duplicates show."""
    return can.Message(
        timestamp=t, arbitration_id=0x100 + i % 64, data=i.to_bytes(4, "big"), is_extended_id=False
    )


def numbers(frames: list[can.Message]) -> list[int]:
    return [int.from_bytes(bytes(m.data), "big") for m in frames]


def write(path: Path, frames: list[can.Message], rotate: Rotation, flush_s: float = 0.0) -> BusLog:
    t = [0.0]
    log = BusLog(path, "rig1", flush_s=flush_s, clock=lambda: t[0], rotate=rotate)
    for m in frames:
        t[0] += 0.01  # the flush clock, apart from the frames' bus time
        log.on_message_received(m)
    log.stop()
    return log


# -- the spec ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "rotation"),
    [
        ("1h", Rotation(every_s=3600.0)),
        ("30min", Rotation(every_s=1800.0)),
        ("600s", Rotation(every_s=600.0)),
        ("1.5d", Rotation(every_s=129600.0)),
        ("0.25s", Rotation(every_s=0.25)),
        ("256MB", Rotation(max_bytes=256_000_000)),
        ("1GiB", Rotation(max_bytes=1 << 30)),
        ("64 kib", Rotation(max_bytes=65536)),
        ("1e6B", Rotation(max_bytes=1_000_000)),
        ("1h,1GiB", Rotation(max_bytes=1 << 30, every_s=3600.0)),
        ("512MB, 2h", Rotation(max_bytes=512_000_000, every_s=7200.0)),
        ("0", NEVER),
        ("off", NEVER),
        (" OFF ", NEVER),
    ],
)
def test_a_rotation_spec_reads_as_time_size_or_both(spec: str, rotation: Rotation) -> None:
    assert parse_rotation(spec) == rotation
    assert parse_rotation(rotation.spec()) == rotation  # what the demo hands the broker


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        ("", "'' is not a number with a unit"),
        ("1", "'1' has no unit"),
        ("10m", "unknown unit 'm'"),
        ("1 hour", "unknown unit 'hour'"),
        ("-1h", "'-1h' is not a number with a unit"),
        ("0s", "'0s' is not > 0"),
        ("1h,2h", "two spans of time"),
        ("1MB,1GB", "two sizes"),
        ("1h,", "'' is not a number"),
        ("h", "'h' is not a number"),
    ],
)
def test_a_bad_rotation_spec_says_what_is_wrong_and_what_to_give(spec: str, why: str) -> None:
    with pytest.raises(BusLogError, match=r"give a span of bus time .* or off") as exc:
        parse_rotation(spec)
    assert why in str(exc.value)


def test_a_rotation_refuses_sizes_and_spans_not_above_zero() -> None:
    with pytest.raises(BusLogError, match="max_bytes must be > 0"):
        Rotation(max_bytes=0)
    with pytest.raises(BusLogError, match="every_s must be > 0"):
        Rotation(every_s=float("nan"))
    assert not NEVER.on and Rotation(every_s=1.0).on and NEVER.spec() == "off"


def test_segments_are_numbered_after_the_stem() -> None:
    assert segment_path(Path("run/bus.log.gz"), 0) == Path("run/bus-0000.log.gz")
    assert segment_path(Path("run/bus-b.blf"), 12) == Path("run/bus-b-0012.blf")
    assert segment_path(Path("run/BUS.ASC"), 10000) == Path("run/BUS-10000.ASC")


# -- rotation in every format -----------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_rotation_by_bus_time_in_every_format(tmp_path: Path, kind: str) -> None:
    frames = [frame(i, 1000.0 + i * 0.125) for i in range(80)]  # 10 s of bus time
    log = write(tmp_path / f"bus{kind}", frames, Rotation(every_s=2.0))
    files = bus_log_files(tmp_path)
    assert [f.name for f in files] == [f"bus-{n:04d}{kind}" for n in range(5)]
    assert not (tmp_path / f"bus{kind}").exists()
    st = log.stats()
    assert [s["name"] for s in st["segments"]] == [f.name for f in files]
    assert [s["frames"] for s in st["segments"]] == [16] * 5  # 2 s each, from its first frame
    assert [s["bytes"] for s in st["segments"]] == [f.stat().st_size for f in files]
    assert st["frames"] == 80 and st["not_logged"] == 0 and log.rollover_count == 4
    if kind.startswith(".txt"):  # the printout: one line per frame, not read back
        assert [_text(f).count("\n") for f in files] == [16] * 5
        return
    alone = [list(can.LogReader(f)) for f in files]  # each segment a whole file of its own
    assert [numbers(seg) for seg in alone] == [list(range(16 * k, 16 * k + 16)) for k in range(5)]
    assert numbers(list(read_frames(tmp_path))) == list(range(80))
    assert numbers(list(read_frames(files))) == list(range(80))
    if kind.startswith(".asc"):
        assert all(_text(f).rstrip().endswith("End TriggerBlock") for f in files)


@pytest.mark.parametrize("kind", [k for k in KINDS if k not in {".blf", ".mf4"}])
def test_rotation_by_size_in_every_text_format(tmp_path: Path, kind: str) -> None:
    frames = [frame(i, i * 1e-3) for i in range(300)]
    header = write(tmp_path / f"empty{kind}", [], NEVER).stats()["segments"][0]["bytes"]
    limit = header + (1500 if kind.endswith(".gz") else 3000)  # 5 to 10 segments
    (tmp_path / f"empty{kind}").unlink()
    log = write(tmp_path / f"bus{kind}", frames, Rotation(max_bytes=limit))
    files = bus_log_files(tmp_path)
    assert len(files) >= 3 and files[0].name == f"bus-0000{kind}"
    sizes = [s["bytes"] for s in log.stats()["segments"]]
    assert sizes == [f.stat().st_size for f in files]
    # a segment ends at the first write that takes it to the limit: one frame's write more
    assert all(size >= limit for size in sizes[:-1])
    if kind in READABLE:
        assert numbers(list(read_frames(tmp_path))) == list(range(300))
        assert sum(len(list(can.LogReader(f))) for f in files) == 300


def test_rotation_by_size_in_blf_ends_at_a_whole_container(tmp_path: Path) -> None:
    frames = [frame(i, i * 1e-4) for i in range(15000)]  # several 128 KiB containers
    log = write(tmp_path / "bus.blf", frames, Rotation(max_bytes=1000))  # a container
    files = bus_log_files(tmp_path)
    assert len(files) >= 3
    seg = log.stats()["segments"]
    assert sum(s["frames"] for s in seg) == 15000
    alone = [list(can.LogReader(f)) for f in files]
    assert [len(a) for a in alone] == [s["frames"] for s in seg]  # each with its counts
    assert numbers([m for a in alone for m in a]) == list(range(15000))


def test_a_silence_longer_than_the_span_opens_one_segment_not_many(tmp_path: Path) -> None:
    frames = [frame(0, 0.0), frame(1, 0.5), frame(2, 10.0), frame(3, 10.9), frame(4, 11.0)]
    log = write(tmp_path / "bus.log", frames, Rotation(every_s=1.0))
    assert [s["frames"] for s in log.stats()["segments"]] == [2, 2, 1]
    assert numbers(list(read_frames(tmp_path))) == [0, 1, 2, 3, 4]


@settings(max_examples=30, deadline=None)
@given(
    steps=st.lists(st.floats(0.0, 3.0), min_size=1, max_size=60),
    every_s=st.one_of(st.none(), st.floats(0.5, 5.0)),
    max_bytes=st.one_of(st.none(), st.integers(1, 400)),
    flush_every=st.integers(1, 7),
)
def test_every_frame_is_in_exactly_one_segment_in_order(
    tmp_path_factory: pytest.TempPathFactory,
    steps: list[float],
    every_s: float | None,
    max_bytes: int | None,
    flush_every: int,
) -> None:
    folder = tmp_path_factory.mktemp("rot")
    t, frames = 0.0, []
    for i, dt in enumerate(steps):
        t += dt
        frames.append(frame(i, t))
    log = write(
        folder / "bus.log", frames, Rotation(max_bytes, every_s), flush_s=0.01 * flush_every
    )
    files = bus_log_files(folder)
    got = [list(can.LogReader(f)) for f in files]
    assert numbers([m for seg in got for m in seg]) == list(range(len(frames)))
    assert all(seg for seg in got)  # no empty segment
    assert [len(seg) for seg in got] == [s["frames"] for s in log.stats()["segments"]]
    if every_s is not None:  # a segment spans less than every_s of bus time
        for seg in got:
            assert seg[-1].timestamp - seg[0].timestamp < every_s + 1e-5  # candump's µs
    if not (every_s or max_bytes):
        assert [f.name for f in files] == ["bus.log"]


# -- the files of a run -----------------------------------------------------------------------


def test_a_log_removes_the_segments_an_earlier_log_left(tmp_path: Path) -> None:
    for n in range(6):
        segment_path(tmp_path / "bus.log", n).write_text("(1.0) old 123#00\n")
    (tmp_path / "bus-b-0000.log").write_text("(1.0) other 123#00\n")  # another log's: kept
    write(tmp_path / "bus.log", [frame(0, 0.0), frame(1, 5.0)], Rotation(every_s=1.0))
    assert [f.name for f in bus_log_files(tmp_path)] == ["bus-0000.log", "bus-0001.log"]
    assert (tmp_path / "bus-b-0000.log").exists()
    write(tmp_path / "bus.log", [frame(7, 0.0)], NEVER)  # one file again: the segments go
    assert bus_log_files(tmp_path) == [tmp_path / "bus.log"]
    assert find_bus_log(tmp_path) == tmp_path / "bus.log"
    assert numbers(list(read_frames(tmp_path))) == [7]
    assert bus_log_files(tmp_path, "bus-b") == [tmp_path / "bus-b-0000.log"]


def test_find_bus_log_in_a_run_without_a_log_or_rotated(tmp_path: Path) -> None:
    assert bus_log_files(tmp_path) == [] and find_bus_log(tmp_path) == tmp_path / "bus.log"
    assert list(read_frames(tmp_path)) == []
    write(tmp_path / "bus.asc.gz", [frame(0, 0.0), frame(1, 2.0)], Rotation(every_s=1.0))
    assert find_bus_log(tmp_path) == tmp_path / "bus-0000.asc.gz"  # the first segment


@pytest.mark.parametrize("kind", [".log", ".asc", ".trc", ".csv"])
def test_the_newest_segment_cut_in_a_line_reads_to_its_last_whole_record(
    tmp_path: Path, kind: str
) -> None:
    frames = [frame(i, i * 0.25) for i in range(12)]
    write(tmp_path / f"bus{kind}", frames, Rotation(every_s=1.0))
    newest = bus_log_files(tmp_path)[-1]
    data = newest.read_bytes()
    last = data.rstrip(b"\r\n").rfind(b"\n") + 1  # a kill -9 in the middle of the last record
    if kind == ".asc":  # its last line is the end line: cut the frame's before it
        last = data[: last - 1].rstrip(b"\r\n").rfind(b"\n") + 1
    newest.write_bytes(data[: last + 9])
    assert numbers(list(read_frames(tmp_path))) == list(range(11))


# -- a full disk at a rollover ----------------------------------------------------------------


@pytest.mark.parametrize(("kind", "fails"), [(".asc", "end"), (".asc", "header"), (".blf", "end")])
def test_a_full_disk_at_a_rollover_stops_logging_with_whole_segments(
    tmp_path: Path,
    kind: str,
    fails: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    log = BusLog(tmp_path / f"bus{kind}", "rig1", flush_s=0.0, rotate=Rotation(every_s=1.0))
    for i in range(12):
        log.on_message_received(frame(i, i * 0.25))  # segments 0000 .. 0002, 4 frames each
    real = buslog._write_all

    def the_end_fits(fd: int, data: bytes) -> None:  # the old segment's end, not the header
        real(fd, data)
        monkeypatch.setattr(buslog, "_write_all", full)

    def full(fd: int, data: bytes) -> None:
        os.write(fd, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(buslog, "_write_all", the_end_fits if fails == "header" else full)
    for i in range(12, 20):
        log.on_message_received(frame(i, i * 0.25))  # 12: the rollover; never raises
    log.stop()
    monkeypatch.undo()
    st = log.stats()
    assert st["error"] == "No space left on device"
    assert st["frames"] + st["not_logged"] == 20
    assert sum(s["frames"] for s in st["segments"]) == st["frames"]
    files = bus_log_files(tmp_path)
    assert [s["name"] for s in st["segments"]] == [f.name for f in files]
    assert len(files) == (4 if fails == "header" else 3)  # the next one opened, empty
    got = numbers(list(read_frames(tmp_path)))
    assert got == list(range(8 if kind == ".blf" else 12))  # .blf: its last container lost
    assert [len(list(can.LogReader(f))) for f in files[:2]] == [4, 4]
    if fails == "header":
        assert _text(files[2]).rstrip().endswith("End TriggerBlock")
        assert files[3].stat().st_size == 0
    assert capsys.readouterr().err.count("bus log") == 1


# -- kill -9 ----------------------------------------------------------------------------------

CHILD = """
import sys, time
from pathlib import Path
import can
from canflock.nodes.buslog import BusLog, Rotation

log = BusLog(Path(sys.argv[1]), "rig1", flush_s=0.002, rotate=Rotation(max_bytes=4000))
told = False
i = 0
while True:
    log.on_message_received(
        can.Message(timestamp=i * 1e-4, arbitration_id=0x100 + i % 64, data=i.to_bytes(8, "big"))
    )
    i += 1
    if not told and log.rollover_count >= 5:
        print("rotated", flush=True)
        told = True
    if i % 50 == 0:
        time.sleep(0.001)  # a rig's pace: the kill lands anywhere in the loop
"""


def test_a_rotating_log_gz_killed_with_sigkill_reads_back_whole(tmp_path: Path) -> None:
    script = tmp_path / "writer.py"
    script.write_text(CHILD)
    child = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "bus.log.gz")],
        stdout=subprocess.PIPE, text=True, env=dict(os.environ),
    )  # fmt: skip
    try:
        assert child.stdout is not None and child.stdout.readline() == "rotated\n"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    assert child.returncode == -signal.SIGKILL
    files = bus_log_files(tmp_path)
    assert len(files) >= 6 and [f.name for f in files[:2]] == ["bus-0000.log.gz", "bus-0001.log.gz"]
    seen: list[int] = []
    for f in files:  # the newest too: whole gzip members, whole lines
        with gzip.open(f) as z:
            text = z.read()
        assert text == b"" or text.endswith(b"\n"), f.name
        frames = list(can.LogReader(f))
        assert len(frames) == text.count(b"\n"), f.name
        seen += numbers(frames)
    assert seen == list(range(len(seen))) and len(seen) > 0  # every frame once, in order
    assert numbers(list(read_frames(tmp_path))) == seen


# -- the commands -----------------------------------------------------------------------------

CLI = [sys.executable, "-m", "canflock.cli"]


def test_bus_serve_log_rotate_writes_segments(tmp_path: Path) -> None:
    from canflock.sim_bus.url import open_bus

    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp_path)}
    broker = subprocess.Popen(
        [*CLI, "bus", "serve", "seg5", "--log", str(tmp_path / "bus.log.gz"),
         "--log-rotate", "0.00001s", "--stats-out", str(tmp_path / "bus.json"), "--quiet"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with (
            open_bus(f"simbus:{tmp_path / 'seg5.sock'}?connect_timeout=60&name=a") as a,
            open_bus(f"simbus:{tmp_path / 'seg5.sock'}?connect_timeout=60&name=b") as b,
        ):
            for i in range(3):  # one after the other: 10 us of bus time apart at least
                a.send(can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False))
                assert b.recv(timeout=30) is not None
    finally:
        broker.send_signal(signal.SIGINT)
        _, err = broker.communicate(timeout=60)
    assert broker.returncode == 0, err
    files = bus_log_files(tmp_path)
    assert [f.name for f in files] == [f"bus-{n:04d}.log.gz" for n in range(3)]
    assert [m.arbitration_id for m in read_frames(tmp_path)] == [0x300, 0x301, 0x302]
    segments = json.loads((tmp_path / "bus.json").read_text())["log"]["segments"]
    assert [(s["name"], s["frames"]) for s in segments] == [(f.name, 1) for f in files]


def test_supervise_log_rotate_reaches_its_log(tmp_path: Path) -> None:
    from canflock.cli.main import build_parser
    from canflock.cli.supervise import _options
    from canflock.nodes.supervise import _writer

    argv = ["supervise", "set-a", "--bus", "virtual:rot", "--log", str(tmp_path / "bus.asc"),
            "--log-rotate", "30min,64MiB"]  # fmt: skip
    _, _, where = _options(build_parser("supervise").parse_args(argv))
    assert where.log_rotate == Rotation(max_bytes=64 << 20, every_s=1800.0)
    writer = _writer(where)
    assert writer is not None and writer.rotate == where.log_rotate
    writer.stop()
    assert bus_log_files(tmp_path) == [tmp_path / "bus-0000.asc"]


def test_demo_bus_log_rotate_reaches_the_brokers_command_line(tmp_path: Path) -> None:
    from canflock.cli.main import build_parser
    from canflock.nodes.clock import WallClock
    from canflock.nodes.demo import Demo, plan_demo
    from canflock.rig import scenario_file

    args = build_parser("demo").parse_args(["demo", "--bus-log-rotate", "1h,1GiB"])
    rotate = parse_rotation(args.bus_log_rotate)
    label, data = scenario_file.load_raw("set-a")
    rig = scenario_file.rig_from_dict(data, label)
    plan = plan_demo(rig, tmp_path, None, 1.0, False, None, ".log.gz", bus_log_rotate=rotate)
    started: dict[str, list[str]] = {}

    class Launcher:  # records what would start
        def start(self, argv: list[str], log: object) -> object:
            started[argv[0] if argv[0] != "bus" else "broker"] = argv
            return object()

    (tmp_path / "logs").mkdir()
    demo = Demo(plan, tmp_path / "scenario.toml", WallClock(), None, None, Launcher())  # type: ignore[arg-type]
    demo.start_services()
    argv = started["broker"]
    assert argv[argv.index("--log") + 1] == str(tmp_path / "bus.log.gz")
    assert parse_rotation(argv[argv.index("--log-rotate") + 1]) == rotate
    default = plan_demo(rig, tmp_path, None, 1.0, False, None)
    assert default.bus_log == ".log.gz" and not default.bus_log_rotate.on  # 1 s: one file
    forever = plan_demo(rig, tmp_path, None, math.inf, False, None)
    assert forever.bus_log_rotate == Rotation(every_s=ROTATE_S)  # thinned: every 5 min
    kept = plan_demo(rig, tmp_path, None, math.inf, False, None, retention=Retention.KEEP_ALL)
    assert kept.bus_log_rotate == Rotation(every_s=3600.0)  # an endless run kept whole: hourly


def _text(path: Path) -> str:
    data = path.read_bytes()
    return (gzip.decompress(data) if path.name.endswith(".gz") else data).decode()


def test_an_mf4_log_gets_a_channel_number_of_one_byte() -> None:
    from canflock.nodes.buslog import written_channel

    assert written_channel(".mf4", "demo-22105-58164") == str(58164 % 256)
    assert written_channel(".mf4", "can0") == "can0"  # small numbers pass as they are
    assert written_channel(".log", "demo-22105-58164") == "demo-22105-58164"
