"""The rerun recorder: a real recorder process against a fake bridge on loopback zenoh.

The fake bridge publishes a 4-follower rig with known values (theta_i = 0.001 k + 0.1 i at
bus time T0 + k / 100 s, seq k); the recorder runs as its own process
(``python -m canflock.cli.record``) and is stopped by SIGINT or SIGTERM mid-run. The
.rrd is then read back with ``canflock.recording.read.read_rrd`` (which refuses a file without
its footer unless told otherwise) and checked by ``rerun rrd verify``. Assertions are on data,
never timing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from canflock.control.metrics import sync_errors
from canflock.nodes import recorder as rec_mod
from canflock.nodes.zsession import free_port, loopback, open_session
from canflock.protocol import telemetry
from canflock.protocol.telemetry import Kind
from canflock.recording import layout
from canflock.recording import viewer as rr_viewer
from canflock.recording.read import read, read_rrd

RERUN = Path(sys.executable).with_name("rerun")
T0 = 1_800_000_000.0  # bus time of tick 0 (epoch s)
N = 4
RIG = "test"


def angles(k: int) -> np.ndarray:
    return 0.001 * k + 0.1 * np.arange(N + 1)


def bus_time(k: int) -> float:
    return T0 + k * 0.01


class FakeBridge:
    """A peer session on a free loopback port publishing the rig's keys (as the bridge does)."""

    def __init__(self, reading: str = "stop", config_text: str | None = None) -> None:
        self.port = free_port()
        self.session = open_session("peer", listen=[loopback(self.port)])
        self.reading = reading
        self.k = 0
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.lock = threading.Lock()
        self.running = threading.Event()
        self.thread: threading.Thread | None = None
        self.queryable = None
        if config_text is not None:
            config_key = f"canflock/{RIG}/config"
            self.queryable = self.session.declare_queryable(
                config_key, lambda q: q.reply(config_key, config_text.encode())
            )
        for key in self.keys():
            self.publisher(key)

    @staticmethod
    def keys() -> list[str]:
        return [*telemetry.KEYS.values(), *(telemetry.motor_key(i) for i in range(1, N + 1))]

    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                f"canflock/{RIG}/{key}",
                congestion_control=zenoh.CongestionControl.BLOCK,
                encoding=telemetry.ENCODING,
            )
        return pub

    def put_raw(self, key: str, data: bytes) -> None:
        with self.lock:
            self.publisher(key).put(data)

    def put(self, key: str, kind: Kind, seq: int, t: float, array: Any) -> None:
        self.put_raw(key, telemetry.encode(kind, seq, t, np.asarray(array, dtype=float)))

    def tick(self, skip: tuple[str, ...] = ()) -> None:
        """Publish tick k of every key (but those in skip) and advance k."""
        k, t, th = self.k, bus_time(self.k), angles(self.k)
        out = {
            "sync/matrix": (Kind.MATRIX, th[:, None] - th[None, :]),
            "sync/graph_error": (Kind.GRAPH, th),
            "sync/errors": (Kind.SYNC, sync_errors(th[:, None], self.reading)[:, 0]),  # type: ignore[arg-type]
            "sync/tracking": (Kind.TRACKING, th[0] - th[1:]),
            "sync/J": (Kind.COST, [k * 1e-3, k * 0.01, 0.25]),
            "leader/state": (Kind.LEADER, [th[0], 0.1]),
        }
        for i in range(1, N + 1):
            out[telemetry.motor_key(i)] = (Kind.MOTOR, [th[i], 0.1, 0.5 * i + k, 0.001])
        for key, (kind, array) in out.items():
            if key not in skip:
                self.put(key, kind, k, t, array)
        if k % 10 == 0 and "bus/stats" not in skip:
            ages = [0.001 * i for i in range(1, N + 1)]
            self.put("bus/stats", Kind.BUS, k // 10, t, [0.3, 1000.0, 0, 0, 100.0, *ages])
        self.k += 1

    def start(self, hz: float = 100.0) -> None:
        """Tick in a thread at about hz until stop()."""
        self.running.set()

        def loop() -> None:
            start = time.monotonic()
            while self.running.is_set():
                self.tick()
                time.sleep(max(0.0, start + self.k / hz - time.monotonic()))

        self.thread = threading.Thread(target=loop, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.running.clear()
        if self.thread is not None:
            self.thread.join(10)

    def wait_subscribed(self, timeout: float = 20.0) -> None:
        """Until every publisher sees a matching subscriber (the recorder's)."""
        deadline = time.monotonic() + timeout
        while not all(p.matching_status.matching for p in self.pubs.values()):
            assert time.monotonic() < deadline, "the recorder never subscribed"
            time.sleep(0.02)

    def close(self) -> None:
        self.stop()
        self.session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def bridge() -> Iterator[FakeBridge]:
    b = FakeBridge()
    yield b
    b.close()


class RecorderProcess:
    """``canflock record`` as a process of its own; stdout and stderr collected by threads."""

    def __init__(self, module: str, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", f"canflock.cli.{module}", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self.started = threading.Event()
        self.readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self.out), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True),
        ]
        for r in self.readers:
            r.start()

    def _read(self, stream: Any, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)
            if "recording canflock/" in line:
                self.started.set()

    def wait_started(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.started.wait(0.1):
            assert self.proc.poll() is None, "".join(self.err)
            assert time.monotonic() < deadline, "the recorder did not start"

    def finish(self, sig: int | None = None, timeout: float = 60.0) -> tuple[int, dict[str, Any]]:
        """Send sig (if any), wait for the exit; (exit code, final stats from stdout)."""
        if sig is not None:
            self.proc.send_signal(sig)
        code = self.proc.wait(timeout)
        for r in self.readers:
            r.join(10)
        lines = [x for x in self.out if x.startswith("{")]
        return code, json.loads(lines[-1]) if lines else {}

    @property
    def stderr(self) -> str:
        return "".join(self.err)


def record(bridge: FakeBridge, out: Path, *extra: str) -> RecorderProcess:
    args = ["--rig", RIG, "--connect", loopback(bridge.port), "--out", str(out), "--flush", "0.2"]
    return RecorderProcess("record", *args, *extra)


def tick_of(ns: int) -> int:
    return round((ns - T0 * 1e9) / 1e7)


def final_stats(data: dict[str, dict[str, list[Any]]]) -> dict[str, Any]:
    """The JSON of the recorder/stats document logged at close."""
    text = data["/recorder/stats"]["static:TextDocument:text"][-1][0]
    match = re.search(r"```json\n(.*)\n```", text, re.S)
    assert match, text
    return json.loads(match.group(1))


def without_parts(stats: dict[str, Any]) -> dict[str, Any]:
    """The stats but the files' (the closing document in a file cannot hold its own size)."""
    return {k: v for k, v in stats.items() if k != "parts"}


def verify(path: Path) -> None:
    """rerun loads it all (the recorder writes no footer: rerun's check of one is off) and
    the recorder closed it (its closing document is in it)."""
    done = subprocess.run(
        [str(RERUN), "rrd", "verify", "--check-footers", "false", str(path)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert read(path).complete


# -- a recorder stopped by a signal --------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_stopped_recorder_leaves_a_complete_rrd_with_the_values(
    bridge: FakeBridge, tmp_path: Path, sig: int
) -> None:
    bridge.start()  # the bridge runs before the recorder: it joins late
    out = tmp_path / "run.rrd"
    proc = record(bridge, out, "--followers", str(N))
    proc.wait_started()
    first = bridge.k
    while bridge.k < first + 150:  # 1.5 s of ticks while recording, then stop it mid-run
        time.sleep(0.05)
    code, stats = proc.finish(sig)
    bridge.stop()
    assert code == 0, proc.stderr
    verify(out)
    data = read_rrd(out)

    # late join: consistent data, no bogus gaps, nothing malformed
    assert stats["gaps"] == stats["missed"] == stats["duplicates"] == stats["out_of_order"] == 0
    assert stats["malformed"] == stats["mismatched"] == stats["unknown_key"] == 0
    assert without_parts(final_stats(data)) == without_parts(stats)
    assert [p["name"] for p in stats["parts"]] == ["run.rrd"] and stats["parts"][0]["complete"]
    assert stats["parts"][0]["bytes"] == out.stat().st_size

    for entity, key, column in [
        ("/angles/theta_0", "leader/state", 0),
        ("/angles/theta_3", "motor/3/state", 3),
    ]:
        d = data[entity]
        ticks = [tick_of(ns) for ns in d["bus_time"]]
        assert ticks[0] > 0  # joined late
        assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # every tick, in order
        assert len(ticks) == stats["keys"][key]["logged"] > 100
        for k, ns, v in zip(ticks, d["bus_time"], d["Scalars:scalars"], strict=True):
            assert v == [angles(k)[column]]  # exact float64
            assert ns == int(layout.bus_time_ns(np.array([bus_time(k)]))[0].astype(np.int64))
    u = data["/effort/u_2"]
    assert all(
        v == [1.0 + tick_of(ns)] for ns, v in zip(u["bus_time"], u["Scalars:scalars"], strict=True)
    )

    m = data["/matrix/D"]
    assert len(m["bus_time"]) == stats["keys"]["sync/matrix"]["logged"]
    k = tick_of(m["bus_time"][-1])
    D = np.frombuffer(bytes(m["DepthImage:buffer"][-1][0]), dtype="<f8").reshape(N + 1, N + 1)
    th = angles(k)
    assert D[2, 1] == th[2] - th[1]
    np.testing.assert_array_equal(D, th[:, None] - th[None, :])
    assert m["static:DepthImage:depth_range"] == [[[-0.5, 0.5]]]

    assert data["/sync/E"]["static:SeriesLines:names"][0] == layout.reading_names("stop", N)
    assert all(len(v) == N - 1 for v in data["/sync/E"]["Scalars:scalars"])
    assert all(len(v) == N for v in data["/bus/reference_age"]["Scalars:scalars"])
    assert data["/recorder/counters"]["Scalars:scalars"][-1][0] == 0.0  # gaps


@pytest.mark.slow
def test_gaps_duplicates_and_malformed_payloads_are_counted_and_ignored(
    bridge: FakeBridge, tmp_path: Path
) -> None:
    out = tmp_path / "faults.rrd"
    proc = record(bridge, out, "--followers", str(N))
    proc.wait_started()
    bridge.wait_subscribed()
    for _ in range(60):
        bridge.tick()
    bridge.tick(skip=("motor/1/state",))  # motor/1 misses seq 60: one gap of one sample
    for _ in range(10):
        bridge.tick()
    leader = telemetry.encode(Kind.LEADER, 70, bus_time(70), np.array([9.0, 9.0]))
    bridge.put_raw("leader/state", leader)  # seq 70 again: a duplicate (dropped)
    old = telemetry.encode(Kind.COST, 65, bus_time(65), np.array([9.0, 9.0, 9.0]))
    bridge.put_raw("sync/J", old)  # seq 65 after 70, older: out of order (dropped)
    bridge.put_raw("motor/2/state", b"garbage")  # malformed
    bridge.put_raw("motor/2/state", telemetry.encode(Kind.MOTOR, 71, 0.0, np.ones(4))[:-3])
    bridge.put("sync/matrix", Kind.MATRIX, 71, bus_time(71), np.ones((N, N)))  # wrong shape
    bridge.put("sync/tracking", Kind.MOTOR, 71, bus_time(71), np.ones(N))  # wrong kind
    bridge.put_raw("nobody/knows", telemetry.encode(Kind.COST, 0, 0.0, np.ones(3)))
    valid = telemetry.encode(Kind.MOTOR, 72, bus_time(72), np.ones(5))
    bridge.session.put(f"canflock/{RIG}/motor/2/state", valid)  # zenoh/bytes: rejected unread
    for _ in range(20):
        bridge.tick()
    bridge.put("bus/stats", Kind.BUS, 0, bus_time(91), [0.5, 1, 0, 0, 1, 0, 0, 0, 0])  # restart
    time.sleep(1.0)  # delivery on loopback takes milliseconds; then stop the recorder
    code, stats = proc.finish(signal.SIGINT)
    assert code == 0, proc.stderr
    keys = stats["keys"]
    assert (stats["gaps"], stats["missed"]) == (1, 1)
    assert (keys["motor/1/state"]["gaps"], keys["motor/1/state"]["logged"]) == (1, 90)
    assert (stats["duplicates"], keys["leader/state"]["duplicates"]) == (1, 1)
    assert (stats["out_of_order"], keys["sync/J"]["out_of_order"]) == (1, 1)
    assert (stats["malformed"], keys["motor/2/state"]["malformed"]) == (2, 2)
    assert stats["mismatched"] == 2
    assert (stats["wrong_encoding"], keys["motor/2/state"]["wrong_encoding"]) == (1, 1)
    assert (stats["unknown_key"], stats["restarts"]) == (1, 1)
    assert keys["leader/state"]["logged"] == keys["sync/matrix"]["logged"] == 91

    verify(out)
    data = read_rrd(out)
    assert final_stats(data)["keys"] == keys
    theta0 = data["/angles/theta_0"]["Scalars:scalars"]
    assert len(theta0) == 91 and [9.0] not in theta0  # the duplicate was not logged
    assert [9.0] not in data["/cost/J"]["Scalars:scalars"]
    ticks = [tick_of(ns) for ns in data["/angles/theta_1"]["bus_time"]]
    assert ticks == [k for k in range(91) if k != 60]
    assert len(data["/angles/theta_2"]["bus_time"]) == 91  # malformed ones ignored
    assert len(data["/matrix/D"]["bus_time"]) == 91  # the 4x4 matrix ignored
    counters = data["/recorder/counters"]["Scalars:scalars"][-1]
    assert counters[:2] == [1.0, 1.0]  # gaps, missed


@pytest.mark.slow
def test_record_splits_into_parts_by_bus_time_and_keeps_the_newest(
    bridge: FakeBridge, tmp_path: Path
) -> None:
    """--split-every 1s --keep 2 on the fake bridge's 100 ticks per second of bus time: the
    parts are whole seconds of bus time, the oldest deleted as new ones begin, and the final
    stats name the parts on disk."""
    from canflock.recording import parts

    out = tmp_path / "split.rrd"
    proc = record(bridge, out, "--followers", str(N), "--split-every", "1s", "--keep", "2",
                  "--chunk", "0.5")  # fmt: skip
    proc.wait_started()
    assert "in parts of 1s of bus time (the newest 2 kept)" in proc.stderr
    bridge.wait_subscribed()
    for _ in range(450):  # 4.5 s of bus time: parts 0..4, 0..2 deleted
        bridge.tick()
        if bridge.k % 50 == 0:
            time.sleep(0.15)
    time.sleep(1.0)
    code, stats = proc.finish(signal.SIGTERM)
    assert code == 0, proc.stderr
    files = parts.of_stem(out)
    assert [p.name for p in files] == ["split-0003.rrd", "split-0004.rrd"]
    assert [p["name"] for p in stats["parts"]] == [p.name for p in files]
    assert stats["parts_deleted"] == 3 and all(p["complete"] for p in stats["parts"])
    assert "write_footer" not in proc.stderr  # rerun's warning about the footer: turned off
    for p, info in zip(files, stats["parts"], strict=True):
        verify(p)
        assert info["bytes"] == p.stat().st_size
    t = read(tmp_path).entities["/angles/theta_0"].bus_time_ns
    assert [tick_of(x) for x in t] == list(range(300, 450))  # the kept seconds, every tick


@pytest.mark.slow
def test_followers_and_reading_come_from_the_bridge_config(tmp_path: Path) -> None:
    import tomli_w

    from canflock.rig import scenario_file

    _, raw = scenario_file.load_raw("set-a")
    raw.setdefault("metrics", {})["sync_reading"] = "wrap"
    bridge = FakeBridge(reading="wrap", config_text=tomli_w.dumps(raw))
    try:
        out = tmp_path / "config.rrd"
        proc = record(bridge, out, "--duration", "3")
        proc.wait_started()
        assert "(4 followers, reading wrap)" in proc.stderr
        bridge.wait_subscribed()
        for _ in range(30):
            bridge.tick()
        code, stats = proc.finish()  # --duration ends it
    finally:
        bridge.close()
    assert code == 0, proc.stderr
    assert stats["keys"]["sync/errors"]["logged"] == 30 and stats["mismatched"] == 0
    data = read_rrd(out)
    names = data["/sync/E"]["static:SeriesLines:names"][0]
    assert names == layout.reading_names("wrap", N) and names[-1].startswith("E_4")
    assert all(len(v) == N for v in data["/sync/E"]["Scalars:scalars"])


@pytest.mark.slow
@pytest.mark.viewer
def test_view_streams_to_a_running_viewer(bridge: FakeBridge, tmp_path: Path) -> None:
    from rerun.experimental import ViewerClient

    port = free_port()
    exe = rr_viewer.rerun_binary()
    assert exe is not None
    viewer = subprocess.Popen(
        [exe, "--headless", "--hide-welcome-screen", "--bind", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        deadline = time.monotonic() + 30
        while not rr_viewer.accepts("127.0.0.1", port, 0.2):
            assert time.monotonic() < deadline and viewer.poll() is None
            time.sleep(0.05)
        bridge.start()
        args = ["--rig", RIG, "--connect", loopback(bridge.port), "--followers", str(N)]
        proc = RecorderProcess("view", *args, "--connect-viewer", url, "--duration", "2")
        proc.wait_started()
        code, stats = proc.finish()
        bridge.stop()
        assert code == 0, proc.stderr
        assert stats["logged"] > 0
        state = ViewerClient(url).get_state()
        timelines = {t.name: t for r in state.recordings for t in r.timelines}
        assert timelines["bus_time"].end is not None
        assert tick_of(timelines["bus_time"].end) > 0
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait(10)


# -- the snapshot command ------------------------------------------------------------------------


def write_rrd(path: Path, ticks: int = 200) -> None:
    """An .rrd of the fake bridge's values, recorded in-process (no zenoh)."""
    r = rec_mod.Recorder(RIG, N, layout.reading_names("stop", N), None, path, None)
    prefix = f"canflock/{RIG}/"
    for k in range(ticks):
        th = angles(k) * 50.0
        t = bus_time(k)
        r.ingest(prefix + "leader/state", telemetry.encode(Kind.LEADER, k, t, np.array([th[0], 0])))
        D = th[:, None] - th[None, :]
        r.ingest(prefix + "sync/matrix", telemetry.encode(Kind.MATRIX, k, t, D))
        for i in range(1, N + 1):
            state = np.array([th[i], 0.0, np.sin(k / 30 + i), 0.0])
            r.ingest(prefix + telemetry.motor_key(i), telemetry.encode(Kind.MOTOR, k, t, state))
        if k % 50 == 0:
            r.flush()
    r.close()


@pytest.mark.slow
def test_snapshot_writes_a_png(tmp_path: Path) -> None:
    """With a Vulkan adapter the headless viewer makes it, without one matplotlib: either way
    a PNG of the asked size, and the command says which renderer made it."""
    rrd, png = tmp_path / "in.rrd", tmp_path / "out.png"
    write_rrd(rrd)
    done = subprocess.run(
        [sys.executable, "-m", "canflock.cli.snapshot", str(rrd), str(png),
         "--window-size", "800x600"],
        capture_output=True, text=True, check=False, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"{png} (" in done.stderr and (
        "rerun headless viewer" in done.stderr or "matplotlib" in done.stderr
    )
    head = png.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", head[16:24]) == (800, 600)
    assert not list(tmp_path.glob(".*partial*"))


def test_snapshot_usage_errors(tmp_path: Path) -> None:
    from canflock.cli import snapshot

    assert snapshot.main([str(tmp_path / "missing.rrd"), str(tmp_path / "x.png")]) == 2
    rrd = tmp_path / "a.rrd"
    rrd.write_bytes(b"")
    assert snapshot.main([str(rrd), str(tmp_path / "x.png"), "--window-size", "big"]) == 2
    assert snapshot.main([str(rrd), str(tmp_path / "no" / "x.png")]) == 2


# -- setup errors: one line, exit 2 --------------------------------------------------------------


def test_unreachable_zenoh_exits_2_with_one_line(tmp_path: Path) -> None:
    port = free_port()  # nobody listens there
    done = subprocess.run(
        [sys.executable, "-m", "canflock.cli.record", "--rig", RIG, "--followers",
         "4", "--connect", loopback(port), "--connect-timeout", "1", "--out",
         str(tmp_path / "x.rrd")],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach zenoh" in lines[0], done.stderr
    assert not (tmp_path / "x.rrd").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "/nonexistent-dir/x.rrd", "--followers", "4"], "no folder"),
        (["--out", "{tmp}", "--followers", "4"], "it is a folder"),
        (["--out", "{tmp}/x.rrd", "--followers", "0"], "--followers"),
        (["--out", "{tmp}/x.rrd", "--followers", "4", "--flush", "0"], "--flush"),
        (["--out", "{tmp}/x.rrd", "{tmp}/none.toml"], "no such file"),
        (["--out", "{tmp}/x.rrd", "set-a", "--followers", "3"], "disagrees"),
        (["--out", "{tmp}/x.rrd", "--followers", "4", "--rig", "a/b"], "invalid rig"),
        (["--out", "{tmp}/x.rrd", "--followers", "4", "--split-every", "1 hour"], "--split-every"),
        (["--out", "{tmp}/x.rrd", "--followers", "4", "--keep", "3"], "only with --split-every"),
        (
            ["--out", "{tmp}/x.rrd", "--followers", "4", "--split-every", "1h", "--keep", "0"],
            "--keep: at least 1",
        ),
        (["--out", "{tmp}/x.rrd", "--followers", "4", "--chunk", "-1"], "--chunk"),
        (
            ["--out", "/nonexistent-dir/x.rrd", "--followers", "4", "--split-every", "1h"],
            "no folder",
        ),
    ],
)
def test_setup_errors_exit_2_before_zenoh(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    from canflock.cli import record

    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    # an unreachable router: exit 2 must come from the check, not from waiting on zenoh
    assert (
        record.main([*argv, "--connect", loopback(free_port()), "--connect-timeout", "0.01"]) == 2
    )
    err = capsys.readouterr().err
    assert message in err and "cannot reach zenoh" not in err, err


def test_view_rejects_a_bad_viewer_url(capsys: pytest.CaptureFixture[str]) -> None:
    from canflock.cli import view

    argv = ["--followers", "4", "--connect-viewer", "http://127.0.0.1:9876", "--connect-timeout",
            "0.01", "--connect", loopback(free_port())]  # fmt: skip
    assert view.main(argv) == 2
    assert "expected rerun+http://" in capsys.readouterr().err


def test_view_without_a_display_says_so(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from canflock.cli import view

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    argv = ["--followers", "4", "--connect-timeout", "0.01", "--connect", loopback(free_port())]
    assert view.main(argv) == 2
    assert "no display" in capsys.readouterr().err


# -- the recorder's bookkeeping, in-process ------------------------------------------------------


def test_sequence_accounting() -> None:
    ks = rec_mod.KeyStats()
    assert ks.sequence(7, 1.0)  # a late joiner's first sample: no gap
    assert ks.sequence(8, 1.1) and ks.sequence(11, 1.2)
    assert (ks.gaps, ks.missed) == (1, 2)
    assert not ks.sequence(11, 1.2) and ks.duplicates == 1
    assert not ks.sequence(9, 1.0) and ks.out_of_order == 1
    assert ks.sequence(12, 1.3) and ks.gaps == 1  # the drops did not move the baseline
    assert ks.sequence(0, 5.0) and ks.restarts == 1  # the publisher restarted
    wrap = rec_mod.KeyStats()
    assert wrap.sequence(0xFFFFFFFF, 1.0) and wrap.sequence(0, 1.1) and wrap.gaps == 0


def test_ingest_rejects_without_logging(tmp_path: Path) -> None:
    r = rec_mod.Recorder(RIG, N, layout.reading_names("stop", N), None, tmp_path / "a.rrd", None)
    p = f"canflock/{RIG}/"
    good = telemetry.encode(Kind.LEADER, 0, T0, np.array([1.0, 2.0]))
    assert r.ingest(p + "leader/state", good)
    assert not r.ingest(p + "leader/state", good)  # duplicate
    assert not r.ingest(p + "motor/9/state", good)  # no follower 9
    assert not r.ingest("canflock/other/leader/state", good)  # another rig
    nan = telemetry.encode(Kind.LEADER, 1, float("nan"), np.array([1.0, 2.0]))
    assert not r.ingest(p + "leader/state", nan)
    again = telemetry.encode(Kind.LEADER, 1, T0 + 0.01, np.array([1.0, 2.0]))
    assert not r.ingest(p + "leader/state", again, encoding="zenoh/bytes")
    s = r.close()
    assert (s["logged"], s["duplicates"], s["unknown_key"], s["malformed"]) == (1, 1, 2, 1)
    assert s["wrong_encoding"] == 1
    # a sample that arrives while the file is being finished is not taken (nor counted): the
    # counters and the file agree
    late = telemetry.encode(Kind.LEADER, 2, T0 + 0.01, np.array([1.0, 2.0]))
    assert not r.ingest(p + "leader/state", late)
    assert r.stats() == s and r.close() == s
    assert len(read_rrd(tmp_path / "a.rrd")["/angles/theta_0"]["bus_time"]) == s["logged"]
    assert read_rrd(tmp_path / "a.rrd")["/angles/theta_0"]["Scalars:scalars"] == [[1.0]]


def test_reading_names_match_the_metrics() -> None:
    theta = np.arange(N + 1, dtype=float)[:, None]
    for reading in ("stop", "wrap", "lead", "track"):
        names = layout.reading_names(reading, N)
        assert len(names) == sync_errors(theta, reading).shape[0]  # type: ignore[arg-type]
    assert layout.reading_names("lead", N)[-1] == "E_4 = theta_4 - theta_0"
    with pytest.raises(ValueError, match="unknown sync reading"):
        layout.reading_names("nope", N)


def test_bus_time_to_nanoseconds_is_exact() -> None:
    t = np.array([T0, T0 + 0.5, 1.25])
    ns = layout.bus_time_ns(t).astype(np.int64)
    assert ns.tolist() == [1_800_000_000_000_000_000, 1_800_000_000_500_000_000, 1_250_000_000]
