"""``canflock eds``: the shipped EDS for the default scenario, any scenario's (plugins too) on
request, for one node or all, and one line with exit code 2 on a wrong scenario or node."""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

import canopen
import pytest

from canflock.cli.main import main
from canflock.rig import device
from tests.plugin_source import MODULE, SOURCE


def test_the_default_is_the_shipped_eds(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eds"]) == 0
    shipped = resources.files("canflock.protocol").joinpath(device.EDS_FILE).read_text("utf-8")
    assert capsys.readouterr().out == shipped


def test_a_nodes_file_with_an_override_reads_back(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "motor2.eds"
    assert (
        main(["eds", "set-b", "--set", "controller.k2=25.0", "--node", "2", "--out", str(out)]) == 0
    )
    od = canopen.import_od(str(out))
    assert od[0x1801][1].default == 0x282 and od[0x1014].default == 0x82
    assert od[0x2200]["k2"].default == 25.0


def test_a_plugin_controllers_gains(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / f"{MODULE}.py").write_text(SOURCE)
    sys.path.insert(0, str(tmp_path))
    try:
        assert main(["eds", "set-a", "--set", f"controller.kind='{MODULE}:PD'"]) == 0
    finally:
        sys.path.remove(str(tmp_path))
    text = capsys.readouterr().out
    assert "[2200sub1]\nParameterName=kp\n" in text and "[2200sub4]\nParameterName=broken\n" in text


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--node", "5"], "--node 5: the scenario has motors 1..4"),
        (["--node", "0"], "--node 0: the scenario has motors 1..4"),
        (["--set", "network.stop_gain=-1.0"], "stop_gain"),
    ],
)
def test_a_wrong_node_or_scenario_is_one_line_and_exit_2(
    args: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eds", "set-a", *args]) == 2
    err = capsys.readouterr()
    assert err.out == "" and len(err.err.strip().splitlines()) == 1 and says in err.err
