"""A scenario file's [bus] and [network] tables, the frame set, and `canflock bus analyze`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from canflock.rig import scenario_file as sf
from canflock.sim_bus.config import BusConfig


def write(tmp_path: Path, text: str) -> str:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return str(path)


def test_defaults_and_the_classic_frame_set() -> None:
    rig = sf.load_rig("set-a")
    assert rig.bus == BusConfig()
    assert rig.reference_hz == 1000.0
    frames = {f.name: f for f in rig.frame_set()}
    assert frames["Reference"].period_s == pytest.approx(1e-3)
    assert frames["State_4"].arbitration_id == 0x284 and frames["State_4"].data_len == 8
    assert frames["StateAux_1"].period_s == pytest.approx(10e-3)
    assert frames["Heartbeat_Leader"].arbitration_id == 0x740
    assert len(frames) == 1 + 4 * 3 + 1


def test_bus_and_network_tables(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        'extends = "set-a"\n[bus]\nbitrate = 500000\nfd = true\n'
        "[bus.faults]\nloss = 0.01\nseed = 4\n[bus.faults.delay]\nkind = 'uniform'\n"
        "low_s = 0.0\nhigh_s = 0.001\n[network]\nlayout = 'fd'\nheartbeat_ms = 50.0\n",
    )
    rig = sf.load_rig(path)
    assert rig.bus.bitrate == 500_000 and rig.bus.faults.loss == 0.01
    assert rig.bus.faults.delay.kind == "uniform" and rig.bus.faults.delay.high_s == 0.001
    names = [f.name for f in rig.frame_set()]
    assert "StateFD_1" in names and "State_1" not in names


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        ("[bus]\nbitrate = 5", "bus.bitrate", "10 kbit/s"),
        ("[bus]\nwarp = 1", "bus.warp", "unknown key"),
        ("[bus.faults]\nloss = 1.5", "bus.faults.loss", "probability"),
        ("[bus.faults.delay]\nkind = 'cosmic'", "bus.faults.delay.kind", "'uniform'"),
        ("[network]\nstate_divider = 0", "network.state_divider", ">= 1"),
        ("[network]\nlayout = 'fd'", "network.layout", "bus.fd"),
    ],
)
def test_wrong_bus_or_network_settings(tmp_path: Path, text: str, key: str, reason: str) -> None:
    with pytest.raises(sf.ScenarioFileError) as info:
        sf.load_rig(write(tmp_path, text))
    assert info.value.key == key and reason in info.value.reason


def test_bus_analyze_command() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "canflock.cli", "bus", "analyze", "set-a", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    assert data["schedulable"] and 0.7 < data["utilization"] < 0.76
    by_name = {f["name"]: f for f in data["frames"]}
    assert by_name["Reference"]["R_s"] == pytest.approx(270e-6)  # blocking + its own frame
    slow = subprocess.run(
        [
            sys.executable,
            "-m",
            "canflock.cli",
            "bus",
            "analyze",
            "set-a",
            "--bitrate",
            "500000",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert slow.returncode == 0 and "NOT SCHEDULABLE" in slow.stdout
