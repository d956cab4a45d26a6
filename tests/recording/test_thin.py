"""An old part thinned in place (canflock.recording.thin): 1 row in stride of every sampled
entity, its values bit for bit; static data, blueprint and the recorder's counters whole; the
part still a recording of its own that merges with its unthinned neighbours; an unfinished
part refused and left alone; a kill before the rename leaves the old part; the command line."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from canflock.recording import layout, parts, thin
from canflock.recording.read import (
    ROW_ID,
    SCALARS,
    Recording,
    RecordingError,
    UnfinishedRecording,
    last_whole_message,
    read,
    read_rrd,
)
from canflock.recording.thin import TMP_SUFFIX, ThinResult, kept_whole, temporary, thin_part
from tests.recording import rig

pytestmark = pytest.mark.xdist_group("test_thin")

ROOT = Path(__file__).resolve().parents[2]
RERUN = Path(sys.executable).with_name("rerun")
DT = 0.1  # s of bus time per tick
TICKS = 600  # 60 s: two parts of 30 s
SPLIT_S = 30.0
CHUNK_S = 2.0  # 20 rows a chunk: a stride of 3 or 10 runs across the chunks' ends


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("split") / "run.rrd"
    rig.record(out, TICKS, write_footer=False, dt=DT, every=37, split_s=SPLIT_S, chunk_s=CHUNK_S)
    return parts.of_stem(out)


def copy(files: list[Path], folder: Path) -> list[Path]:
    folder.mkdir(exist_ok=True)
    return [Path(shutil.copy2(p, folder / p.name)) for p in files]


def timeline_rows(rec: Recording) -> int:
    return sum(e.bus_time_ns.size for e in rec.entities.values())


def statics(path: Path) -> dict[str, dict[str, Any]]:
    """Entity -> its static columns, as rerun's arrow columns hold them."""
    raw = read_rrd(path)
    return {e: {c: v for c, v in d.items() if c.startswith("static:")} for e, d in raw.items()}


def chunks(path: Path, blueprint: bool = False) -> list[Any]:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no footer: rerun scans the part, as it should
        reader = RrdReader(path)
    store = (reader.blueprints() if blueprint else reader.recordings())[0]
    return [c.to_record_batch() for c in reader.stream(store=store)]


def row_ids(path: Path) -> dict[str, set[Any]]:
    """Entity -> the row ids of its rows on the timeline."""
    out: dict[str, set[Any]] = {}
    for rb in chunks(path):
        if layout.TIMELINE in rb.schema.names:
            entity = rb.schema.metadata[b"rerun:entity_path"].decode()
            out.setdefault(entity, set()).update(map(str, rb.column(ROW_ID).to_pylist()))
    return out


