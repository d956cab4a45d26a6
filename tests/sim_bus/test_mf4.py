"""python-can's .mf4 support on demand (``canflock.sim_bus.mf4``): deferred, python-can loads
without asammdf while asammdf is still found; loaded, python-can's own MF4 writer works. Each
case in a fresh interpreter (python-can is imported once per process), with a stand-in
asammdf; the broker's real .mf4 log where asammdf is installed."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.nodes.test_imports import stand_in_asammdf

CHILD = r"""
import importlib.util, sys
from canflock.sim_bus import mf4

mf4.defer()
import can

writer = can.io.logger.MESSAGE_WRITERS[".mf4"]
assert "asammdf" not in sys.modules and "pandas" not in sys.modules
assert can.io.mf4.asammdf is None
assert importlib.util.find_spec("asammdf") is not None  # still found: .mf4 can be asked for
try:
    writer(sys.argv[1])
except NotImplementedError:
    pass
else:
    raise AssertionError("python-can's MF4 writer ran without asammdf")
mf4.load()
assert not mf4.deferred() and can.io.mf4.asammdf is sys.modules["asammdf"]
assert can.io.logger.MESSAGE_WRITERS[".mf4"] is writer
# the writer python-can's tables hold reads the module's globals: asammdf is there now
assert writer.__init__.__globals__["asammdf"] is sys.modules["asammdf"]
mf4.load()  # once is enough; again changes nothing
print("ok")
"""


def env_with(lib: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(lib), *filter(None, [env.get("PYTHONPATH")])])
    return env


def test_deferred_python_can_loads_without_asammdf_and_load_brings_it(tmp_path: Path) -> None:
    stand_in_asammdf(tmp_path / "lib")
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path / "x.mf4")],
        env=env_with(tmp_path / "lib"), capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0 and out.stdout == "ok\n", out.stderr


def test_defer_after_asammdf_was_imported_changes_nothing(tmp_path: Path) -> None:
    stand_in_asammdf(tmp_path / "lib")
    code = (
        "import asammdf\nfrom canflock.sim_bus import mf4\nmf4.defer()\n"
        "assert not mf4.deferred()\nimport can\nassert can.io.mf4.asammdf is asammdf\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env_with(tmp_path / "lib"), capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is None, reason="needs asammdf (mf4)")
def test_the_broker_of_the_rig_writes_an_mf4_log(tmp_path: Path) -> None:
    """``bus serve`` is one of the rig's processes (asammdf deferred): its .mf4 log is python-
    can's, read back whole (as tests/nodes/test_other_interfaces.py reads a .blf)."""
    import can

    from canflock.sim_bus.url import open_bus

    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp_path)}
    log = tmp_path / "seg4.mf4"
    broker = subprocess.Popen(
        [sys.executable, "-m", "canflock.cli", "bus", "serve", "seg4", "--log", str(log), "-q"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        url = f"simbus:{tmp_path / 'seg4.sock'}?connect_timeout=120"
        with open_bus(f"{url}&name=a") as a, open_bus(f"{url}&name=b") as b:
            for i in range(3):
                a.send(can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False))
            assert all(b.recv(timeout=30) is not None for _ in range(3))
    finally:
        broker.send_signal(signal.SIGINT)
        _, err = broker.communicate(timeout=120)
    assert broker.returncode == 0, err
    assert [m.arbitration_id for m in can.LogReader(log)] == [0x300, 0x301, 0x302]
