"""The lockstep simulator: fixed-step RK4 plants, zero-order-hold control at its own rate,
vectorized over followers and over a batch of scenarios, deterministic for a seed.

``simulate(scenario)`` runs one scenario; ``simulate_batch(scenarios)`` runs many, grouped by
shape and in memory-bounded chunks, through the compiled kernel (``canflock.control.kernel``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from canflock.control.law import compile_group, listen_graph
from canflock.control.metrics import Summary, summarize
from canflock.control.plant_data import channel, plant_data, tables
from canflock.control.plants import PlantModel
from canflock.control.reference import evaluate_reference
from canflock.control.robustness import Robustness, check
from canflock.control.scenario import Scenario

#: a state beyond this (rad, rad/s or A) stops the scenario as diverged
DIVERGENCE_LIMIT = 1e6
#: memory for one chunk of recorded trajectories
CHUNK_BYTES = 64 * 2**20


@dataclass(frozen=True)
class Trajectory:
    """One simulated run, sampled at the control instants t_k = k dt.

    theta, omega: (n+1, T), row 0 the leader reference (x_d, x_d'); accel_ref: x_d'' (T,);
    u: (n, T) control held over [t_k, t_k+1); current: (n, T) armature current (the plant's
    third state; zeros for the reduced plant); a, b: (n, T) the DC motor's parameters in effect
    (its channels a and b; NaN for a plant without them); diverged_at_s: None, or the time the
    state left the limit (NaN from there on).
    """

    scenario: Scenario
    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    accel_ref: np.ndarray
    u: np.ndarray
    current: np.ndarray
    a: np.ndarray
    b: np.ndarray
    diverged_at_s: float | None

    def summary(self) -> Summary:
        """The scenario's metrics over this run."""
        return summarize(self.t, self.theta, self.u, self.scenario.metrics, self.diverged_at_s)


def control_grid(s: Scenario) -> np.ndarray:
    """t_k = k dt, k = 0..K."""
    return np.arange(s.steps + 1) * s.dt


def stage_grid(s: Scenario) -> np.ndarray:
    """The half-step grid of the RK4 stages, j h / 2 for j = 0 .. 2 K substeps."""
    h = s.dt / s.rates.substeps
    return np.arange(2 * s.steps * s.rates.substeps + 1) * (h / 2.0)


def plant_tables(s: Scenario) -> np.ndarray:
    """The plant's channels on the stage grid, (n, S, C) (the DC motor's: a(t), b(t) and
    w(t) = -T_L/J)."""
    return tables(s, stage_grid(s))


class _DCTables:
    """The DC motor's channel tables by what they depend on, the most recently used last, at
    most CHUNK_BYTES of them (or the one in use): a batch's chunks, and runs one after the
    other of the same plant under other gains or initial states, compute them once. Nothing
    outside reads them but the kernels (a trajectory's a and b are copies)."""

    def __init__(self) -> None:
        self._tables: dict[object, np.ndarray] = {}

    def get(self, key: object, s: Scenario) -> np.ndarray:
        """The tables of ``key``, computed for ``s`` unless kept. Two threads at once may
        compute the same tables twice, never wrong ones (the dict's operations are atomic)."""
        found = self._tables.pop(key, None)
        if found is None:
            found = plant_tables(s)
        self._tables[key] = found  # the most recent last
        while len(self._tables) > 1 and self.nbytes() > CHUNK_BYTES:
            self._tables.pop(next(iter(self._tables)), None)
        return found

    def nbytes(self) -> int:
        """The memory the tables hold."""
        return sum(a.nbytes for a in self._tables.values())


_DC_TABLES = _DCTables()


class _Tables:
    """Unique plant and reference tables of a batch (scenarios that share them share memory)."""

    def __init__(self) -> None:
        self.plant: dict[object, int] = {}
        self.plant_rows: list[np.ndarray] = []
        self.ref: dict[object, int] = {}
        self.ref_rows: list[np.ndarray] = []

    def plant_index(self, s: Scenario) -> int:
        key: object = (
            (s.plant, s.motors, s.b_form, s.variation, s.load, s.steps, s.dt, s.rates.substeps)
            if isinstance(s.plant, PlantModel)
            else id(s)  # a plugin's tables() may read anything of the scenario
        )
        if key not in self.plant:
            self.plant[key] = len(self.plant_rows)
            if isinstance(s.plant, PlantModel):  # by value: kept for a later chunk or run
                self.plant_rows.append(_DC_TABLES.get(key, s))
            else:
                self.plant_rows.append(plant_tables(s))
        return self.plant[key]

    def ref_index(self, s: Scenario) -> int:
        key: object = (s.reference, s.steps, s.dt)
        try:
            hash(key)
        except TypeError:  # a plugin reference's parameters that do not hash
            key = (id(s.reference), s.steps, s.dt)
        if key not in self.ref:
            self.ref[key] = len(self.ref_rows)
            self.ref_rows.append(evaluate_reference(s.reference, control_grid(s)))
        return self.ref[key]


def _padded(rows: list[np.ndarray], axis_sizes: tuple[int, ...]) -> np.ndarray:
    """Arrays of equal rank stacked, each zero-padded to ``axis_sizes`` (one per axis)."""
    if len(rows) == 1 and rows[0].shape == axis_sizes:
        return np.ascontiguousarray(rows[0][None])
    out = np.zeros((len(rows), *axis_sizes))
    for k, r in enumerate(rows):
        out[k][tuple(slice(0, d) for d in r.shape)] = r
    return out


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    """np.stack without the copy for a single row."""
    return rows[0][None] if len(rows) == 1 else np.stack(rows)


def _graph_key(s: Scenario) -> object:
    """What a controller's listening graph depends on: its parameters (by value where they
    hash) and the topology."""
    try:
        return hash(s.controller), s.controller, s.topology
    except TypeError:  # a plugin's parameters that do not hash: by identity
        return id(s.controller), s.topology


def _run_group(group: Sequence[Scenario]) -> list[Trajectory]:
    """Run scenarios of one shape (n, K, dt, substeps) in one kernel call."""
    s0 = group[0]
    B, n, K = len(group), s0.n, s0.steps
    tables = _Tables()
    tab_idx = np.array([tables.plant_index(s) for s in group], dtype=np.int64)
    ref_idx = np.array([tables.ref_index(s) for s in group], dtype=np.int64)
    S = tables.plant_rows[0].shape[1]
    tabs = _padded(tables.plant_rows, (n, S, max(r.shape[2] for r in tables.plant_rows)))
    ref_tab = _stack(tables.ref_rows)

    plants = [plant_data(s) for s in group]
    law = compile_group([s.controller for s in group], [pd.model for pd in plants])
    adj = np.empty((B, n + 1, n + 1))
    plant = np.array([law.kernels.plant_code(pd.model) for pd in plants], dtype=np.int64)
    pconst = _padded(
        [pd.constants for pd in plants], (n, max(pd.constants.shape[1] for pd in plants))
    )
    x0 = _padded([pd.x0 for pd in plants], (n, max(pd.x0.shape[1] for pd in plants)))
    graphs: dict[object, np.ndarray] = {}
    for bi, s in enumerate(group):
        gkey = _graph_key(s)
        if gkey not in graphs:
            graphs[gkey] = listen_graph(s.controller, s.adjacency)
        adj[bi] = graphs[gkey]

    theta = np.empty((B, n + 1, K + 1))
    omega = np.empty((B, n + 1, K + 1))
    current = np.empty((B, n, K + 1))
    u = np.empty((B, n, K + 1))
    diverged = np.empty(B, dtype=np.int64)
    law.kernels.module.run_batch(
        law.codes,
        law.params,
        adj,
        plant,
        pconst,
        x0,
        tab_idx,
        tabs,
        ref_idx,
        ref_tab,
        s0.dt,
        s0.rates.substeps,
        DIVERGENCE_LIMIT,
        law.n_mem,
        theta,
        omega,
        current,
        u,
        diverged,
    )

    t = control_grid(s0)
    ctrl_cols = slice(0, None, 2 * s0.rates.substeps)
    return [
        Trajectory(
            scenario=s,
            t=t,
            theta=theta[bi],
            omega=omega[bi],
            accel_ref=ref_tab[ref_idx[bi], 2],
            u=u[bi],
            current=current[bi],
            a=_channel(s, tabs[tab_idx[bi], :, ctrl_cols], "a"),
            b=_channel(s, tabs[tab_idx[bi], :, ctrl_cols], "b"),
            diverged_at_s=None if diverged[bi] < 0 else float(t[diverged[bi]]),
        )
        for bi, s in enumerate(group)
    ]


def _channel(s: Scenario, tab: np.ndarray, name: str) -> np.ndarray:
    """(n, T) the plant's channel ``name`` (the DC motor's a or b), NaN for a plant without."""
    got = channel(s, tab, name)
    return np.full(tab.shape[:2], np.nan) if got is None else got.copy()


def simulate(scenario: Scenario) -> Trajectory:
    """Run one scenario in lockstep."""
    return _run_group([scenario])[0]


def _shape_key(s: Scenario) -> tuple[int, int, float, int]:
    return (s.n, s.steps, s.dt, s.rates.substeps)


def simulate_batch(
    scenarios: Sequence[Scenario],
    chunk: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Iterator[Trajectory]:
    """Run many scenarios; yields trajectories in input order.

    Scenarios of the same shape run together in chunks small enough for CHUNK_BYTES of
    recorded data (or ``chunk`` scenarios); ``progress(k)`` is called after each chunk of k.
    """
    order = sorted(range(len(scenarios)), key=lambda i: (_shape_key(scenarios[i]), i))
    pending: dict[int, Trajectory] = {}
    emitted = 0
    pos = 0
    while pos < len(order):
        key = _shape_key(scenarios[order[pos]])
        n, K = key[0], key[1]
        per = (n * 4 + 2 * (n + 1) + 2 * n) * (K + 1) * 8
        size = chunk or max(1, CHUNK_BYTES // per)
        end = pos
        while end < len(order) and end - pos < size and _shape_key(scenarios[order[end]]) == key:
            end += 1
        idx = order[pos:end]
        for i, traj in zip(idx, _run_group([scenarios[i] for i in idx]), strict=True):
            pending[i] = traj
        if progress is not None:
            progress(len(idx))
        pos = end
        while emitted in pending:
            yield pending.pop(emitted)
            emitted += 1


def summarize_batch(scenarios: Sequence[Scenario], chunk: int | None = None) -> list[Summary]:
    """Metrics of many scenarios without keeping their trajectories."""
    return [traj.summary() for traj in simulate_batch(scenarios, chunk)]


def robustness(traj: Trajectory) -> Robustness:
    """The robustness check (``canflock.control.robustness``) along a trajectory."""
    return check(traj.scenario, traj.t, traj.theta, traj.omega, traj.accel_ref, traj.a, traj.b)