@pytest.mark.parametrize("stride", [3, 10])
def test_a_part_keeps_1_row_in_stride_with_its_values_and_static_data(
    split: list[Path], tmp_path: Path, stride: int
) -> None:
    (part, _) = copy(split, tmp_path)
    before, st, static = read(part), part.stat(), statics(part)
    size = st.st_size
    result = thin_part(part, stride)
    after = read(part)
    assert part.stat().st_mtime_ns == st.st_mtime_ns  # the part is as old as its data
    assert after.complete and after.dropped_bytes == 0
    assert (after.application_id, after.recording_id, after.name) == (
        before.application_id, before.recording_id, before.name,
    )  # fmt: skip
    assert set(after.entities) == set(before.entities)
    for name, old in before.entities.items():
        new = after.entities[name]
        keep = slice(None) if kept_whole(name) else slice(None, None, stride)
        np.testing.assert_array_equal(new.bus_time_ns, old.bus_time_ns[keep])
        for got, want in ((new.scalars, old.scalars), (new.frames, old.frames)):
            assert (got is None) == (want is None), name
            if want is not None:
                np.testing.assert_array_equal(got, want[keep])  # exact float64
        assert (new.names, new.text, new.depth_range) == (old.names, old.text, old.depth_range)
    counters = after.entities["/recorder/counters"].bus_time_ns
    assert counters.size == before.entities["/recorder/counters"].bus_time_ns.size >= 3
    assert after.entities["/angles/theta_1"].bus_time_ns.size == -(-300 // stride)
    assert statics(part) == static  # names, colours, depth range and format, the documents
    assert result == ThinResult(
        timeline_rows(before), timeline_rows(after), size, part.stat().st_size
    )
    assert result.bytes_out < result.bytes_in
    assert not temporary(part).exists()


def chunk(entity: str, t_s: list[float], timeline: str = layout.TIMELINE) -> Any:
    import rerun as rr
    from rerun.chunk import Chunk

    t = np.array([round(x * 1e9) for x in t_s], dtype=np.int64).astype("datetime64[ns]")
    values = np.array(t_s, dtype=np.float64).reshape(-1, 1)
    return Chunk.from_columns(
        entity,
        indexes=[rr.TimeColumn(timeline, timestamp=t)],
        columns=rr.Scalars.columns(scalars=values),
    )


def test_rows_are_counted_per_entity_across_chunks_each_chunk_by_bus_time() -> None:
    import rerun as rr
    from rerun.chunk import Chunk

    thinner = thin._Thinner(2)
    fed = [
        chunk("/a", [5, 3, 4]),  # by bus time 3 4 5: rows 0 1 2 of /a, 3 and 5 kept
        chunk("/b", [1, 2, 3, 4]),
        chunk("/a", []),
        chunk("/recorder/counters", [1, 2, 3]),  # whole
        chunk("/a", [6, 7, 8, 9]),  # rows 3 4 5 6: 7 and 9 kept
        chunk("/c", [1, 2, 3], timeline="other"),  # not on bus_time: whole
        Chunk.from_columns("/a", [], rr.SeriesLines.columns(names=["a"])),  # static: held go first
        chunk("/b", [5]),
    ]
    out = [c for f in fed for c in thinner.feed(f)] + thinner.drain()
    kept: dict[str, list[float]] = {}
    for c in out:
        rb = c.to_record_batch()
        if not c.is_static:
            kept.setdefault(c.entity_path, []).extend(x[0] for x in rb.column(SCALARS).to_pylist())
    assert {e: sorted(v) for e, v in kept.items()} == {
        "/a": [3, 5, 7, 9],
        "/b": [1, 3, 5],
        "/recorder/counters": [1, 2, 3],
        "/c": [1, 2, 3],
    }
    assert out[-2].is_static and out[-2].entity_path == "/a"  # after the rows held before it
    assert (thinner.rows_in, thinner.rows_kept) == (15, 10)  # "other" rows are not counted


def test_kept_rows_keep_their_row_ids_and_the_blueprint_stays(
    split: list[Path], tmp_path: Path
) -> None:
    (part, _) = copy(split, tmp_path)
    ids, blueprint = row_ids(part), chunks(part, blueprint=True)
    thin_part(part, 3)
    for entity, kept in row_ids(part).items():
        assert kept <= ids[entity], entity  # no row is new: the same rows, fewer of them
        assert len(kept) == (len(ids[entity]) if kept_whole(entity) else -(-len(ids[entity]) // 3))
    again = chunks(part, blueprint=True)
    assert len(again) == len(blueprint)
    assert all(a.equals(b, check_metadata=True) for a, b in zip(again, blueprint, strict=True))


def test_a_thinned_part_passes_rerun_verify(split: list[Path], tmp_path: Path) -> None:
    (part, _) = copy(split, tmp_path)
    thin_part(part, 10)
    done = subprocess.run(
        [str(RERUN), "rrd", "verify", "--check-footers", "false", str(part)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr


def test_a_thinned_part_reads_as_one_recording_with_its_unthinned_neighbour(
    split: list[Path], tmp_path: Path
) -> None:
    first, second = copy(split, tmp_path)
    thin_part(first, 10)
    a, b, whole = read(first), read(second), read(tmp_path)
    assert whole.complete and whole.parts == (first, second)
    assert a.recording_id == b.recording_id == whole.recording_id  # one recording for rerun
    for name, e in whole.entities.items():
        t = e.bus_time_ns
        assert np.all(np.diff(t) > 0), name  # in bus time order, each row once
        parts_t = [r.entities[name].bus_time_ns for r in (a, b) if name in r.entities]
        np.testing.assert_array_equal(t, np.concatenate(parts_t))
    theta = whole.entities["/angles/theta_2"]
    assert theta.bus_time_ns.size == 30 + 300  # 1 in 10 of part 0, all of part 1
    assert theta.scalars is not None
    want = [rig.angles(k)[2] for k in [*range(0, 300, 10), *range(300, 600)]]
    np.testing.assert_array_equal(theta.scalars[:, 0], want)


def unfinished(split: list[Path], tmp_path: Path, how: str) -> Path:
    """A part the recorder did not close: still open (its rows, no closing document), or
    cut inside its last message."""
    if how == "open":
        out = tmp_path / "open.rrd"
        r = rig.record(out, 100, write_footer=False, close=False, dt=DT)
        shutil.copy2(out, tmp_path / "newest-0007.rrd")
        r.close()
        return tmp_path / "newest-0007.rrd"
    (part, _) = copy(split, tmp_path)
    end = last_whole_message(part)
    assert end is not None
    part.write_bytes(part.read_bytes()[: end - 40])
    return part


@pytest.mark.parametrize("how", ["open", "cut"])
def test_an_unfinished_part_is_refused_and_left_alone(
    split: list[Path], tmp_path: Path, how: str
) -> None:
    part = unfinished(split, tmp_path, how)
    data = part.read_bytes()
    assert not read(part).complete
    with pytest.raises(UnfinishedRecording, match="not finished"):
        thin_part(part, 10)
    assert part.read_bytes() == data and not temporary(part).exists()


def test_a_stride_below_1_is_refused_and_a_stride_of_1_changes_nothing(
    split: list[Path], tmp_path: Path
) -> None:
    (part, _) = copy(split, tmp_path)
    data = part.read_bytes()
    for bad in (0, -3):
        with pytest.raises(ValueError, match="stride"):
            thin_part(part, bad)
    result = thin_part(part, 1)
    rows = timeline_rows(read(part))
    assert result == ThinResult(rows, rows, len(data), len(data))
    assert part.read_bytes() == data
    with pytest.raises(RecordingError, match="no such recording"):
        thin_part(tmp_path / "gone-0000.rrd", 10)


KILLED = """
import os, signal, sys
from pathlib import Path
from canflock.recording import thin
thin._replace = lambda tmp, path: os.kill(os.getpid(), signal.SIGKILL)
thin.thin_part(Path(sys.argv[1]), 10)
"""


def test_a_kill_before_the_rename_leaves_the_part_and_a_temporary_that_is_ignored(
    split: list[Path], tmp_path: Path
) -> None:
    files = copy(split, tmp_path)
    data = files[0].read_bytes()
    done = subprocess.run(
        [sys.executable, "-c", KILLED, str(files[0])], cwd=ROOT, capture_output=True, check=False
    )
    assert done.returncode == -signal.SIGKILL
    tmp = temporary(files[0])
    assert tmp.name == "run-0000.rrd" + TMP_SUFFIX and tmp.stat().st_size > 0
    assert files[0].read_bytes() == data  # the old part, whole
    assert parts.find(tmp_path) == parts.find(files[0]) == files  # the temporary is no part
    assert read(tmp_path).parts == tuple(files) and read(tmp_path).complete
    thin_part(files[0], 10)  # thinned again: over the leftover temporary
    assert not tmp.exists() and read(files[0]).complete
    assert read(files[0]).entities["/cost/J"].bus_time_ns.size == 30


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "canflock.recording.thin", *args],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip


def test_the_command_line_prints_a_json_line_per_part(split: list[Path], tmp_path: Path) -> None:
    files = copy(split, tmp_path)
    sizes = [p.stat().st_size for p in files]
    done = run_cli(*map(str, files), "--stride", "10")
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert [line.pop("part") for line in lines] == [str(p) for p in files]
    for line, p, size in zip(lines, files, sizes, strict=True):
        result = ThinResult(**line)
        assert result.bytes_in == size and result.bytes_out == p.stat().st_size < size
        assert result.rows_kept < result.rows_in
    assert "WARN" not in done.stderr  # rerun's warning of a file without footer is off


def test_the_command_line_refuses_a_bad_part_in_one_line(split: list[Path], tmp_path: Path) -> None:
    (part, _) = copy(split, tmp_path)
    missing = tmp_path / "missing-0000.rrd"
    done = run_cli(str(missing), str(part), "--stride", "3")
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        f"python -m canflock.recording.thin: no such recording: {missing}"
    ]
    assert [json.loads(line)["part"] for line in done.stdout.splitlines()] == [str(part)]


def test_the_command_line_checks_its_arguments(
    split: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as bad:  # argparse's exit, before the part is touched
        thin.main([str(split[0]), "--stride", "0"])
    assert bad.value.code == 2 and "--stride must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as helped:
        thin.main(["--help"])
    assert helped.value.code == 0 and "--stride N" in capsys.readouterr().out
