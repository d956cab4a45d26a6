"""simbus behaves as SocketCAN where python-can users notice: the checks of
tests/socketcan_parity.py on a simulated segment (the VM runs the same ones on vcan0, in
tests/vcan/test_socketcan_parity.py), and what only the simulated segment has (its rates, its
statistics, its bus log)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from tests import socketcan_parity as parity
from tests.sim_bus.brokers import ThreadBroker


@pytest.fixture
def logged() -> list[can.Message]:
    return []


@pytest.fixture
def segment(
    run_dir: Path, logged: list[can.Message]
) -> Iterator[tuple[ThreadBroker, parity.Segment]]:
    """A segment "rig" in the run directory, its broker in a thread logging to ``logged``."""
    tb = ThreadBroker(run_dir / "run" / "rig.sock", on_frame=logged.append)

    def join(**kw: Any) -> can.BusABC:
        return can.Bus(interface="simbus", channel="rig", **kw)

    yield tb, parity.Segment("simbus", "rig", join)
    assert tb.alive(), tb.errors
    tb.close()


@pytest.mark.parametrize("check", parity.CHECKS, ids=lambda c: c.__name__.removeprefix("check_"))
def test_simbus_as_socketcan(
    segment: tuple[ThreadBroker, parity.Segment], check: Callable[[parity.Segment], None]
) -> None:
    check(segment[1])


def test_python_can_player_on_simbus(
    segment: tuple[ThreadBroker, parity.Segment], tmp_path: Path
) -> None:
    parity.check_python_can_player_replays_a_log(segment[1], tmp_path)
