"""`canflock reproduce` as a real process: results table and findings with numbers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_reproduce")


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("reproduce")
    # the recording and its picture: tests/studies/test_reproduce_recording.py; the figures
    # (0.5 s of drawing each, 89 of them): test_reproduce_report.py draws them all without
    # rendering, test_reproduce_figures.py renders each kind, CI runs `./dev reproduce`
    command = ["reproduce", "--out", str(folder), "--no-recording", "--no-figures"]
    done = subprocess.run(
        [sys.executable, "-m", "canflock.cli", *command],
        check=False,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    assert "report:" in done.stdout
    return folder


def test_results_put_paper_claims_beside_measured_values(out: Path) -> None:
    data = json.loads((out / "results.json").read_text())
    assert data["paper_claims"]["exp2"]["apf_smc"]["J"] == 0.009
    runs = {
        (r["experiment"], r["set"], r["reading"], r["controller_label"]): r for r in data["runs"]
    }
    smc = runs[("exp2", "A", "b1", "apf_smc")]["metrics"]
    apf = runs[("exp2", "A", "b1", "apf")]["metrics"]
    assert smc["J"] == pytest.approx(0.009, rel=0.05)
    assert apf["J"] == pytest.approx(0.075, rel=0.05)
    assert set(smc["J_by_reading"]) == {"stop", "wrap", "lead", "track"}
    lit = runs[("exp2", "A", "literal", "apf_smc")]
    assert lit["robustness"]["b_crosses_zero_at_s"] == pytest.approx(3.38, abs=0.01)
    assert lit["robustness"]["condition_holds"] is False


def test_report_states_findings_with_numbers(out: Path) -> None:
    report = (out / "report.md").read_text()
    assert "J1 = 0.009" in report and "J2 = 0.075" in report
    for title in (
        "makes b negative",
        "APF alone cannot settle",
        "J depends on the horizon",
        "reproduces the paper's J pair",
        "chattering",
        "Eq. 21",
    ):
        assert title in report
    assert "3.380 s" in report  # first zero of b under the literal reading
    findings = json.loads((out / "results.json").read_text())["findings"]
    horizon = next(f for f in findings if "horizon" in f["title"])["numbers"]["J_by_horizon"]["apf"]
    assert horizon["3"] < horizon["10"] < horizon["20"]  # J grows with the horizon
    assert "](figures/" not in report and not (out / "figures").exists()  # --no-figures
    assert "The same run in the rig's rerun view" not in report  # --no-recording
    assert not (out / "recording.rrd").exists()
