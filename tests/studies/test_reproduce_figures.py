"""The reproduction's figures: matplotlib Figure objects (no pyplot, no backend chosen at
import), written by a separate save, from a table of figure specs."""

from __future__ import annotations

import dataclasses
import itertools
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest
from matplotlib.figure import Figure

from canflock.control.simulate import Trajectory, simulate
from canflock.rig import scenario_file as sf
from canflock.studies import figures
from canflock.studies.reproduce import design
from canflock.studies.reproduce import figures as rf
from canflock.studies.reproduce import runs as rp

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_reproduce_figures")

#: the figure count the CLI's progress bar expects (canflock.cli.reproduce)
CLI_FIGURES = 3 * (2 * 4 + 4 * 5) + 5


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    """Set A (Experiment 2, b1, APF+SMC) for 0.5 s."""
    return simulate(sf.load("set-a", ["scenario.duration_s=0.5"]))


def test_importing_the_figures_selects_no_backend_and_no_pyplot() -> None:
    code = (
        "import sys, matplotlib\n"
        "before = matplotlib.rcParams._get_backend_or_none()\n"
        "import canflock.studies.figures, canflock.studies.reproduce.figures\n"
        "import canflock.studies.reproduce.runs, canflock.studies.experiments.plots\n"
        "import canflock.recording.snapshot\n"
        "assert matplotlib.rcParams._get_backend_or_none() == before, before\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr


def test_a_figure_is_returned_and_saved_at_the_papers_size(
    traj: Trajectory, tmp_path: Path
) -> None:
    fig = figures.position_tracking(traj, [1, 2], "Fig. 4")
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    assert [line.get_label() for line in fig.axes[0].lines] == [
        r"$\theta_0$ (leader)",
        r"$\theta_1$ (M1)",
        r"$\theta_2$ (M2)",
    ]
    path = figures.save(fig, tmp_path / "a" / "b.png")
    assert path == tmp_path / "a" / "b.png"
    assert matplotlib.image.imread(path).shape[:2] == (418, 704)  # 3.8 x 6.4 in at 110 dpi
    pair = figures.save(figures.errors_pair(traj, traj, "Fig. 10", "sync"), tmp_path / "p.png")
    assert matplotlib.image.imread(pair).shape[:2] == (429, 1210)


def test_the_figure_table_covers_what_the_cli_counts_and_draws_lazily(tmp_path: Path) -> None:
    per_set = len(design.B_FORMS) * len(rf.EXP1) + len(design.EXP2_READINGS) * len(rf.EXP2)
    assert len(design.SETS) * per_set + len(rf.EXTRAS) == CLI_FIGURES
    run = rp.Reproduction(rp.plan(), tmp_path).find("exp1", "A", "none", "apf", "paper")
    short = dataclasses.replace(run, scenario=run.scenario.replace(duration_s=0.5))
    short.traj = simulate(short.scenario)
    drawn = list(itertools.islice(rf.draw(rp.Reproduction([short], tmp_path)), len(rf.EXP1)))
    assert [rel for rel, _ in drawn] == [Path("exp1", "A-paper", s.file) for s in rf.EXP1]
    assert all(isinstance(fig, Figure) for _, fig in drawn)
    assert not (tmp_path / "figures").exists()  # drawing writes nothing; draw_all saves
