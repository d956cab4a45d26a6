"""The control law of one node, as a node process calls it: ``Law(controller, A, n, dt)``.

The leader (a motor leader tracking f(t)) and every follower call the same compiled law
(``kernel.law_one``) with the same eight arguments: the kernel code and packed parameters of
the controller, the graph the controller listens on, the follower's index, the rig state as the
node sees it, the controller memory and the control period. ``Law`` holds what does not change
from tick to tick (code, parameters, graph, memory z, dt) so that a node writes only::

    law = Law(scenario.controller, scenario.adjacency, scenario.n, scenario.dt)
    law.warm_up(index, theta, omega)    # compile or load numba's cache now, not in a tick
    u = law(index, theta, omega)        # u_i, eq. (8) / (14); z[i - 1] updated in place

The lockstep simulator (``kernel.run_batch``) and the virtual network engine
(``kernel.run_network``) run the same law on the same layout, so a node's u equals the
simulator's for the same view of the rig.
"""

from __future__ import annotations

import numpy as np

from canflock.control.codes import N_MEMORY
from canflock.control.controllers import Controller
from canflock.control.kernel import law_one


class Law:
    """The law of ``controller`` on a rig of ``n`` followers with adjacency ``A`` (see the
    module docstring). theta and omega given to a call are (n+1,) arrays, node 0 the leader's
    reference (rad, rad/s); dt is the control period (s)."""

    def __init__(self, controller: Controller, A: np.ndarray, n: int, dt: float) -> None:
        self.controller = controller
        self.code = int(controller.code)
        self.p = controller.pack()
        self.adj = np.ascontiguousarray(controller.graph(A))
        self.z = np.zeros((n, N_MEMORY))
        self.dt = float(dt)

    def __call__(self, index: int, theta: np.ndarray, omega: np.ndarray) -> float:
        """u of follower ``index`` (1..n) for the rig state (theta, omega); updates its memory."""
        return float(law_one(self.code, self.p, self.adj, index, theta, omega, self.z, self.dt))

    def warm_up(self, index: int, theta: np.ndarray, omega: np.ndarray) -> None:
        """One call on copies (state and memory untouched): numba compiles the law, or loads
        it from its on-disk cache, before the node reports ready."""
        law_one(
            self.code, self.p, self.adj, index, theta.copy(), omega.copy(), self.z.copy(), self.dt
        )

    def listens_to(self, index: int) -> list[int]:
        """The followers (1..n, not ``index`` itself) whose state the law of ``index`` reads."""
        n = self.z.shape[0]
        return [j for j in range(1, n + 1) if j != index and self.adj[index, j]]
