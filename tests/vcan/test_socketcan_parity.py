"""The checks simbus is held to (tests/socketcan_parity.py), on python-can's own socketcan
interface over vcan0: what the kernel does, in the VM (``./dev test-vcan``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

from tests import socketcan_parity as parity

pytestmark = pytest.mark.vcan


def _join(**kw: Any) -> can.BusABC:
    return can.Bus(interface="socketcan", channel="vcan0", ignore_config=True, **kw)


VCAN0 = parity.Segment("socketcan", "vcan0", _join)


@pytest.mark.parametrize("check", parity.CHECKS, ids=lambda c: c.__name__.removeprefix("check_"))
def test_socketcan_as_simbus_is_held_to(check: Callable[[parity.Segment], None]) -> None:
    check(VCAN0)


def test_python_can_player_on_vcan0(tmp_path: Path) -> None:
    parity.check_python_can_player_replays_a_log(VCAN0, tmp_path)
