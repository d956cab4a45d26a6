"""The motors' CANopen device of a rig: the shipped EDS and the table of docs/canopen.md are
what the one source (canflock.protocol.motor_od) gives for the default scenario (regenerate
both with ``python tools/dbc-cache.py``), and any rig's controller gives its own gains."""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import pytest

from canflock.protocol import motor_od
from canflock.rig import device
from canflock.rig.scenario_file import load_rig
from tests.plugin_source import MODULE, SOURCE

ROOT = Path(__file__).resolve().parents[2]
REGENERATE = "out of date: python tools/dbc-cache.py"


def test_the_shipped_eds_is_the_generators() -> None:
    shipped = resources.files("canflock.protocol").joinpath(device.EDS_FILE).read_text("utf-8")
    assert shipped == device.eds_text(device.default_rig()), f"{device.EDS_FILE} is {REGENERATE}"


def test_the_object_dictionary_page_is_the_generators() -> None:
    page = (ROOT / "docs" / "canopen.md").read_text("utf-8")
    assert page == device.with_table(page, device.default_rig()), f"docs/canopen.md is {REGENERATE}"


def test_the_default_device_has_set_as_gains_and_network_limits() -> None:
    d = device.device(device.default_rig())
    found = {g.name: g.value for g in d.gains}
    assert (found["k1"], found["k2"], found["c"]) == (30.0, 20.0, 20.0)
    assert math.isnan(found["u_max"])  # unset
    assert (d.heartbeat_ms, d.stop_gain, d.extrapolate_s, d.drive_hold_periods) == (
        100, 20.0, 0.05, 2,
    )  # fmt: skip
    assert "Allowed: (0, 1000]" in d.limit_descriptions["stop_gain"]
    assert (d.state_period_ms, d.aux_period_ms, d.fd) == (1, 10, False)


def test_a_rig_at_an_odd_rate_has_no_event_timer_and_fd_has_its_tpdo() -> None:
    rig = load_rig("set-a", ["rates.control_hz=3000.0", "network.layout='fd'", "bus.fd=true"])
    d = device.device(rig)
    assert (d.state_period_ms, d.fd) == (0, True)
    od = motor_od.dictionary(d, 2)
    assert od[0x1803][1].default == 0x482 and od[0x1803][5].default == 0


@pytest.fixture
def plugin(tmp_path: Path) -> Iterator[str]:
    (tmp_path / f"{MODULE}.py").write_text(SOURCE)
    sys.path.insert(0, str(tmp_path))
    try:
        yield MODULE
    finally:
        sys.path.remove(str(tmp_path))


def test_a_plugin_controller_gives_its_own_gains(plugin: str) -> None:
    rig = load_rig("set-a", [f"controller.kind='{plugin}:PD'"])
    od = motor_od.dictionary(device.device(rig), 1)
    gains = od[motor_od.GAINS_INDEX]
    assert [gains[s].name for s in gains] == [
        "Highest sub-index supported", "kp", "kd", "u_max", "broken",
    ]  # fmt: skip
    assert gains["kp"].default == 400.0 and gains["broken"].default == 0.0
