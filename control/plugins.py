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

Plants (``PlantPlugin``, group ``canflock.plants``, a scenario's ``[plant] kind``) and
reference profiles (``ReferencePlugin``, group ``canflock.references``, ``[reference] kind``)
are found the same ways; the DC motor and the shipped profiles are plugins of those forms.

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
from typing import Any, NamedTuple

import numpy as np

from canflock.control.controllers import (
    APF,
    APFSMC,
    CrossCoupling,
    MasterSlavePID,
    OpenLoop,
    RelativeCoupling,
)
from canflock.control.plants import STRICT_DATA, PlantModel, dc_model, disturbance
from canflock.control.reference import REFERENCES as BUILTIN_REFERENCES

GROUP = "canflock.controllers"
PLANT_GROUP = "canflock.plants"
REFERENCE_GROUP = "canflock.references"
#: the parameters of the documented step signature, in order
STEP_PARAMETERS = ("p", "i", "theta", "omega", "w", "mem", "dt")
#: the parameters of a plant's derivative function, in order
DERIV_PARAMETERS = ("p", "x", "u", "c")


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
        CONTROLLERS.register(self)

    @property
    def step_ref(self) -> str:
        """``module:attribute`` of the step function (what a generated kernel imports)."""
        return function_ref(f"controller {self.name!r}", "step", self.step)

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
    return load_function(what, "step", step, STEP_PARAMETERS, "u")


def load_function(
    what: str, role: str, fn: Callable[..., Any] | str, parameters: tuple[str, ...], out: str
) -> Callable[..., Any]:
    """``load_step`` for any compiled function of a plugin: its ``role`` ("step", "deriv")
    takes ``parameters`` and returns ``out``."""
    got = _import(fn, f"{what}: {role}") if isinstance(fn, str) else fn
    got = getattr(got, "py_func", got)
    if not callable(got):
        raise PluginError(f"{what}: the {role} {got!r} is not a function")
    check_signature(what, got, parameters, role, out)
    return got


def check_signature(
    what: str,
    fn: Callable[..., Any],
    parameters: tuple[str, ...] = STEP_PARAMETERS,
    role: str = "step",
    out: str = "u",
) -> None:
    """PluginError unless fn takes exactly ``parameters`` (positional: the seven of a step by
    default)."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        raise PluginError(f"{what}: cannot read the {role}'s signature") from None
    params = list(sig.parameters.values())
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if len(positional) != len(parameters) or len(params) != len(positional):
        got = ", ".join(p.name for p in params)
        raise PluginError(
            f"{what}: the {role} must take ({', '.join(parameters)}) -> {out} (got ({got}))"
        )


def function_ref(what: str, role: str, fn: Callable[..., Any] | str) -> str:
    """``module:attribute`` of a plugin's compiled function (what a generated kernel imports)."""
    if isinstance(fn, str):
        return fn
    raw = inspect.unwrap(getattr(fn, "py_func", fn))
    qual = getattr(raw, "__qualname__", "")
    if "<" in qual or not getattr(raw, "__module__", None):
        raise PluginError(
            f"{what}: the {role} {qual or raw!r} must be a module-level function of an "
            "importable module (a kernel imports it by name)"
        )
    return f"{raw.__module__}:{qual}"


class Dynamics(NamedTuple):
    """What a kernel integrates for a plant: its state dimension, its number of channels and
    its derivative function (``module:attribute``)."""

    dim: int
    channels: int
    deriv: str


@dataclass(frozen=True)
class PlantPlugin:
    """A plant: ``params`` (a dataclass of its own: a scenario's ``[plant]`` table), ``dim``
    (floats of state: x[0] the angle in rad, x[1] the speed in rad/s, which the controllers
    see, then the plant's own), ``deriv`` (the derivative function, see
    ``canflock.control.dynamics`` for the signature, or its ``"module:attribute"``) and
    ``channels`` (the names of its time-varying inputs, which ``deriv`` reads as ``c``).

    Optional methods of the parameter class, each given the validated ``Scenario``:

    - ``constants(scenario) -> (n, P)``: each follower's constants, ``p`` of ``deriv``
      (default: the parameter fields packed as floats, the same for every follower);
    - ``tables(scenario, t) -> C arrays (n, len(t))``: the parameter-variation hook, the value
      of each channel at the times t (default: one channel ``w``, the scenario's loads as an
      acceleration -T_L / J with J of its ``[[motors]]``);
    - ``initial(scenario) -> (n, dim)``: the initial state (default: ``[initial]``'s angles and
      speeds, its ``current_a`` as x[2], zeros for the rest);
    - ``input_gain(scenario) -> (n,)``: d(speed')/du near rest, which the safe stop divides by
      (u = -g omega / b; default 1);
    - ``check(scenario)``: raise ``ParamError`` (keyed as the scenario file's key, e.g.
      ``plant.mass_kg``) for a scenario this plant cannot run.

    ``select(params) -> (dim, deriv)`` is for a plant whose equations depend on a parameter
    (the DC motor: reduced or electrical); without it every instance runs ``dim`` and
    ``deriv``.
    """

    name: str
    params: type
    dim: int
    deriv: Callable[..., Any] | str
    channels: tuple[str, ...] = ("w",)
    description: str = ""
    select: Callable[[Any], tuple[int, Callable[..., Any] | str]] | None = None
    _ref: list[str] = field(default_factory=list, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise PluginError(f"a plant plugin needs a name (got {self.name!r})")
        what = f"plant {self.name!r}"
        if not (isinstance(self.params, type) and dataclasses.is_dataclass(self.params)):
            raise PluginError(f"{what}: params must be a dataclass (got {self.params!r})")
        if not isinstance(self.dim, int) or isinstance(self.dim, bool) or self.dim < 2:
            raise PluginError(
                f"{what}: dim must be an int >= 2 (angle and speed first; got {self.dim!r})"
            )
        if not isinstance(self.channels, tuple) or not all(
            isinstance(c, str) and c for c in self.channels
        ):
            raise PluginError(f"{what}: channels must be a tuple of names (got {self.channels!r})")
        PLANTS.register(self)

    def model(self, params: object) -> Dynamics:
        """The dynamics that ``params`` run: dim, channels, derivative."""
        dim, deriv = self.select(params) if self.select is not None else (self.dim, self.deriv)
        ref = function_ref(f"plant {self.name!r}", "deriv", deriv)
        return Dynamics(dim, len(self.channels), ref)

    def deriv_function(self, params: object | None = None) -> Callable[..., Any]:
        """The derivative as a Python function (imported if given by name), signature checked."""
        fn = self.deriv if params is None or self.select is None else self.select(params)[1]
        return load_function(f"plant {self.name!r}", "deriv", fn, DERIV_PARAMETERS, "dx")

    def constants(self, params: object, scenario: Any) -> np.ndarray:
        """(n, P) float64: each follower's ``p``."""
        own = getattr(params, "constants", None)
        n = len(scenario.motors)
        if callable(own):
            out = np.asarray(own(scenario), dtype=np.float64)
        else:
            out = np.tile(np.asarray(default_pack(params), dtype=np.float64), (n, 1))
        out = out.reshape(n, -1) if out.size else np.zeros((n, 0))
        return self._finite(out, "constants")

    def tables(self, params: object, scenario: Any, t: np.ndarray) -> np.ndarray:
        """(n, len(t), C) float64: every channel at the times t."""
        own = getattr(params, "tables", None)
        if callable(own):
            chans = own(scenario, t)
        else:
            chans = (disturbance(scenario.load, t, scenario.motors),)
        n = len(scenario.motors)
        chans = list(chans)
        if len(chans) != len(self.channels):
            raise PluginError(
                f"plant {self.name!r}: tables() gave {len(chans)} channels for "
                f"{len(self.channels)} declared ({', '.join(self.channels)})"
            )
        out = np.empty((n, t.size, len(chans)))  # the kernels read a stage's channels at once
        for j, c in enumerate(chans):
            try:
                out[:, :, j] = c  # broadcast: one value, one row per follower or per time
            except ValueError:
                raise PluginError(
                    f"plant {self.name!r}: tables() channel {self.channels[j]!r} has shape "
                    f"{np.shape(c)}, not ({n}, {t.size})"
                ) from None
        return out

    def initial(self, params: object, scenario: Any) -> np.ndarray:
        """(n, dim) float64: the initial state."""
        dim = self.model(params).dim
        own = getattr(params, "initial", None)
        n = len(scenario.motors)
        if callable(own):
            x0 = np.asarray(own(scenario), dtype=np.float64)
            if x0.shape != (n, dim):
                raise PluginError(
                    f"plant {self.name!r}: initial() gave shape {x0.shape}, not ({n}, {dim})"
                )
        else:
            x0 = np.zeros((n, dim))
            given = scenario.initial.state(n)
            x0[:, : min(dim, 3)] = given[:, : min(dim, 3)]
        return self._finite(x0, "initial")

    def input_gain(self, params: object, scenario: Any) -> np.ndarray:
        """(n,) float64: what the safe stop divides by (u = -g omega / b)."""
        own = getattr(params, "input_gain", None)
        n = len(scenario.motors)
        gain = np.ones(n) if not callable(own) else np.asarray(own(scenario), dtype=np.float64)
        return self._finite(np.broadcast_to(gain, (n,)).copy(), "input_gain")

    def check(self, params: object, scenario: Any) -> None:
        """The parameter class's ``check(scenario)``, if it has one (raises ParamError)."""
        own = getattr(params, "check", None)
        if callable(own):
            own(scenario)

    def _finite(self, a: np.ndarray, hook: str) -> np.ndarray:
        if not np.isfinite(a).all():
            raise PluginError(f"plant {self.name!r}: {hook}() gave a value that is not finite")
        return np.ascontiguousarray(a, dtype=np.float64)


@dataclass(frozen=True)
class ReferencePlugin:
    """A reference profile theta_0 = f(t): ``params`` (a dataclass of its own: a scenario's
    ``[reference]`` table) with a method ``evaluate(t) -> (3, len(t))``: the angle, speed and
    acceleration (rad, rad/s, rad/s^2) at the times t, vectorized, the derivatives exact. It
    runs as plain Python (numpy) in the leader and the simulators; nothing is compiled."""

    name: str
    params: type
    description: str = ""
    _ref: list[str] = field(default_factory=list, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise PluginError(f"a reference plugin needs a name (got {self.name!r})")
        if not (isinstance(self.params, type) and dataclasses.is_dataclass(self.params)):
            raise PluginError(
                f"reference {self.name!r}: params must be a dataclass (got {self.params!r})"
            )
        if not callable(getattr(self.params, "evaluate", None)):
            raise PluginError(
                f"reference {self.name!r}: {self.params.__name__} needs a method evaluate(t) "
                "-> (3, len(t))"
            )
        REFERENCES.register(self)


class Registry:
    """The plugins of one kind: the built-ins, those resolved by name, and the parameter class
    of each (the class of a scenario's table says which plugin it runs)."""

    def __init__(self, what: str, group: str, cls: type) -> None:
        self.what, self.group, self.cls = what, group, cls
        self.builtin: dict[str, Any] = {}
        self.by_params: dict[type, Any] = {}
        self.by_name: dict[str, Any] = {}

    def register(self, plugin: Any) -> None:
        """Record ``plugin``'s parameter class (one plugin per class)."""
        other = self.by_params.get(plugin.params)
        if other is not None and other != plugin:
            raise PluginError(
                f"{self.what} {plugin.name!r}: {plugin.params.__name__} is already the parameter "
                f"class of {self.what} {other.name!r}; give each {self.what} a class of its own "
                "(a subclass will do)"
            )
        if "__pydantic_config__" not in vars(plugin.params):
            plugin.params.__pydantic_config__ = STRICT_DATA
        self.by_params[plugin.params] = plugin

    def add_builtin(self, *found: Any) -> None:
        for plugin in found:
            self.builtin[plugin.name] = plugin
            plugin._ref.append(plugin.name)

    def choices(self) -> str:
        """The "choose from ..." of an error about a kind."""
        names = ", ".join(self.builtin)
        return f"choose from {names}, an entry point of {self.group} or module:attribute"

    def resolve(self, kind: str) -> Any:
        """The plugin ``kind`` names: a built-in, an entry point of the group or
        ``module:attribute``. PluginError when none."""
        if kind in self.builtin:
            return self.builtin[kind]
        if kind in self.by_name:
            return self.by_name[kind]
        what = f"{self.what} {kind!r}"
        plugin = self._as_plugin(_import(kind, what), what) if ":" in kind else self._entry(kind)
        if plugin is None:
            raise PluginError(f"unknown kind {kind!r} ({self.choices()})")
        if isinstance(plugin, ControllerPlugin):
            plugin.step_function()  # the step imports and has the signature, or one sentence
        elif isinstance(plugin, PlantPlugin):
            plugin.deriv_function()
        if not plugin._ref:
            plugin._ref.append(kind)
        self.by_name[kind] = plugin
        return plugin

    def _entry(self, name: str) -> Any:
        found = [ep for ep in entry_points(group=self.group) if ep.name == name]
        if not found:
            return None
        what = f"{self.what} {name!r} (entry point {found[0].value})"
        try:
            obj = found[0].load()
        except Exception as exc:
            raise PluginError(f"{what}: cannot import it ({type(exc).__name__}: {exc})") from None
        return self._as_plugin(obj, what)

    def _as_plugin(self, obj: Any, what: str) -> Any:
        if not isinstance(obj, self.cls):
            raise PluginError(f"{what}: {obj!r} is not a canflock {self.cls.__name__}")
        return obj

    def plugin_of(self, params: object) -> Any:
        """The plugin whose parameter class ``params`` is an instance of."""
        plugin = self.by_params.get(type(params))
        if plugin is None:
            raise PluginError(f"not the parameters of a {self.what} plugin: {params!r}")
        return plugin

    def kind_of(self, params: object) -> str:
        """What a scenario file writes as the table's ``kind`` for these parameters."""
        plugin = self.plugin_of(params)
        if plugin._ref:
            return str(plugin._ref[0])
        raise PluginError(
            f"{self.what} {plugin.name!r} was never named (resolve it by module:attribute or "
            "entry point), so a scenario file cannot refer to it"
        )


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


CONTROLLERS = Registry("controller", GROUP, ControllerPlugin)
PLANTS = Registry("plant", PLANT_GROUP, PlantPlugin)
REFERENCES = Registry("reference", REFERENCE_GROUP, ReferencePlugin)

CONTROLLERS.add_builtin(
    ControllerPlugin("open_loop", OpenLoop, "canflock.control.laws:open_loop"),
    ControllerPlugin("apf", APF, "canflock.control.laws:apf"),
    ControllerPlugin("apf_smc", APFSMC, "canflock.control.laws:apf_smc"),
    ControllerPlugin("pid", MasterSlavePID, "canflock.control.laws:pid", memory=1),
    ControllerPlugin("cross_coupling", CrossCoupling, "canflock.control.laws:pid", 1),
    ControllerPlugin("relative_coupling", RelativeCoupling, "canflock.control.laws:pid", 1),
)
#: the built-in controllers by kind
BUILTIN: dict[str, ControllerPlugin] = CONTROLLERS.builtin

PLANTS.add_builtin(
    PlantPlugin(
        "dc_motor", PlantModel, 2, "canflock.control.dynamics:dc_reduced", ("a", "b", "w"),
        "the paper's DC motor: eq. 11 (reduced) or eq. 10 (electrical)", select=dc_model,
    )
)  # fmt: skip
REFERENCES.add_builtin(*(ReferencePlugin(name, cls) for name, cls in BUILTIN_REFERENCES.items()))


def resolve(kind: str) -> ControllerPlugin:
    """The controller plugin a scenario's ``controller.kind`` names: a built-in, an entry point
    of ``canflock.controllers`` or ``module:attribute``. PluginError when none."""
    return CONTROLLERS.resolve(kind)


def plugin_of(params: object) -> ControllerPlugin:
    """The controller plugin whose parameter class ``params`` is an instance of."""
    return CONTROLLERS.plugin_of(params)


def kind_of(params: object) -> str:
    """What a scenario file writes as ``controller.kind`` for these parameters."""
    return CONTROLLERS.kind_of(params)


def plant_of(params: object) -> PlantPlugin:
    """The plant plugin whose parameter class ``params`` (a scenario's plant) is an instance of."""
    return PLANTS.plugin_of(params)
