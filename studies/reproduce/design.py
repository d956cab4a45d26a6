"""What the reproduction runs and what the paper claims, and how a reproduction is read.

The grid (parameter sets, variation readings, forms of b, baseline controllers), the paper's
stated values (Section V.A) and the headline run are data that the plan of runs (``runs``),
the findings (``findings``), the report (``report``) and the figures (``figures``) all read.
The last three read a reproduction through the Protocols below (``runs.Reproduction`` is one),
so none of them imports ``runs``, which imports them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

from canflock.control.controllers import Controller, CrossCoupling, MasterSlavePID, RelativeCoupling
from canflock.control.metrics import Summary
from canflock.control.robustness import Robustness
from canflock.control.scenario import Scenario
from canflock.control.simulate import Trajectory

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

#: the classical schemes of the paper's introduction, run on the set A rig
BASELINES: dict[str, Controller] = {
    "pid": MasterSlavePID(),
    "cross_coupling": CrossCoupling(),
    "relative_coupling": RelativeCoupling(),
}

#: the run recorded as the rig's rerun view: (experiment, set, reading, controller)
HEADLINE = ("exp2", "A", "b1", "apf_smc")
RECORDING = "recording.rrd"
RECORDING_PNG = "figures/recording.png"
RECORDING_HZ = 100.0  # the bridge's default output rate

#: progress(stage, steps done): "simulating", "drawing" and "recording" (the CLI's bar)
Progress = Callable[[str, int], None]


class StudyRun(Protocol):
    """One scored run as findings, report and figures read it (``runs.Run``)."""

    @property
    def experiment(self) -> str: ...
    @property
    def set_name(self) -> str: ...
    @property
    def reading(self) -> str: ...
    @property
    def b_form(self) -> str: ...
    @property
    def label(self) -> str: ...
    @property
    def scenario(self) -> Scenario: ...
    @property
    def traj(self) -> Trajectory | None: ...
    @property
    def summary(self) -> Summary | None: ...
    @property
    def robust(self) -> Robustness | None: ...


class Snapshot(Protocol):
    """The headline run's recording as the report reads it (``runs.Recording``)."""

    @property
    def png(self) -> Path | None: ...
    @property
    def problem(self) -> str | None: ...
    @property
    def renderer(self) -> str | None: ...


class Study(Protocol):
    """A reproduction as findings, report and figures read it (``runs.Reproduction``)."""

    @property
    def runs(self) -> Sequence[StudyRun]: ...
    @property
    def out(self) -> Path: ...
    @property
    def recording(self) -> Snapshot | None: ...

    def find(
        self, experiment: str, set_name: str, reading: str, label: str, b_form: str | None = None
    ) -> StudyRun:
        """The run with these coordinates (KeyError if there is none)."""
        ...

    def on_set_a(self, reading: str, label: str) -> StudyRun:
        """The set A rig (10 s) under a reading with any controller."""
        ...
