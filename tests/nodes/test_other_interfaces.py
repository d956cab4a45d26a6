"""The rig on a bus that is neither simbus nor SocketCAN: the leader and a motor as processes
on python-can's socketcand interface (a small socketcand server in this process,
tests/sim_bus/socketcand.py), started, watched and stopped by ``canflock supervise``, which
logs the bus as .asc; and ``canflock bus serve`` logging a segment as .blf."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import tomli_w

from canflock.protocol import ids
from canflock.rig import scenario_file
from canflock.sim_bus.url import open_bus
from tests.launching import launcher
from tests.sim_bus.socketcand import SocketcandHub

CLI = [sys.executable, "-m", "canflock.cli"]


def test_leader_and_motor_run_on_socketcand_and_supervise_logs_asc(tmp_path: Path) -> None:
    _, data = scenario_file.load_raw("set-a")
    data = scenario_file.apply_overrides(data, ["rates.control_hz=250"])
    scenario = tmp_path / "rig.toml"
    scenario.write_text(tomli_w.dumps(scenario_file.scale_followers(data, 1)))
    out, logs = tmp_path / "nodes", tmp_path / "logs"
    logs.mkdir()
    with SocketcandHub() as hub:
        url = hub.url("can0")
        common = [str(scenario), "--bus", url, "--out", str(out)]
        procs = {}
        for name, argv in (
            ("leader", ["leader", *common]),
            ("motor-1", ["motor", "--id", "1", *common]),
        ):
            with (logs / f"{name}.log").open("wb") as log:
                procs[name] = launcher().start(argv, log, env=dict(os.environ))
        try:
            sup = subprocess.run(
                [*CLI, "supervise", str(scenario), "--bus", url, "--duration", "1.5",
                 "--log", str(tmp_path / "bus.asc")],
                check=False, capture_output=True, text=True, timeout=180,
            )  # fmt: skip
            assert sup.returncode == 0, sup.stdout + sup.stderr
            codes = {n: p.wait(timeout=60) for n, p in procs.items()}
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
                    p.wait(timeout=20)
        assert codes == {"leader": 0, "motor-1": 0}, {
            n: (logs / f"{n}.log").read_text(errors="replace") for n in procs
        }
        assert hub.frames > 100
    motor = json.loads((out / "motor-1.json").read_text())
    assert motor["frames"]["received"] > 100  # the reference reached it over socketcand
    frames = list(can.LogReader(tmp_path / "bus.asc"))
    kinds = {ids.classify(m.arbitration_id)[0] for m in frames}
    assert {ids.FrameKind.HEARTBEAT, ids.FrameKind.REFERENCE} <= kinds
    assert {m.channel for m in frames} == {0}  # "can0": python-can's ASC channel 1, read as 0


def test_bus_serve_logs_blf_with_the_segments_name(tmp_path: Path) -> None:
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp_path)}
    log = tmp_path / "seg3.blf"
    broker = subprocess.Popen(
        [*CLI, "bus", "serve", "seg3", "--log", str(log), "--quiet"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with (
            open_bus(f"simbus:{tmp_path / 'seg3.sock'}?connect_timeout=60&name=a") as a,
            open_bus(f"simbus:{tmp_path / 'seg3.sock'}?connect_timeout=60&name=b") as b,
        ):
            for i in range(3):
                a.send(can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False))
            assert all(b.recv(timeout=30) is not None for _ in range(3))
    finally:
        broker.send_signal(signal.SIGINT)
        _, err = broker.communicate(timeout=60)
    assert broker.returncode == 0, err
    frames = list(can.LogReader(log))
    assert [m.arbitration_id for m in frames] == [0x300, 0x301, 0x302]
    assert {m.channel for m in frames} == {3}  # "seg3": written as BLF channel 4, read as 3
