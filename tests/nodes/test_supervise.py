"""`canflock supervise`: the supervisor as a node of its own.

In lockstep (the real leader and motor classes on a virtual-time segment, the supervisor's
loop on the same stepped clock) and as real processes on a simulated bus, as containers run
it. Assertions are on what the nodes and the supervisor report, never on timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import tomli_w

from canflock.cli.main import main
from canflock.nodes.launch import NodeProcess
from canflock.nodes.supervise import SuperviseConfig, supervise
from canflock.protocol import ids
from canflock.protocol.ids import MotorStatus
from canflock.rig import scenario_file
from canflock.rig import scenario_file as sf
from tests.launching import exit_codes, launcher
from tests.nodes.test_nodes_lockstep import Rig4

CLI = [sys.executable, "-m", "canflock.cli"]
NAMES = {ids.LEADER_NODE: "leader"} | {i: f"motor-{i}" for i in range(1, 5)}


# --- lockstep ---------------------------------------------------------------------------------


class RigClock:
    """The supervisor's clock: waiting steps every node of the rig up to that time."""

    def __init__(self, rig: Rig4) -> None:
        self.rig = rig

    def now(self) -> float:
        return self.rig.clock.now()

    def sleep_until(self, t: float) -> None:
        self.rig.steps.run_until(t)


@pytest.fixture
def rig4() -> Iterator[Rig4]:
    r = Rig4(sf.load_rig("set-a", ["scenario.duration_s=3.0"]))
    yield r
    r.close()


def config(duration_s: float, start_timeout_s: float = 2.0) -> SuperviseConfig:
    return SuperviseConfig(NAMES, start_timeout_s, duration_s, silent_s=0.5, status_every_s=0.5)


def test_lockstep_start_run_and_stop(rig4: Rig4) -> None:
    lines: list[str] = []
    out = supervise(rig4.sup, config(1.0), RigClock(rig4), lambda: False, lines.append)
    assert out.exit_code == 0 and out.started and out.silent == {} and out.not_stopped == []
    assert out.ran_s >= 1.0
    assert set(out.gaps) == set(NAMES.values()) and 0 < max(out.gaps.values()) < 0.5
    assert rig4.leader.t0 is not None and rig4.leader.frames > 500  # 1 kHz from START
    for m in rig4.motors:
        assert m.done and m.status in (MotorStatus.RUNNING, MotorStatus.EXTRAPOLATING)
    assert rig4.leader.done
    assert any("all 5 nodes up" in line for line in lines)
    assert any(line.startswith("running") and "5/5 beating" in line for line in lines)


def test_lockstep_a_follower_that_goes_silent_is_named(rig4: Rig4) -> None:
    lines: list[str] = []
    motor2 = rig4.motors[1]

    def stop() -> bool:  # motor-2's process "dies" half a second into the run
        if rig4.leader.t0 is not None and rig4.clock.now() > rig4.leader.t0 + 0.5:
            motor2.done = True
        return False

    out = supervise(rig4.sup, config(2.0), RigClock(rig4), stop, lines.append)
    assert out.started and out.exit_code == 1
    assert set(out.silent) == {"motor-2"} and out.silent["motor-2"] > 0.5
    assert out.gaps["motor-2"] == out.silent["motor-2"]
    assert all(gap < 0.5 for name, gap in out.gaps.items() if name != "motor-2")
    assert any(line.startswith("motor-2 went silent") for line in lines)
    assert any("(silent: motor-2)" in line for line in lines)


def test_lockstep_a_missing_follower_misses_the_start(rig4: Rig4) -> None:
    rig4.steps.nodes.remove(rig4.motors[2])  # motor-3 never runs
    out = supervise(rig4.sup, config(1.0, 1.0), RigClock(rig4), lambda: False, lambda _: None)
    assert not out.started and out.exit_code == 1
    assert out.missed_start == ["motor-3"]
    assert rig4.leader.t0 is None  # no START was sent ...
    assert rig4.leader.done and all(m.done for m in rig4.motors if m.index != 3)  # ... but STOP


# --- real processes on a simulated bus --------------------------------------------------------


