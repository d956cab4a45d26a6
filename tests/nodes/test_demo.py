"""`canflock demo` with real processes on the simulated bus: the rig as users run it.

Assertions are on data (the run folder), never on timing.
"""

from __future__ import annotations

import json
import math
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from canflock.control.topology import star
from canflock.nodes.buslog import bus_log_files, read_frames
from canflock.nodes.samples import read_samples
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.recording.parts import find as find_parts
from canflock.recording.read import read_rrd
from canflock.rig import scenario_file as sf
from tests.nodes.sockets import LOOPBACK, _tree, open_sockets
from tests.waiting import wait_for

CLI = [sys.executable, "-m", "canflock.cli"]


def start_demo(out: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*CLI, "demo", *args, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env or os.environ.copy(),
    )


def wait_started(out: Path, proc: subprocess.Popen[str], timeout: float = 120.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout
    while not (out / "started").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the demo did not start"
        time.sleep(0.05)
    return json.loads((out / "pids.json").read_text())


def finish(proc: subprocess.Popen[str], timeout: float = 120.0) -> tuple[int, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out + err


#: the rig of these tests: the demo's set-a at 250 Hz (a fifth of the CPU: two rigs and a CPU
#: hog beside them still leave each node most of its periods) and a 0.5 s extrapolation
#: (a host stall of a few hundred ms is no reference timeout), so what they check is the
#: rig's behaviour, not the host's real time; timing figures are benchmarks (bench/)
RIG = ("--set", "rates.control_hz=250", "--set", "network.extrapolate_s=0.5")
CONVERGED_RAD = 0.02  # median |e_i| over the last second of a converged follower


def tracking_errors(out: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per follower: (t, e_i = theta_0 - theta_i) at its samples, against the reference the
    leader sent (interpolated; both on the start command's time origin)."""
    leader = read_samples(out / "nodes", "leader")
    assert leader is not None
    errors = {}
    for js in sorted((out / "nodes").glob("motor-*.json")):
        m = read_samples(out / "nodes", js.stem)
        assert m is not None, js.stem
        t = m["sample_t"]
        errors[js.stem] = (
            t,
            np.interp(t, leader["ref_t"], leader["ref_theta"]) - m["sample_theta"],
        )
    return errors


def converged(out: Path) -> dict[str, float]:
    """Per follower: the median |e_i| over the last second of the run (rad)."""
    return {
        name: float(np.median(np.abs(e[t >= t[-1] - 1.0])))
        for name, (t, e) in tracking_errors(out).items()
    }


#: the tests of the one normal run: on one worker, so that the run is made once
NORMAL_RUN = pytest.mark.xdist_group("demo-normal-run")


@dataclass
class NormalRun:
    """The one run of the rig as users run it, and what was seen while it ran."""

    out: Path
    code: int
    text: str
    run_dir: Path  # the simulated bus's run directory
    listening: list[tuple[str, str]]  # (protocol, address) of the rig's network sockets
    unix: list[str]  # the rig's listening Unix sockets
    unix_dirs: dict[str, tuple[int, int]]  # their directories: (owner, mode), while it ran


@pytest.fixture(scope="module")
def normal_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[NormalRun]:
    """Experiment 2 with set A (reading b1), 4 followers, with the bridge and the recorder:
    started to run forever (samples in parts of 500 rows: 2 s at 250 Hz), its sockets read
    from /proc while it runs, and stopped after a few seconds by SIGTERM, as a service
    manager stops it (SIGINT, Ctrl-C, is the other tests')."""
    out = tmp_path_factory.mktemp("demo")
    run_dir = tmp_path_factory.mktemp("sockets")
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(run_dir)}
    proc = start_demo(out, "set-a", "--duration", "forever", "--part-rows", "500", *RIG, env=env)
    try:
        pids = wait_started(out, proc)
        listening, unix = open_sockets(
            _tree(proc.pid) | {v for v in pids.values() if isinstance(v, int)}
        )
        dirs = {str(Path(u).parent) for u in unix if not u.startswith("@")}
        unix_dirs = {d: (os.stat(d).st_uid, stat.S_IMODE(os.stat(d).st_mode)) for d in dirs}
        time.sleep(4.0)  # the run: any length does; it converges within a second
    finally:
        proc.send_signal(signal.SIGTERM)
    code, text = finish(proc)
    yield NormalRun(out, code, text, run_dir, listening, unix, unix_dirs)


@NORMAL_RUN
def test_followers_converge_and_nobody_dies(normal_run: NormalRun) -> None:
    out, code, text = normal_run.out, normal_run.code, normal_run.text
    assert code == 0, text
    s = json.loads((out / "summary.json").read_text())
    assert s["dead"] == {} and s["missed_start"] == []
    errors = converged(out)
    assert sorted(errors) == ["motor-1", "motor-2", "motor-3", "motor-4"]
    assert all(e < CONVERGED_RAD for e in errors.values()), errors
    for name in errors:  # every follower ran on references to the end
        assert s["nodes"][name]["final_status"] in ("RUNNING", "EXTRAPOLATING")
        assert s["nodes"][name]["safe_stops"] == 0
    m = s["metrics"]  # J against the lockstep simulator: stated, its ratio is bench_rig's
    assert m["demo"]["J"] > 0 and m["lockstep"]["J"] > 0 and m["J_ratio"] > 0
    assert "J (stop" in text and "per node" in text


@NORMAL_RUN
def test_run_folder_has_the_bus_log_node_files_and_per_frame_latency(
    normal_run: NormalRun,
) -> None:
    out = normal_run.out
    # compressed by default; an endless run rotates it hourly: its first segment
    assert [p.name for p in bus_log_files(out)] == ["bus-0000.log.gz"]
    frames = list(read_frames(out))
    s = json.loads((out / "summary.json").read_text())
    refs = [f for f in frames if f.arbitration_id == ids.REFERENCE_ID]
    assert len(refs) == s["nodes"]["leader"]["frames_sent"] > 0  # the log has every one
    assert {f.arbitration_id for f in frames} >= {0x1C0, 0x281, 0x284, 0x384, 0x740, 0x000}
    # CiA 301: every node's first heartbeat is its boot-up, one byte 0x00; then one-byte states
    beats = [f for f in frames if 0x701 <= f.arbitration_id <= 0x77F]
    first: dict[int, bytes] = {}
    for f in beats:
        first.setdefault(f.arbitration_id, bytes(f.data))
    assert first and set(first.values()) == {b"\x00"}
    assert {len(f.data) for f in beats} == {1} and {f.data[0] for f in beats} <= {0, 4, 5, 127}
    assert len(frames) == s["bus"]["frames"] - s["bus"]["lost_frames"]
    for name in ("leader", "motor-1", "motor-4"):
        assert (out / "nodes" / f"{name}.json").exists()
        assert (out / "nodes" / name / "part-000000.npz").exists()
        assert not (out / "nodes" / f"{name}.npz").exists()  # streamed in parts instead
    rx = read_samples(out / "nodes", "motor-1")["rx_counter"]  # type: ignore[index]
    lat = s["latency_s"]["motor-1"]["reference"]
    assert lat["n"] == rx.size > 0  # one per received reference frame, each joined by counter
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert 0 < s["bus"]["load"] < 1


ANGLE_QUANTUM = 1e-7  # rad: angle_rad of the Reference and State frames (protocol/canflock.dbc)


def _bus_angles(run: Path, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per node (0 the leader's reference, 1..n the followers): (times, angles) from the
    run's bus log."""
    db = codec()
    found: list[tuple[list[float], list[float]]] = [([], []) for _ in range(n + 1)]
    for f in read_frames(run):
        kind, node = ids.classify(f.arbitration_id)
        if kind == ids.FrameKind.REFERENCE:
            node = 0
        elif kind != ids.FrameKind.STATE or node is None or node > n:
            continue
        t, a = found[node]
        t.append(f.timestamp)
        a.append(db.by_id(f.arbitration_id).decode(f.data).angle_rad)
    return [(np.array(t), np.array(a)) for t, a in found]


@NORMAL_RUN
def test_the_recording_holds_the_bus_matrix_and_the_topology_error(
    normal_run: NormalRun,
) -> None:
    """demo.rrd (bridge -> zenoh -> recorder, three processes) against bus.log (the broker).

    D_ij = theta_i - theta_j (eq. 4) of the angles the bridge held, and every one of those is
    the angle of one of motor i's State frames (the Reference for i = 0) of the last bus
    periods before the tick, within the frame quantization; E = (A o D) 1 for the scenario's
    star topology (eq. 5-6).
    """
    out, code, text = normal_run.out, normal_run.code, normal_run.text
    assert code == 0, text
    rig = sf.load_rig(str(out / "scenario.toml"))
    n = rig.scenario.n
    (rrd,) = find_parts(out / "demo.rrd")  # an endless run: hourly parts, one so far
    assert rrd.name == "demo-0000.rrd"
    data = read_rrd(rrd)
    m = data["/matrix/D"]
    ticks = np.array(m["bus_time"]) * 1e-9
    D = np.array([np.frombuffer(bytes(b[0]), dtype="<f8").reshape(n + 1, n + 1)
                  for b in m["DepthImage:buffer"]])  # fmt: skip
    assert len(ticks) > 100  # 4 s at 100 Hz, the recorder joined before the start
    # the angles the bridge held at each tick, as recorded (same bus_time as D)
    theta = np.empty((len(ticks), n + 1))
    for i in range(n + 1):
        a = data[f"/angles/theta_{i}"]
        at = {t: v[0] for t, v in zip(a["bus_time"], a["Scalars:scalars"], strict=True)}
        theta[:, i] = [at.get(t, math.nan) for t in m["bus_time"]]
    assert np.isfinite(theta).all()
    np.testing.assert_allclose(D, theta[:, :, None] - theta[:, None, :], atol=1e-12)  # eq. 4
    # ... and each is the angle of one of the last frames of that node on the bus
    bus = _bus_angles(out, n)
    start = max(t[0] for t, _ in bus)
    checked = 0
    for k in np.flatnonzero(ticks > start + 0.05):
        for i, (t, a) in enumerate(bus):
            # frames up to the tick (+ 2 ms: the log stamps the end of a frame on the wire,
            # the bridge its own clock): the last 20 of them, or all of the last 0.5 s if
            # more (a host stall delays the bridge's reading)
            j = np.searchsorted(t, ticks[k] + 2e-3)
            recent = a[max(0, min(j - 20, np.searchsorted(t, ticks[k] - 0.5))) : j]
            assert np.abs(recent - theta[k, i]).min() <= ANGLE_QUANTUM, (k, i)
            checked += 1
    assert checked > 100 * (n + 1)
    # E = (A o D) 1 with the scenario's adjacency, from the recorded D (eq. 5-6)
    g = data["/graph/E"]
    assert g["bus_time"] == m["bus_time"]
    E = np.array(g["Scalars:scalars"])
    A = rig.scenario.adjacency
    np.testing.assert_allclose(E, (A[None, :, :] * D).sum(axis=2), atol=1e-12)
    assert (star(n) == A).all()


def last_emcy_reasons(run: Path) -> dict[int, int]:
    """Per node: the reason of its last EMCY in the run's bus log so far (whole lines only)."""
    last: dict[int, int] = {}
    if bus_log_files(run):
        for f in read_frames(run):
            kind, node = ids.classify(f.arbitration_id)
            if kind == ids.FrameKind.EMCY and node is not None and len(f.data) >= 4:
                last[node] = f.data[3]
    return last


def test_stopping_the_leader_brings_every_follower_to_a_safe_stop(tmp_path: Path) -> None:
    # the run ends (SIGINT) once both followers' last EMCY is the reference timeout of their
    # safe stop, as the bus log shows: no reference comes after that. 60 s is a hang guard
    proc = start_demo(tmp_path, "set-a", "--duration", "60", "--no-zenoh", "--followers", "2", *RIG)
    pids = wait_started(tmp_path, proc)
    time.sleep(1.0)
    os.kill(pids["leader"], signal.SIGTERM)
    timeout = int(ids.EmcyReason.REFERENCE_TIMEOUT)

    def safe_stopped() -> bool:
        reasons = last_emcy_reasons(tmp_path)
        return all(reasons.get(i) == timeout for i in (1, 2))

    try:
        # the log is read whole each time: a few times a second
        wait_for(lambda: proc.poll() is not None or safe_stopped(), what="safe stops", every=0.2)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    code, text = finish(proc)
    assert code != 0 and "leader died" in text
    s = json.loads((tmp_path / "summary.json").read_text())
    for i in range(1, 3):
        st = s["nodes"][f"motor-{i}"]
        assert st["final_status"] == "SAFE_STOP"
        assert st["safe_stops"] >= 1  # more if an overloaded host delayed references before
    reasons = {(e["node"], e["reason"]) for e in s["emcy"]}
    assert {(i, 1) for i in range(1, 3)} <= reasons  # EMCY reference timeout from each


#: the tests of the one hostile run: on one worker, so that the run is made once
HOSTILE_RUN = pytest.mark.xdist_group("demo-hostile-run")


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, int, str]]:
    """The CAN rig alone (no zenoh services), 3 followers: a rogue node replays captured
    reference frames and sends CRC-corrupted copies, then follower 2 is killed (-9)."""
    out = tmp_path_factory.mktemp("hostile")
    proc = start_demo(out, "set-a", "--duration", "3", "--no-zenoh", "--followers", "3", *RIG)
    try:
        pids = wait_started(out, proc)
        _inject(str(pids["bus"]).split(":", 1)[1], frames=20)
        os.kill(pids["motor-2"], signal.SIGKILL)
    except BaseException:
        proc.kill()
        raise
    code, text = finish(proc)
    yield out, code, text


def _inject(channel: str, frames: int) -> None:
    """For each of ``frames`` references: a CRC-corrupted copy and two replays."""
    bus = can.Bus(
        interface="simbus",
        channel=channel,
        name="rogue",
        can_filters=[{"can_id": ids.REFERENCE_ID, "can_mask": 0x7FF}],
    )
    try:
        for _ in range(frames):
            msg = bus.recv(60.0)
            assert msg is not None
            data = bytes(msg.data)
            for payload in (bytes([data[0] ^ 0x5A]) + data[1:], data, data):
                bus.send(
                    can.Message(arbitration_id=ids.REFERENCE_ID, data=payload, is_extended_id=False)
                )
            time.sleep(0.02)
    finally:
        bus.shutdown()


@HOSTILE_RUN
def test_a_killed_follower_is_reported_and_the_others_go_on(
    hostile_run: tuple[Path, int, str],
) -> None:
    out, code, text = hostile_run
    assert code != 0
    assert "motor-2 died" in text
    s = json.loads((out / "summary.json").read_text())
    assert set(s["dead"]) == {"motor-2"}
    for name in ("motor-1", "motor-3"):
        st = s["nodes"][name]
        assert st is not None and st["final_status"] in ("RUNNING", "EXTRAPOLATING")
        assert st["safe_stops"] == 0


@HOSTILE_RUN
def test_injected_bad_crc_and_replayed_frames_are_rejected(
    hostile_run: tuple[Path, int, str],
) -> None:
    out, _, _ = hostile_run
    s = json.loads((out / "summary.json").read_text())
    for i in (1, 3):
        rejected = s["nodes"][f"motor-{i}"]["frames"]["rejected"]
        assert rejected.get("bad_crc", 0) >= 20
        assert rejected.get("repeated", 0) + rejected.get("skipped", 0) >= 20
        assert s["nodes"][f"motor-{i}"]["final_status"] in ("RUNNING", "EXTRAPOLATING")
        u = read_samples(out / "nodes", f"motor-{i}")["sample_u"]  # type: ignore[index]
        assert u.size and np.isfinite(u).all()


@NORMAL_RUN
def test_sigterm_stops_an_endless_run_cleanly_with_a_summary(normal_run: NormalRun) -> None:
    out, code, text = normal_run.out, normal_run.code, normal_run.text
    assert code == 0, text
    assert "until Ctrl-C or SIGTERM" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["dead"] == {} and math.isfinite(s["duration_s"])
    assert all(s["nodes"][f"motor-{i}"] is not None for i in range(1, 5))
    for name in ("leader", *(f"motor-{i}" for i in range(1, 5))):
        st = s["nodes"][name]["samples"]
        assert st["parts"] >= 2 and st["failed"] == st["dropped"] == 0, (name, st)
        assert len(list((out / "nodes" / name).glob("part-*.npz"))) == st["parts"]
    # the summary joined every received reference across the parts, as one run
    rx = read_samples(out / "nodes", "motor-2")
    assert rx is not None and s["latency_s"]["motor-2"]["reference"]["n"] == rx["rx_counter"].size
    assert (out / "bus-0000.log.gz").stat().st_size > 0
    assert (out / "demo-0000.rrd").stat().st_size > 0 and (out / "demo.png").exists()


@NORMAL_RUN
def test_a_running_rig_listens_on_loopback_and_private_unix_sockets_only(
    normal_run: NormalRun,
) -> None:
    """Nothing listens beyond loopback: the sockets of the running rig (zenoh router, broker,
    bridge, recorder, leader and motors), read from /proc while it ran. Its Unix sockets are
    the broker's, in the rig's run directory, and the fork server's, in a directory of its
    own; both directories are the owner's alone."""
    assert normal_run.listening, "the zenoh router should listen (on loopback)"
    assert all(addr in LOOPBACK for _, addr in normal_run.listening), normal_run.listening
    assert normal_run.unix, "the bus broker should listen on its Unix socket"
    files = [Path(p) for p in normal_run.unix if not p.startswith("@")]  # no abstract ones
    assert len(files) == len(normal_run.unix), normal_run.unix
    assert any(p.is_relative_to(normal_run.run_dir) for p in files), files  # the broker's
    for path in files:
        assert path.is_relative_to(normal_run.run_dir) or path.parent.name.startswith("pymp-")
        owner, mode = normal_run.unix_dirs[str(path.parent)]
        assert owner == os.getuid() and mode & 0o077 == 0, (path, oct(mode))


def test_a_wrong_scenario_starts_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "set-a"\n[network]\nreference_hz = -1.0\n')
    done = subprocess.run(
        [*CLI, "demo", str(bad), "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert "network.reference_hz" in done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("view", "why"),
    [
        (["--view", "http://127.0.0.1:1/x"], "expected rerun+http://HOST:PORT/proxy"),
        (["--view", "rerun+http://127.0.0.1:1/proxy"], "no rerun viewer is listening"),
        (["--view", "rerun+http://127.0.0.1:1/proxy", "--no-zenoh"], "drop --no-zenoh"),
    ],
)
def test_a_view_that_cannot_work_starts_nothing(tmp_path: Path, view: list[str], why: str) -> None:
    done = subprocess.run(
        [*CLI, "demo", "--out", str(tmp_path / "run"), *view],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert why in done.stderr
    assert "--view" in done.stderr
    assert not (tmp_path / "run").exists()


def test_a_gateway_hop_puts_the_followers_on_a_segment_of_their_own(tmp_path: Path) -> None:
    """network.gateway_hop: the followers on a second simulated segment joined to the leader's
    by two gateways over zenoh; every reference they use crossed the hop."""
    proc = start_demo(
        tmp_path, "set-a", "--duration", "3", "--followers", "1", "--set", "network.gateway_hop=true",
        "--no-screenshot", *RIG,
    )  # fmt: skip
    code, text = finish(proc)
    assert code == 0, text
    s = json.loads((tmp_path / "summary.json").read_text())
    assert not s["dead"] and not s["missed_start"]
    on_b = {f.arbitration_id for f in read_frames(tmp_path, "bus-b")}
    assert ids.REFERENCE_ID in on_b  # the leader's frames reached segment b
    on_a = {f.arbitration_id for f in read_frames(tmp_path)}
    assert ids.state_id(1) in on_a  # and the follower's states came back
    for seg in ("a", "b"):
        g = json.loads((tmp_path / "nodes" / f"gateway-{seg}.json").read_text())
        assert g["bus_send_failed"] == 0 and g["payload_errors"] == 0, g
    node = s["nodes"]["motor-1"]
    assert node["final_status"] in ("RUNNING", "EXTRAPOLATING")
    # nothing bad arrived; a loaded host may make a reference too old to use (counted)
    rejected = node["frames"]["rejected"]
    assert node["frames"]["accepted"] > 100 and set(rejected) <= {"stale", "skipped"}, rejected
    assert (tmp_path / "demo.rrd").stat().st_size > 0
    assert not (tmp_path / "demo.png").exists()  # --no-screenshot


def test_a_gateway_hop_needs_zenoh_and_the_simulated_bus(tmp_path: Path) -> None:
    done = subprocess.run(
        [*CLI, "demo", "--no-zenoh", "--set", "network.gateway_hop=true", "--out", str(tmp_path / "r")],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 2 and "network.gateway_hop" in done.stderr
    assert not (tmp_path / "r").exists()
