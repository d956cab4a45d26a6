"""The control law of one node, as a node process calls it: ``Law(controller, A, n, dt)``.

The leader (a motor leader tracking f(t)) and every follower call the compiled law of their
controller plugin (``law_one`` of the kernel module ``canflock.control.compiled`` builds for
it) with the same arguments: the controller's kernel code and packed parameters, the graph the
controller listens on, the follower's index, the rig state as the node sees it, the controller
memory and the control period. ``Law`` holds what does not change from tick to tick (code,
parameters, graph, memory z, dt) so that a node writes only::

    law = Law(scenario.controller, scenario.adjacency, scenario.n, scenario.dt)
    law.warm_up(index, theta, omega)    # compile or load numba's cache now, not in a tick
    u = law(index, theta, omega)        # u_i, eq. (8) / (14); z[i - 1] updated in place
    law.set_parameter("k2", 25.0)       # a gain at run time (the motor's object 0x2200)

The lockstep simulator (``run_batch``) and the virtual network engine (``run_network``) of the
same kernel module run the same law on the same layout, so a node's u equals the simulator's
for the same view of the rig.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from canflock.control import gains
from canflock.control.compiled import Kernels, kernels_for
from canflock.control.errors import ParamError
from canflock.control.plugins import ControllerPlugin, Dynamics, PluginError, plugin_of


@dataclass(frozen=True)
class Compiled:
    """The kernels that run a group of controllers, with each one's code, packed parameters
    (padded to one width) and the memory width the group needs."""

    kernels: Kernels
    codes: np.ndarray
    params: np.ndarray
    n_mem: int


def compile_group(controllers: Sequence[object], plants: Sequence[Dynamics] = ()) -> Compiled:
    """Kernels, codes and packed parameters for these controllers (one per scenario), in a
    kernel module that also integrates the plant dynamics ``plants``."""
    plugins = [plugin_of(c) for c in controllers]
    kernels = kernels_for(plugins, plants)
    packs = [pl.pack(c) for pl, c in zip(plugins, controllers, strict=True)]
    params = np.zeros((len(packs), max([1, *(len(p) for p in packs)])))
    for k, p in enumerate(packs):
        params[k, : len(p)] = p
    codes = np.array([kernels.code(pl) for pl in plugins], dtype=np.int64)
    return Compiled(kernels, codes, params, max([1, *(pl.memory for pl in plugins)]))


def listen_graph(controller: object, A: np.ndarray) -> np.ndarray:
    """The weights the controller's law listens with on adjacency A (contiguous float64)."""
    return np.ascontiguousarray(plugin_of(controller).graph(controller, A), dtype=np.float64)


def check(controller: object, A: np.ndarray, theta0: np.ndarray, dt: float) -> None:
    """Compile the law of ``controller`` now (or load it from numba's cache) and run it once
    for follower 1 at the state theta0 (n+1,) at rest: PluginError with one sentence when its
    step does not compile or raises. The built-in laws pass; a plugin is checked before a run
    starts anything."""
    from numba.core.errors import NumbaError

    plugin = plugin_of(controller)
    n = theta0.shape[0] - 1
    try:
        Law(controller, A, n, dt).warm_up(1, np.asarray(theta0, dtype=float), np.zeros(n + 1))
    except NumbaError as exc:
        raise PluginError(
            f"controller {plugin.name!r}: its step does not compile: {_numba_reason(exc)}"
        ) from None
    except Exception as exc:  # the plugin's own code raised: one sentence, not a traceback
        raise PluginError(
            f"controller {plugin.name!r}: its step raised {type(exc).__name__}: {exc}"
        ) from None


def _numba_reason(exc: Exception) -> str:
    """The line of a numba error that says what is wrong (numba's message is a page)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    skip = ("Failed in nopython mode pipeline", "During:", "File ", "^", "raised from")
    useful = [ln for ln in lines if not ln.startswith(skip) and not ln.startswith("<")]
    return (useful or lines or [type(exc).__name__])[0]


class Law:
    """The law of ``controller`` on a rig of ``n`` followers with adjacency ``A`` (see the
    module docstring). theta and omega given to a call are (n+1,) arrays, node 0 the leader's
    reference (rad, rad/s); dt is the control period (s)."""

    def __init__(self, controller: object, A: np.ndarray, n: int, dt: float) -> None:
        self.controller = controller
        self.plugin: ControllerPlugin = plugin_of(controller)
        group = compile_group([controller])
        self.code = int(group.codes[0])
        self.p = group.params[0]
        self._law_one: Callable[..., float] = group.kernels.module.law_one
        self._A = np.array(A, dtype=np.float64)
        self.adj = listen_graph(controller, A)
        self.z = np.zeros((n, group.n_mem))
        self.dt = float(dt)

    def __call__(self, index: int, theta: np.ndarray, omega: np.ndarray) -> float:
        """u of follower ``index`` (1..n) for the rig state (theta, omega); updates its memory."""
        return float(
            self._law_one(self.code, self.p, self.adj, index, theta, omega, self.z, self.dt)
        )

    def warm_up(self, index: int, theta: np.ndarray, omega: np.ndarray) -> None:
        """One call on copies (state and memory untouched): numba compiles the law, or loads
        it from its on-disk cache, before the node reports ready."""
        self._law_one(
            self.code, self.p, self.adj, index, theta.copy(), omega.copy(), self.z.copy(), self.dt
        )

    def parameters(self) -> dict[str, float]:
        """The controller's gains by field name (``canflock.control.gains``: NaN is an unset
        optional gain; bools and strings are not gains and are left out)."""
        return {g.name: g.value for g in gains.gains(self.controller)}

    def set_parameter(self, name: str, value: float) -> None:
        """Set gain ``name`` of the running law: checked as the scenario's value is
        (ParamError, the law unchanged, if refused), then packed into ``self.p`` in place, so
        the compiled step reads it from the next call on (its memory z is kept). The graph
        the law listens with is computed again (a plugin's ``graph`` may read a gain)."""
        new = gains.with_gain(self.controller, name, value)
        p = self.plugin.pack(new)
        adj = listen_graph(new, self._A)
        if p.size > self.p.size or adj.shape != self.adj.shape:
            raise ParamError(name, "changes the shape of the packed parameters")
        self.p[: p.size] = p
        self.p[p.size :] = 0.0
        self.adj[...] = adj
        self.controller = new

    def listens_to(self, index: int) -> list[int]:
        """The followers (1..n, not ``index`` itself) whose state the law of ``index`` reads."""
        n = self.z.shape[0]
        return [j for j in range(1, n + 1) if j != index and self.adj[index, j]]


def outputs(
    ctrl: object,
    A: np.ndarray,
    theta: np.ndarray,
    omega: np.ndarray,
    z: np.ndarray | None = None,
    dt: float = 0.0,
) -> np.ndarray:
    """u for every follower at one instant (a convenience over the compiled ``law_all``).

    theta, omega: (n+1,) with the leader reference at index 0; A: the scenario's adjacency;
    z: the followers' memory (n, m), updated in place (zeros when None).
    """
    n = theta.shape[0] - 1
    law = compile_group([ctrl])
    mem = np.zeros((n, law.n_mem)) if z is None else z
    u = np.zeros(n)
    law.kernels.module.law_all(
        int(law.codes[0]), law.params[0], listen_graph(ctrl, A),
        theta.astype(float), omega.astype(float), mem, dt, u,
    )  # fmt: skip
    return u
