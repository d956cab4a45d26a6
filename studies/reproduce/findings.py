"""The findings of the reproduction: what does not hold as printed, with the numbers behind it.

Each finding is a function of the reproduction that returns its numbers (published in
results.json) and, apart, whatever else its text quotes; the title and text are Jinja2
templates in ``findings.toml``, filled from both. The templates also see ``pi``, ``paper``
(the paper's claims) and the formats ``sig`` and ``cost`` (also used by the report).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from canflock.control.controllers import APFSMC
from canflock.control.metrics import SYNC_READINGS, MetricsConfig, cost_J, sync_errors
from canflock.control.simulate import Trajectory
from canflock.studies.report import environment
from canflock.studies.reproduce.design import EXP2_READINGS, PAPER, PAPER_EXP2, SETS, Study

PACKAGE = "canflock.studies.reproduce"
TEMPLATES = "findings.toml"


@dataclass(frozen=True)
class Finding:
    """A statement about the paper, with the numbers behind it."""

    title: str
    text: str
    numbers: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"title": self.title, "text": self.text, "numbers": self.numbers}


def sig(x: float | None, digits: int = 3) -> str:
    """``digits`` significant digits, or "never" for None or a non-finite time."""
    if x is None or not math.isfinite(x):
        return "never"
    return f"{x:.{digits}g}"


def cost(x: float) -> str:
    """A cost J: 4 decimals below 10, else 3 significant digits; "inf" if it diverged."""
    if not math.isfinite(x):
        return "inf"
    return f"{x:.4f}" if x < 10 else f"{x:.3g}"


def closest_reading(rep: Study) -> tuple[float, dict[str, Any]]:
    """(distance, coordinates) of the (set, reading, sync reading) closest to the paper's J pair.

    Distance: the larger of |log(J1/0.009)| and |log(J2/0.075)| (the paper's J1, J2).
    """
    paper_j1, paper_j2 = PAPER_EXP2["apf_smc"]["J"], PAPER_EXP2["apf"]["J"]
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
                dist = max(abs(math.log(j1 / paper_j1)), abs(math.log(j2 / paper_j2)))
                if dist < best[0]:
                    where = {"set": set_name, "reading": reading, "sync_reading": sr}
                    best = (dist, {**where, "J1": j1, "J2": j2})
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


def horizon_curves(rep: Study) -> dict[str, Any]:
    """J(H) of the 20 s runs for H = 0.5 .. 20 s: {"horizons": H, "curves": {label: J(H)}}."""
    hs = np.arange(0.5, 20.0001, 0.5)
    curves: dict[str, np.ndarray] = {}
    for label in ("apf_smc", "apf"):
        run = rep.find("horizon", "A", "b1", label)
        assert run.traj is not None
        E = sync_errors(run.traj.theta, "stop")
        t = run.traj.t
        w = MetricsConfig().weight_for(run.scenario.n)
        ends = [round(h / run.scenario.dt) + 1 for h in hs]
        curves[label] = np.array([float(cost_J(E[:, :k], t[:k], w)) for k in ends])
    return {"horizons": hs, "curves": curves}


# --- the facts of each finding -------------------------------------------------------------

#: (the numbers, published in results.json; what else the text quotes)
Facts = tuple[dict[str, Any], dict[str, Any]]


def b_negative(rep: Study) -> Facts:
    """Experiment 2 as printed: b(t) = b_bar + 10 sin t crosses zero (M1, set A)."""
    lit = rep.find("exp2", "A", "literal", "apf_smc")
    lit_apf = rep.find("exp2", "A", "literal", "apf")
    assert lit.robust and lit.summary and lit_apf.summary
    b_bar = float(lit.robust.b_nominal[0])
    numbers = {
        "b_bar_M1": b_bar,
        "t_first_zero_s": math.pi + math.asin(b_bar / 10.0),
        "negative_span_s": math.pi - 2 * math.asin(b_bar / 10.0),
        "sampled_first_zero_s": lit.robust.b_crosses_zero_at_s,
        "max_error_apf_smc_rad": float(np.max(lit.summary.max_abs)),
        "max_error_apf_rad": float(np.max(lit_apf.summary.max_abs)),
        "J_apf_smc": lit.summary.J,
    }
    return numbers, {}


def apf_settling(rep: Study) -> Facts:
    """Settling times of APF (set A; b1 and fixed parameters) and APF+SMC into 0.05 / 0.01 rad."""
    a1 = rep.find("exp2", "A", "b1", "apf")
    s1 = rep.find("exp2", "A", "b1", "apf_smc")
    e1 = rep.find("exp1", "A", "none", "apf", "paper")
    assert a1.summary and s1.summary and e1.summary and a1.robust
    zeta = a1.robust.apf_zeta
    assert zeta is not None
    numbers = {
        "zeta": [float(z) for z in zeta],
        "apf_t005_s": a1.summary.t_track_all(0.05),
        "apf_t001_s": a1.summary.t_track_all(0.01),
        "exp1_t005_s": e1.summary.t_track_all(0.05),
        "exp1_t001_s": e1.summary.t_track_all(0.01),
        "smc_t001_s": s1.summary.t_track_all(0.01),
    }
    return numbers, {}


def horizon(rep: Study) -> Facts:
    """J over 3, 5, 10 and 20 s of APF and APF+SMC (set A, b1)."""
    hz = horizon_curves(rep)
    growth = {
        name: {
            f"{h:g}": round(float(v), 5)
            for h, v in zip(hz["horizons"], J, strict=True)
            if h in (3, 5, 10, 20)
        }
        for name, J in hz["curves"].items()
    }
    return {"J_by_horizon": growth}, {}


def closest(rep: Study) -> Facts:
    """The (set, reading, sync reading) closest to the paper's (J1, J2)."""
    dist, best = closest_reading(rep)
    return {"distance": dist, **best}, {}


def chattering(rep: Study) -> Facts:
    """Switching of u under sgn(s) against the boundary layer sat(s/phi) (M1, set A, b1)."""
    s1 = rep.find("exp2", "A", "b1", "apf_smc")
    sat = rep.find("exp2", "A", "b1", "apf_smc_sat")
    assert s1.summary and s1.traj and sat.summary
    u = s1.traj.u[0]
    tail = s1.traj.t >= 1.0
    flips = int(np.count_nonzero(np.diff(np.sign(u[tail] - np.median(u[tail]))) != 0))
    ctrl = s1.scenario.controller
    assert isinstance(ctrl, APFSMC)
    numbers = {
        "tv_sgn_per_s": float(s1.summary.chattering[0]),
        "tv_sat_per_s": float(sat.summary.chattering[0]),
        "switches_per_s": flips / float(s1.traj.t[-1] - 1.0),
        "J_sgn": s1.summary.J,
        "J_sat": sat.summary.J,
    }
    return numbers, {"k2": ctrl.k2, "control_hz": s1.scenario.rates.control_hz}


def reaching_condition(rep: Study) -> Facts:
    """The k2 the sufficient reaching condition asks for along the run (set A, b1), eq. (18)."""
    rb = rep.find("exp2", "A", "b1", "apf_smc").robust
    assert rb is not None and rb.k2_required is not None and rb.k2_required_sliding is not None
    numbers = {
        "k2_required": [float(v) for v in rb.k2_required],
        "k2_required_sliding": [float(v) for v in rb.k2_required_sliding],
        "k2": rb.k2,
    }
    return numbers, {}


def sliding_decay(rep: Study) -> Facts:
    """Decay rate of |e1| on the sliding surface against c, eq. (21) (M1, set A, b1)."""
    s1 = rep.find("exp2", "A", "b1", "apf_smc")
    ctrl = s1.scenario.controller
    assert s1.traj is not None and isinstance(ctrl, APFSMC)
    return {"decay_rate_1_s": decay_rate(s1.traj), "c": ctrl.c}, {}


def dead_zone(rep: Study) -> Facts:
    """The largest APF error of every set A run (Exps. 1 and 2) against the dead zone d (rad)."""
    d = 0.45  # set A
    apf_a = {
        f"{r.reading}/{r.b_form}": float(np.max(r.summary.max_abs))
        for r in rep.runs
        if r.summary and r.experiment in ("exp1", "exp2") and r.set_name == "A" and r.label == "apf"
    }
    lost = {k: v for k, v in apf_a.items() if v >= d and not k.startswith("literal")}
    kept = {k: v for k, v in apf_a.items() if v < d}
    return {"max_error_apf_set_a_rad": apf_a, "d": d}, {"lost": lost, "kept": kept}


#: every finding in the report's order: its template id in findings.toml, the function of its facts
FINDINGS: dict[str, Callable[[Study], Facts]] = {
    "b_negative": b_negative,
    "apf_settling": apf_settling,
    "horizon": horizon,
    "closest": closest,
    "chattering": chattering,
    "reaching_condition": reaching_condition,
    "sliding_decay": sliding_decay,
    "dead_zone": dead_zone,
}


@cache
def templates() -> dict[str, dict[str, str]]:
    """The title and text templates of each finding, by id (findings.toml)."""
    text = resources.files(PACKAGE).joinpath(TEMPLATES).read_text(encoding="utf-8")
    return tomllib.loads(text)


def fill(key: str, numbers: dict[str, Any], quoted: dict[str, Any]) -> Finding:
    """The finding ``key`` with its title and text filled from its numbers."""
    env = environment()
    context = {"pi": math.pi, "paper": PAPER, "sig": sig, "cost": cost, **numbers, **quoted}
    texts = templates()[key]
    title = env.from_string(texts["title"]).render(context)
    return Finding(title, env.from_string(texts["text"]).render(context), numbers)


def findings(rep: Study) -> list[Finding]:
    """What does not hold as printed, with numbers from this run."""
    return [fill(key, *facts(rep)) for key, facts in FINDINGS.items()]
