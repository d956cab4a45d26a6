"""canflock's public Python API: load a scenario, simulate it, run the rig, run a sweep, read
what a run left behind. The names in ``__all__`` are the stable ones; everything else in
canflock is internal and may change.

Example::

    from pathlib import Path
    from canflock import api

    if __name__ == "__main__":  # run_sweep starts a pool of spawned processes
        loaded = api.load("set-a", ["controller.k2=30"])        # a preset or a TOML file
        traj = api.simulate(loaded)                              # the lockstep simulator
        print("J =", traj.summary().J)
        result = api.run_rig(loaded, Path("runs/mine"), 2.0, zenoh=False)  # the real processes
        run = api.read_run(result.run)                           # every node's samples
        print(result.exit_code, sorted(run.nodes), run.summary["metrics"]["demo"]["J"])
        api.run_sweep("loss", Path("runs/loss"))                 # a shipped sweep, virtual time

``load`` returns a ``Loaded``: the validated ``Rig`` together with the scenario data it was
built from, because the rig's processes read that data (the run folder's scenario.toml);
``simulate`` takes a ``Loaded``, a ``Rig`` or a ``Scenario``, ``run_rig`` a ``Loaded``.
A bad scenario or override raises ``ScenarioFileError`` (a ValueError), a bad sweep
``SweepError``, an unreadable recording ``RecordingError``. ``run_sweep`` runs its points in
a pool of spawned processes, which import the calling script again: in a script, call it under
``if __name__ == "__main__":`` as any multiprocessing program does (``run_rig``'s nodes do not
import the script).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from canflock.control.scenario import Scenario
from canflock.control.simulate import Trajectory
from canflock.control.simulate import simulate as _simulate
from canflock.nodes.demo import DemoResult
from canflock.nodes.retention import Retention
from canflock.nodes.samples import PART_ROWS, iter_parts, read_samples, sample_names
from canflock.rig import scenario_file
from canflock.rig.rig import Rig
from canflock.rig.scenario_file import ScenarioFileError
from canflock.rig.sweep import SweepError

if TYPE_CHECKING:
    from canflock.recording.read import Recording, RecordingError
    from canflock.studies.experiments.run import Outcome

__all__ = [
    "DemoResult",
    "Loaded",
    "Recording",
    "RecordingError",
    "Retention",
    "Rig",
    "RunData",
    "Scenario",
    "ScenarioFileError",
    "SweepError",
    "Trajectory",
    "iter_samples",
    "load",
    "read_recording",
    "read_run",
    "run_rig",
    "run_sweep",
    "simulate",
]


@dataclass(frozen=True)
class Loaded:
    """A loaded scenario: ``rig`` (validated), ``data`` (the merged TOML tables it was built
    from, ``extends`` resolved and overrides applied: what the rig's processes read) and
    ``label`` (where it came from, for messages). Do not change ``data`` in place."""

    rig: Rig
    data: Mapping[str, Any]
    label: str

    @property
    def scenario(self) -> Scenario:
        """The control scenario of the rig."""
        return self.rig.scenario


def load(source: str | Path, overrides: Sequence[str] = ()) -> Loaded:
    """The scenario of a preset name or a TOML file, with ``KEY=VALUE`` overrides (the CLI's
    ``--set``, e.g. ``"rates.control_hz=250"``); ScenarioFileError when it is not valid."""
    label, data = scenario_file.load_raw(str(source))
    if overrides:
        data = scenario_file.apply_overrides(data, list(overrides))
    return Loaded(scenario_file.rig_from_dict(data, label), data, label)


def simulate(what: Loaded | Rig | Scenario) -> Trajectory:
    """The lockstep simulation of a scenario (of a loaded one, or of a rig); ``.summary()``
    of the result has the metrics (J, convergence, chattering)."""
    from canflock.control.check import check_scenario

    if isinstance(what, Loaded):
        what = what.rig
    scenario = what.scenario if isinstance(what, Rig) else what
    check_scenario(scenario)  # a plugin that does not compile or run: one PluginError
    return _simulate(scenario)


def run_rig(
    loaded: Loaded,
    out: Path,
    seconds: float | None = None,
    *,
    zenoh: bool = False,
    launch: Literal["fork", "exec"] = "fork",
    bus: str | None = None,
    status: Callable[[str], Any] | None = None,
    part_rows: int = PART_ROWS,
    retention: Retention | None = None,
) -> DemoResult:
    """Run the rig as ``canflock demo`` does (the bus, the leader and one process per motor)
    for ``seconds`` (default: the scenario's duration) into the run folder ``out``; ``zenoh``
    adds the bridge and the recorder (demo.rrd), ``bus`` a real bus (``socketcan:vcan0``)
    instead of a simulated one. The result's ``exit_code`` is 0 when every node ran to the
    end; ``run`` is the folder, ``summary`` what summary.json holds, ``dead`` who died.
    ``part_rows``: the nodes stream their samples in parts of this many rows; ``retention``:
    what a run longer than its span keeps whole (default ``Retention()``: the newest 15
    minutes, one sample in 10 before; ``Retention.KEEP_ALL``: everything). ValueError for
    a rig that cannot run so (e.g. a gateway hop without zenoh), PluginError (a ValueError)
    for a plugin that does not compile or run, before anything starts."""
    from canflock.nodes.demo import run_demo
    from canflock.rig.plugin_check import check_plugins

    data = copy.deepcopy(dict(loaded.data))
    rig = loaded.rig
    if seconds is not None:
        if not seconds > 0:
            raise ValueError(f"seconds: must be > 0 (got {seconds})")
        data.setdefault("scenario", {})["duration_s"] = float(seconds)
        rig = scenario_file.rig_from_dict(data, loaded.label)
    check_plugins(rig)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return run_demo(
        rig, data, out, bus, None, status=status, zenoh=zenoh, screenshot=False, launch=launch,
        part_rows=part_rows, retention=retention,
    )  # fmt: skip


def run_sweep(
    sweep: str | Path,
    out: Path,
    mode: Literal["virtual", "realtime", "vcan"] | None = "virtual",
    *,
    jobs: int = 1,
    repetitions: int | None = None,
    fresh: bool = False,
) -> Outcome:
    """Run a sweep (a TOML file or a shipped sweep's name) as ``canflock experiment`` does,
    into ``out`` (results.jsonl, results.csv, plots/, report.md; an interrupted sweep resumes),
    every point in ``mode`` (None: the modes the file names). SweepError for a bad sweep."""
    from canflock.studies.experiments.plan import load_plan
    from canflock.studies.experiments.run import run_sweep as _run_sweep

    plan = load_plan(str(sweep), modes=(mode,) if mode else None, repetitions=repetitions)
    return _run_sweep(plan, Path(out), jobs=jobs, fresh=fresh)


@dataclass(frozen=True)
class RunData:
    """What a run folder holds: per node (``leader``, ``motor-1``, ...) its samples (name ->
    numpy array: its parts ``nodes/<name>/part-*.npz`` as one table, or ``nodes/<name>.npz``
    of an older run) and statistics (``nodes/<name>.json``), and the run's ``summary``
    (summary.json; None if the run wrote none)."""

    folder: Path
    nodes: dict[str, dict[str, np.ndarray]]
    stats: dict[str, dict[str, Any]]
    summary: dict[str, Any] | None


def read_run(folder: Path) -> RunData:
    """The samples, statistics and summary a run (``run_rig``, ``canflock demo``) left in
    ``folder``; FileNotFoundError when it is not a run folder (no nodes/)."""
    folder = Path(folder)
    nodes_dir = folder / "nodes"
    if not nodes_dir.is_dir():
        raise FileNotFoundError(f"{folder}: not a run folder (no nodes/)")
    nodes = {name: read_samples(nodes_dir, name) or {} for name in sample_names(nodes_dir)}
    stats = {js.stem: json.loads(js.read_text()) for js in sorted(nodes_dir.glob("*.json"))}
    summary_path = folder / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    return RunData(folder, nodes, stats, summary)


def iter_samples(folder: Path, name: str) -> Iterator[dict[str, np.ndarray]]:
    """Node ``name``'s samples in ``folder`` (a run folder) part by part, for a run too long
    to read whole: each part holds the rows of a span of the run (module
    ``canflock.nodes.samples``); an older run's single .npz is one part."""
    return iter_parts(Path(folder) / "nodes", name)


def read_recording(path: Path) -> Recording:
    """A recording (.rrd, e.g. a run's demo.rrd) as numpy arrays per entity path; also reads
    one cut short. RecordingError when it cannot be read. Needs the rerun extra
    (``canflock[rerun]``: pyarrow)."""
    from canflock.recording.read import read

    return read(Path(path))


def __getattr__(name: str) -> Any:
    """``Recording`` and ``RecordingError``, imported when first asked for: reading a
    recording needs the rerun extra (pyarrow), the rest of the API does not."""
    if name in ("Recording", "RecordingError"):
        from canflock.recording import read

        return getattr(read, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
