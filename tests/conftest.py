"""Test-wide settings: no wall-clock deadlines anywhere (these machines are shared and noisy).

Tests marked ``vcan`` need a real SocketCAN interface vcan0 (a kernel with CAN): where there
is none they are deselected, not skipped, and the summary says how to run them (in the VM:
``./dev test-vcan``).
"""

from __future__ import annotations

import pytest
from hypothesis import settings

from canflock.sim_bus.vcan import interface_is_up, socketcan_available

settings.register_profile("canflock", deadline=None, print_blob=True)
settings.load_profile("canflock")

_DESELECTED: list[int] = []


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if socketcan_available() and interface_is_up("vcan0"):
        return
    keep = [i for i in items if i.get_closest_marker("vcan") is None]
    dropped = [i for i in items if i.get_closest_marker("vcan") is not None]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = keep
        _DESELECTED.append(len(dropped))


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if _DESELECTED:
        terminalreporter.write_line(
            f"{_DESELECTED[0]} real-vcan tests deselected: no SocketCAN vcan0 here; "
            "they run in the VM with `./dev test-vcan`"
        )
