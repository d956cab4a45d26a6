"""``canflock reproduce``: the paper's simulation section, under every named reading.

Runs Experiment 1 (fixed parameters, APF) and Experiment 2 (varying parameters, APF + SMC
against APF) for parameter sets A, B, C under the variation readings literal, b1, rel10 and km,
scores every run in the four sync-error readings, and writes into an output folder:

- ``figures/``: the paper's Figs. 4-12 for every set and reading, plus figures the paper lacks;
- ``results.json``: every run with its inputs, metrics and robustness check;
- ``report.md``: the paper's claims beside the measured values, and the findings;
- ``recording.rrd``: the headline run (Experiment 2, set A, b1, APF+SMC) as the rig's rerun
  recording (``canflock.studies.reproduce.recording``), and ``figures/recording.png``, its
  screenshot by ``canflock snapshot`` (skipped, and said so in the report, without a viewer
  that can render).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from canflock.control.controllers import APF, APFSMC
from canflock.control.metrics import Summary
from canflock.control.plants import PlantModel
from canflock.control.robustness import Robustness
from canflock.control.scenario import Scenario
from canflock.control.simulate import Trajectory, robustness, simulate_batch
from canflock.control.variation import Variation
from canflock.rig import scenario_file
from canflock.studies.reproduce.design import (
    B_FORMS,
    BASELINES,
    EXP2_READINGS,
    HEADLINE,
    PAPER,
    RECORDING,
    RECORDING_HZ,
    RECORDING_PNG,
    SETS,
    Progress,
)
from canflock.studies.reproduce.findings import findings
from canflock.studies.reproduce.report import report


@dataclass
class Run:
    """One simulated run and its scores."""

    experiment: str
    set_name: str
    reading: str
    b_form: str
    label: str
    scenario: Scenario
    traj: Trajectory | None = None
    summary: Summary | None = None
    robust: Robustness | None = None

    def record(self) -> dict[str, Any]:
        """JSON-ready description of the run."""
        assert self.summary is not None and self.robust is not None
        s = self.scenario
        return {
            "experiment": self.experiment,
            "set": self.set_name,
            "reading": self.reading,
            "b_form": self.b_form,
            "controller_label": self.label,
            "controller": {"kind": s.controller.kind, **_plain(s.controller)},
            "duration_s": s.duration_s,
            "control_hz": s.rates.control_hz,
            "substeps": s.rates.substeps,
            "metrics": self.summary.as_dict(),
            "robustness": self.robust.as_dict(),
        }


def _plain(obj: Any) -> dict[str, Any]:
    return {k: getattr(obj, k) for k in obj.__dataclass_fields__ if k != "kind"}


def apf_of(ctrl: APFSMC) -> APF:
    """The APF controller with the same field (k = k1, d, d1, rho2, dead zone)."""
    return APF(
        k=ctrl.k1, d=ctrl.d, d1=ctrl.d1, rho2=ctrl.rho2, dead_zone=ctrl.dead_zone, u_max=ctrl.u_max
    )


def boundary_layer_of(ctrl: APFSMC, b_max: float, dt: float) -> APFSMC:
    """APF+SMC with sat(s/phi), phi chosen so that b k2 Ts / phi <= 1 (stable, see notes)."""
    return dataclasses.replace(ctrl, switching="sat", phi=max(0.05, b_max * ctrl.k2 * dt))


def _with_reading(base: Scenario, reading: str, b_form: str | None = None) -> Scenario:
    plant = PlantModel(model=base.plant.model, b_form=b_form, inductance_h=base.plant.inductance_h)  # type: ignore[arg-type]
    return base.replace(variation=Variation(reading), plant=plant)  # type: ignore[arg-type]


def plan() -> list[Run]:
    """Every run of the reproduction."""
    runs: list[Run] = []
    for set_name, preset in SETS.items():
        base = scenario_file.load(preset)
        smc = base.controller
        assert isinstance(smc, APFSMC)
        for form in B_FORMS:  # Experiment 1: fixed parameters
            s = _with_reading(base, "none", form)
            runs.append(Run("exp1", set_name, "none", form, "apf", s.with_controller(apf_of(smc))))
            runs.append(Run("exp1", set_name, "none", form, "apf_smc", s))
        for reading in EXP2_READINGS:  # Experiment 2: varying parameters
            s = _with_reading(base, reading)
            b_max = float(np.max(s.nominal_b()) + (10.0 if reading in ("literal", "km") else 1.0))
            runs.append(Run("exp2", set_name, reading, s.b_form, "apf_smc", s))
            runs.append(
                Run("exp2", set_name, reading, s.b_form, "apf", s.with_controller(apf_of(smc)))
            )
            runs.append(
                Run(
                    "exp2",
                    set_name,
                    reading,
                    s.b_form,
                    "apf_smc_sat",
                    s.with_controller(boundary_layer_of(smc, b_max, s.dt)),
                )
            )
    base_a = scenario_file.load(SETS["A"])
    for reading in ("none", *EXP2_READINGS):
        s = _with_reading(base_a, reading)
        for label, ctrl in BASELINES.items():
            runs.append(Run("baseline", "A", reading, s.b_form, label, s.with_controller(ctrl)))
    long = base_a.replace(duration_s=20.0)  # J against the horizon
    for label, ctrl in (("apf_smc", base_a.controller), ("apf", apf_of(base_a.controller))):  # type: ignore[arg-type]
        runs.append(Run("horizon", "A", "b1", "paper", label, long.with_controller(ctrl)))
    return runs


@dataclass
class Reproduction:
    """All runs and the files written."""

    runs: list[Run]
    out: Path
    files: list[Path] = field(default_factory=list)
    recording: Recording | None = None

    def find(
        self, experiment: str, set_name: str, reading: str, label: str, b_form: str | None = None
    ) -> Run:
        """The run with these coordinates."""
        for r in self.runs:
            if (r.experiment, r.set_name, r.reading, r.label) == (
                experiment,
                set_name,
                reading,
                label,
            ) and (b_form is None or r.b_form == b_form):
                return r
        raise KeyError((experiment, set_name, reading, label, b_form))

    def on_set_a(self, reading: str, label: str) -> Run:
        """The set A rig (10 s) under a reading with any controller: a baseline run, or the
        Experiment 1 (reading none, paper form) or Experiment 2 run of APF / APF+SMC."""
        if label in BASELINES:
            return self.find("baseline", "A", reading, label)
        if reading == "none":
            return self.find("exp1", "A", "none", label, "paper")
        return self.find("exp2", "A", reading, label)


@dataclass(frozen=True)
class Recording:
    """The headline run's .rrd, its screenshot, or why there is none."""

    rrd: Path
    png: Path | None
    problem: str | None = None
    renderer: str | None = None  # how the PNG was made (``Snapshot.describe``)


