"""Bad command lines: one clear message naming what is wrong, exit code 2, nothing started.

Every case runs the CLI as a real process in a session of its own (``start_new_session``),
in an empty folder with its own simulated-bus directory, and checks afterwards: exit code 2,
no traceback, the last line of stderr names the option or path, the output it was given does
not exist, no simulated bus socket was created and no process of its session is left.
Commands that neither block nor start processes when their input is wrong are run in-process.
Bad scenario and sweep files: ``tests/test_cli_bad_files.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest

from canflock.cli.main import main

TIMEOUT_S = 120  # a bound for a hung process, not a timing assertion


def prepare(tmp: Path) -> None:
    """The inputs the cases refer to: {t}/file (a regular file), {t}/folder, and a few files."""
    (tmp / "file").write_text("not a folder\n")
    (tmp / "folder").mkdir()
    (tmp / "not-toml.toml").write_text("x = [\n")
    (tmp / "latin1.toml").write_bytes(b"\xff\xfe[scenario]\n")
    (tmp / "bad-url.toml").write_text('extends = "set-a"\n[bus]\nurl = "nope"\n')


def expand(args: Sequence[str], tmp: Path) -> list[str]:
    return [a.replace("{t}", str(tmp)) for a in args]


def survivors(pgid: int) -> list[int]:
    """Processes still in the process group ``pgid``."""
    left = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if os.getpgid(int(entry)) == pgid:
                    left.append(int(entry))
            except ProcessLookupError:
                pass
    return left


def check_message(err: str, needles: Sequence[str]) -> None:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert lines, "no message on stderr"
    last = lines[-1]
    assert last.startswith("canflock"), err
    for needle in needles:
        assert needle in last, err
    assert len(err) < 2000, err


def check_nothing_left(tmp: Path, absent: Sequence[str]) -> None:
    for path in absent:
        assert not (tmp / path).exists(), f"{path} was created"
    assert not (tmp / "runs").exists(), "a default run folder was created"
    assert not list((tmp / "bus-run").glob("*")), "a simulated bus was started"


# (id, arguments, what the message names, paths that must not exist afterwards)
PROCESS_CASES: list[tuple[str, list[str], list[str], list[str]]] = [
    ("demo-duration-negative", ["demo", "--duration", "-1", "--out", "{t}/run"], ["--duration"], ["run"]),
    ("demo-duration-type", ["demo", "--duration", "abc", "--out", "{t}/run"], ["--duration"], ["run"]),
    ("demo-followers-beyond-dbc", ["demo", "--followers", "17", "--out", "{t}/run"], ["motors", "17"], ["run"]),
    ("demo-out-is-file", ["demo", "--out", "{t}/file"], ["--out", "file"], []),
    ("demo-unknown-scenario", ["demo", "{t}/missing.toml", "--out", "{t}/run"], ["missing.toml"], ["run"]),
    ("demo-followers-zero", ["demo", "--followers", "0", "--out", "{t}/run"], ["--followers"], ["run"]),
    ("demo-bad-bus", ["demo", "--bus", "nope:x", "--out", "{t}/run"], ["--bus", "nope"], ["run"]),
    ("demo-bus-log-format", ["demo", "--bus-log-format", "db", "--out", "{t}/run"], ["--bus-log-format", ".db"], ["run"]),
    ("demo-bus-log-rotate", ["demo", "--bus-log-rotate", "10m", "--out", "{t}/run"], ["--bus-log-rotate", "'10m' has an unknown unit"], ["run"]),
    ("demo-bus-url-in-file", ["demo", "{t}/bad-url.toml", "--out", "{t}/run"], ["bus.url"], ["run"]),
    ("demo-out-under-file", ["demo", "--out", "{t}/file/run"], ["--out", "file"], ["file/run"]),
    ("demo-view-bad-url", ["demo", "--view", "nope", "--out", "{t}/run"], ["--view", "nope"], ["run"]),
    ("leader-bad-bus", ["leader", "set-a", "--bus", "nope:x"], ["--bus"], []),
    ("motor-id-zero", ["motor", "--id", "0", "set-a"], ["--id 0", "1..4"], []),
    ("bridge-bad-bus", ["bridge", "set-a", "--bus", "nope:x"], ["--bus"], []),
    ("gateway-bad-bus", ["gateway", "--bus", "nope:x"], ["--bus"], []),
    ("supervise-log-under-file", ["supervise", "set-a", "--log", "{t}/file/bus.log"], ["--log"], []),
    ("supervise-log-suffix", ["supervise", "set-a", "--log", "{t}/bus.xyz"], ["--log", ".xyz"], ["bus.xyz"]),
    ("supervise-log-rotate", ["supervise", "set-a", "--log", "{t}/bus.log", "--log-rotate", "1h,2h"], ["--log-rotate", "two spans"], ["bus.log"]),
    ("record-bad-endpoint", ["record", "--out", "{t}/x.rrd", "--followers", "4", "--connect", "bogus"], ["bogus"], ["x.rrd"]),
    ("view-bad-viewer-url", ["view", "--followers", "4", "--connect-viewer", "nope"], ["nope"], []),
    ("zenoh-router-bad-endpoint", ["zenoh-router", "--connect", "bogus"], ["bogus"], []),
    ("bus-serve-stats-out-folder", ["bus", "serve", "x", "--stats-out", "{t}/folder"], ["--stats-out"], []),
    ("snapshot-rrd-is-folder", ["snapshot", "{t}/folder", "{t}/x.png"], ["folder"], ["x.png"]),
    ("snapshot-png-is-folder", ["snapshot", "{t}/file", "{t}/folder"], ["folder"], []),
    ("vcan-vm-cpus-zero", ["vcan-vm", "--cpus", "0", "--", "true"], ["--cpus"], []),
    ("vcan-vm-rwdir-under-file", ["vcan-vm", "--rwdir", "{t}/file/x", "--", "true"], ["--rwdir"], []),
]  # fmt: skip


@pytest.mark.parametrize(
    ("args", "needles", "absent"),
    [pytest.param(a, n, x, id=i) for i, a, n, x in PROCESS_CASES],
)
def test_bad_command_line_starts_nothing(
    tmp_path: Path, args: list[str], needles: list[str], absent: list[str]
) -> None:
    prepare(tmp_path)
    (tmp_path / "bus-run").mkdir()
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp_path / "bus-run"), "NO_COLOR": "1"}
    env.pop("ZENOH_CONFIG", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "canflock.cli", *expand(args, tmp_path)],
        cwd=tmp_path,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        left = survivors(proc.pid)
        if proc.poll() is None or left:
            os.killpg(proc.pid, 9)
    assert proc.returncode == 2, err
    check_message(err, [n.replace("{t}", str(tmp_path)) for n in needles])
    assert not left, f"processes left behind: {left}"
    check_nothing_left(tmp_path, absent)


# The rest in-process: they fail before they open a bus, a zenoh session or a file.
INPROCESS_CASES: list[tuple[str, list[str], list[str], list[str]]] = [
    ("leader-out-under-file", ["leader", "set-a", "--out", "{t}/file/x"], ["--out"], []),
    ("motor-id-beyond", ["motor", "--id", "5", "set-a"], ["--id 5", "1..4"], []),
    ("motor-id-type", ["motor", "--id", "x", "set-a"], ["--id"], []),
    ("motor-id-missing", ["motor", "set-a"], ["--id"], []),
    ("bridge-rate-type", ["bridge", "set-a", "--rate", "abc"], ["--rate"], []),
    ("bridge-rate-zero", ["bridge", "set-a", "--rate", "0"], ["--rate"], []),
    ("bridge-bus-url-in-file", ["bridge", "{t}/bad-url.toml"], ["bus.url"], []),
    ("gateway-batch-negative", ["gateway", "--bus", "simbus:x", "--batch-us", "-1"], ["--batch-us"], []),
    ("gateway-bad-filter", ["gateway", "--bus", "simbus:x", "--to-zenoh", "zz"], ["zz"], []),
    ("gateway-out-is-file", ["gateway", "--bus", "simbus:x", "--out", "{t}/file"], ["--out"], []),
    ("supervise-duration-negative", ["supervise", "set-a", "--duration", "-1"], ["--duration"], []),
    ("supervise-start-timeout-zero", ["supervise", "set-a", "--start-timeout", "0"], ["--start-timeout"], []),
    ("supervise-bad-bus", ["supervise", "set-a", "--bus", "simbus:a b"], ["a b"], []),
    ("record-followers-zero", ["record", "--out", "{t}/x.rrd", "--followers", "0"], ["--followers"], ["x.rrd"]),
    ("record-out-under-file", ["record", "--out", "{t}/file/x.rrd", "--followers", "4"], ["file"], []),
    ("zenoh-router-public-listen", ["zenoh-router", "--listen", "tcp/0.0.0.0:7447"], ["tcp/0.0.0.0:7447"], []),
    ("zenoh-router-missing-config", ["zenoh-router", "--zenoh-config", "{t}/missing.json5"], ["missing.json5"], []),
    ("bus-serve-bitrate-zero", ["bus", "serve", "x", "--bitrate", "0"], ["--bitrate"], []),
    ("bus-serve-duration-negative", ["bus", "serve", "x", "--duration", "-1"], ["--duration"], []),
    ("bus-serve-log-under-file", ["bus", "serve", "x", "--log", "{t}/file/bus.log"], ["--log"], []),
    ("bus-serve-log-suffix", ["bus", "serve", "x", "--log", "{t}/bus.db"], ["--log", ".db", ".blf"], ["bus.db"]),
    ("bus-serve-log-rotate", ["bus", "serve", "x", "--log", "{t}/bus.log", "--log-rotate", "1"], ["--log-rotate", "'1' has no unit"], ["bus.log"]),
    ("simulate-out-under-file", ["simulate", "set-a", "--out", "{t}/file/x"], ["--out"], []),
    ("simulate-set-wrong-type", ["simulate", "set-a", "--set", "rates.control_hz=abc"], ["rates.control_hz"], []),
    ("simulate-set-no-value", ["simulate", "set-a", "--set", "rates.control_hz"], ["--set"], []),
    ("simulate-set-not-a-table", ["simulate", "set-a", "--set", "scenario.name.x=1"], ["scenario.name.x"], []),
    ("simulate-missing-scenario", ["simulate", "{t}/missing.toml", "--out", "{t}/o"], ["missing.toml"], ["o"]),
    ("simulate-scenario-is-folder", ["simulate", "{t}/folder"], ["folder"], []),
    ("simulate-not-toml", ["simulate", "{t}/not-toml.toml"], ["not-toml.toml", "TOML"], []),
    ("simulate-not-utf8", ["simulate", "{t}/latin1.toml"], ["latin1.toml"], []),
    ("scenario-check-missing", ["scenario", "check", "{t}/missing.toml"], ["missing.toml"], []),
    ("scenario-check-bus-url", ["scenario", "check", "{t}/bad-url.toml"], ["bus.url"], []),
    ("scenario-show-bus-url", ["scenario", "show", "{t}/bad-url.toml"], ["bus.url"], []),
    ("scenario-no-verb", ["scenario"], ["scenario"], []),
    ("bus-analyze-bitrate-zero", ["bus", "analyze", "set-a", "--bitrate", "0"], ["--bitrate"], []),
    ("bus-analyze-bitrate-type", ["bus", "analyze", "set-a", "--bitrate", "abc"], ["--bitrate"], []),
    ("bus-stats-bad-name", ["bus", "stats", "a b"], ["a b"], []),
    ("bus-stats-no-broker", ["bus", "stats", "nobroker"], ["nobroker"], []),
    ("experiment-jobs-zero", ["experiment", "loss", "--jobs", "0", "--out", "{t}/o"], ["--jobs"], ["o"]),
    ("experiment-jobs-type", ["experiment", "loss", "--jobs", "x", "--out", "{t}/o"], ["--jobs"], ["o"]),
    ("experiment-repetitions-zero", ["experiment", "loss", "--repetitions", "0", "--out", "{t}/o"], ["--repetitions"], ["o"]),
    ("experiment-bad-mode", ["experiment", "loss", "--mode", "warp", "--out", "{t}/o"], ["--mode"], ["o"]),
    ("experiment-out-is-file", ["experiment", "loss", "--out", "{t}/file"], ["--out"], []),
    ("experiment-out-under-file", ["experiment", "loss", "--out", "{t}/file/o"], ["--out"], []),
    ("experiment-report-missing", ["experiment", "report", "{t}/missing"], ["missing"], ["missing"]),
    ("experiment-report-no-dir", ["experiment", "report"], ["DIR"], []),
    ("experiment-list-extra", ["experiment", "list", "extra"], ["extra"], []),
    ("reproduce-out-is-file", ["reproduce", "--out", "{t}/file"], ["--out"], []),
    ("reproduce-out-under-file", ["reproduce", "--out", "{t}/file/o"], ["--out"], []),
    ("vcan-up-bad-name", ["vcan", "up", "bad name!"], ["bad name!"], []),
    ("vcan-status-too-long", ["vcan", "status", "waytoolonginterfacename"], ["waytoolonginterfacename"], []),
    ("vcan-vm-timeout-negative", ["vcan-vm", "--timeout", "-1", "--", "true"], ["--timeout"], []),
    ("vcan-vm-bad-memory", ["vcan-vm", "--memory", "lots", "--", "true"], ["--memory"], []),
    ("vcan-vm-bad-interface", ["vcan-vm", "--interface", "a b", "--", "true"], ["a b"], []),
    ("vcan-vm-no-command", ["vcan-vm"], ["--"], []),
    ("unknown-command", ["warp"], ["warp"], []),
]  # fmt: skip


def run_in_process(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        code = main(args)
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code if isinstance(exc.code, int) else 1
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "needles", "absent"),
    [pytest.param(a, n, x, id=i) for i, a, n, x in INPROCESS_CASES],
)
def test_bad_command_line_in_process(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    needles: list[str],
    absent: list[str],
) -> None:
    prepare(tmp_path)
    (tmp_path / "bus-run").mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CANFLOCK_RUN_DIR", str(tmp_path / "bus-run"))
    code, err = run_in_process(expand(args, tmp_path), capsys)
    assert code == 2, err
    check_message(err, needles)
    check_nothing_left(tmp_path, absent)
