"""`canflock reproduce` as a real process: figures, results table and findings with numbers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_reproduce")

PAPER_FIGS = (
    "fig08_M1_apf_smc",
    "fig09_M1_apf",
    "fig10_tracking_errors",
    "fig11_sync_errors",
    "fig12_positions_apf_smc",
)


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("reproduce")
    done = subprocess.run(
        # the recording and its picture: tests/studies/test_reproduce_recording.py
        [sys.executable, "-m", "canflock.cli", "reproduce", "--out", str(folder), "--no-recording"],
        check=False,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    assert "report:" in done.stdout
    return folder


def test_figures_for_every_set_and_reading(out: Path) -> None:
    for s in "ABC":
        for form in ("paper", "km"):
            for name in (
                "fig04_position_M1",
                "fig05_tracking_error_M1",
                "fig06_tracking_errors",
                "fig07_sync_errors",
            ):
                assert (
                    out / "figures" / "exp1" / f"{s}-{form}" / f"{name}.png"
                ).stat().st_size > 10_000
        for reading in ("literal", "b1", "rel10", "km"):
            for name in PAPER_FIGS:
                path = out / "figures" / "exp2" / f"{s}-{reading}" / f"{name}.png"
                assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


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
    for rel in ("figures/exp2/A-b1/fig10_tracking_errors.png", "figures/extra/b_of_t.png"):
        assert f"]({rel})" in report and (out / rel).exists()
    assert "The same run in the rig's rerun view" not in report  # --no-recording
    assert not (out / "recording.rrd").exists()
