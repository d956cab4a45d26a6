"""The fault campaign as data: faults.toml played for two followers is exactly the campaign it
was written from (so the table cannot drift silently), and a table that cannot be played is
refused when it is loaded, naming the fault and the key. Also the campaign loop on fakes."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from canflock.studies.faults import run as faults_run
from canflock.studies.faults.campaign import (
    ACTIONS,
    OUTCOMES,
    CampaignError,
    Fault,
    Step,
    campaign,
    load_table,
)
from canflock.studies.faults.check import Detection, Row

T0, OUTAGE, DURATION = 1.5, 0.8, 4.5  # faults.toml's [times]
BACK = T0 + OUTAGE
REFS = ("reference timeout:motor-1", "reference timeout:motor-2")
RESUMED = ("EMCY resumed:motor-1", "EMCY resumed:motor-2")
BABBLER = {"arbitration_id": 0, "share": 1.0, "name": "babbler"}

EXPECTED_2 = (
    Fault("kill-leader", "kill -9 leader", (Step(T0, "kill", "leader"),),
          ("heartbeat lost:leader", *REFS), "followers_safe_stop", "leader", duration_s=DURATION),
    Fault("kill-motor-1", "kill -9 motor-1", (Step(T0, "kill", "motor-1"),),
          ("heartbeat lost:motor-1",), "others_run", "motor-1", duration_s=DURATION),
    Fault("kill-motor-2", "kill -9 motor-2", (Step(T0, "kill", "motor-2"),),
          ("heartbeat lost:motor-2",), "others_run", "motor-2", duration_s=DURATION),
    Fault("kill-bridge", "kill -9 bridge", (Step(T0, "kill", "bridge"),),
          ("presence lost:bridge",), "rig_runs", "bridge", duration_s=DURATION),
    Fault("kill-recorder", "kill -9 recorder", (Step(T0, "kill", "recorder"),),
          ("presence lost:recorder",), "rig_runs_partial_rrd", "recorder", duration_s=DURATION),
    Fault("kill-broker", "kill -9 bus broker", (Step(T0, "kill", "broker"),),
          ("bus lost",), "bus_gone", "broker", duration_s=DURATION),
    Fault("leader-return", "leader frozen 0.8 s (SIGSTOP), resumed",
          (Step(T0, "stop", "leader"), Step(BACK, "cont", "leader")),
          ("heartbeat lost:leader", *REFS, "heartbeat back:leader", *RESUMED),
          "all_recover", "leader", duration_s=DURATION),
    Fault("freeze-motor-1", "motor-1 frozen 0.8 s (SIGSTOP), resumed",
          (Step(T0, "stop", "motor-1"), Step(BACK, "cont", "motor-1")),
          ("heartbeat lost:motor-1", "heartbeat back:motor-1"), "all_recover", "motor-1",
          duration_s=DURATION),
    Fault("loss-burst", "bus: every frame lost for 0.2 s",
          (Step(T0, "bus_faults", arg={"loss": 1.0}), Step(T0 + 0.2, "bus_faults", arg={})),
          REFS, "all_recover", duration_s=DURATION),
    Fault("error-storm", "bus: 30 % of transmissions destroyed by error frames for 0.3 s",
          (Step(T0, "bus_faults", arg={"error_rate": 0.3, "seed": 1}),
           Step(T0 + 0.3, "bus_faults", arg={})),
          ("error frames",), "all_recover", duration_s=DURATION),
    Fault("babbling", "bus: a babbling node at id 0x000 for 0.6 s",
          (Step(T0, "bus_faults", arg={"interference": [BABBLER]}),
           Step(T0 + 0.6, "bus_faults", arg={})),
          ("heartbeat lost:leader", *REFS), "all_recover", duration_s=DURATION),
    Fault("bus-off-motor-1", "bus-off of motor-1, rejoins after 0.8 s",
          (Step(T0, "bus_off", "motor-1", OUTAGE), Step(BACK, "none")),
          ("bus off:motor-1", "heartbeat lost:motor-1", "heartbeat back:motor-1"),
          "all_recover", "motor-1", duration_s=DURATION),
    Fault("router-restart", "zenoh router killed (-9), back after 1 s",
          (Step(T0, "kill", "zenoh-router"), Step(T0 + 1.0, "restart", "zenoh-router")),
          ("presence lost:recorder", "presence back:recorder"), "rig_runs_zenoh_gap",
          "zenoh-router", duration_s=DURATION + 4.0),
    Fault("bridge-restart", "bridge killed (-9) and restarted",
          (Step(T0, "kill", "bridge"), Step(BACK, "restart", "bridge")),
          ("presence lost:bridge", "presence back:bridge"), "rig_runs_zenoh_gap", "bridge",
          duration_s=DURATION + 3.0),
    Fault("disk-full", "run folder on a full disk (8 MiB tmpfs)", (Step(T0, "fill"),), (),
          "disk_full", tmpfs_bytes=8 << 20, duration_s=DURATION),
)  # fmt: skip


def test_the_table_for_two_followers_is_the_campaign() -> None:
    faults = campaign(2)
    assert [f.name for f in faults] == [f.name for f in EXPECTED_2]
    for got, want in zip(faults, EXPECTED_2, strict=True):
        assert got == want, got.name
        assert [s.at_s.hex() for s in got.steps] == [s.at_s.hex() for s in want.steps]


def test_each_motor_and_every_motor_expand_with_the_followers() -> None:
    faults = {f.name: f for f in campaign(4)}
    assert [n for n in faults if n.startswith("kill-motor-")] == [
        f"kill-motor-{i}" for i in range(1, 5)
    ]
    assert faults["kill-leader"].expect[1:] == tuple(
        f"reference timeout:motor-{i}" for i in range(1, 5)
    )
    assert len(campaign(1)) == len(EXPECTED_2) - 1


def table() -> dict[str, Any]:
    return copy.deepcopy(load_table())


def fault_named(data: dict[str, Any], name: str) -> dict[str, Any]:
    return next(f for f in data["fault"] if f["name"] == name)


def _set(name: str, key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda d: fault_named(d, name).__setitem__(key, value)


def _drop(name: str, key: str) -> Callable[[dict[str, Any]], None]:
    return lambda d: fault_named(d, name).pop(key)


def _step(name: str, k: int, key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda d: fault_named(d, name)["steps"][k].__setitem__(key, value)


BROKEN = {
    "unknown action": (_step("kill-leader", 0, "action", "explode"),
                       r"fault 'kill-leader': step 1: action: unknown 'explode'"),
    "unknown outcome": (_set("kill-bridge", "outcome", "fine"),
                        r"fault 'kill-bridge': outcome: unknown 'fine'"),
    "a time that is no time": (_step("loss-burst", 1, "at", "later"),
                               r"fault 'loss-burst': step 2: at: 'later'"),
    "a bad offset": (_step("loss-burst", 1, "at", "inject + 1.2.3"),
                     r"fault 'loss-burst': step 2: at: 'inject \+ 1.2.3'"),
    "a time after the run": (_step("loss-burst", 1, "at", 99.0),
                             r"fault 'loss-burst': step 2: at: 99 s is outside the run"),
    "steps out of order": (_step("leader-return", 1, "at", 1.0),
                           r"fault 'leader-return': step 2: at: 1 s is before step 1"),
    "a missing key": (_drop("kill-broker", "outcome"),
                      r"fault 'kill-broker': missing key 'outcome'"),
    "a missing step key": (lambda d: fault_named(d, "babbling")["steps"][0].pop("at"),
                           r"fault 'babbling': step 1: missing key 'at'"),
    "a missing target": (lambda d: fault_named(d, "kill-leader")["steps"][0].pop("target"),
                         r"fault 'kill-leader': step 1: missing key 'target'"),
    "a target where none belongs": (_step("disk-full", 0, "target", "leader"),
                                    r"fault 'disk-full': step 1: target: fill takes none"),
    "an unknown key": (_set("kill-bridge", "outcom", "rig_runs"),
                       r"fault 'kill-bridge': unknown key 'outcom'"),
    "a key of the wrong type": (_set("disk-full", "tmpfs_mib", "8"),
                                r"fault 'disk-full': tmpfs_mib: '8' is of the wrong type"),
    "an arg of the wrong type": (_step("bus-off-motor-1", 0, "arg", "long"),
                                 r"fault 'bus-off-motor-1': step 1: arg: bus_off takes a number"),
    "an arg where none belongs": (_step("kill-leader", 0, "arg", 1.0),
                                  r"fault 'kill-leader': step 1: arg: kill takes none"),
    "a placeholder that is not there": (_set("kill-bridge", "title", "kill {who}"),
                                        r"fault 'kill-bridge': title: cannot fill in"),
    "{motor} without each": (_set("kill-bridge", "target", "{motor}"),
                             r"fault 'kill-bridge': target: cannot fill in"),
    "an unknown each": (_set("kill-bridge", "each", "node"),
                        r"fault 'kill-bridge': each: 'node'"),
    "a name twice": (_set("kill-bridge", "name", "kill-recorder"),
                     r"fault 'kill-recorder': name: more than one fault has it"),
    "a fault without a name": (_drop("kill-bridge", "name"), r"fault #3: missing key 'name'"),
    "no times": (lambda d: d.pop("times"), r"no \[times\]"),
    "a missing time": (lambda d: d["times"].pop("outage_s"), r"\[times\]: outage_s: a number"),
    "a time that is no number": (lambda d: d["times"].__setitem__("inject_s", "soon"),
                                 r"\[times\]: inject_s: a number"),
    "no faults": (lambda d: d.__setitem__("fault", []), r"no \[\[fault\]\]"),
}  # fmt: skip


@pytest.mark.parametrize("name", BROKEN)
def test_a_table_that_cannot_be_played_is_refused_naming_the_fault_and_the_key(name: str) -> None:
    break_it, message = BROKEN[name]
    data = table()
    break_it(data)
    with pytest.raises(CampaignError, match=message):
        campaign(2, data)


def test_the_shipped_table_uses_every_outcome_and_only_known_actions() -> None:
    faults = campaign(2)
    assert {f.outcome for f in faults} == set(OUTCOMES)
    assert {s.action for f in faults for s in f.steps} <= set(ACTIONS)


# -- the campaign loop, on fakes ----------------------------------------------------------------


def test_the_loop_says_each_fault_and_runs_one_failed_on_an_overloaded_host_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    faults = [f for f in campaign(2) if f.name in ("kill-bridge", "loss-burst")]
    runs: list[str] = []

    def run_fault(fault: Fault, _rig: Any, _data: Any, out: Path) -> Any:
        runs.append(fault.name)
        run = out / fault.name
        (run / "nodes").mkdir(parents=True, exist_ok=True)
        share = 0.5 if runs.count(fault.name) == 1 else 0.0
        (run / "nodes" / "leader.json").write_text(json.dumps({"loop": {"overrun_share": share}}))
        return SimpleNamespace(run=run)

    def judge(fr: Any, _rig: Any) -> Row:
        run = fr.run
        ok = run.name == "kill-bridge" or runs.count(run.name) > 1
        dets = [Detection("presence lost:bridge", 10.0, 0.25), Detection("bus lost", 1.0, None)]
        return Row(run.name, run.name, dets, "x", [] if ok else ["no"], "refs missed: 0")

    monkeypatch.setattr(faults_run, "run_fault", run_fault)
    monkeypatch.setattr(faults_run, "judge", judge)
    said: list[str] = []
    rows = faults_run.run_campaign(faults, None, {}, tmp_path, say=said.append)  # type: ignore[arg-type]
    assert runs == ["kill-bridge", "loss-burst", "loss-burst"]
    assert [r.ok for r in rows] == [True, True]
    assert "rerun" not in rows[0].figures
    assert rows[1].figures["rerun"] == (
        "the first run failed on an overloaded host (leader overran 50 % of its periods)"
    )
    assert said[0] == "[1/2] kill-bridge: kill -9 bridge ..."
    assert said[1].startswith("      ok (") and said[1].endswith(
        " s) | presence lost:bridge 250 ms, bus lost - | refs missed: 0"
    )
    assert said[2] == "[2/2] loss-burst: bus: every frame lost for 0.2 s ..."
    assert said[3] == (
        "      failed on an overloaded host (leader overran 50 % of its periods): once more"
    )
    assert len(said) == 5
