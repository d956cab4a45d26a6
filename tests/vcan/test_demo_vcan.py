"""The whole rig on a real vcan0, with can-utils beside it: `candump -L` records the bus,
`cantools decode` reads that log back to the values the nodes logged, and frames injected with
`cansend`/`cangen` on the reference identifier are rejected by every follower's E2E checks.

Marked ``vcan`` (deselected without SocketCAN; here they run in the VM, ``./dev test-vcan``).
Python runs about 16x slower under emulation, so the rig runs at 100 Hz and the assertions are
on data, never timing.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from canflock.nodes.samples import read_samples
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.protocol.e2e import e2e_crc

pytestmark = pytest.mark.vcan
CLI = [sys.executable, "-m", "canflock.cli"]
DBC = Path(__file__).resolve().parents[2] / "protocol" / "canflock.dbc"
RATE = [
    "--set", "rates.control_hz=100",
    "--set", "network.start_timeout_s=400",
    "--set", "network.extrapolate_s=0.5",  # emulation stalls a process for whole periods
    "--followers", "2",  # under emulation a tick costs ~25x the host's: 2 followers keep 100 Hz
]  # fmt: skip
FOLLOWERS = (1, 2)
BAD_CRC = 20
RANDOM = 30


@dataclass
class Run:
    out: Path
    code: int
    text: str
    summary: dict
    candump: Path


def _bad_crc_frame(counter: int) -> str:
    """A Reference frame with valid values and a CRC that is certainly wrong."""
    data = bytearray(
        codec()
        .by_id(ids.REFERENCE_ID)
        .encode({"crc": 0, "counter": counter, "angle_rad": 0.25, "speed_rad_s": 0.0})
    )
    data[0] = e2e_crc(ids.REFERENCE_ID, bytes(data)) ^ 0xA5
    return f"{ids.REFERENCE_ID:03X}#{bytes(data).hex().upper()}"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    assert shutil.which("candump") and shutil.which("cangen"), "apt-get install can-utils"
    out = tmp_path_factory.mktemp("vcan") / "run"
    dump = out.parent / "candump.log"
    with dump.open("w") as fh:
        candump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
    demo = subprocess.Popen(
        [*CLI, "demo", "set-a", "--bus", "socketcan:vcan0", "--no-zenoh", "--duration", "600",
         *RATE, "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 600
        while not (out / "started").exists():
            assert demo.poll() is None, demo.communicate()[0]
            assert time.monotonic() < deadline, "the demo did not start"
            time.sleep(0.2)
        time.sleep(2.0)  # into the run: the followers hold a reference stream
        # a rogue node on the reference id: random payloads, then CRC-corrupted frames
        subprocess.run(
            ["cangen", "vcan0", "-I", f"{ids.REFERENCE_ID:X}", "-L", "8", "-D", "r",
             "-g", "5", "-n", str(RANDOM)],
            check=True,
        )  # fmt: skip
        frames = " ".join(_bad_crc_frame(k) for k in range(BAD_CRC))
        subprocess.run(["sh", "-c", f"for f in {frames}; do cansend vcan0 $f; done"], check=True)
        time.sleep(3.0)  # the rig goes on; then Ctrl-C, as a user ends a run
        assert demo.poll() is None, "the demo ended before the injection was over"
        demo.send_signal(signal.SIGINT)
        text, _ = demo.communicate(timeout=900)
    finally:
        if demo.poll() is None:
            demo.kill()
        candump.send_signal(signal.SIGINT)
        candump.wait(timeout=30)
    summary = json.loads((out / "summary.json").read_text())
    yield Run(out, demo.returncode, text, summary, dump)


def test_the_rig_runs_and_converges_on_real_vcan(run: Run) -> None:
    assert run.code == 0, run.text
    s = run.summary
    assert not s["dead"] and not s["missed_start"]
    for i in FOLLOWERS:
        node = s["nodes"][f"motor-{i}"]
        assert node["final_status"] in ("RUNNING", "EXTRAPOLATING")
        assert node["frames"]["accepted"] > 100
    demo, lock = s["metrics"]["demo"], s["metrics"]["lockstep"]
    # the loop is closed over the kernel's CAN: every follower ends near the reference and
    # removes most of the error a follower standing still would have. How much of it depends on
    # how many deadlines emulation lets it miss: J against the lockstep simulator is a timing
    # figure (printed, not asserted; 6x to 14x measured in the VM). A broken loop stands still
    # (ratio 1) or diverges (above 1); on the host the ratio is about 0.01
    assert np.isfinite(demo["J"]) and demo["J"] > 0
    assert max(demo["steady_state_error_rad"]) < 0.1
    leader = read_samples(run.out / "nodes", "leader")
    for i in FOLLOWERS:
        node = read_samples(run.out / "nodes", f"motor-{i}")
        t, theta = node["sample_t"], node["sample_theta"]
        ref = np.interp(t, leader["ref_t"], leader["ref_theta"])
        closed = np.mean(np.abs(ref - theta))
        standing = np.mean(np.abs(ref - theta[0]))
        assert np.isfinite(closed) and closed < 0.5 * standing, (i, closed, standing)
        print(f"motor-{i}: mean tracking error {closed:.4f} rad, {closed / standing:.3f} of a "
              "follower standing still")  # fmt: skip
    print(f"J demo/lockstep = {demo['J'] / lock['J']:.2f} at 100 Hz under emulation")


def test_latency_uses_kernel_receive_timestamps(run: Run) -> None:
    """Every reference a follower logged carries the timestamp candump saw for that frame:
    the kernel stamps a vcan frame once and every socket reads that stamp."""
    stamps = []
    for line in run.candump.read_text().splitlines():
        m = re.match(r"\((\d+\.\d{6})\) vcan0 (\w+)#", line)
        if m and int(m.group(2), 16) == ids.REFERENCE_ID:
            stamps.append(float(m.group(1)))
    assert stamps
    for i in FOLLOWERS:
        rx = read_samples(run.out / "nodes", f"motor-{i}")["rx_rx_timestamp"]
        assert len(rx) > 100
        # candump prints whole microseconds of the stamp python-can reads in nanoseconds, and
        # a float64 epoch time holds 0.24 us: the same stamp is within 1 us + 2 ulp
        ok = _near(rx, np.array(stamps), 1.0e-6 + 2 * np.spacing(rx.max()))
        bad = rx[~ok]
        gaps = [float(np.min(np.abs(np.array(stamps) - t))) for t in bad[:5]]
        assert ok.all(), f"{len(bad)} of {len(rx)} stamps not in candump: {list(bad[:5])} {gaps}"
        lat = run.summary["latency_s"][f"motor-{i}"]["reference"]
        # how long a reference waits is a timing figure (printed): here it is ordered and > 0
        assert lat["n"] > 100 and 0 < lat["p50"] <= lat["p99"] <= lat["max"], lat
        print(f"motor-{i}: reference latency p50 {lat['p50'] * 1e3:.2f} ms under emulation")


def _decoded(candump: Path) -> dict[str, list[dict[str, float]]]:
    """`cantools decode` of the candump log: message name -> list of its signal values."""
    done = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
        stdin=candump.open(), capture_output=True, text=True, check=True,
    )  # fmt: skip
    out: dict[str, list[dict[str, float]]] = {}
    for line in done.stdout.splitlines():
        m = re.search(r":: (\w+)\((.*)\)$", line)
        if not m:
            continue
        values = {}
        for part in m.group(2).split(", "):
            key, _, raw = part.partition(": ")
            num = re.match(r"-?[\d.e+-]+", raw)
            if num:
                values[key] = float(num.group(0))
        out.setdefault(m.group(1), []).append(values)
    return out


def _near(values: np.ndarray, logged: np.ndarray, tol: float) -> np.ndarray:
    """For each value, whether some logged value lies within tol."""
    srt = np.sort(logged)
    j = np.clip(np.searchsorted(srt, values), 1, len(srt) - 1)
    return np.minimum(np.abs(values - srt[j - 1]), np.abs(values - srt[j])) <= tol


def test_cantools_decodes_the_candump_log_to_what_the_nodes_logged(run: Run) -> None:
    frames = _decoded(run.candump)
    q = 0.5e-7 + 1e-12  # half the DBC's angle quantum, 1e-7 rad
    leader = read_samples(run.out / "nodes", "leader")
    sent = np.array([f["angle_rad"] for f in frames["Reference"]])
    assert _near(leader["ref_theta"], sent, q).all()  # every reference the leader logged
    for i in FOLLOWERS:
        theta = read_samples(run.out / "nodes", f"motor-{i}")["sample_theta"]
        states = np.array([f["angle_rad"] for f in frames[f"State_{i}"]])
        assert len(states) > 100
        assert _near(states, theta, q).all()  # every State frame is a logged angle


def test_frames_injected_with_can_utils_are_rejected_and_counted(run: Run) -> None:
    frames = _decoded(run.candump)
    assert len(frames["Reference"]) >= len(read_samples(run.out / "nodes", "leader")["ref_t"])
    for i in FOLLOWERS:
        node = run.summary["nodes"][f"motor-{i}"]
        rejected = node["frames"]["rejected"]
        assert rejected.get("bad_crc", 0) >= BAD_CRC + RANDOM * 0.9
        assert sum(rejected.values()) >= BAD_CRC + RANDOM
        u = read_samples(run.out / "nodes", f"motor-{i}")["sample_u"]
        assert np.isfinite(u).all()
