"""The fault campaign: its parts on data (bus log on a failing disk, atomic files, the heartbeat
consumer on a stepped clock, the data-lost account), and ``canflock faults`` on the real rig
for a few faults (the whole campaign runs in CI: ``.ci/run``)."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import can
import numpy as np
import pytest

from canflock.nodes import buslog, runfolder
from canflock.nodes.buslog import BusLog
from canflock.nodes.runfolder import save_outputs
from canflock.nodes.supervisor import EmcyLog
from canflock.studies.faults.campaign import LOSS_PERIODS, Fault, Step, Watch, campaign, select
from canflock.studies.faults.check import Follower, read_bus_log, reference_gaps

CLI = [sys.executable, "-m", "canflock.cli"]


def frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + i % 7, data=bytes([i % 256] * 8), timestamp=i * 1e-3)


# -- the bus log ------------------------------------------------------------------------------


def test_bus_log_flushes_whole_lines_on_its_clock(tmp_path: Path) -> None:
    t = [0.0]
    log = BusLog(tmp_path / "bus.log", "simbus", flush_s=0.2, clock=lambda: t[0])
    for i in range(100):
        t[0] = i * 0.01
        log.on_message_received(frame(i))
        on_disk = (tmp_path / "bus.log").read_bytes()
        assert on_disk == b"" or on_disk.endswith(b"\n")  # a kill -9 never leaves half a line
    assert 0 < (tmp_path / "bus.log").read_bytes().count(b"\n") < 100
    log.stop()
    assert read_bus_log(tmp_path / "bus.log") == (100, None)
    size = (tmp_path / "bus.log").stat().st_size
    assert log.stats() == {
        "frames": 100,
        "not_logged": 0,
        "error": None,
        "segments": [{"name": "bus.log", "frames": 100, "bytes": size}],
    }


def test_bus_log_on_a_full_disk_keeps_whole_lines_and_counts_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    t = [0.0]
    log = BusLog(tmp_path / "bus.log", "simbus", flush_s=0.05, clock=lambda: t[0])
    for i in range(40):  # flushed every 5 frames
        t[0] = i * 0.01
        log.on_message_received(frame(i))

    def full(fd: int, data: bytes) -> None:
        os.write(fd, data[:10])  # half a line reaches the disk
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(buslog, "_write_all", full)
    for i in range(40, 100):
        t[0] = i * 0.01
        log.on_message_received(frame(i))  # never raises
    monkeypatch.undo()
    log.stop()
    n, problem = read_bus_log(tmp_path / "bus.log")
    assert problem is None  # truncated back to the last whole line
    st = log.stats()
    assert st["frames"] == n and st["frames"] + st["not_logged"] == 100
    assert st["error"] == "No space left on device"
    err = capsys.readouterr().err
    assert err.count("bus log") == 1 and "No space left on device" in err and "runs on" in err


def test_atomic_writes_leave_the_old_file_or_none(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "summary.json"
    runfolder.write_text(target, '{"old": 1}')

    def no_space(_fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OSError):
        runfolder.write_text(target, '{"new": 2}')
    with pytest.raises(OSError):
        runfolder.save_npz(tmp_path / "samples.npz", {"x": np.arange(3.0)})
    assert json.loads(target.read_text()) == {"old": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temporaries


def test_a_node_that_cannot_write_its_outputs_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "file").write_text("")
    assert not save_outputs(tmp_path / "file" / "nodes", "motor-1", {"a": 1}, {})
    err = capsys.readouterr().err
    assert err.startswith("motor-1: cannot write its statistics and samples") and err[-1] == "\n"
    assert save_outputs(tmp_path / "nodes", "motor-1", {"a": 1}, {"x": np.ones(2)})
    assert json.loads((tmp_path / "nodes" / "motor-1.json").read_text()) == {"a": 1}


# -- the watch on a stepped clock -----------------------------------------------------------------


class FakeCtx:
    """What the watch reads of a running rig, on a clock the test moves."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.rig = SimpleNamespace(network=SimpleNamespace(heartbeat_ms=100.0))
        self.children = [SimpleNamespace(name="leader", node_id=0)]
        self.sup = SimpleNamespace(
            seen={}, emergencies=EmcyLog(), bus_errors=0, bus=SimpleNamespace(tec=0, rec=0)
        )  # the bus has ErrorCounters (and BrokerControl once a test gives it control())
        self.services = SimpleNamespace(zenoh=None)
        self.run = Path("/nonexistent")

    def now(self) -> float:
        return self.t


