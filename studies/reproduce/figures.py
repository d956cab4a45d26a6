"""The figure set of ``canflock reproduce`` (Figs. 4-12 per set and reading, plus extras)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from canflock.studies import figures

if TYPE_CHECKING:
    from canflock.studies.reproduce.runs import Progress, Reproduction


def draw_all(rep: Reproduction, progress: Progress | None = None) -> list[Path]:
    """Draw every figure into rep.out / "figures"; returns the files."""
    from canflock.studies.reproduce.runs import B_FORMS, BASELINES, EXP2_READINGS, SETS

    root = rep.out / "figures"
    files: list[Path] = []

    def tick(path: Path) -> None:
        files.append(path)
        if progress:
            progress("drawing", 1)

    for set_name in SETS:
        for form in B_FORMS:
            run = rep.find("exp1", set_name, "none", "apf", form)
            assert run.traj is not None
            d = root / "exp1" / f"{set_name}-{form}"
            tick(
                figures.position_tracking(
                    run.traj,
                    d / "fig04_position_M1.png",
                    [1],
                    "Fig. 4: position tracking of M1 (APF, fixed parameters)",
                )
            )
            tick(
                figures.errors(
                    run.traj,
                    d / "fig05_tracking_error_M1.png",
                    "Fig. 5: tracking errors (APF, fixed parameters)",
                )
            )
            tick(
                figures.errors(
                    run.traj,
                    d / "fig06_tracking_errors.png",
                    "Fig. 6: tracking errors based on APF",
                )
            )
            tick(
                figures.errors(
                    run.traj,
                    d / "fig07_sync_errors.png",
                    "Fig. 7: synchronous error based on APF",
                    kind="sync",
                )
            )
        for reading in EXP2_READINGS:
            smc = rep.find("exp2", set_name, reading, "apf_smc").traj
            apf = rep.find("exp2", set_name, reading, "apf").traj
            assert smc is not None and apf is not None
            d = root / "exp2" / f"{set_name}-{reading}"
            tick(
                figures.tracking_with_error(
                    smc, d / "fig08_M1_apf_smc.png", "Fig. 8: tracking of M1, APF + SMC"
                )
            )
            tick(
                figures.tracking_with_error(
                    apf, d / "fig09_M1_apf.png", "Fig. 9: tracking of M1, APF"
                )
            )
            tick(
                figures.errors_pair(
                    smc,
                    apf,
                    d / "fig10_tracking_errors.png",
                    "Fig. 10: tracking errors",
                    "tracking",
                )
            )
            tick(
                figures.errors_pair(
                    smc, apf, d / "fig11_sync_errors.png", "Fig. 11: synchronous errors", "sync"
                )
            )
            tick(
                figures.position_tracking(
                    smc,
                    d / "fig12_positions_apf_smc.png",
                    [1, 2, 3, 4],
                    "Fig. 12: position tracking of M1..M4, APF + SMC",
                )
            )

    extra = root / "extra"
    b_runs = [rep.find("exp2", "A", r, "apf_smc").traj for r in EXP2_READINGS]
    tick(figures.parameter_b([t for t in b_runs if t is not None], extra / "b_of_t.png"))
    lit = rep.find("exp2", "A", "literal", "apf").traj
    assert lit is not None
    tick(figures.divergence(lit, extra / "literal_divergence.png"))
    from canflock.studies.reproduce.runs import horizon_curves

    hz = horizon_curves(rep)
    tick(
        figures.horizon_growth(
            hz["horizons"],
            {"APF+SMC": hz["curves"]["apf_smc"], "APF": hz["curves"]["apf"]},
            extra / "J_vs_horizon.png",
        )
    )
    effort = [rep.find("exp2", "A", "b1", lab).traj for lab in ("apf_smc", "apf_smc_sat", "apf")]
    tick(
        figures.control_effort(
            [t for t in effort if t is not None], extra / "control_effort.png", (2.0, 2.05)
        )
    )
    labels = [*BASELINES, "apf", "apf_smc"]
    groups: dict[str, list[float]] = {}
    for reading in ("none", "b1", "rel10", "km"):
        vals = []
        for label in labels:
            run = rep.on_set_a(reading, label)
            assert run.summary is not None
            vals.append(run.summary.J)
        groups[reading] = vals
    tick(
        figures.bars(
            labels,
            groups,
            extra / "controllers_J.png",
            "J (10 s, sync reading stop) per controller and variation reading",
            "J",
        )
    )
    return files
