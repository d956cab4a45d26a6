"""report.md of ``canflock reproduce``: the paper's claims beside the measured values.

``report_data`` gathers the report's data (tables as rows of formatted cells, the findings,
the figures written, the recording) and ``report.md.j2`` lays it out; ``report`` does both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from canflock.control.metrics import SYNC_READINGS
from canflock.studies.report import render, template
from canflock.studies.reproduce.design import (
    B_FORMS,
    BASELINES,
    EXP2_READINGS,
    PAPER,
    PAPER_EXP2,
    RECORDING,
    RECORDING_HZ,
    RECORDING_PNG,
    SETS,
    Snapshot,
    Study,
)
from canflock.studies.reproduce.findings import Finding, closest_reading, cost, sig

PACKAGE = "canflock.studies.reproduce"
TEMPLATE = "report.md.j2"

Rows = list[list[str]]

#: the figures shown in the report (path under the output folder, caption), if written
FEATURED = (
    ("figures/exp1/A-paper/fig04_position_M1.png", "Fig. 4: position tracking of M1 (Exp. 1, APF)"),
    ("figures/exp1/A-paper/fig06_tracking_errors.png", "Fig. 6: tracking errors (Exp. 1, APF)"),
    ("figures/exp1/A-paper/fig07_sync_errors.png", "Fig. 7: sync errors (Exp. 1, APF)"),
    ("figures/exp2/A-b1/fig08_M1_apf_smc.png", "Fig. 8: M1 under APF+SMC (Exp. 2, set A, b1)"),
    ("figures/exp2/A-b1/fig09_M1_apf.png", "Fig. 9: M1 under APF (Exp. 2, set A, b1)"),
    ("figures/exp2/A-b1/fig10_tracking_errors.png", "Fig. 10: tracking errors (Exp. 2, set A, b1)"),
    ("figures/exp2/A-b1/fig11_sync_errors.png", "Fig. 11: sync errors (Exp. 2, set A, b1)"),
    (
        "figures/exp2/A-b1/fig12_positions_apf_smc.png",
        "Fig. 12: positions under APF+SMC (set A, b1)",
    ),
    ("figures/extra/b_of_t.png", "b(t) under each reading"),
    ("figures/extra/literal_divergence.png", "Literal reading: divergence while b < 0"),
    ("figures/extra/J_vs_horizon.png", "J against the horizon"),
    ("figures/extra/control_effort.png", "Control effort: sgn against boundary layer"),
    ("figures/extra/controllers_J.png", "J per controller and reading"),
)


def exp2_J(rep: Study) -> Rows:
    """Experiment 2: J1 / J2 (APF+SMC / APF) in every sync reading, per set and reading."""
    rows = []
    for set_name in SETS:
        for reading in EXP2_READINGS:
            smc = rep.find("exp2", set_name, reading, "apf_smc")
            apf = rep.find("exp2", set_name, reading, "apf")
            assert smc.summary and apf.summary
            cells = [
                f"{cost(smc.summary.J_by_reading[r])} / {cost(apf.summary.J_by_reading[r])}"
                for r in SYNC_READINGS
            ]
            rows.append([set_name, reading, smc.b_form, f"{smc.summary.horizon_s:g} s", *cells])
    return rows


def _claim(paper: dict[str, float], key: str) -> str:
    """The paper's value in brackets, if it states one."""
    return f" ({paper[key]})" if paper else ""


def exp2_convergence(rep: Study) -> Rows:
    """Experiment 2: times into 0.05 / 0.01 rad (s, the paper's in brackets) and chattering."""
    rows = []
    for set_name in SETS:
        for reading in EXP2_READINGS:
            for label in ("apf_smc", "apf_smc_sat", "apf"):
                m = rep.find("exp2", set_name, reading, label).summary
                assert m
                paper = PAPER_EXP2.get(label, {})
                rows.append(
                    [
                        set_name,
                        reading,
                        label,
                        f"{sig(float(m.t_track[0.05][0]))} / {sig(float(m.t_track[0.01][0]))}"
                        + _claim(paper, "t_M1_s"),
                        f"{sig(m.t_track_all(0.05))} / {sig(m.t_track_all(0.01))}"
                        + _claim(paper, "t_all_s"),
                        f"{sig(m.t_sync[0.05])} / {sig(m.t_sync[0.01])}"
                        + _claim(paper, "t_sync_s"),
                        f"{m.chattering[0]:.0f}",
                        sig(float(np.max(m.max_abs))),
                    ]
                )
    return rows


