"""The two ways the rig starts a process: forked from the fork server, or a new interpreter.
Both give the same process: command line, environment, log, exit codes and signals."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from canflock.nodes.launch import MODES, Launcher, command
from tests.waiting import wait_for


@pytest.fixture(scope="module")
def launchers() -> dict[str, Launcher]:
    return {mode: Launcher(mode) for mode in MODES}  # type: ignore[arg-type]


@pytest.mark.parametrize("mode", MODES)
def test_a_process_has_the_command_line_the_environment_and_the_signals_of_its_own(
    mode: str, launchers: dict[str, Launcher], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the environment as it is at start (set after the fork server started): the broker's
    # socket goes into CANFLOCK_RUN_DIR
    monkeypatch.setenv("CANFLOCK_RUN_DIR", str(tmp_path))
    argv = ["bus", "serve", "seg", "--stats-out", str(tmp_path / "bus.json")]
    with (tmp_path / "bus.log").open("ab") as log:
        proc = launchers[mode].start(argv, log)
        wait_for((tmp_path / "seg.sock").exists, what="the broker's socket")
        assert proc.poll() is None and proc.returncode is None
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().decode().rstrip("\0")
        assert cmdline.split("\0") == command(argv) or cmdline == " ".join(command(argv))
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(timeout=0.05)
        proc.send_signal(signal.SIGTERM)  # the broker stops cleanly: statistics, exit 0
        assert proc.wait(timeout=60) == 0 and proc.returncode == 0
    assert (tmp_path / "bus.json").exists()
    proc.kill()  # after the end: nothing (as Popen)


@pytest.mark.parametrize("unbuffered", ["", "1"])
@pytest.mark.parametrize("mode", MODES)
def test_exit_codes_output_and_kills_are_those_of_the_command(
    mode: str,
    unbuffered: str,
    launchers: dict[str, Launcher],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("PYTHONUNBUFFERED", unbuffered)  # the output is there either way
    log_path = tmp_path / "motor.log"
    log_path.write_bytes(b"before\n")  # a restarted node's log goes on
    with log_path.open("ab") as log:
        bad = launchers[mode].start(["motor", "--id", "0", "set-a", "--bus", "virtual:x"], log)
        assert bad.wait(timeout=60) == 2  # wrong usage: one line on stderr, exit 2
    text = log_path.read_text()
    assert text.startswith("before\n") and "canflock: --id 0" in text, text
    assert "Traceback" not in text
    with (tmp_path / "bus.log").open("ab") as log:
        proc = launchers[mode].start(["bus", "serve", str(tmp_path / "k.sock")], log)
        wait_for((tmp_path / "k.sock").exists, what="the broker's socket")
        proc.kill()
        assert proc.wait(timeout=60) == -signal.SIGKILL


def test_a_bad_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="launch mode 'spawn': one of fork, exec"):
        Launcher("spawn")  # type: ignore[arg-type]


def test_the_preload_starts_no_thread_and_leaves_rerun_to_the_recorder() -> None:
    """The fork server forks from the state this import leaves: no thread of its own (a lock
    held by another thread at the fork stays held in every node), no tokio runtime (rerun's),
    only numpy's OpenBLAS worker, which OpenBLAS stops for a fork; and what it imported frozen
    (gc.freeze), so that a node's garbage collection does not copy the shared pages."""
    code = (
        "import gc, os, sys, threading\n"
        "import canflock.nodes.preload\n"
        "comm = [open(f'/proc/self/task/{t}/comm').read().strip()\n"
        "        for t in os.listdir('/proc/self/task')]\n"
        "print(threading.active_count(), sorted(set(comm)), 'rerun' in sys.modules,\n"
        "      'zenoh' in sys.modules, 'canflock.nodes.motor' in sys.modules,\n"
        "      gc.get_freeze_count() > 10000)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[0] == "1 ['python'] False True True True", out
    assert out.stderr == "", out.stderr  # the preload did not fail


def test_a_script_without_a_main_guard_runs_once(tmp_path: Path) -> None:
    """A user's script that starts a node at its top level: the node does not import the
    script again (multiprocessing's habit), so the script runs once and the node runs."""
    script = tmp_path / "mine.py"
    script.write_text(
        "import sys\n"
        "print('top', flush=True)\n"
        "from canflock.nodes.launch import Launcher\n"
        "with open(sys.argv[1], 'ab') as log:\n"
        "    proc = Launcher('fork').start(['scenario', 'show', 'set-a'], log)\n"
        "print('exit', proc.wait(timeout=120), flush=True)\n"
    )
    log = tmp_path / "node.log"
    done = subprocess.run(
        [sys.executable, str(script), str(log)],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.stdout == "top\nexit 0\n", (done.stdout, done.stderr)
    assert "set-a" in log.read_text()