class Nodes:
    """A broker, the leader and some motors of set-a as processes, as containers run them."""

    def __init__(self, tmp: Path, motors: tuple[int, ...] = (1, 2)) -> None:
        self.tmp = tmp
        self.env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp / "run")}
        self.bus = "simbus:sv"
        self.out = tmp / "nodes"
        self.logs = tmp / "logs"
        self.logs.mkdir()
        # set-a with 2 followers at a quarter of the demo's rate: these tests are about
        # starting, watching and stopping a rig, not its real time
        _, data = scenario_file.load_raw("set-a")
        data = scenario_file.apply_overrides(data, ["rates.control_hz=250"])
        self.scenario = tmp / "rig.toml"
        self.scenario.write_text(tomli_w.dumps(scenario_file.scale_followers(data, 2)))
        scen = str(self.scenario)
        self.broker = self._start("broker", "bus", "serve", "sv", scen, "--quiet")
        common = (scen, "--bus", self.bus, "--out", str(self.out))
        self.nodes = {"leader": self._start("leader", "leader", *common)}
        for i in motors:
            self.nodes[f"motor-{i}"] = self._start(f"motor-{i}", "motor", "--id", str(i), *common)

    def _start(self, name: str, *argv: str) -> NodeProcess:
        with (self.logs / f"{name}.log").open("wb") as log:
            return launcher().start(list(argv), log, env=self.env)

    def supervise(self, *argv: str) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [*CLI, "supervise", str(self.scenario), "--bus", self.bus, *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=self.env,
        )

    def exit_codes(self, timeout: float = 60.0) -> dict[str, int | None]:
        """Each node's exit code once it has stopped by itself (None: it did not)."""
        return exit_codes(self.nodes, timeout)

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def close(self) -> None:
        for proc in [*self.nodes.values(), self.broker]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in [*self.nodes.values(), self.broker]:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def nodes(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Nodes]:
    n = Nodes(tmp_path, getattr(request, "param", (1, 2)))  # the motors that run
    yield n
    n.close()


def finish(proc: subprocess.Popen[str], timeout: float = 180.0) -> tuple[int, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out + err


def test_supervise_starts_the_rig_runs_it_and_stops_it(nodes: Nodes) -> None:
    code, text = finish(nodes.supervise("--duration", "2"))
    assert code == 0, text
    assert "all 3 nodes up" in text and "START" in text and "STOP sent: ok" in text
    gaps = next(line for line in text.splitlines() if "longest heartbeat gap:" in line)
    assert all(name in gaps for name in ("leader", "motor-1", "motor-2")), gaps
    codes = nodes.exit_codes()  # STOP ended every node: none needs a signal
    assert codes == dict.fromkeys(nodes.nodes, 0), {n: nodes.log(n) for n in nodes.nodes}
    leader = json.loads((nodes.out / "leader.json").read_text())
    assert leader["t0"] is not None and leader["frames_sent"] > 100
    for i in (1, 2):
        st = json.loads((nodes.out / f"motor-{i}.json").read_text())
        assert st["frames"]["received"] > 100  # it ran on the reference
        assert st["final_status"] in ("RUNNING", "EXTRAPOLATING", "SAFE_STOP")


@pytest.mark.parametrize("nodes", [(1,)], indirect=True)
def test_a_missing_motor_is_named_and_the_others_are_stopped(nodes: Nodes) -> None:
    code, text = finish(nodes.supervise("--duration", "2", "--start-timeout", "6"))
    assert code == 1, text
    missed = next(line for line in text.splitlines() if "missed the start" in line)
    assert "motor-2" in missed
    assert "START" not in text
    codes = nodes.exit_codes()  # the nodes that were up got STOP and ended by themselves
    assert codes == dict.fromkeys(nodes.nodes, 0), {n: nodes.log(n) for n in nodes.nodes}
    assert json.loads((nodes.out / "leader.json").read_text())["frames_sent"] == 0


def test_sigterm_ends_the_run_with_stop_and_exit_0(nodes: Nodes) -> None:
    proc = nodes.supervise("--status-every", "0.5")
    assert proc.stderr is not None
    for line in proc.stderr:  # the run is on once the first status line is printed
        if line.startswith("canflock supervise: running"):
            break
    else:
        pytest.fail(f"supervise ended before the run: {finish(proc)}")
    proc.send_signal(signal.SIGTERM)
    code, text = finish(proc)
    assert code == 0, text
    assert "STOP sent: ok" in text
    assert nodes.exit_codes() == dict.fromkeys(nodes.nodes, 0)


def test_a_bad_scenario_or_option_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "set-a"\n[network]\nheartbeat_ms = 1.0\n')
    cases = [
        ([str(bad)], "network.heartbeat_ms"),
        (["set-a", "--duration", "-1"], "--duration"),
        (["set-a", "--bus", "nosuch:x"], "nosuch"),
        (["set-a", "--wait-for", "recorder"], "--connect"),
    ]
    for argv, why in cases:  # in-process: they stop before a bus or zenoh is opened
        assert main(["supervise", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert why in err, (argv, err)
