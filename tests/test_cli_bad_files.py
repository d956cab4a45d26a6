"""Bad scenario and sweep files: one clear message naming the key or path, exit code 2, and
nothing written (the run or output folder given is not created).

Scenario files go through ``canflock scenario check`` and ``canflock simulate --out``, sweeps
through ``canflock experiment --out``, in-process (they fail before anything runs); the demo
on a bad file, which would start processes, is in ``tests/test_cli_bad_input.py``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_cli_bad_input import check_message, run_in_process

# (id, file content, what the message names)
SCENARIOS: list[tuple[str, str | bytes, list[str]]] = [
    ("not-toml", "x = [\n", ["TOML"]),
    ("not-utf8", b"\xff\xfe[scenario]\n", ["cannot be read"]),
    ("string-for-number", '[scenario]\nduration_s = "ten"\n', ["scenario.duration_s"]),
    ("date-for-number", "[scenario]\nduration_s = 1979-05-27\n", ["scenario.duration_s", "date"]),
    ("date-in-array", '[[motors]]\nname = "M1"\nR_ohm = 07:32:00\n', ["motors[0].R_ohm"]),
    ("unknown-key", "[scenario]\nbogus = 1\n", ["scenario.bogus", "unknown key"]),
    ("unknown-section", "[bogus]\nx = 1\n", ["bogus", "unknown section"]),
    ("not-a-table", "scenario = 3\n", ["scenario", "table"]),
    ("negative-duration", "[scenario]\nduration_s = -3\n", ["duration_s", "> 0"]),
    ("missing-kind", "[controller]\nk = 30\n", ["controller.kind", "missing"]),
    ("unknown-kind", '[controller]\nkind = "fuzzy"\n', ["controller.kind", "fuzzy"]),
    ("missing-gain", '[controller]\nkind = "apf"\n', ["controller"]),
    ("topology-kind", '[topology]\nkind = "mesh"\n', ["topology.kind"]),
    ("topology-no-matrix", '[topology]\nkind = "custom"\n', ["topology.adjacency"]),
    ("topology-leader-follows", '[topology]\nkind = "custom"\nadjacency = [[0,1],[1,0]]\n', ["topology.adjacency"]),
    ("initial-count", "[initial]\ntheta_rad = [0.1]\n", ["initial.theta_rad"]),
    ("bitrate-zero", "[bus]\nbitrate = 0\n", ["bus.bitrate"]),
    ("loss-out-of-range", "[bus.faults]\nloss = 2.0\n", ["bus.faults.loss"]),
    ("bus-url", '[bus]\nurl = "nope"\n', ["bus.url", "nope"]),
    ("network-string", '[network]\nheartbeat_ms = "x"\n', ["network.heartbeat_ms"]),
    ("network-range", "[network]\nheartbeat_ms = 1\n", ["heartbeat_ms"]),
    ("leader-kind", '[leader]\nkind = "robot"\n', ["leader.kind"]),
    ("extends-missing", 'extends = "nosuch.toml"\n', ["extends", "nosuch.toml"]),
    ("extends-type", "extends = 3\n", ["extends"]),
]  # fmt: skip


@pytest.mark.parametrize("command", ["check", "simulate"])
@pytest.mark.parametrize(("text", "needles"), [pytest.param(t, n, id=i) for i, t, n in SCENARIOS])
def test_bad_scenario_file(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    command: str,
    text: str | bytes,
    needles: list[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "bad.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    out = tmp_path / "out"
    args = (
        ["scenario", "check", str(path)]
        if command == "check"
        else ["simulate", str(path), "--out", str(out)]
    )
    code, err = run_in_process(args, capsys)
    assert code == 2, err
    check_message(err, [str(path), *needles])
    assert not out.exists()


@pytest.mark.parametrize(
    ("path", "needles"),
    [
        pytest.param("missing.toml", ["missing.toml", "no such file"], id="missing"),
        pytest.param("folder", ["folder", "not a scenario file"], id="folder"),
    ],
)
def test_unreadable_scenario_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], path: str, needles: list[str]
) -> None:
    (tmp_path / "folder").mkdir()
    code, err = run_in_process(["scenario", "check", str(tmp_path / path)], capsys)
    assert code == 2, err
    check_message(err, needles)


AXIS = '[[axis]]\nkind = "loss"\nvalues = [0.1]\n'
# (id, sweep content, what the message names)
SWEEPS: list[tuple[str, str | bytes, list[str]]] = [
    ("not-toml", "x = [\n", ["TOML"]),
    ("not-utf8", b"\xff\xfename = 1\n", ["cannot be read"]),
    ("unknown-key", f'base = "set-a"\nbogus = 1\n{AXIS}', ["bogus", "unknown key"]),
    ("axis-not-tables", 'base = "set-a"\naxis = 3\n', ["axis", "[[axis]]"]),
    ("axis-no-key-or-kind", 'base = "set-a"\n[[axis]]\nvalues = [0.1]\n', ["axis 1", "key"]),
    ("axis-unknown-kind", 'base = "set-a"\n[[axis]]\nkind = "warp"\nvalues = [1]\n', ["axis 1 kind", "warp"]),
    ("axis-unknown-key", 'base = "set-a"\n[[axis]]\nkey = "bus.nope"\nvalues = [1]\n', ["bus.nope", "unknown key"]),
    ("axis-unknown-param", 'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = [0.1]\nfoo = 1\n', ["axis 1", "foo"]),
    ("axis-empty-values", 'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = []\n', ["axis 1", "values"]),
    ("axis-values-string", 'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = "abc"\n', ["axis 1", "values"]),
    ("axis-value-out-of-range", 'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = [2.0]\n', ["bus.faults.loss", "probability"]),
    ("axis-value-wrong-type", 'base = "set-a"\n[[axis]]\nkind = "loss"\nvalues = ["x"]\n', ["axis 1"]),
    ("axis-followers-zero", 'base = "set-a"\n[[axis]]\nkind = "followers"\nvalues = [0]\n', ["followers", "values[0]"]),
    ("axis-bad-range", 'base = "set-a"\n[[axis]]\nkind = "loss"\nrange = {start = 0}\n', ["axis 1", "range"]),
    ("repetitions-string", f'base = "set-a"\nrepetitions = "3"\n{AXIS}', ["repetitions"]),
    ("repetitions-zero", f'base = "set-a"\nrepetitions = 0\n{AXIS}', ["repetitions"]),
    ("mode-unknown", f'base = "set-a"\nmode = "warp"\n{AXIS}', ["mode", "warp"]),
    ("base-missing", f'base = "nosuch"\n{AXIS}', ["base", "nosuch"]),
    ("duration-negative", f'base = "set-a"\nduration_s = -1.0\n{AXIS}', ["duration_s"]),
    ("set-unknown-key", f'base = "set-a"\n[set]\ncontroller.bogus = 1\n{AXIS}', ["controller.bogus"]),
]  # fmt: skip


@pytest.mark.parametrize(("text", "needles"), [pytest.param(t, n, id=i) for i, t, n in SWEEPS])
def test_bad_sweep_file(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    text: str | bytes,
    needles: list[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "sweep.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    out = tmp_path / "out"
    code, err = run_in_process(["experiment", str(path), "--out", str(out)], capsys)
    assert code == 2, err
    check_message(err, [str(path), *needles])
    assert not out.exists()
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    ("path", "needles"),
    [
        pytest.param("missing.toml", ["missing.toml", "no such file"], id="missing"),
        pytest.param("folder", ["folder", "not a sweep file"], id="folder"),
    ],
)
def test_unreadable_sweep_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], path: str, needles: list[str]
) -> None:
    (tmp_path / "folder").mkdir()
    out = tmp_path / "out"
    code, err = run_in_process(["experiment", str(tmp_path / path), "--out", str(out)], capsys)
    assert code == 2, err
    check_message(err, needles)
    assert not out.exists()
