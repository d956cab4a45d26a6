"""The python ``canopen`` library as an independent CANopen master of a canflock rig.

One body of checks that tests/nodes/test_canopen_master.py runs on the simulated bus and
tests/vcan/test_canopen_vcan.py on SocketCAN in the VM. The leader and motor 1 run as real
processes with no canflock supervisor: the test is the rig's NMT master. It sees the boot-up
and the heartbeats (pre-operational), reads the motor's identity and a gain over SDO, starts
the rig with an NMT start, receives the motor's State PDOs decoded per the shipped EDS, reads
the CiA 402 statusword, writes a gain over SDO (the saturation u_max) and sees it take effect
in the run, stops the leader and decodes the motor's EMCY (reference timeout), and ends the
rig with an NMT stop, after which every process exits 0.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import canopen
import numpy as np
import tomli_w

from canflock.nodes.launch import NodeProcess
from canflock.nodes.samples import read_samples
from canflock.protocol import cia402, ids
from canflock.rig import scenario_file
from tests.launching import exit_codes, launcher

EDS = Path(__file__).resolve().parents[2] / "protocol" / "canflock_motor.eds"
MOTOR = 1
GAIN = "u_max"  # the saturation of APF+SMC (set A): a write is visible in every later u
VALUE = 0.5


class Rig:
    """The leader and motor 1 of set A (2 followers) as processes on ``bus``, and, on a
    simulated bus, its broker; no supervisor."""

    def __init__(self, tmp: Path, bus: str, overrides: list[str]) -> None:
        self.env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp / "run")}
        self.out, self.logs = tmp / "nodes", tmp / "logs"
        self.logs.mkdir()
        _, data = scenario_file.load_raw("set-a")
        data = scenario_file.apply_overrides(data, overrides)
        scen = tmp / "rig.toml"
        scen.write_text(tomli_w.dumps(scenario_file.scale_followers(data, 2)))
        self.procs: dict[str, NodeProcess] = {}
        if bus.startswith("simbus:"):
            name = bus.removeprefix("simbus:")
            self.procs["broker"] = self._start("broker", "bus", "serve", name, str(scen), "-q")
        common = (str(scen), "--bus", bus, "--out", str(self.out))
        self.nodes = {
            "leader": self._start("leader", "leader", *common),
            f"motor-{MOTOR}": self._start(f"motor-{MOTOR}", "motor", "--id", str(MOTOR), *common),
        }
        self.procs |= self.nodes

    def _start(self, name: str, *argv: str) -> NodeProcess:
        with (self.logs / f"{name}.log").open("wb") as log:
            return launcher().start(list(argv), log, env=self.env)

    def exit_codes(self, timeout: float) -> dict[str, int | None]:
        """Each node's exit code once it has stopped by itself (None: it did not)."""
        return exit_codes(self.nodes, timeout)

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@dataclass
class Seen:
    """What the master saw."""

    boot_state: str = ""
    running_state: str = ""
    vendor: int = -1
    product: int = -1
    gain_before: float = float("nan")
    gain_after: float = float("nan")
    power_state: cia402.State | None = None
    positions: list[float] = field(default_factory=list)
    write_t: float = 0.0
    emcy: Any = None


def _wait(cond: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def run_master(bus_kwargs: dict[str, Any], wait_s: float, pdos: int) -> Seen:
    """Be the NMT master of the rig on the python-can bus ``bus_kwargs`` (see the module
    docstring); ``wait_s`` bounds each wait, ``pdos`` State PDOs are taken before and after
    the write."""
    seen = Seen()
    network = canopen.Network()
    network.connect(**bus_kwargs)
    try:
        node = network.add_node(MOTOR, str(EDS))
        leader = network.add_node(ids.LEADER_NODE, canopen.ObjectDictionary())
        # heartbeat consumer: both nodes beat, pre-operational, before the start
        seen.boot_state = node.nmt.wait_for_heartbeat(timeout=wait_s)
        leader.nmt.wait_for_heartbeat(timeout=wait_s)
        node.sdo.RESPONSE_TIMEOUT = wait_s / 4  # an emulated node answers in its own tick
        seen.vendor = node.sdo[0x1018][1].raw
        seen.product = node.sdo[0x1018][2].raw
        gains = node.sdo["Controller gains"]
        seen.gain_before = float(gains[GAIN].raw)
        node.tpdo.read(from_od=True)  # the PDO maps as the EDS gives them
        state = next(p for p in node.tpdo.values() if p.cob_id == ids.state_id(MOTOR))
        state.add_callback(lambda m: seen.positions.append(m["Position actual value"].phys))
        network.nmt.send_command(int(ids.NmtCommand.START))  # every node
        _wait(lambda: len(seen.positions) >= pdos, wait_s, "the motor's State PDOs")
        seen.running_state = node.nmt.wait_for_heartbeat(timeout=wait_s)
        seen.power_state = cia402.state_of(node.sdo[0x6041].raw)
        seen.write_t = time.time()
        gains[GAIN].raw = VALUE
        seen.gain_after = float(gains[GAIN].raw)
        _wait(lambda: len(seen.positions) >= 2 * pdos, wait_s, "State PDOs after the write")
        # the leader stops: the motor's reference times out, it stops safely and says so
        leader.nmt.send_command(int(ids.NmtCommand.STOP))
        seen.emcy = node.emcy.wait(int(ids.EmcyCode.REFERENCE_TIMEOUT), timeout=wait_s)
        network.nmt.send_command(int(ids.NmtCommand.STOP))
    finally:
        network.disconnect()
    return seen


def check(seen: Seen, rig: Rig, wait_s: float) -> None:
    """What both buses must show: the master's view, and the motor's own record of the run."""
    codes = rig.exit_codes(wait_s)
    assert codes == dict.fromkeys(rig.nodes, 0), {n: rig.log(n) for n in rig.nodes}
    assert seen.boot_state == "PRE-OPERATIONAL" and seen.running_state == "OPERATIONAL"
    assert (seen.vendor, seen.product, seen.power_state) == (
        0,
        0x0CF10001,
        cia402.State.OPERATION_ENABLED,
    )
    assert seen.gain_after == VALUE and np.isnan(seen.gain_before)  # set A: no saturation
    assert np.all(np.isfinite(seen.positions)) and np.ptp(seen.positions) > 0  # it moves
    e = seen.emcy
    assert e is not None, "no EMCY 0x8130 from the motor"
    assert e.code == ids.EmcyCode.REFERENCE_TIMEOUT and e.register == 0x11  # generic, comms
    assert e.data[0] == ids.EmcyReason.REFERENCE_TIMEOUT
    # the motor's record: the write, and u within the new saturation from then on (until the
    # leader stopped and the safe stop's braking took over)
    st = json.loads((rig.out / f"motor-{MOTOR}.json").read_text())
    writes = st["sdo"]["writes"]
    assert [(w["index"], w["name"], w["new"]) for w in writes] == [
        (0x2200, f"Controller gains.{GAIN}", VALUE)
    ], writes
    assert st["sdo"]["aborts"] == {} and st["sdo"]["errors"] == 0
    a = read_samples(rig.out, f"motor-{MOTOR}")
    assert a is not None
    t = a["t0"][0] + a["sample_t"]
    u, status = a["sample_u"], a["sample_status"]
    after = (t > writes[0]["t"]) & (status != ids.MotorStatus.SAFE_STOP)
    assert after.sum() > 10 and np.all(np.abs(u[after]) <= VALUE + 1e-12)
    assert np.max(np.abs(u[t < writes[0]["t"]])) > VALUE  # it was not so before
