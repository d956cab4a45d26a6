"""The compiled kernels for a set of controllers and plants: ``kernels_for(plugins, plants)``.

``canflock.control.kernel`` holds the lockstep kernel and the network kernel, with a
placeholder where the control law goes and one where the plant's RK4 step goes. For a set of
controller plugins and plant models this module writes a copy of kernel.py whose ``law_one``
dispatches on a code to each plugin's step function and whose ``plant_advance`` dispatches on a
code to an RK4 step of each plant's derivative function (imported by name, compiled inline,
unrolled over the plant's state), imports it and returns it with the code of each. The
built-in laws and plants share one module, always in the same order (warmed ahead by
``canflock.rig.warm``); a set with a plugin in it gets a module of exactly the laws and plants
it runs, which compiles in a fraction of the time (the built-in laws are most of the code).

The copy lives in the kernel directory (``CANFLOCK_KERNEL_DIR``, else ``~/.cache/canflock/
kernels``) under a name made of the hash of everything it is compiled from: kernel.py, the
modules of the step functions (a plugin's own file included) and numba's version. numba caches
its machine code beside it, so a plugin compiles once and loads from the cache in every later
run and process; an edit of any of those files gives a new name, never stale code. The file's
time stamp is fixed, so that the same copy written on another host (a VM) matches the cache.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from canflock.control import kernel as template
from canflock.control.plugins import (
    DERIV_PARAMETERS,
    ControllerPlugin,
    Dynamics,
    PluginError,
    load_function,
    load_step,
)

BEGIN, END = "# canflock:laws-begin", "# canflock:laws-end"
PLANTS_BEGIN, PLANTS_END = "# canflock:plants-begin", "# canflock:plants-end"
#: the built-in step functions, in their kernel codes' order
BUILTIN_STEPS = (
    "canflock.control.laws:open_loop",
    "canflock.control.laws:apf",
    "canflock.control.laws:apf_smc",
    "canflock.control.laws:pid",
)
#: the built-in plant dynamics (state dimension, channels, derivative), in their codes' order
BUILTIN_DERIVS: tuple[Dynamics, ...] = (
    Dynamics(2, 3, "canflock.control.dynamics:dc_reduced"),
    Dynamics(3, 3, "canflock.control.dynamics:dc_electrical"),
)
#: modules the kernel and the built-in laws compile in (constants), hashed into the name
DEPENDS = ("canflock.control.codes",)
STAMP = 1_000_000_000  # the generated files' mtime (s): the same on every host


@dataclass(frozen=True)
class Kernels:
    """A generated kernel module, the step functions and the plant models it dispatches to, by
    code."""

    module: ModuleType
    steps: tuple[str, ...]
    path: Path
    derivs: tuple[Dynamics, ...] = BUILTIN_DERIVS

    def code(self, plugin: ControllerPlugin) -> int:
        """The code that runs ``plugin``'s step in this module's ``law_one``."""
        return self.steps.index(plugin.step_ref)

    def plant_code(self, model: Dynamics) -> int:
        """The code that integrates the plant dynamics ``model`` in ``plant_advance``."""
        return self.derivs.index(model)


def kernel_dir() -> Path:
    """Where generated kernels (and numba's cache of them) live."""
    env = os.environ.get("CANFLOCK_KERNEL_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "canflock" / "kernels"


def key_for(
    plugins: Iterable[ControllerPlugin], plants: Iterable[Dynamics] = ()
) -> tuple[tuple[str, ...], tuple[Dynamics, ...]]:
    """(steps, dynamics) of the kernel module that runs them: the built-in module (every
    built-in law and plant, in their codes' order) when they are all built-ins, else exactly
    the steps and dynamics asked for, sorted (a smaller kernel compiles in a fraction of the
    time: the built-in laws are most of its code)."""
    steps = {p.step_ref for p in plugins}
    derivs = set(plants)
    if steps <= set(BUILTIN_STEPS) and derivs <= set(BUILTIN_DERIVS):
        return BUILTIN_STEPS, BUILTIN_DERIVS
    return tuple(sorted(steps)), tuple(sorted(derivs))


def kernels_for(plugins: Iterable[ControllerPlugin], plants: Iterable[Dynamics] = ()) -> Kernels:
    """The kernels that run every plugin in ``plugins`` and every plant's dynamics in
    ``plants``: the module of ``key_for`` them, or for plugins one this process has loaded
    already for a larger set (a comparison of several plugins compiles each kernel once; the
    built-ins alone always run their own module, warmed ahead). PluginError if a function
    cannot be imported or has the wrong signature."""
    key = key_for(plugins, plants)
    with _LOCK:
        if key in _LOADED:
            return _LOADED[key]
        builtin = key == (BUILTIN_STEPS, BUILTIN_DERIVS)  # always its own, warmed module
        for (steps, derivs), loaded in _LOADED.items():
            # a module already loaded in this process that runs all of them and more: its
            # kernels (compiled here once) serve this set of plugins as well
            if not builtin and set(key[0]) <= set(steps) and set(key[1]) <= set(derivs):
                return loaded
        _LOADED[key] = _load(*key)
        return _LOADED[key]


_LOCK = threading.Lock()
_LOADED: dict[tuple[tuple[str, ...], tuple[Dynamics, ...]], Kernels] = {}


def source(steps: tuple[str, ...], derivs: tuple[Dynamics, ...] = BUILTIN_DERIVS) -> str:
    """kernel.py with its law placeholder replaced by the dispatch over ``steps`` and its plant
    placeholder by the RK4 steps of ``derivs``."""
    text = inspect.getsource(template)
    text = _replace(text, PLANTS_BEGIN, PLANTS_END, _plants(steps, derivs))
    return _replace(text, BEGIN, END, _laws(steps))


def _replace(text: str, begin: str, end: str, body: str) -> str:
    head, sep, rest = text.partition(begin)
    _, sep2, tail = rest.partition(end)
    if not sep or not sep2:
        raise RuntimeError(f"{template.__file__}: the {begin} / {end} markers are missing")
    return head + begin + "\n" + body + end + tail


def _wrapped(prefix: str, refs: Iterable[str]) -> str:
    """Imports of the functions ``refs`` as _raw<prefix>_<code>, each wrapped as an inlined
    njit function _<prefix>_<code>."""
    lines = []
    for code, ref in enumerate(refs):
        module, _, attr = ref.partition(":")
        raw = f"_raw{prefix}_{code}"
        lines.append(f"from {module} import {attr} as {raw}")
        lines.append(
            f"_{prefix}_{code} = njit(inline='always')({raw}.py_func "
            f"if isinstance({raw}, _Dispatcher) else {raw})"
        )
    return "\n".join(lines)


def _laws(steps: tuple[str, ...]) -> str:
    if not steps:  # a module for a plant alone (a motor's plant runner): no law is called
        return "# generated by canflock.control.compiled for no control law\n\n" + LAW_ONE.format(
            branches="    return 0.0"
        )
    call = "(p, i, theta, omega, w, mem, dt)"
    branches = [
        f"    if code == {c}:\n        return float(_step_{c}{call})" for c in range(len(steps) - 1)
    ]
    branches.append(f"    return float(_step_{len(steps) - 1}{call})")
    body = LAW_ONE.format(branches="\n".join(branches))
    return (
        f"# generated by canflock.control.compiled for: {', '.join(steps)}\n"
        f"from numba.core.registry import CPUDispatcher as _Dispatcher\n"
        f"{_wrapped('step', steps)}\n\n{body}\n"
    )


def _plants(steps: tuple[str, ...], derivs: tuple[Dynamics, ...]) -> str:
    if not derivs:  # a module for a law alone (a motor's law): no plant is integrated
        return "# generated by canflock.control.compiled for no plant\n\n" + PLANT_ADVANCE.format(
            branches="    return"
        )
    parts = [
        f"# generated by canflock.control.compiled for: {', '.join(d.deriv for d in derivs)}",
        "from numba.core.registry import CPUDispatcher as _Dispatcher",
        _wrapped("deriv", (d.deriv for d in derivs)),
    ]
    for code, d in enumerate(derivs):
        parts.append(_rk4(code, d.dim, d.channels))
    args = "x, u, h, substeps, tab, s_base, pc"
    branches = [
        f"    {'if' if c == 0 else 'elif'} code == {c}:\n        _advance_{c}({args})"
        for c in range(len(derivs) - 1)
    ]
    last = f"_advance_{len(derivs) - 1}({args})"
    branches.append(f"    else:\n        {last}" if branches else f"    {last}")
    parts.append(PLANT_ADVANCE.format(branches="\n".join(branches)))
    return "\n\n".join(parts) + "\n"


def _rk4(code: int, dim: int, channels: int) -> str:
    """One control period of RK4 steps of derivative ``code``, unrolled over ``dim`` states;
    the ``channels`` at a stage are a tuple of scalars read from the table (no array view)."""
    xs = [f"x{j}" for j in range(dim)]
    d = f"_deriv_{code}"

    def stage(k: str, scale: str) -> str:
        return "(" + ", ".join(f"x{j} + {scale}h * {k}[{j}]" for j in range(dim)) + ",)"

    def chans(row: str) -> str:
        return "(" + "".join(f"tab[{row}, {j}], " for j in range(channels)) + ")"

    lines = [
        '@njit(cache=True, inline="always", error_model="numpy")',
        f"def _advance_{code}(x, u, h, substeps, tab, s_base, pc):",
        *(f"    x{j} = x[{j}]" for j in range(dim)),
        "    for m in range(substeps):",
        "        s0 = s_base + 2 * m",
        f"        c0 = {chans('s0')}",
        f"        cm = {chans('s0 + 1')}",
        f"        c1 = {chans('s0 + 2')}",
        f"        k1 = {d}(pc, ({', '.join(xs)},), u, c0)",
        f"        k2 = {d}(pc, {stage('k1', '0.5 * ')}, u, cm)",
        f"        k3 = {d}(pc, {stage('k2', '0.5 * ')}, u, cm)",
        f"        k4 = {d}(pc, {stage('k3', '')}, u, c1)",
        *(
            f"        x{j} = x{j} + h / 6.0 * (k1[{j}] + 2.0 * k2[{j}] + 2.0 * k3[{j}] + k4[{j}])"
            for j in range(dim)
        ),
        *(f"    x[{j}] = x{j}" for j in range(dim)),
    ]
    return "\n".join(lines)


PLANT_ADVANCE = '''
@njit(cache=True, inline="always", error_model="numpy")
def plant_advance(
    code: int,
    x: np.ndarray,
    u: float,
    h: float,
    substeps: int,
    tab: np.ndarray,
    s_base: int,
    pc: np.ndarray,
) -> None:
    """One control period of the plant of ``code``: RK4 substeps with u held, x in place."""
{branches}
'''


LAW_ONE = '''
@njit(cache=True, inline="always", error_model="numpy")
def law_one(
    code: int,
    p: np.ndarray,
    adj: np.ndarray,
    i: int,
    theta: np.ndarray,
    omega: np.ndarray,
    z: np.ndarray,
    dt: float,
) -> float:
    """u of follower i (1..n): the step function of ``code`` on row i of the graph and the
    follower's memory z[i - 1] (updated in place)."""
    w = adj[i]
    mem = z[i - 1]
{branches}
'''


def _inputs_digest(refs: Iterable[str], text: str) -> str:
    import numba

    h = hashlib.sha256(text.encode())
    h.update(numba.__version__.encode())
    for module in sorted({ref.partition(":")[0] for ref in refs} | set(DEPENDS)):
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            raise PluginError(f"module {module!r} cannot be found")
        if Path(spec.origin).is_file():
            h.update(Path(spec.origin).read_bytes())
    return h.hexdigest()[:20]


def _load(steps: tuple[str, ...], derivs: tuple[Dynamics, ...]) -> Kernels:
    for ref in steps:  # a clear error before numba sees anything
        load_step(ref, ref)
    for d in derivs:
        load_function(d.deriv, "deriv", d.deriv, DERIV_PARAMETERS, "dx")
    text = source(steps, derivs)
    digest = _inputs_digest([*steps, *(d.deriv for d in derivs)], text)
    path = _write(f"canflock_kernel_{digest}.py", text)
    name = path.stem
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return Kernels(module, steps, path, derivs)


def _write(name: str, text: str) -> Path:
    """The file ``name`` with ``text`` in the kernel directory (atomically; a temporary
    directory if that one is not writable)."""
    for folder in (kernel_dir(), Path(tempfile.gettempdir()) / "canflock-kernels"):
        path = folder / name
        try:
            if not (path.is_file() and path.read_text() == text):
                folder.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".py")
                with os.fdopen(fd, "w") as fh:
                    fh.write(text)
                os.utime(tmp, (STAMP, STAMP))
                os.replace(tmp, path)
            return path
        except OSError:
            continue
    raise PluginError(f"no writable directory for the compiled kernels (tried {kernel_dir()})")
