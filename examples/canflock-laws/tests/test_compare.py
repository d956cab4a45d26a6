"""``canflock-laws-compare`` (examples/canflock-laws, canflock_laws.compare) as a real process:
a --quick run writes the report, its numbers and the figure, and the numbers say what the laws
claim: super-twisting switches u far less often than APF + SMC, and a bus delay costs APF + SMC
some J."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

LAWS = ("apf", "apf_smc", "super_twisting", "consensus")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

#: a subprocess that may compile the laws' kernels on a cold cache (tens of seconds)
pytestmark = pytest.mark.slow


def command() -> list[str]:
    """The console script beside this interpreter, else the module (same code)."""
    script = Path(sys.executable).with_name("canflock-laws-compare")
    found = script if script.exists() else shutil.which("canflock-laws-compare")
    return [str(found)] if found else [sys.executable, "-m", "canflock_laws.compare"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*command(), *args], check=False, capture_output=True, text=True, timeout=900
    )


def test_quick_comparison_writes_report_numbers_and_figure(tmp_path: Path) -> None:
    out = tmp_path / "compare"
    done = run("--quick", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert f"report: {out / 'compare.md'}" in done.stdout

    data = json.loads((out / "compare.json").read_text())
    assert set(data["lockstep"]) == set(LAWS) and set(data["delay_sweep"]) == set(LAWS)
    for name in LAWS:
        J = data["lockstep"][name]["J"]
        assert J is not None and math.isfinite(J) and J > 0, name
        assert all(r["J"] is not None and math.isfinite(r["J"]) for r in data["delay_sweep"][name])

    # the point of the second-order sliding mode: u no longer switches at every period
    lock = data["lockstep"]
    assert lock["super_twisting"]["switches_per_s"] < lock["apf_smc"]["switches_per_s"]
    assert lock["super_twisting"]["tv_u_per_s"] < lock["apf_smc"]["tv_u_per_s"]

    # a bus delay does not help APF + SMC
    smc = sorted(data["delay_sweep"]["apf_smc"], key=lambda r: r["delay_ms"])
    assert smc[0]["delay_ms"] == 0.0 and smc[-1]["delay_ms"] > 0.0
    assert smc[-1]["J"] >= smc[0]["J"]

    assert (out / "j_vs_delay.png").read_bytes()[:8] == PNG_MAGIC
    report = (out / "compare.md").read_text()
    assert "## Lockstep simulator" in report and "## Added bus delay, virtual mode" in report
    assert "j_vs_delay.png" in report


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (("--delays-ms", "-1"), "--delays-ms"),
        (("--duration", "0"), "--duration"),
        (("--no-such-option",), "unrecognized"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    tmp_path: Path, args: tuple[str, ...], names: str
) -> None:
    done = run(*args, "--out", str(tmp_path / "never"))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0], done.stderr
    assert not (tmp_path / "never").exists()
