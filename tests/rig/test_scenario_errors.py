"""A scenario file's errors all at once, one line each, with "did you mean" where a key or a
value is misspelt."""

from __future__ import annotations

from pathlib import Path

import pytest

from canflock.cli.main import main
from canflock.rig import scenario_file

THREE = """\
extends = "set-a"

[rates]
control_hz = -1.0

[topology]
kind = "rign"

[controller]
kind = "apf_smc"
k22 = 30.0
"""


def test_every_error_of_a_file_is_reported_with_what_is_close(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "three.toml"
    path.write_text(THREE)
    with pytest.raises(scenario_file.ScenarioFileError) as exc:
        scenario_file.load_rig(str(path))
    assert [(e.key, e.reason) for e in exc.value.errors] == [
        ("topology.kind", "Input should be 'star', 'chain', 'ring', 'complete' or 'custom' "
         "(did you mean 'ring'?)"),
        ("rates.control_hz", "must be > 0 (got -1.0)"),
        ("controller.k22", "unknown key (did you mean 'k2'?)"),
    ]  # fmt: skip
    assert main(["scenario", "check", str(path)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines == [f"canflock: {path}: {e.key}: {e.reason}" for e in exc.value.errors]


@pytest.mark.parametrize(
    ("text", "key", "hint"),
    [
        ("[scenari]\n", "scenari", "did you mean 'scenario'?"),
        ("[scenario]\ndurations = 2.0\n", "scenario.durations", "did you mean 'duration_s'?"),
        ("[bus.faults]\nlos = 0.1\n", "bus.faults.los", "did you mean 'loss'?"),
        ('[controller]\nkind = "apf_smcc"\n', "controller.kind", "did you mean 'apf_smc'?"),
        ('[[load]]\nkind = "stepp"\n', "load[0].kind", "did you mean 'step'?"),
        ("[leader]\ntheta0 = 1.0\n", "leader.theta0", "did you mean 'theta0_rad'?"),
    ],
)
def test_a_misspelt_key_or_kind_gets_a_did_you_mean(
    tmp_path: Path, text: str, key: str, hint: str
) -> None:
    path = tmp_path / "s.toml"
    path.write_text('extends = "set-a"\n' + text)
    with pytest.raises(scenario_file.ScenarioFileError) as exc:
        scenario_file.load_rig(str(path))
    assert exc.value.key == key and hint in exc.value.reason, str(exc.value)
    assert len(exc.value.errors) == 1


def test_a_sweep_file_with_a_misspelt_kind_or_mode_gets_a_did_you_mean(tmp_path: Path) -> None:
    from canflock.rig.sweep import SweepError, load_sweep

    path = tmp_path / "s.toml"
    path.write_text(
        'base = "set-a"\nmode = "virtul"\n[[axis]]\nkey = "rates.control_hz"\nvalues = [500]\n'
    )
    with pytest.raises(SweepError, match="did you mean 'virtual'"):
        load_sweep(str(path))
    path.write_text('base = "set-a"\nmodes = ["virtual"]\nrepetitons = 2\n')
    with pytest.raises(SweepError, match="did you mean 'repetitions'"):
        load_sweep(str(path))


SWEEP_THREE = """\
base = "set-a"
mode = "virtul"
repetitons = 2

[[axis]]
kind = "delayy"
values = [0.001]

[[axis]]
key = "rates.control_hz"
values = [500, 1000]

[[axis]]
key = "rates.reference_hz"
range = {start = 1, stop = 2}
"""


def test_every_error_of_a_sweep_file_is_reported_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from canflock.rig.sweep import SweepError, load_sweep

    path = tmp_path / "four.toml"
    path.write_text(SWEEP_THREE)
    with pytest.raises(SweepError) as exc:
        load_sweep(str(path))
    found = [(e.where, e.reason) for e in exc.value.errors]
    assert [w for w, _ in found] == [
        "repetitons", "mode", "axis 1 kind", "axis 3 key 'rates.reference_hz' range"
    ]  # fmt: skip
    assert "did you mean 'repetitions'" in found[0][1]
    assert "did you mean 'virtual'" in found[1][1]
    assert "did you mean 'delay'" in found[2][1]
    assert main(["experiment", str(path)]) == 2
    err = capsys.readouterr().err
    for e in exc.value.errors:  # the command line says each one
        assert e.line in err, err
