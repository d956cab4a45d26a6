"""The figure set of ``canflock reproduce`` (Figs. 4-12 per set and reading, plus extras).

The figures are data: ``EXP1`` and ``EXP2`` say which runs of a set go into which drawing of
``canflock.studies.figures`` under which file name, ``EXTRAS`` names the figures drawn from
several runs. ``draw`` returns the ``matplotlib.figure.Figure`` objects, ``draw_all`` writes them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from canflock.control.simulate import Trajectory
from canflock.studies import figures
from canflock.studies.reproduce.design import (
    B_FORMS,
    BASELINES,
    EXP2_READINGS,
    SETS,
    Progress,
    Study,
)
from canflock.studies.reproduce.findings import horizon_curves


@dataclass(frozen=True)
class Spec:
    """One figure of a set: the file, the controllers whose runs it shows, how it is drawn."""

    file: str
    labels: tuple[str, ...]
    draw: Callable[..., Figure]
    options: dict[str, Any] = field(default_factory=dict)


#: Experiment 1 (fixed parameters), per set and form of b: figures/exp1/<set>-<form>/
EXP1 = (
    Spec(
        "fig04_position_M1.png",
        ("apf",),
        figures.position_tracking,
        {"followers": [1], "title": "Fig. 4: position tracking of M1 (APF, fixed parameters)"},
    ),
    Spec(
        "fig05_tracking_error_M1.png",
        ("apf",),
        figures.errors,
        {"title": "Fig. 5: tracking errors (APF, fixed parameters)"},
    ),
    Spec(
        "fig06_tracking_errors.png",
        ("apf",),
        figures.errors,
        {"title": "Fig. 6: tracking errors based on APF"},
    ),
    Spec(
        "fig07_sync_errors.png",
        ("apf",),
        figures.errors,
        {"title": "Fig. 7: synchronous error based on APF", "kind": "sync"},
    ),
)

#: Experiment 2 (varying parameters), per set and reading: figures/exp2/<set>-<reading>/
EXP2 = (
    Spec(
        "fig08_M1_apf_smc.png",
        ("apf_smc",),
        figures.tracking_with_error,
        {"title": "Fig. 8: tracking of M1, APF + SMC"},
    ),
    Spec(
        "fig09_M1_apf.png",
        ("apf",),
        figures.tracking_with_error,
        {"title": "Fig. 9: tracking of M1, APF"},
    ),
    Spec(
        "fig10_tracking_errors.png",
        ("apf_smc", "apf"),
        figures.errors_pair,
        {"title": "Fig. 10: tracking errors", "kind": "tracking"},
    ),
    Spec(
        "fig11_sync_errors.png",
        ("apf_smc", "apf"),
        figures.errors_pair,
        {"title": "Fig. 11: synchronous errors", "kind": "sync"},
    ),
    Spec(
        "fig12_positions_apf_smc.png",
        ("apf_smc",),
        figures.position_tracking,
        {"followers": [1, 2, 3, 4], "title": "Fig. 12: position tracking of M1..M4, APF + SMC"},
    ),
)


Coords = tuple[str, str, str, str, str | None]  # experiment, set, reading, controller, b form


def _trajs(rep: Study, coords: list[Coords]) -> list[Trajectory]:
    """The trajectories of the runs at these coordinates (b form None: the only one)."""
    found = [rep.find(*c).traj for c in coords]
    assert all(t is not None for t in found)
    return [t for t in found if t is not None]


def b_of_t(rep: Study) -> Figure:
    """b(t) of M1 under each reading of Experiment 2 (set A)."""
    return figures.parameter_b(
        _trajs(rep, [("exp2", "A", r, "apf_smc", None) for r in EXP2_READINGS])
    )


def literal_divergence(rep: Study) -> Figure:
    """APF's tracking errors under the literal reading while b(t) <= 0 (set A)."""
    return figures.divergence(*_trajs(rep, [("exp2", "A", "literal", "apf", None)]))


def J_vs_horizon(rep: Study) -> Figure:
    """J(H) of APF+SMC and APF over 20 s (set A, b1)."""
    hz = horizon_curves(rep)
    curves = {"APF+SMC": hz["curves"]["apf_smc"], "APF": hz["curves"]["apf"]}
    return figures.horizon_growth(hz["horizons"], curves)


def control_effort(rep: Study) -> Figure:
    """u of M1 under sgn, the boundary layer and APF (set A, b1), zoomed on 2-2.05 s."""
    labels = ("apf_smc", "apf_smc_sat", "apf")
    trajs = _trajs(rep, [("exp2", "A", "b1", label, None) for label in labels])
    return figures.control_effort(trajs, (2.0, 2.05))


def controllers_J(rep: Study) -> Figure:
    """J of every controller on the set A rig per reading (the literal one diverges: left out)."""
    labels = [*BASELINES, "apf", "apf_smc"]
    groups: dict[str, list[float]] = {}
    for reading in ("none", "b1", "rel10", "km"):
        summaries = [rep.on_set_a(reading, label).summary for label in labels]
        assert all(s is not None for s in summaries)
        groups[reading] = [s.J for s in summaries if s is not None]
    return figures.bars(
        labels, groups, "J (10 s, sync reading stop) per controller and variation reading", "J"
    )


#: the figures that compare runs: figures/extra/<file>
EXTRAS: tuple[tuple[str, Callable[[Study], Figure]], ...] = (
    ("b_of_t.png", b_of_t),
    ("literal_divergence.png", literal_divergence),
    ("J_vs_horizon.png", J_vs_horizon),
    ("control_effort.png", control_effort),
    ("controllers_J.png", controllers_J),
)


def _drawn(
    rep: Study, specs: tuple[Spec, ...], folder: Path, where: tuple[str, str, str, str | None]
) -> Iterator[tuple[Path, Figure]]:
    """The figures ``specs`` of the runs at where = (experiment, set, reading, b form)."""
    experiment, set_name, reading, b_form = where
    for spec in specs:
        trajs = _trajs(rep, [(experiment, set_name, reading, lab, b_form) for lab in spec.labels])
        yield folder / spec.file, spec.draw(*trajs, **spec.options)


def draw(rep: Study) -> Iterator[tuple[Path, Figure]]:
    """Every figure with its path under ``figures/``, one at a time (drawn when asked for)."""
    for set_name in SETS:
        for form in B_FORMS:
            folder = Path("exp1", f"{set_name}-{form}")
            yield from _drawn(rep, EXP1, folder, ("exp1", set_name, "none", form))
        for reading in EXP2_READINGS:
            folder = Path("exp2", f"{set_name}-{reading}")
            yield from _drawn(rep, EXP2, folder, ("exp2", set_name, reading, None))
    for file, make in EXTRAS:
        yield Path("extra", file), make(rep)


def draw_all(rep: Study, progress: Progress | None = None) -> list[Path]:
    """Draw every figure into rep.out / "figures"; returns the files."""
    files = []
    for rel, fig in draw(rep):
        files.append(figures.save(fig, rep.out / "figures" / rel))
        if progress:
            progress("drawing", 1)
    return files