def test_the_heartbeat_consumer_declares_loss_after_its_periods_and_sees_the_return() -> None:
    fault = Fault(
        "f", "f", (Step(1.0, "none"), Step(2.0, "none")), (), "all_recover", duration_s=3.0
    )
    w, ctx = Watch(fault), FakeCtx()
    w.started(ctx)  # type: ignore[arg-type]
    t0 = ctx.t
    for k in range(300):  # 3 s at the demo's 20 ms passes; the leader beats every 100 ms
        ctx.t = t0 + k * 0.02
        beating = not 1.0 <= ctx.t - t0 < 2.0
        if beating and k % 5 == 0:
            ctx.sup.seen[0] = (ctx.t, 5, 0)
        if k == 120:
            ctx.sup.bus_errors = 1
            ctx.sup.bus.rec = 8
        if k == 140:
            ctx.sup.emergencies.append({"node": 1, "time": ctx.t, "reason": 1})
        w.tick(ctx)  # type: ignore[arg-type]
    ev = {k: round(t - t0, 3) for t, k in w.obs.events}
    assert w.obs.injected_at == pytest.approx(t0 + 1.0) and w.obs.restored_at == pytest.approx(
        t0 + 2.0
    )
    # last beat at 0.9 s (before the silence from 1.0 s): lost once older than 3 periods
    assert ev["heartbeat lost:leader"] == pytest.approx(0.9 + LOSS_PERIODS * 0.1, abs=0.021)
    assert ev["heartbeat back:leader"] == pytest.approx(2.0)  # the heartbeat's own time
    assert ev["bus lost"] == ev["bus errors"] == pytest.approx(2.4)
    assert ev["EMCY safe stop:motor-1"] == pytest.approx(2.8)
    assert len(w.obs.events) == 5  # each once


def test_a_fault_that_ends_on_its_own_ends_at_its_time_even_when_the_watch_is_late() -> None:
    # a bus-off that the broker lifts 0.8 s after the request; the leader beats again from
    # 1.85 s, every 0.1 s; the watch's loop stalls from 1.78 s to 1.96 s (a loaded host), and
    # its first pass after the stall sees the newest beat, 1.95 s
    steps = (Step(1.0, "bus_off", "leader", 0.8), Step(1.8, "none"))
    fault = Fault("f", "f", steps, (), "all_recover", duration_s=3.0)
    w, ctx = Watch(fault), FakeCtx()
    ctx.sup.bus.control = lambda request: {"op": request["op"], "ok": True, "bus": {}}
    w.started(ctx)  # type: ignore[arg-type]
    t0 = ctx.t
    for k in range(150):
        t = round(k * 0.02, 6)
        if t < 1.0 or t >= 1.85:
            ctx.sup.seen[0] = (t0 + t - t % 0.1 + (0.05 if t >= 1.85 else 0.0), 5, 0)
        if 1.78 < t < 1.95:
            continue  # the loop is late: no pass
        ctx.t = t0 + t
        w.tick(ctx)  # type: ignore[arg-type]
    assert w.obs.injected_at == pytest.approx(t0 + 1.0)
    assert w.obs.restored_at == pytest.approx(t0 + 1.8)  # not 1.96, when the loop got there
    back = w.obs.first("heartbeat back:leader", w.obs.restored_at)
    assert back is not None and back - t0 == pytest.approx(1.95)


def test_the_bus_monitor_sees_error_frames_and_node_states_once_each() -> None:
    steps = (Step(0.5, "bus_faults", arg={"error_rate": 0.3}),)
    fault = Fault("f", "f", steps, (), "all_recover", duration_s=2.0)
    w, ctx = Watch(fault), FakeCtx()
    script = [(0, "error_active")] * 3 + [(5, "error_active"), (9, "error_passive")]
    script += [(20, "bus_off"), (20, "bus_off"), (21, "error_active")]
    requests: list[dict[str, Any]] = []

    def control(request: dict[str, Any]) -> dict[str, Any]:
        requests.append(request)
        if request["op"] == "faults":
            return {"op": "faults", "ok": True}
        errors, state = script[min(len(script) - 1, sum(r["op"] == "stats" for r in requests) - 1)]
        return {"bus": {"error_frames": errors, "nodes": {"2:leader": {"state": state}}}}

    ctx.sup.bus.control = control
    w.started(ctx)  # type: ignore[arg-type]
    t0 = ctx.t
    for k in range(60):
        ctx.t = t0 + k * 0.02
        w.tick(ctx)  # type: ignore[arg-type]
    assert {"op": "faults", "faults": {"error_rate": 0.3}} in requests
    kinds = [k for _, k in w.obs.events]
    assert kinds == ["error frames", "error frames", "error passive:leader", "error frames",
                     "bus off:leader", "error frames", "error active:leader"]  # fmt: skip


