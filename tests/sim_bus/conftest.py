"""The simulated segment's broker as a real process, for the broker and filter tests."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from canflock.nodes.launch import NodeProcess
from tests.launching import launcher
from tests.waiting import wait_for


@pytest.fixture
def run_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("CANFLOCK_RUN_DIR", str(tmp_path / "run"))
    return tmp_path


@pytest.fixture
def broker(run_dir: Path) -> Iterator[NodeProcess]:
    """`canflock bus serve rig` with a candump log and a stats file, stopped by SIGTERM; its
    output in broker.out."""
    argv = ["bus", "serve", "rig", "--log", str(run_dir / "bus.log")]
    with (run_dir / "broker.out").open("ab") as out:
        proc = launcher().start([*argv, "--stats-out", str(run_dir / "stats.json")], out)
    wait_for(lambda: (run_dir / "run" / "rig.sock").exists() or proc.poll() is not None)
    assert proc.poll() is None, (run_dir / "broker.out").read_text()
    yield proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)  # a hang guard, not a timing