def exp1(rep: Study) -> Rows:
    """Experiment 1 (fixed parameters): times into 0.05 / 0.01 rad (s), J, steady error (rad)."""
    rows = []
    for set_name in SETS:
        for form in B_FORMS:
            for label in ("apf", "apf_smc"):
                m = rep.find("exp1", set_name, "none", label, form).summary
                assert m
                rows.append(
                    [
                        set_name,
                        form,
                        label,
                        f"{sig(float(m.t_track[0.05][0]))} / {sig(float(m.t_track[0.01][0]))}",
                        f"{sig(m.t_track_all(0.05))} / {sig(m.t_track_all(0.01))}",
                        cost(m.J_by_reading["stop"]),
                        cost(m.J_by_reading["track"]),
                        f"{float(np.max(m.steady)):.2e}",
                    ]
                )
    return rows


def baselines(rep: Study) -> Rows:
    """The baseline controllers against APF and APF+SMC on the set A rig, per reading."""
    rows = []
    for reading in ("none", *EXP2_READINGS):
        for label in (*BASELINES, "apf", "apf_smc"):
            m = rep.on_set_a(reading, label).summary
            assert m
            rows.append(
                [
                    reading,
                    label,
                    cost(m.J),
                    sig(m.t_track_all(0.01)),
                    sig(m.t_sync[0.01]),
                    f"{m.chattering[0]:.0f}",
                    sig(float(np.max(m.max_abs))),
                ]
            )
    return rows


def _k2(required: float) -> str:
    return "none suffices" if not math.isfinite(required) else f"{required:.3g}"


def robustness(rep: Study) -> Rows:
    """The sufficient reaching condition of APF+SMC (sgn) per set and reading, eq. (18)."""
    rows = []
    for set_name in SETS:
        for reading in EXP2_READINGS:
            rb = rep.find("exp2", set_name, reading, "apf_smc").robust
            assert rb is not None and rb.k2_required is not None and rb.apf_zeta is not None
            assert rb.k2_required_sliding is not None
            rows.append(
                [
                    set_name,
                    reading,
                    f"{float(np.min(rb.b_min)):.3f}",
                    sig(rb.b_crosses_zero_at_s, 4),
                    f"{rb.k2:g}",
                    _k2(float(np.max(rb.k2_required))),
                    _k2(float(np.max(rb.k2_required_sliding))),
                    "yes" if rb.condition_holds else "no",
                    f"{float(np.min(rb.apf_zeta)):.3f}",
                ]
            )
    return rows


def recording(rec: Snapshot | None) -> dict[str, Any] | None:
    """The report's data on the headline run's recording (None: no recording was made)."""
    if rec is None:
        return None
    png = RECORDING_PNG if rec.png is not None else None
    plotted = png is not None and rec.renderer is not None and "matplotlib" in rec.renderer
    return {
        "rrd": RECORDING,
        "png": png,
        "problem": rec.problem,
        "hz": RECORDING_HZ,
        "drawn": rec.renderer if plotted else None,
    }


def report_data(rep: Study, found: Sequence[Finding]) -> dict[str, Any]:
    """Everything report.md.j2 shows, for the reproduction ``rep`` and its findings."""
    return {
        "paper": PAPER,
        "j_columns": [f"J1 / J2 ({r})" for r in SYNC_READINGS],
        "exp2_J": exp2_J(rep),
        "closest": closest_reading(rep)[1],
        "exp2_convergence": exp2_convergence(rep),
        "exp1": exp1(rep),
        "baselines": baselines(rep),
        "robustness": robustness(rep),
        "findings": found,
        "featured": [
            {"path": rel, "caption": caption}
            for rel, caption in FEATURED
            if (rep.out / rel).exists()
        ],
        "recording": recording(rep.recording),
    }


def report(rep: Study, found: Sequence[Finding]) -> str:
    """The Markdown report."""
    return render(PACKAGE, TEMPLATE, **report_data(rep, found))


def recording_section(rec: Snapshot) -> str:
    """The report's section on the headline run in the rig's rerun view (its block alone)."""
    tmpl = template(PACKAGE, TEMPLATE)
    return "".join(tmpl.blocks["recording"](tmpl.new_context({"recording": recording(rec)})))