def test_reference_gaps_split_inside_and_outside_the_fault_across_the_counter_wrap() -> None:
    counters = np.array([250, 251, 252, 255, 0, 1, 10, 11, 12, 14], dtype=float)
    ts = np.arange(counters.size, dtype=float)
    arrays = {"rx_counter": counters, "rx_rx_timestamp": ts}
    f = Follower("motor-1", None, arrays)
    # gaps: 252->255 (2, at t 2..3), 1->10 (8, at t 5..6), 12->14 (1, at t 8..9)
    assert reference_gaps(f, (5.0, 6.0)) == (8, 3)
    assert reference_gaps(f, (0.0, 100.0)) == (11, 0)


def test_a_cut_bus_log_is_reported(tmp_path: Path) -> None:
    p = tmp_path / "bus.log"
    p.write_text("(1.000000) simbus 123#00 R\n(1.001000) simbus 12")
    n, problem = read_bus_log(p)
    assert n == 1 and problem is not None


def test_the_campaign_covers_every_node_and_fault_kind() -> None:
    names = [f.name for f in campaign(3)]
    for n in ("leader", "motor-1", "motor-2", "motor-3", "bridge", "recorder", "broker"):
        assert f"kill-{n}" in names
    for n in ("leader-return", "freeze-motor-1", "loss-burst", "error-storm", "babbling"):
        assert n in names
    for n in ("bus-off-motor-1", "router-restart", "bridge-restart", "disk-full"):
        assert n in names
    assert len(set(names)) == len(names)
    with pytest.raises(ValueError, match="unknown fault 'nope'"):
        select(campaign(2), ["nope"])


# -- the real rig -------------------------------------------------------------------------------------


def run_faults(out: Path, *only: str) -> tuple[subprocess.CompletedProcess[str], Any]:
    """``canflock faults --only ...`` with 1 follower at 250 Hz (the campaign's detections and
    outcomes depend on neither; the whole campaign, at its own rate, runs in CI)."""
    args = [a for name in only for a in ("--only", name)]
    done = subprocess.run(
        [*CLI, "faults", *args, "--rate", "250", "--followers", "1", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    rows = json.loads((out / "faults.json").read_text()) if (out / "faults.json").exists() else None
    return done, rows


@pytest.mark.campaign
def test_campaign_on_the_real_rig(tmp_path: Path) -> None:
    """A frozen leader on the real rig: every kind of detection the supervisor's seat has,
    then every node recovers (the other faults, a full disk among them: the whole campaign,
    which CI runs)."""
    faults = ["leader-return"]
    done, rows = run_faults(tmp_path, *faults)
    assert done.returncode == 0, done.stderr[-3000:]
    by = {r["fault"]: r for r in rows}
    assert set(by) == set(faults) and all(r["ok"] for r in rows)
    lr = by["leader-return"]
    kinds = {d["kind"]: d["measured_s"] for d in lr["detections"]}
    assert kinds.keys() >= {"heartbeat lost:leader", "reference timeout:motor-1",
                            "EMCY resumed:motor-1", "heartbeat back:leader"}  # fmt: skip
    assert all(v is not None and v >= 0 for v in kinds.values())
    assert lr["figures"]["finals"] == {"motor-1": "RUNNING"}
    assert "| fault | detected by |" in (tmp_path / "faults.md").read_text()


def test_faults_cli_usage(tmp_path: Path) -> None:
    done = subprocess.run(
        [*CLI, "faults", "--only", "nope", "--out", str(tmp_path / "c")],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert done.returncode == 2 and "unknown fault 'nope'" in done.stderr
    assert not (tmp_path / "c").exists()
    listed = subprocess.run(
        [*CLI, "faults", "--list"], capture_output=True, text=True, timeout=120, check=False
    )
    assert listed.returncode == 0 and "kill-broker" in listed.stdout
