"""Scenario files: presets load, wrong files fail before anything runs, naming file, key, reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from canflock.control.controllers import APF, APFSMC
from canflock.rig import scenario_file as sf


def test_every_preset_loads_and_matches_its_set() -> None:
    names = sf.preset_names()
    assert {"paper-exp1", "paper-exp2", "set-a", "set-b", "set-c"} <= set(names)
    a, b, c = sf.load("set-a"), sf.load("set-b"), sf.load("set-c")
    assert isinstance(a.controller, APFSMC) and (a.controller.k1, a.controller.k2) == (30.0, 20.0)
    assert a.variation.reading == "b1" and a.duration_s == 10.0
    assert b.variation.reading == "literal" and b.duration_s == 3.0
    assert isinstance(b.controller, APFSMC) and b.controller.k1 == 120.0
    assert c.b_form == "km" and isinstance(c.controller, APFSMC) and c.controller.k2 == 5.0
    exp1 = sf.load("paper-exp1")
    assert isinstance(exp1.controller, APF) and exp1.variation.is_fixed
    assert exp1.initial.theta_rad == (-0.1, -0.2, -0.25, -0.4)


def write(tmp_path: Path, text: str) -> str:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        (
            "[controller]\nkind = 'apf'\nk = 30\nd = 0.45\nd1 = 0.1\nzz = 1",
            "controller.zz",
            "unknown key",
        ),
        ("[controller]\nkind = 'apf'\nk = 'x'\nd = 0.45\nd1 = 0.1", "controller.k", "valid number"),
        (
            "[controller]\nkind = 'apf'\nk = true\nd = 0.45\nd1 = 0.1",
            "controller.k",
            "valid number",
        ),
        (
            "[controller]\nkind = 'apf'\nk = 30\nd = 0.3\nd1 = 0.1",
            "controller.d",
            "largest initial error",
        ),
        ("[controller]\nkind = 'apf'\nk = 30", "controller.d", "missing"),
        ("[controller]\nkind = 'lqr'", "controller.kind", "unknown kind"),
        ("[rates]\ncontrol_hz = -5.0", "rates.control_hz", "must be > 0"),
        ("[rates]\ncontrol_hz = nan", "rates.control_hz", "finite"),
        ("[rates]\nsubsteps = 2.5", "rates.substeps", "valid integer"),
        ("[initial]\ntheta_rad = [0.1]", "initial.theta_rad", "4 followers"),
        ("[gateway]\nurl = 'x'", "gateway", "unknown section"),
        ("[scenario]\nduration_s = 'long'", "scenario.duration_s", "valid number"),
        ("[scenario]\ncolour = 1", "scenario.colour", "unknown key"),
        ("[metrics]\nhorizon_s = 20.0", "metrics.horizon_s", "longer than the run"),
        ("[plant]\nb_form = 'paper'\n[variation]\nreading = 'km'", "plant.b_form", "km"),
        ("[variation]\nreading = 'twice'", "variation.reading", "literal"),
        (
            "[[variation.components]]\nkind = 'sinusoid'\ntarget = 'c'\namplitude = 1.0",
            "variation.components[0].target",
            "'a' or 'b'",
        ),
        (
            "[topology]\nkind = 'custom'\nadjacency = [[0, 0], [0, 0]]",
            "topology.adjacency",
            "reached",
        ),
        ("[[load]]\nkind = 'step'\ntime_s = -1.0\ntorque_nm = 1.0", "load[0].time_s", ">= 0"),
    ],
)
def test_wrong_scenario_names_file_key_and_reason(
    tmp_path: Path, text: str, key: str, reason: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(sf.ScenarioFileError) as info:
        sf.load(path)
    err = info.value
    assert err.source == path
    assert err.key == key
    assert reason in err.reason
    assert str(err).startswith(f"{path}: {key}: ")


def test_unreadable_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(sf.ScenarioFileError, match="no such file or preset"):
        sf.load(str(tmp_path / "missing.toml"))
    bad = write(tmp_path, "[controller\nkind = 1")
    with pytest.raises(sf.ScenarioFileError, match="not valid TOML"):
        sf.load(bad)


def test_extends_merges_and_a_new_controller_kind_replaces_the_table(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        'extends = "set-a"\n[scenario]\nduration_s = 2.0\n'
        "[controller]\nkind = 'apf'\nk = 10.0\nd = 0.5\nd1 = 0.2\n",
    )
    s = sf.load(path)
    assert s.duration_s == 2.0 and s.variation.reading == "b1"
    assert s.controller == APF(k=10.0, d=0.5, d1=0.2)
    loop = write(tmp_path, f'extends = "{tmp_path / "s.toml"}"\n')
    with pytest.raises(sf.ScenarioFileError, match="extends itself"):
        sf.load(loop)


def test_overrides() -> None:
    s = sf.load("set-a", ["controller.k2=35", "variation.reading=rel10"])
    assert isinstance(s.controller, APFSMC) and s.controller.k2 == 35.0
    assert s.variation.reading == "rel10"
    s = sf.load("set-a", ["controller.kind=apf", "controller.k=30"])
    assert s.controller == APF(k=30.0, d=0.45, d1=0.1125)
    with pytest.raises(sf.ScenarioFileError, match="unknown key"):
        sf.load("set-a", ["controller.k3=5"])
    with pytest.raises(sf.ScenarioFileError, match="KEY=VALUE"):
        sf.load("set-a", ["controller.k2"])
