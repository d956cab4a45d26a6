"""Controller plugins: a parameter dataclass and a step function, found by name.

A controller is a ``ControllerPlugin``::

    from dataclasses import dataclass
    from canflock.control.plugins import ControllerPlugin

    @dataclass(frozen=True)
    class Gains:                 # validated like every scenario table: unknown key, wrong type
        kp: float = 10.0         # or a check in __post_init__ (raise ParamError) -> one message
        def __post_init__(self) -> None:
            require_positive("kp", self.kp)

    def step(p, i, theta, omega, w, mem, dt):   # the signature of canflock.control.laws
        return p[0] * (theta[0] - theta[i])

    PLUGIN = ControllerPlugin(name="p_only", params=Gains, step=step)

A scenario names it as ``[controller] kind = "my_package.laws:PLUGIN"`` (module:attribute), or
by the name of an entry point in the group ``canflock.controllers`` that points to the plugin.
The built-in laws (``apf``, ``apf_smc``, ``pid``, ...) are plugins of this same form.

The step function is compiled (numba, inlined) into canflock's kernels: the lockstep simulator,
the virtual network engine and the motor processes all run it unchanged
(``canflock.control.compiled``). It must be a module-level function of an importable module
(plain Python, or already ``numba.njit``-ed) written in the subset of Python numba compiles.

This module imports no numba: a scenario is validated without compiling anything.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from canflock.control.controllers import (
    APF,
    APFSMC,
    CrossCoupling,
    MasterSlavePID,
    OpenLoop,
    RelativeCoupling,
)
from canflock.control.plants import STRICT_DATA

GROUP = "canflock.controllers"
#: the parameters of the documented step signature, in order
STEP_PARAMETERS = ("p", "i", "theta", "omega", "w", "mem", "dt")


class PluginError(ValueError):
    """A plugin that cannot be used: not found, not importable, a wrong step signature, bad
    declared parameters or a step that does not compile. One sentence naming the plugin."""


@dataclass(frozen=True)
class ControllerPlugin:
    """A controller: ``params`` (a dataclass of its own, whose instances are a scenario's
    controller: the class says which plugin a scenario runs),
    ``step`` (the law, see ``canflock.control.laws`` for the signature) and ``memory`` (floats
    of per-follower memory the step may keep in ``mem``).

    ``step`` is the function or its ``"module:attribute"`` (imported only when a kernel is
    built). Optional methods of the parameter class: ``pack() -> np.ndarray`` (default: the
    fields in order, as floats: bool as 0/1, None as inf) and ``graph(A) -> np.ndarray`` (the
    weights the law listens with; default the scenario's adjacency A).
    """

    name: str
    params: type
    step: Callable[..., float] | str
    memory: int = 0
    description: str = ""
    _ref: list[str] = field(default_factory=list, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise PluginError(f"a controller plugin needs a name (got {self.name!r})")
        if not (isinstance(self.params, type) and dataclasses.is_dataclass(self.params)):
            raise PluginError(
                f"controller {self.name!r}: params must be a dataclass (got {self.params!r})"
            )
        if not isinstance(self.memory, int) or self.memory < 0:
            raise PluginError(
                f"controller {self.name!r}: memory must be an int >= 0 (got {self.memory!r})"
            )
        other = _BY_PARAMS.get(self.params)
        if other is not None and other != self:
            raise PluginError(
                f"controller {self.name!r}: {self.params.__name__} is already the parameter "
                f"class of controller {other.name!r}; give each controller a class of its own "
                "(a subclass will do)"
            )
        if "__pydantic_config__" not in vars(self.params):
            self.params.__pydantic_config__ = STRICT_DATA  # type: ignore[attr-defined]
        _BY_PARAMS[self.params] = self

    @property
    def step_ref(self) -> str:
        """``module:attribute`` of the step function (what a generated kernel imports)."""
        if isinstance(self.step, str):
            return self.step
        fn = inspect.unwrap(getattr(self.step, "py_func", self.step))
        qual = getattr(fn, "__qualname__", "")
        if "<" in qual or not getattr(fn, "__module__", None):
            raise PluginError(
                f"controller {self.name!r}: the step {qual or fn!r} must be a module-level "
                "function of an importable module (a kernel imports it by name)"
            )
        return f"{fn.__module__}:{qual}"

    def step_function(self) -> Callable[..., float]:
        """The step as a Python function (imported if given by name), signature checked."""
        return load_step(f"controller {self.name!r}", self.step)

    def pack(self, params: object) -> np.ndarray:
        """The packed parameter vector the step reads as ``p`` (float64)."""
        own = getattr(params, "pack", None)
        p = np.asarray(own() if callable(own) else default_pack(params), dtype=np.float64)
        if p.ndim != 1:
            raise PluginError(f"controller {self.name!r}: pack() must give a 1-d array")
        return p

    def graph(self, params: object, A: np.ndarray) -> np.ndarray:
        """The weights the law listens with: ``params.graph(A)`` if defined, else A."""
        own = getattr(params, "graph", None)
        return np.asarray(own(A) if callable(own) else A, dtype=np.float64)


def default_pack(params: object) -> list[float]:
    """The fields of a parameter dataclass in order, as floats (bool 0/1, None inf)."""
    out = []
    for f in dataclasses.fields(params):  # type: ignore[arg-type]
        if f.name == "kind":
            continue
        v = getattr(params, f.name)
        if v is None:
            out.append(math.inf)
        elif isinstance(v, bool | int | float):
            out.append(float(v))
        else:
            raise PluginError(
                f"{type(params).__name__}.{f.name}: a {type(v).__name__} does not pack into "
                "floats; give the parameter class a pack() method"
            )
    return out


def load_step(what: str, step: Callable[..., float] | str) -> Callable[..., float]:
    """The Python function of a step (imported if given as module:attribute; an njit
    dispatcher's ``py_func``), its signature checked. PluginError naming ``what``."""
    fn = _import(step, f"{what}: step") if isinstance(step, str) else step
    fn = getattr(fn, "py_func", fn)
    if not callable(fn):
        raise PluginError(f"{what}: the step {fn!r} is not a function")
    check_signature(what, fn)
    return fn


def check_signature(what: str, fn: Callable[..., Any]) -> None:
    """PluginError unless fn takes exactly the seven positional parameters of a step."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        raise PluginError(f"{what}: cannot read the step's signature") from None
    params = list(sig.parameters.values())
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if len(positional) != len(STEP_PARAMETERS) or len(params) != len(positional):
        got = ", ".join(p.name for p in params)
        raise PluginError(
            f"{what}: the step must take ({', '.join(STEP_PARAMETERS)}) -> u (got ({got}))"
        )


_BY_PARAMS: dict[type, ControllerPlugin] = {}
_BY_NAME: dict[str, ControllerPlugin] = {}

BUILTIN: dict[str, ControllerPlugin] = {
    p.name: p
    for p in (
        ControllerPlugin("open_loop", OpenLoop, "canflock.control.laws:open_loop"),
        ControllerPlugin("apf", APF, "canflock.control.laws:apf"),
        ControllerPlugin("apf_smc", APFSMC, "canflock.control.laws:apf_smc"),
        ControllerPlugin("pid", MasterSlavePID, "canflock.control.laws:pid", memory=1),
        ControllerPlugin("cross_coupling", CrossCoupling, "canflock.control.laws:pid", 1),
        ControllerPlugin("relative_coupling", RelativeCoupling, "canflock.control.laws:pid", 1),
    )
}
for _name, _plugin in BUILTIN.items():
    _plugin._ref.append(_name)


def _import(ref: str, what: str) -> Any:
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise PluginError(f"{what}: {ref!r} is not module:attribute")
    try:
        obj: Any = importlib.import_module(module)
    except Exception as exc:  # any error of the user's module: one sentence, not a traceback
        raise PluginError(
            f"{what}: cannot import {module!r} ({type(exc).__name__}: {exc})"
        ) from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{what}: module {module!r} has no {attr!r}") from None
    return obj


def _entry_point(name: str) -> ControllerPlugin | None:
    found = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not found:
        return None
    try:
        obj = found[0].load()
    except Exception as exc:
        raise PluginError(
            f"controller {name!r} (entry point {found[0].value}): cannot import it "
            f"({type(exc).__name__}: {exc})"
        ) from None
    return _as_plugin(obj, f"controller {name!r} (entry point {found[0].value})")


def _as_plugin(obj: Any, what: str) -> ControllerPlugin:
    if not isinstance(obj, ControllerPlugin):
        raise PluginError(f"{what}: {obj!r} is not a canflock ControllerPlugin")
    return obj


def resolve(kind: str) -> ControllerPlugin:
    """The plugin a scenario's ``controller.kind`` names: a built-in, an entry point of
    ``canflock.controllers`` or ``module:attribute``. PluginError when none."""
    if kind in BUILTIN:
        return BUILTIN[kind]
    if kind in _BY_NAME:
        return _BY_NAME[kind]
    plugin = (
        _as_plugin(_import(kind, f"controller {kind!r}"), f"controller {kind!r}")
        if ":" in kind
        else _entry_point(kind)
    )
    if plugin is None:
        raise PluginError(
            f"unknown kind {kind!r} (choose from {', '.join(BUILTIN)}, an entry point of "
            f"{GROUP} or module:attribute)"
        )
    plugin.step_function()  # the step imports and has the signature, or one sentence now
    if not plugin._ref:
        plugin._ref.append(kind)
    _BY_NAME[kind] = plugin
    return plugin


def plugin_of(params: object) -> ControllerPlugin:
    """The plugin whose parameter class ``params`` is an instance of."""
    plugin = _BY_PARAMS.get(type(params))
    if plugin is None:
        raise PluginError(f"not the parameters of a controller plugin: {params!r}")
    return plugin


def kind_of(params: object) -> str:
    """What a scenario file writes as ``controller.kind`` for these parameters."""
    plugin = plugin_of(params)
    if plugin._ref:
        return plugin._ref[0]
    raise PluginError(
        f"controller {plugin.name!r} was never named (resolve it by module:attribute or "
        "entry point), so a scenario file cannot refer to it"
    )
