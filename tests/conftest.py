"""Test-wide settings: no wall-clock deadlines anywhere (these machines are shared and noisy).

Tests marked ``vcan`` need a real SocketCAN interface vcan0 (a kernel with CAN): where there
is none they are deselected, not skipped, and the summary says how to run them (in the VM:
``./dev test-vcan``). Tests marked ``viewer`` need a live rerun viewer, which needs a Vulkan
adapter (``canflock.recording.vulkan``, the same look the snapshot takes): where there is
none they are deselected too, and the summary says how to get one (mesa-vulkan-drivers).
Tests marked ``netns`` (root, network namespaces: the multi-host rig) run only when asked
for, with ``-m netns`` (``./dev test-host``, which CI runs); so do the tests marked
``campaign`` (the fault campaign on the real rig, a heavy part: ``-m campaign``, which CI runs
beside the whole campaign) and ``notebook`` (the example notebooks executed: ``-m notebook``;
``./dev notebook``, which CI runs, executes them the same way) and ``long`` (a minute or more
of the rig each: ``-m long``, ``./dev test-long``, which CI runs).
"""

from __future__ import annotations

import pytest
from hypothesis import settings

from canflock.recording import vulkan
from canflock.sim_bus.vcan import interface_is_up, socketcan_available

settings.register_profile("canflock", deadline=None, print_blob=True)
settings.load_profile("canflock")

_DESELECTED: dict[str, int] = {}
_WHY = {
    "vcan": "real-vcan tests deselected: no SocketCAN vcan0 here; they run in the VM with "
    "`./dev test-vcan`",
    "viewer": f"rerun viewer tests deselected: no Vulkan adapter here ({vulkan.HINT})",
    "netns": "multi-host tests deselected: they need root and network namespaces; "
    "`./dev test-host` runs them",
    "campaign": "fault-campaign tests deselected: they run the campaign on the real rig; "
    "`pytest -m campaign` runs them (CI does, beside `canflock faults`)",
    "long": "long rig tests deselected: a minute or more of the rig each; "
    "`./dev test-long` runs them (CI does)",
    "notebook": "notebook tests deselected: they execute the example notebooks; "
    "`./dev notebook` (CI) or `pytest -m notebook` runs them",
}


def _deselect(config: pytest.Config, items: list[pytest.Item], marker: str) -> None:
    """Drop the items marked ``marker`` (counted for the summary)."""
    dropped = [i for i in items if i.get_closest_marker(marker) is not None]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = [i for i in items if i.get_closest_marker(marker) is None]
        _DESELECTED[marker] = len(dropped)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not (socketcan_available() and interface_is_up("vcan0")):
        _deselect(config, items, "vcan")
    if not vulkan.available():
        _deselect(config, items, "viewer")
    for marker in ("netns", "campaign", "notebook", "long"):  # only when asked for (-m netns, ...)
        if marker not in (config.getoption("markexpr") or ""):
            _deselect(config, items, marker)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    for marker, count in _DESELECTED.items():
        terminalreporter.write_line(f"{count} {_WHY[marker]}")
