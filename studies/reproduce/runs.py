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
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from canflock.control.controllers import (
    APF,
    APFSMC,
    Controller,
    CrossCoupling,
    MasterSlavePID,
    RelativeCoupling,
)
from canflock.control.metrics import SYNC_READINGS, MetricsConfig, Summary, cost_J, sync_errors
from canflock.control.plants import PlantModel
from canflock.control.robustness import Robustness
from canflock.control.scenario import Scenario
from canflock.control.simulate import Trajectory, robustness, simulate_batch
from canflock.control.variation import Variation
from canflock.rig import scenario_file

SETS = {"A": "set-a", "B": "set-b", "C": "set-c"}
EXP2_READINGS = ("literal", "b1", "rel10", "km")
B_FORMS = ("paper", "km")
BANDS = (0.01, 0.05)

#: what the paper states (Section V.A), for the side-by-side tables
PAPER_EXP1 = {"t_M1_s": 2.0}
PAPER_EXP2: dict[str, dict[str, float]] = {
    "apf_smc": {"J": 0.009, "t_M1_s": 0.5, "t_all_s": 0.3, "t_sync_s": 0.4},
    "apf": {"J": 0.075, "t_M1_s": 2.0, "t_all_s": 3.0, "t_sync_s": 2.5},
}
PAPER = {"exp1": PAPER_EXP1, "exp2": PAPER_EXP2}

Progress = Callable[[str, int], None]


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


BASELINES: dict[str, Controller] = {
    "pid": MasterSlavePID(),
    "cross_coupling": CrossCoupling(),
    "relative_coupling": RelativeCoupling(),
}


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


#: the run recorded as the rig's rerun view: (experiment, set, reading, controller)
HEADLINE = ("exp2", "A", "b1", "apf_smc")
RECORDING = "recording.rrd"
RECORDING_PNG = "figures/recording.png"
RECORDING_HZ = 100.0  # the bridge's default output rate


@dataclass(frozen=True)
class Recording:
    """The headline run's .rrd, its screenshot, or why there is none."""

    rrd: Path
    png: Path | None
    problem: str | None = None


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
        snap.snapshot(rrd, png)
    except (snap.SnapshotError, OSError) as exc:
        return Recording(rrd, None, " ".join(str(exc).split()) or type(exc).__name__)
    return Recording(rrd, png)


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
    results = {
        "paper_claims": PAPER,
        "runs": [r.record() for r in runs],
        "findings": [f.as_dict() for f in findings(rep)],
    }
    (out / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    (out / "report.md").write_text(report(rep))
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


# --- findings -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Finding:
    """A statement about the paper, with the numbers behind it."""

    title: str
    text: str
    numbers: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"title": self.title, "text": self.text, "numbers": self.numbers}


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return "never"
    return f"{x:.{digits}g}"


def closest_reading(rep: Reproduction) -> tuple[float, dict[str, Any]]:
    """(distance, coordinates) of the (set, reading, sync reading) closest to the paper's J pair.

    Distance: the larger of |log(J1/0.009)| and |log(J2/0.075)|.
    """
    best: tuple[float, dict[str, Any]] = (math.inf, {})
    for set_name in SETS:
        for reading in EXP2_READINGS:
            smc = rep.find("exp2", set_name, reading, "apf_smc").summary
            apf = rep.find("exp2", set_name, reading, "apf").summary
            assert smc is not None and apf is not None
            for sr in SYNC_READINGS:
                j1, j2 = smc.J_by_reading[sr], apf.J_by_reading[sr]
                if not (math.isfinite(j1) and math.isfinite(j2)) or j1 <= 0 or j2 <= 0:
                    continue
                dist = max(abs(math.log(j1 / 0.009)), abs(math.log(j2 / 0.075)))
                if dist < best[0]:
                    best = (
                        dist,
                        {
                            "set": set_name,
                            "reading": reading,
                            "sync_reading": sr,
                            "J1": j1,
                            "J2": j2,
                        },
                    )
    return best