def record_headline(rep: Reproduction) -> Recording:
    """Write the HEADLINE run to rep.out / RECORDING and its screenshot to RECORDING_PNG.

    A snapshot that fails (no viewer binary, no Vulkan driver) is no failure of the
    reproduction: the Recording says why, and the .rrd is there all the same.
    """
    from canflock.recording import snapshot as snap
    from canflock.studies.reproduce.recording import record_trajectory

    run = rep.find(*HEADLINE)
    assert run.traj is not None
    name = "reproduce-" + "-".join(HEADLINE)
    rrd = record_trajectory(run.traj, name, rep.out / RECORDING, RECORDING_HZ)
    png = rep.out / RECORDING_PNG
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)  # no stale picture of an earlier run beside a failed one
    try:
        shot = snap.take_snapshot(rrd, png)
    except (snap.SnapshotError, OSError) as exc:
        return Recording(rrd, None, " ".join(str(exc).split()) or type(exc).__name__)
    return Recording(rrd, png, renderer=shot.describe())


def run_all(runs: list[Run], progress: Progress | None = None) -> None:
    """Simulate and score every run (in one batch per shape)."""
    for run, traj in zip(runs, simulate_batch([r.scenario for r in runs]), strict=True):
        run.traj = traj
        run.summary = traj.summary()
        run.robust = robustness(traj)
        if progress:
            progress("simulating", 1)


def reproduce(
    out: Path, progress: Progress | None = None, figures: bool = True, recording: bool = True
) -> Reproduction:
    """Run everything and write figures, the headline run's recording (``recording``),
    results.json and report.md into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    runs = plan()
    rep = Reproduction(runs, out)
    run_all(runs, progress)
    if figures:
        from canflock.studies.reproduce.figures import draw_all

        rep.files += draw_all(rep, progress)
    if recording:
        if progress:
            progress("recording", 0)
        rep.recording = record_headline(rep)
        rep.files += [p for p in (rep.recording.rrd, rep.recording.png) if p is not None]
        if progress:
            progress("recording", 1)
    found = findings(rep)
    results = {
        "paper_claims": PAPER,
        "runs": [r.record() for r in runs],
        "findings": [f.as_dict() for f in found],
    }
    (out / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    (out / "report.md").write_text(report(rep, found))
    rep.files += [out / "results.json", out / "report.md"]
    return rep


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
