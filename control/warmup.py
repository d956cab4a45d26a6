"""Every numba kernel of the project compiled (or loaded from numba's cache) at once:
``compile_kernels``, run by ``python -m canflock.rig.warm`` and the VM runner; and those of a
node process alone: ``node_kernels``, which the rig's fork server loads before it forks the
nodes (``canflock.nodes.launch``)."""

from __future__ import annotations

import numpy as np

from canflock.control.law import Law, outputs
from canflock.control.laws import apf_force
from canflock.control.netsim import ideal_views, simulate_network
from canflock.control.plant_runner import PlantRunner
from canflock.control.scenario import Scenario
from canflock.control.simulate import robustness, simulate

#: the kernels in two parts that two processes can compile at once on a fresh machine: the
#: batch simulator (parallel; about two thirds of a cold compile) and all the others
PARTS = ("batch", "others")


def compile_kernels(scenario: Scenario, parts: tuple[str, ...] = PARTS) -> None:
    """Compile (or load from numba's cache) every kernel of the project, with the argument
    types a run of ``scenario`` gives them: the batch simulator and the robustness check's APF
    part ("batch"); the plant step of a follower, the one-follower and all-followers control
    laws, the virtual network engine and the APF force ("others"). For a cache warmed ahead of
    time, e.g. for a VM whose CPU differs from this one, or once before the test suite's
    workers start."""
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"no kernel part {sorted(unknown)[0]!r} (parts: {', '.join(PARTS)})")
    s = scenario
    short = s.replace(duration_s=2 * s.dt)
    if "batch" in parts:
        robustness(simulate(short))
    if "others" in parts:
        node_kernels(s)
        theta, omega = np.zeros(s.n + 1), np.zeros(s.n + 1)
        outputs(s.controller, s.adjacency, theta, omega)
        simulate_network(short, ideal_views(short), stop_gain=20.0)
        apf_force(0.0, 1.0, 1.0, 0.5, 1.0, True)


def node_kernels(scenario: Scenario) -> None:
    """Compile (or load from numba's cache) the kernels a node process runs: the plant step
    and the one-follower law, each called once on copies, as the nodes' own warm-ups call
    them. No parallel kernel runs, so no worker thread is started: a process may fork after
    this."""
    s = scenario
    PlantRunner(s, 1).warm_up()
    Law(s.controller, s.adjacency, s.n, s.dt).warm_up(1, np.zeros(s.n + 1), np.zeros(s.n + 1))