def decay_rate(traj: Trajectory, band_hi: float = 0.05, band_lo: float = 0.002) -> float:
    """Mean exponential rate of |e1| of M1 while it falls from band_hi to band_lo (1/s)."""
    e = np.abs(traj.theta[0] - traj.theta[1])
    hi = np.flatnonzero(e > band_hi)
    start = hi[-1] + 1 if hi.size else 0
    below = np.flatnonzero(e[start:] < band_lo)
    if below.size == 0 or start >= e.size:
        return math.nan
    stop = start + below[0]
    if stop - start < 3:
        return math.nan
    return float(-np.log(e[stop] / e[start]) / (traj.t[stop] - traj.t[start]))


def findings(rep: Reproduction) -> list[Finding]:
    """What does not hold as printed, with numbers from this run."""
    out: list[Finding] = []
    lit = rep.find("exp2", "A", "literal", "apf_smc")
    lit_apf = rep.find("exp2", "A", "literal", "apf")
    assert lit.robust and lit.summary and lit_apf.summary
    b_bar = float(lit.robust.b_nominal[0])
    t_cross = math.pi + math.asin(b_bar / 10.0)
    neg_len = math.pi - 2 * math.asin(b_bar / 10.0)
    out.append(
        Finding(
            "Experiment 2 as printed makes b negative",
            f"With Delta_b = 10 sin t and the printed b = ku/(J R) = {b_bar:.4f} (M1), b(t) = "
            f"{b_bar:.4f} + 10 sin t first reaches zero at t = pi + asin({b_bar:.4f}/10) = "
            f"{t_cross:.3f} s and stays negative for {neg_len:.3f} s of every 2 pi s "
            f"({100 * neg_len / (2 * math.pi):.1f} %). While b < 0 the input acts backwards and every "
            f"controller is positive feedback: under set A, APF+SMC reaches a max |e| of "
            f"{_fmt(float(np.max(lit.summary.max_abs)))} rad and J = {_fmt(lit.summary.J)} over 10 s; "
            f"APF reaches {_fmt(float(np.max(lit_apf.summary.max_abs)))} rad. The printed figures can "
            f"only come from a horizon shorter than {t_cross:.2f} s (set B's 3 s) or another reading.",
            {
                "b_bar_M1": b_bar,
                "t_first_zero_s": t_cross,
                "negative_span_s": neg_len,
                "sampled_first_zero_s": lit.robust.b_crosses_zero_at_s,
                "max_error_apf_smc_rad": float(np.max(lit.summary.max_abs)),
                "max_error_apf_rad": float(np.max(lit_apf.summary.max_abs)),
                "J_apf_smc": lit.summary.J,
            },
        )
    )
    a1 = rep.find("exp2", "A", "b1", "apf")
    s1 = rep.find("exp2", "A", "b1", "apf_smc")
    e1 = rep.find("exp1", "A", "none", "apf", "paper")
    assert a1.summary and s1.summary and e1.summary and a1.robust
    zeta = a1.robust.apf_zeta
    assert zeta is not None
    out.append(
        Finding(
            "APF alone cannot settle in 2-3 s to a tight band",
            f"APF has no derivative term: near e = 0 the loop is e'' + a e' + b K e = forcing with "
            f"K = k + 1/d^2, damping ratio zeta = {float(np.min(zeta)):.3f}-{float(np.max(zeta)):.3f} for "
            f"set A. Measured (set A, b1): all followers inside 0.05 rad after "
            f"{_fmt(a1.summary.t_track_all(0.05))} s, inside 0.01 rad: "
            f"{_fmt(a1.summary.t_track_all(0.01))}; fixed parameters (Exp. 1): 0.05 rad after "
            f"{_fmt(e1.summary.t_track_all(0.05))} s, 0.01 rad: {_fmt(e1.summary.t_track_all(0.01))}. The "
            f"paper's '2-3 s' only fits the 0.05 rad band. APF+SMC: 0.01 rad after "
            f"{_fmt(s1.summary.t_track_all(0.01))} s.",
            {
                "zeta": [float(z) for z in zeta],
                "apf_t005_s": a1.summary.t_track_all(0.05),
                "apf_t001_s": a1.summary.t_track_all(0.01),
                "exp1_t005_s": e1.summary.t_track_all(0.05),
                "exp1_t001_s": e1.summary.t_track_all(0.01),
                "smc_t001_s": s1.summary.t_track_all(0.01),
            },
        )
    )
    hz = horizon_curves(rep)
    hs = hz["horizons"]
    growth = {
        name: {
            f"{h:g}": round(float(v), 5) for h, v in zip(hs, J, strict=True) if h in (3, 5, 10, 20)
        }
        for name, J in hz["curves"].items()
    }
    apf_J = growth["apf"]
    out.append(
        Finding(
            "J depends on the horizon; the integral to infinity diverges",
            "The paper writes J = 0.25 integral_0^inf sum |E_i| dt. APF leaves a persistent "
            f"oscillation, so its J grows without bound: {apf_J.get('3')} (3 s), {apf_J.get('5')} (5 s), "
            f"{apf_J.get('10')} (10 s), {apf_J.get('20')} (20 s) under set A, b1. APF+SMC levels off "
            f"({growth['apf_smc'].get('10')} at 10 s, {growth['apf_smc'].get('20')} at 20 s). Every J "
            "here states its horizon.",
            {"J_by_horizon": growth},
        )
    )
    dist, best = closest_reading(rep)
    out.append(
        Finding(
            "Which reading reproduces the paper's J pair",
            f"Closest to (J1, J2) = (0.009, 0.075): set {best['set']}, variation reading "
            f"{best['reading']}, sync reading {best['sync_reading']}: J1 = {best['J1']:.4f}, "
            f"J2 = {best['J2']:.4f} (largest log ratio {dist:.3f}). The results table has every "
            "combination.",
            {"distance": dist, **best},
        )
    )
    chat = s1.summary.chattering[0]
    sat = rep.find("exp2", "A", "b1", "apf_smc_sat")
    assert sat.summary and sat.traj and s1.traj
    u = s1.traj.u[0]
    tail = s1.traj.t >= 1.0
    flips = int(np.count_nonzero(np.diff(np.sign(u[tail] - np.median(u[tail]))) != 0))
    out.append(
        Finding(
            "'Almost no chattering' holds for the error, not for u",
            f"With sgn(s), u switches by about 2 k2 = {2 * s1.scenario.controller.k2:g} "  # type: ignore[union-attr]
            f"around its mean {flips / float(s1.traj.t[-1] - 1.0):.0f} times per second after t = 1 s (the "
            f"control rate is {s1.scenario.rates.control_hz:g} Hz); total variation of u: {chat:.0f} per s "
            f"(M1). The boundary layer sat(s/phi) cuts it to {sat.summary.chattering[0]:.1f} per s "
            f"with J = {sat.summary.J:.4f} (sgn: {s1.summary.J:.4f}).",
            {
                "tv_sgn_per_s": float(chat),
                "tv_sat_per_s": float(sat.summary.chattering[0]),
                "switches_per_s": flips / float(s1.traj.t[-1] - 1.0),
                "J_sgn": s1.summary.J,
                "J_sat": sat.summary.J,
            },
        )
    )
    rb = s1.robust
    assert rb is not None and rb.k2_required is not None and rb.k2_required_sliding is not None
    out.append(
        Finding(
            "The reaching condition (eq. 18) is circular; a sufficient form is conservative",
            "Delta_f of eq. 17 contains k2, so eq. 18 cannot be checked. The sufficient condition "
            "k2 min b(t) >= sup|x_d'' + a x2 + c e2 - b u1| + eta, measured along the run "
            f"(set A, b1), asks for k2 >= {float(np.max(rb.k2_required)):.3g}, and still "
            f"{float(np.max(rb.k2_required_sliding)):.3g} after the reaching time (on the surface "
            f"c e2 = -c^2 e1 is large while e1 decays); set A has k2 = {rb.k2:g} and converges "
            "anyway: the condition is sufficient, not necessary. Under the literal reading b(t) "
            "reaches 0 (delta2 = 10 > b_bar) and no k2 satisfies it.",
            {
                "k2_required": [float(v) for v in rb.k2_required],
                "k2_required_sliding": [float(v) for v in rb.k2_required_sliding],
                "k2": rb.k2,
            },
        )
    )
    rate = decay_rate(s1.traj)
    c = s1.scenario.controller.c  # type: ignore[union-attr]
    out.append(
        Finding(
            "Eq. 21 should start at the reaching time",
            f"On the sliding surface s = 0, e1' = -c e1, so e1(t) = e1(t_r) exp(-c (t - t_r)) from the "
            f"reaching time t_r, not e1(0) exp(-c t). Measured decay rate of |e1| (M1, set A, b1) "
            f"after it enters 0.05 rad: {rate:.1f} 1/s against c = {c:g}.",
            {"decay_rate_1_s": rate, "c": c},
        )
    )
    apf_a = {
        f"{r.reading}/{r.b_form}": float(np.max(r.summary.max_abs))
        for r in rep.runs
        if r.summary and r.experiment in ("exp1", "exp2") and r.set_name == "A" and r.label == "apf"
    }
    lost = {k: v for k, v in apf_a.items() if v >= 0.45 and not k.startswith("literal")}
    kept = {k: v for k, v in apf_a.items() if v < 0.45}
    out.append(
        Finding(
            "The dead zone needs d above the largest error, not just the initial one",
            "f = 0 for |e| >= d: a follower whose error ever exceeds d loses all control. The "
            "initial errors are at most 0.4 rad, but the leader moves away first: under set A "
            f"(d = 0.45) the largest APF error is {max(kept.values()):.3f} rad where the loop "
            f"holds ({', '.join(sorted(kept))}); with the km form of b (b about 14, damping "
            "ratio about 0.035) the first overshoot leaves the field and the error drifts to "
            f"{max(lost.values(), default=0.0):.2f} rad ({', '.join(sorted(lost)) or 'none'}). "
            "Scenario files are refused when d does not exceed the initial errors; "
            "dead_zone = false removes the zone.",
            {"max_error_apf_set_a_rad": apf_a, "d": 0.45},
        )
    )
    return out


def horizon_curves(rep: Reproduction) -> dict[str, Any]:
    """J(H) of the 20 s runs for H = 0.5 .. 20 s."""
    hs = np.arange(0.5, 20.0001, 0.5)
    curves: dict[str, np.ndarray] = {}
    for label in ("apf_smc", "apf"):
        run = rep.find("horizon", "A", "b1", label)
        assert run.traj is not None
        E = sync_errors(run.traj.theta, "stop")
        t = run.traj.t
        w = MetricsConfig().weight_for(run.scenario.n)
        curves[label] = np.array(
            [
                float(
                    cost_J(
                        E[:, : round(h / run.scenario.dt) + 1],
                        t[: round(h / run.scenario.dt) + 1],
                        w,
                    )
                )
                for h in hs
            ]
        )
    return {"horizons": hs, "curves": curves}


# --- report ---------------------------------------------------------------------------------


def _j(x: float) -> str:
    if not math.isfinite(x):
        return "inf"
    return f"{x:.4f}" if x < 10 else f"{x:.3g}"


def _table(header: Iterable[str], rows: Iterable[Iterable[str]]) -> str:
    head = list(header)
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def report(rep: Reproduction) -> str:
    """The Markdown report."""
    parts = [
        "# canflock reproduction of the paper's simulation section",
        "",
        "Zhang et al., *Robust Synchronous Control of Multi-Motor Integrated With Artificial "
        "Potential Field and Sliding Mode Variable Structure*, Section V.A, reproduced with the "
        "lockstep simulator of canflock (RK4 plant, 2 substeps per control period, ZOH control "
        "at 1 kHz, leader theta0 = sin t, followers M1..M4 of Table 1 from -0.1, -0.2, -0.25, "
        "-0.4 rad at rest). Errors: e = theta0 - theta_i; sync readings: stop (E_i = theta_i - "
        "theta_i+1, i = 1..3), wrap (+ theta4 - theta1), lead (+ theta4 - theta0), track (theta_i - "
        "theta0, eq. 6). J = 0.25 integral sum |E_i| dt over the stated horizon.",
        "",
        "Parameter sets (the paper gives no gains; PAPER-NOTES): A: k = k1 = 30, d = 0.45, "
        "d1 = 0.1125, k2 = 20, c = 20 (10 s); B: k = k1 = 120, d = 1, d1 = 0.5, k2 = 50, c = 25 "
        "(3 s); C: k = k1 = 10, d = 0.6, d1 = 0.3, k2 = 5, c = 25 (10 s). Variation readings: "
        "literal (Delta_b = 10 sin t, as printed), b1 (Delta_b = sin t), rel10 (b (1 + 0.1 sin t)), "
        "km (km form of b, + 10 sin t); Delta_a = sin t in all.",
        "",
        "## Experiment 2: J (paper: J1 = 0.009 for APF+SMC, J2 = 0.075 for APF)",
        "",
    ]
    rows = []
    for set_name in SETS:
        for reading in EXP2_READINGS:
            smc = rep.find("exp2", set_name, reading, "apf_smc")
            apf = rep.find("exp2", set_name, reading, "apf")
            assert smc.summary and apf.summary
            cells = [
                f"{_j(smc.summary.J_by_reading[r])} / {_j(apf.summary.J_by_reading[r])}"
                for r in SYNC_READINGS
            ]
            rows.append([set_name, reading, smc.b_form, f"{smc.summary.horizon_s:g} s", *cells])
    parts.append(
        _table(
            ["set", "reading", "b form", "horizon", *(f"J1 / J2 ({r})" for r in SYNC_READINGS)],
            rows,
        )
    )
    _, best = closest_reading(rep)
    parts += [
        "",
        f"Closest to the paper: set {best['set']}, reading {best['reading']}, sync "
        f"reading {best['sync_reading']} (J1 = {best['J1']:.4f}, J2 = {best['J2']:.4f}).",
        "",
    ]

    p2 = PAPER_EXP2
    parts += [
        "## Experiment 2: convergence (s) and chattering",
        "",
        f"Paper: APF+SMC tracks M1 within {p2['apf_smc']['t_M1_s']} s, all followers within "
        f"{p2['apf_smc']['t_all_s']} s, synchronizes within {p2['apf_smc']['t_sync_s']} s; APF "
        f"needs {p2['apf']['t_M1_s']} s, {p2['apf']['t_all_s']} s and {p2['apf']['t_sync_s']} s. "
        "Bands are not given: both 0.05 and 0.01 rad are shown (0.05 / 0.01). 'never' = not "
        "inside the band at the end of the horizon. TV(u): total variation of M1's u per second.",
        "",
    ]
    rows = []
    for set_name in SETS:
        for reading in EXP2_READINGS:
            for label in ("apf_smc", "apf_smc_sat", "apf"):
                r = rep.find("exp2", set_name, reading, label)
                m = r.summary
                assert m
                paper = p2.get(label, {})
                rows.append(
                    [
                        set_name,
                        reading,
                        label,
                        f"{_fmt(float(m.t_track[0.05][0]))} / {_fmt(float(m.t_track[0.01][0]))}"
                        + (f" ({paper['t_M1_s']})" if paper else ""),
                        f"{_fmt(m.t_track_all(0.05))} / {_fmt(m.t_track_all(0.01))}"
                        + (f" ({paper['t_all_s']})" if paper else ""),
                        f"{_fmt(m.t_sync[0.05])} / {_fmt(m.t_sync[0.01])}"
                        + (f" ({paper['t_sync_s']})" if paper else ""),
                        f"{m.chattering[0]:.0f}",
                        _fmt(float(np.max(m.max_abs))),
                    ]
                )
    parts.append(
        _table(
            [
                "set",
                "reading",
                "controller",
                "M1 (paper)",
                "all (paper)",
                "sync (paper)",
                "TV(u) /s",
                "max abs(e) rad",
            ],
            rows,
        )
    )

    parts += [
        "",
        "## Experiment 1: fixed parameters",
        "",
        f"Paper: under APF, M1 matches M0 within about {PAPER_EXP1['t_M1_s']} s and "
        "all followers synchronize (slowly).",
        "",
    ]
    rows = []
    for set_name in SETS:
        for form in B_FORMS:
            for label in ("apf", "apf_smc"):
                r = rep.find("exp1", set_name, "none", label, form)
                m = r.summary
                assert m
                rows.append(
                    [
                        set_name,
                        form,
                        label,
                        f"{_fmt(float(m.t_track[0.05][0]))} / {_fmt(float(m.t_track[0.01][0]))}",
                        f"{_fmt(m.t_track_all(0.05))} / {_fmt(m.t_track_all(0.01))}",
                        _j(m.J_by_reading["stop"]),
                        _j(m.J_by_reading["track"]),
                        f"{float(np.max(m.steady)):.2e}",
                    ]
                )
    parts.append(
        _table(
            [
                "set",
                "b form",
                "controller",
                "M1 0.05 / 0.01",
                "all 0.05 / 0.01",
                "J stop",
                "J track",
                "steady abs(e) (last 1 s)",
            ],
            rows,
        )
    )

    parts += [
        "",
        "## Baselines (set A rig, 10 s, sync reading stop)",
        "",
        "The classical schemes the paper's introduction names, with canflock's default gains "
        "(kp = 400, ki = 100, kd = 40; coupling kc = 200, kcd = 20), against APF and APF+SMC.",
        "",
    ]
    rows = []
    for reading in ("none", *EXP2_READINGS):
        for label in (*BASELINES, "apf", "apf_smc"):
            r = rep.on_set_a(reading, label)
            m = r.summary
            assert m
            rows.append(
                [
                    reading,
                    label,
                    _j(m.J),
                    f"{_fmt(m.t_track_all(0.01))}",
                    f"{_fmt(m.t_sync[0.01])}",
                    f"{m.chattering[0]:.0f}",
                    _fmt(float(np.max(m.max_abs))),
                ]
            )
    parts.append(
        _table(
            [
                "reading",
                "controller",
                "J",
                "all in 0.01 rad (s)",
                "sync in 0.01 rad (s)",
                "TV(u) /s",
                "max abs(e)",
            ],
            rows,
        )
    )

    parts += [
        "",
        "## Robustness check (APF+SMC, sgn)",
        "",
        "Sufficient reaching condition k2 min b(t) >= F + eta, F = sup|x_d'' + a x2 + c e2 - "
        "b u1| along the run (eta = 0.1), over the whole run and after the reaching time "
        "(sliding); zeta: APF damping ratio near e = 0.",
        "",
    ]
    rows = []
    for set_name in SETS:
        for reading in EXP2_READINGS:
            rb = rep.find("exp2", set_name, reading, "apf_smc").robust
            assert rb is not None and rb.k2_required is not None and rb.apf_zeta is not None
            assert rb.k2_required_sliding is not None
            req = float(np.max(rb.k2_required))
            req_s = float(np.max(rb.k2_required_sliding))
            rows.append(
                [
                    set_name,
                    reading,
                    f"{float(np.min(rb.b_min)):.3f}",
                    _fmt(rb.b_crosses_zero_at_s, 4),
                    f"{rb.k2:g}",
                    "none suffices" if not math.isfinite(req) else f"{req:.3g}",
                    "none suffices" if not math.isfinite(req_s) else f"{req_s:.3g}",
                    "yes" if rb.condition_holds else "no",
                    f"{float(np.min(rb.apf_zeta)):.3f}",
                ]
            )
    parts.append(
        _table(
            [
                "set",
                "reading",
                "min b",
                "b reaches 0 at (s)",
                "k2",
                "k2 required",
                "k2 required (sliding)",
                "holds",
                "zeta (APF)",
            ],
            rows,
        )
    )

    parts += ["", "## Findings: what does not hold as printed", ""]
    for f in findings(rep):
        parts += [f"### {f.title}", "", f.text, ""]

    parts += [
        "## Figures",
        "",
        "Every set and reading has its own folder under `figures/`. A selection:",
        "",
    ]
    for rel, caption in FEATURED:
        if (rep.out / rel).exists():
            parts += [f"**{caption}** (`{rel}`)", "", f"![{caption}]({rel})", ""]
    if rep.recording is not None:
        parts += recording_section(rep.recording)
    return "\n".join(parts) + "\n"


def recording_section(rec: Recording) -> list[str]:
    """The report's section on the headline run in the rig's rerun view (lines)."""
    caption = "Experiment 2, set A, b1, APF+SMC in the rig's rerun view"
    if rec.png is not None:
        shown = [f"![{caption}]({RECORDING_PNG})"]
    else:
        shown = [
            f"No screenshot (`canflock snapshot` failed: {rec.problem}); open the recording "
            f"with `rerun {RECORDING}`."
        ]
    return [
        "## The same run in the rig's rerun view",
        "",
        f"`{RECORDING}` is the headline run (Experiment 2, set A, b1, APF+SMC) replayed through "
        f"the bridge's sync state into the recorder at {RECORDING_HZ:g} Hz; the live demo's "
        "`demo.rrd` has the same entities and layout (and fills the bus load and reference age "
        "views, empty here: a lockstep run has no bus).",
        "",
        *shown,
        "",
    ]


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
