"""Scenario files: TOML in, a validated ``Scenario`` out, or one clear error naming the key.

A scenario file has these tables (all optional; the defaults are the paper's rig with set A)::

    extends = "set-a"          # a preset name or a path: start from it, override below
    [scenario]   name, description, duration_s, seed
    [plant]      model = "reduced" | "electrical", b_form = "paper" | "km", inductance_h
    [[motors]]   name, R_ohm, km_nm_a, ce_v_s, J_kgm2, ku   (default: Table 1, M1..M4)
    [variation]  reading = "none" | "literal" | "b1" | "rel10" | "km"
    [[variation.components]]  kind = "sinusoid" | "step" | "random_walk", target = "a" | "b", ...
    [[load]]     kind = "step" | "sinusoid", torque_nm, ...
    [reference]  kind = "sine" | "multisine" | "step" | "ramp" | "trapezoid" | "scurve", ...
    [topology]   kind = "star" | "chain" | "ring" | "complete" | "custom",
                 follower_coupling, adjacency
    [controller] kind = "apf" | "apf_smc" | "pid" | "cross_coupling" | "relative_coupling"
                 | "open_loop", and its gains
    [rates]      control_hz, substeps
    [initial]    theta_rad, omega_rad_s, current_a
    [metrics]    sync_reading, weight, horizon_s, bands_rad, steady_window_s, eta
    [bus]        url, bitrate, data_bitrate, fd, stuffing, tx_queue, and [bus.faults]:
                 loss, error_rate, error_ids, seed, [bus.faults.delay] kind = "none" |
                 "fixed" | "uniform" | "normal" | "histogram", [[bus.faults.interference]],
                 [[bus.faults.bus_off]]   (canflock.sim_bus.config)
    [network]    reference_hz, state_divider, aux_divider, heartbeat_ms, layout = "classic"
                 | "fd", extrapolate_s, stop_gain, start_timeout_s   (canflock.rig.rig)
    [leader]     kind = "ideal" | "motor", theta0_rad, [leader.motor] (Table 1 row),
                 [leader.controller] (as [controller]; default master-slave PID)

Types are checked strictly (TOML integers are accepted where a float is expected, nothing else
is converted), unknown keys are errors, and every constraint of the control core is checked
before anything runs. Every error of a file is reported at once, one line each (``source:
key: reason``), an unknown key or value with "did you mean ...?" where one is close; the
checks across tables (the control core's, the rig's) run once the tables themselves are right.
Presets ship in ``canflock.rig.presets``.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import difflib
import functools
import json
import tomllib
import typing
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import pydantic

from canflock.control import plugins
from canflock.control.errors import ParamError
from canflock.control.load import LOADS
from canflock.control.metrics import MetricsConfig
from canflock.control.plants import MotorParams
from canflock.control.scenario import Initial, Rates, Scenario
from canflock.control.topology import Topology
from canflock.control.variation import COMPONENTS, Variation
from canflock.rig import presets
from canflock.rig.file_errors import Collected, FileError
from canflock.rig.rig import Leader, Network, NetworkError, Rig
from canflock.sim_bus.config import BusConfig

SECTIONS = (
    "extends", "scenario", "plant", "motors", "variation", "load", "reference", "topology",
    "controller", "rates", "initial", "metrics", "bus", "network", "leader",
)  # fmt: skip
SCENARIO_KEYS = ("name", "description", "duration_s", "seed")


class ScenarioFileError(FileError):
    """A scenario that cannot be used: ``source: key: reason``; with several errors, one such
    line each (``errors``; ``source``, ``key`` and ``reason`` are the first one's)."""

    @property
    def key(self) -> str:
        """The dotted key the error is about ("" for the file as a whole)."""
        return self.where


def did_you_mean(word: object, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the choice closest to ``word``; "" if none is close."""
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def preset_names() -> list[str]:
    """Names of the shipped presets."""
    return presets.names()


def _read_toml(source: str) -> tuple[str, dict[str, Any]]:
    """(label, data) of a preset name or a file path."""
    if source in preset_names():
        text = resources.files("canflock.rig.presets").joinpath(f"{source}.toml").read_text()
        label = f"preset {source}"
    else:
        path = Path(source)
        if not path.exists():
            names = ", ".join(preset_names())
            raise ScenarioFileError(source, "", f"no such file or preset (presets: {names})")
        if path.is_dir():
            raise ScenarioFileError(source, "", "is a folder, not a scenario file")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioFileError(source, "", f"cannot be read ({exc})") from None
        label = str(path)
    try:
        return label, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioFileError(label, "", f"is not valid TOML ({exc})") from None


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of tables; arrays and values of ``over`` replace those of ``base``, and so
    does a table whose ``kind`` differs from the base's (another controller, say)."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        old = out.get(key)
        if (
            isinstance(value, Mapping)
            and isinstance(old, dict)
            and value.get("kind", old.get("kind")) == old.get("kind")
        ):
            out[key] = _merge(old, value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _resolve(source: str, seen: tuple[str, ...] = ()) -> tuple[str, dict[str, Any]]:
    label, data = _read_toml(source)
    parent = data.pop("extends", None)
    if parent is None:
        return label, data
    if not isinstance(parent, str):
        raise ScenarioFileError(label, "extends", "must be a preset name or a path (a string)")
    if parent in seen or parent == source:
        raise ScenarioFileError(label, "extends", f"{parent!r} extends itself")
    if not Path(parent).is_absolute() and not Path(parent).exists() and "/" in parent:
        parent = str(Path(source).parent / parent)
    if parent not in preset_names() and not Path(parent).exists():
        names = ", ".join(preset_names())
        raise ScenarioFileError(
            label, "extends", f"no such file or preset {parent!r} (presets: {names})"
        )
    _, base = _resolve(parent, (*seen, source))
    return label, _merge(base, data)


@functools.cache
def _adapter(cls: Any) -> pydantic.TypeAdapter[Any]:
    """pydantic's validator of cls, built once (building one generates its schema: ~12 ms)."""
    return pydantic.TypeAdapter(cls)


def _validate(cls: Any, data: Any, label: str, key: str) -> Any:
    """Validate data into cls (a dataclass or a tuple type), strict JSON semantics."""
    _reject_datetimes(data, label, key)
    try:
        return _adapter(cls).validate_json(json.dumps(data), strict=True)
    except pydantic.ValidationError as exc:
        errors = [_error(cls, err, data, label, key) for err in exc.errors()]
        raise ScenarioFileError.of(errors) from None
    except (TypeError, ValueError) as exc:  # e.g. a TOML date where a number belongs
        raise ScenarioFileError(label, key, str(exc)) from None


def _error(cls: Any, err: Any, data: Any, label: str, key: str) -> ScenarioFileError:
    """One of pydantic's errors as ours: the key's path, and what is close to a misspelling."""
    inner = err.get("ctx", {}).get("error")
    loc = ".".join(_loc(p) for p in err["loc"]).replace(".[", "[")
    if isinstance(inner, ValueError) and hasattr(inner, "key") and hasattr(inner, "reason"):
        return ScenarioFileError(
            label, ".".join(x for x in (key, loc, inner.key) if x), inner.reason
        )
    msg = err["msg"]
    if err["type"] == "unexpected_keyword_argument":
        msg = "unknown key" + did_you_mean(err["loc"][-1], _keys_at(cls, err["loc"][:-1]))
    elif err["type"] == "missing_argument" or err["type"] == "missing":
        msg = "missing (required)"
    elif err["type"] == "literal_error":
        expected = [x.strip(" '") for x in err["ctx"]["expected"].replace(" or ", ", ").split(",")]
        msg = f"{msg}{did_you_mean(err.get('input'), expected)}"
    return ScenarioFileError(label, ".".join(x for x in (key, loc) if x), msg)


def _keys_at(cls: Any, loc: tuple[Any, ...]) -> list[str]:
    """The keys the table at ``loc`` inside ``cls`` takes ([] where that is not a dataclass)."""
    tp = cls
    for part in loc:
        tp = _table_type(tp)
        if isinstance(part, int):
            continue
        if not dataclasses.is_dataclass(tp):
            return []
        tp = typing.get_type_hints(tp).get(part)
    tp = _table_type(tp)
    return [f.name for f in dataclasses.fields(tp)] if dataclasses.is_dataclass(tp) else []


def _table_type(tp: Any) -> Any:
    """The dataclass behind an annotation: X of ``X | None``, ``tuple[X, ...]``, ``Annotated``."""
    for _ in range(4):
        args = [a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis]
        if dataclasses.is_dataclass(tp) or not args:
            return tp
        tp = next((a for a in args if dataclasses.is_dataclass(a)), args[0])
    return tp


def _reject_datetimes(data: Any, label: str, key: str) -> None:
    """ScenarioFileError at the first TOML date or time in data: no setting takes one."""
    if isinstance(data, datetime.date | datetime.time):
        raise ScenarioFileError(label, key, f"a date or time ({data}) is not a valid value here")
    items = (
        data.items()
        if isinstance(data, dict)
        else enumerate(data)
        if isinstance(data, list)
        else ()
    )
    for k, v in items:
        _reject_datetimes(v, label, f"{key}[{k}]" if isinstance(k, int) else f"{key}.{k}")


def _loc(part: str | int) -> str:
    return f"[{part}]" if isinstance(part, int) else str(part)


def _kind(
    table: Any, registry: Mapping[str, Any], label: str, key: str, default: str | None
) -> Any:
    if not isinstance(table, dict):
        raise ScenarioFileError(label, key, "must be a table")
    kind = table.get("kind", default)
    if kind is None:
        raise ScenarioFileError(
            label, f"{key}.kind", f"missing (choose from {', '.join(registry)})"
        )
    if kind not in registry:
        raise ScenarioFileError(
            label,
            f"{key}.kind",
            f"unknown kind {kind!r} (choose from {', '.join(registry)})"
            + did_you_mean(kind, registry),
        )
    return _validate(registry[kind], table, label, key)


def _plugin_table(
    table: Any, registry: plugins.Registry, label: str, key: str, default: str | None = None
) -> Any:
    """The parameters of the plugin ``table.kind`` names (a built-in, an entry point or
    module:attribute; ``default`` when the table has no kind), validated like every table."""
    if not isinstance(table, dict):
        raise ScenarioFileError(label, key, "must be a table")
    kind = table.get("kind", default)
    if not isinstance(kind, str):
        raise ScenarioFileError(label, f"{key}.kind", f"missing ({registry.choices()})")
    try:
        plugin = registry.resolve(kind)
    except plugins.PluginError as exc:
        hint = "" if ":" in kind else did_you_mean(kind, registry.builtin)
        raise ScenarioFileError(label, f"{key}.kind", f"{exc}{hint}") from None
    names = {f.name for f in dataclasses.fields(plugin.params)}
    values = table if "kind" in names else {k: v for k, v in table.items() if k != "kind"}
    return _validate(plugin.params, values, label, key)


def _controller(table: Any, label: str, key: str) -> Any:
    """The parameters of the controller plugin ``table.kind`` names."""
    return _plugin_table(table, plugins.CONTROLLERS, label, key)


def _list(data: Any, label: str, key: str) -> list[Any]:
    if not isinstance(data, list):
        raise ScenarioFileError(label, key, "must be an array of tables ([[" + key + "]])")
    return data


def from_dict(data: Mapping[str, Any], label: str = "scenario") -> Scenario:
    """The control Scenario of parsed TOML (without ``extends``); ScenarioFileError with every
    error of its tables."""
    errors = Collected(ScenarioFileError)
    for key in data:
        if key not in SECTIONS:
            errors.found.append(ScenarioFileError(
                label, key, f"unknown section (known: {', '.join(SECTIONS[1:])})"
                + did_you_mean(key, SECTIONS[1:]),
            ))  # fmt: skip
    fields: dict[str, Any] = {}
    with errors.check():
        _scenario_table(data.get("scenario", {}), label, fields, errors)
    simple = {
        "motors": tuple[MotorParams, ...], "topology": Topology, "rates": Rates,
        "initial": Initial, "metrics": MetricsConfig,
    }  # fmt: skip
    for key, cls in simple.items():
        if key in data:
            with errors.check():
                fields[key] = _validate(cls, data[key], label, key)
    tables: dict[str, Any] = {
        "plant": lambda t: _plugin_table(t, plugins.PLANTS, label, "plant", "dc_motor"),
        "variation": lambda t: _variation(t, label, errors),
        "load": lambda t: _loads(t, label, errors),
        "reference": lambda t: _plugin_table(t, plugins.REFERENCES, label, "reference", "sine"),
        "controller": lambda t: _controller(t, label, "controller"),
    }
    for key, table in tables.items():
        if key in data:
            with errors.check():
                fields[key] = table(data[key])
    errors.raise_any()  # the checks across tables need every table right
    try:
        return Scenario(**fields)
    except ParamError as exc:
        raise ScenarioFileError(label, exc.key, exc.reason) from None


def _scenario_table(
    meta: Any, label: str, fields: dict[str, Any], errors: Collected[ScenarioFileError]
) -> None:
    if not isinstance(meta, dict):
        raise ScenarioFileError(label, "scenario", "must be a table")
    types = {"name": str, "description": str, "duration_s": float, "seed": int}
    for key, value in meta.items():
        with errors.check():
            if key not in SCENARIO_KEYS:
                hint = did_you_mean(key, SCENARIO_KEYS)
                raise ScenarioFileError(label, f"scenario.{key}", "unknown key" + hint)
            fields[key] = _validate(types[key], value, label, f"scenario.{key}")


def _variation(var: Any, label: str, errors: Collected[ScenarioFileError]) -> Variation:
    if not isinstance(var, dict):
        raise ScenarioFileError(label, "variation", "must be a table")
    comps = []
    for k, c in enumerate(_list(var.get("components", []), label, "variation.components")):
        with errors.check():
            comps.append(_kind(c, COMPONENTS, label, f"variation.components[{k}]", None))
    rest = {k: v for k, v in var.items() if k != "components"}
    base = _validate(Variation, rest, label, "variation")
    return Variation(reading=base.reading, components=tuple(comps))


def _loads(table: Any, label: str, errors: Collected[ScenarioFileError]) -> tuple[Any, ...]:
    out = []
    for k, x in enumerate(_list(table, label, "load")):
        with errors.check():
            out.append(_kind(x, LOADS, label, f"load[{k}]", None))
    return tuple(out)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` (VALUE in TOML syntax; bare words are strings) -> (path, value)."""
    if "=" not in text:
        raise ScenarioFileError("--set", text, "expected KEY=VALUE, e.g. controller.k2=30")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ScenarioFileError("--set", text, "empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


#: the tables whose ``kind`` names a plugin, and the kind a table without one has
PLUGIN_TABLES: dict[str, tuple[plugins.Registry, str | None]] = {
    "controller": (plugins.CONTROLLERS, None),
    "plant": (plugins.PLANTS, "dc_motor"),
    "reference": (plugins.REFERENCES, "sine"),
}


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Set dotted keys in parsed TOML (``--set controller.k2=30``).

    When an override changes the ``kind`` of the controller, the plant or the reference, the
    old kind's keys are dropped: from one built-in kind to another those the new kind does not
    know (the laws share gains such as ``k1``), to or from a plugin all of them (a plugin's
    ``c`` is not APF + SMC's). Keys given by overrides are kept, so a typo is still an error.
    """
    out = copy.deepcopy(data)
    old_kinds = {
        table: (out[table].get("kind", default) if isinstance(out.get(table), dict) else default)
        for table, (_, default) in PLUGIN_TABLES.items()
    }
    given: dict[str, set[str]] = {table: set() for table in PLUGIN_TABLES}
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ScenarioFileError("--set", ".".join(path), f"{part} is not a table")
            node = nxt
        node[path[-1]] = value
        if path[0] in given and len(path) == 2:
            given[path[0]].add(path[1])
    for table, (registry, default) in PLUGIN_TABLES.items():
        section = out.get(table)
        if not isinstance(section, dict) or section.get("kind", default) == old_kinds[table]:
            continue
        kind = section.get("kind", default)
        known = _fields_of(registry, kind)
        if known is not None and not {kind, old_kinds[table]} <= set(registry.builtin):
            known = {"kind"}  # a plugin's key named like the old kind's is not the same gain
        for key in [k for k in section if known is not None and k not in known]:
            if key not in given[table]:
                del section[key]
    return out


def _fields_of(registry: plugins.Registry, kind: Any) -> set[str] | None:
    """The keys a kind takes (with ``kind``); None when it does not resolve (the error comes
    when the scenario is validated)."""
    if not isinstance(kind, str):
        return None
    try:
        params = registry.resolve(kind).params
    except plugins.PluginError:
        return None
    return {f.name for f in dataclasses.fields(params)} | {"kind"}


def load_raw(source: str) -> tuple[str, dict[str, Any]]:
    """(label, merged TOML data) of a preset name or path, ``extends`` resolved."""
    return _resolve(source)


def load(source: str, overrides: list[str] | None = None) -> Scenario:
    """A validated Scenario from a preset name or a TOML path, with optional overrides."""
    label, data = load_raw(source)
    if overrides:
        data = apply_overrides(data, overrides)
    return from_dict(data, label)


def rig_from_dict(data: Mapping[str, Any], label: str = "scenario") -> Rig:
    """The whole Rig of parsed TOML: the scenario, its [bus] and [network] tables;
    ScenarioFileError with every error of every table."""
    errors = Collected(ScenarioFileError)
    parts: dict[str, Any] = {}
    with errors.check():
        parts["scenario"] = from_dict(data, label)
    with errors.check():
        parts["bus"] = (
            _validate(BusConfig, data["bus"], label, "bus") if "bus" in data else BusConfig()
        )
    with errors.check():
        parts["net"] = (
            _validate(Network, data["network"], label, "network")
            if "network" in data
            else Network()
        )
    with errors.check():
        parts["leader"] = _leader(data.get("leader", {}), label)
    errors.raise_any()
    scenario, bus, net, leader = parts["scenario"], parts["bus"], parts["net"], parts["leader"]
    try:
        return Rig(scenario, bus, net, leader)
    except NetworkError as exc:
        raise ScenarioFileError(label, exc.key, exc.reason) from None


def _leader(table: Any, label: str) -> Leader:
    if not isinstance(table, dict):
        raise ScenarioFileError(label, "leader", "must be a table")
    fields: dict[str, Any] = {}
    for key, value in table.items():
        if key == "controller":
            fields[key] = _controller(value, label, "leader.controller")
        elif key == "motor":
            fields[key] = _validate(MotorParams, value, label, "leader.motor")
        elif key == "kind":
            fields[key] = _validate(str, value, label, "leader.kind")
        elif key == "theta0_rad":
            fields[key] = _validate(float, value, label, "leader.theta0_rad")
        else:
            hint = did_you_mean(key, ("controller", "motor", "kind", "theta0_rad"))
            raise ScenarioFileError(label, f"leader.{key}", "unknown key" + hint)
    try:
        return Leader(**fields)
    except NetworkError as exc:
        raise ScenarioFileError(label, f"leader.{exc.key}", exc.reason) from None


def load_rig(source: str, overrides: list[str] | None = None) -> Rig:
    """A validated Rig from a preset name or a TOML path, with optional overrides."""
    label, data = load_raw(source)
    if overrides:
        data = apply_overrides(data, overrides)
    return rig_from_dict(data, label)


def scale_followers(data: dict[str, Any], n: int) -> dict[str, Any]:
    """Parsed TOML with ``n`` followers: Table 1's M1..M4 and the paper's initial angles,
    repeated (``canflock demo --followers N``); explicit [[motors]] and initial values repeat
    too."""
    from canflock.control.plants import TABLE1
    from canflock.control.scenario import PAPER_THETA0

    if n < 1:
        raise ScenarioFileError("--followers", "", f"needs at least 1 follower (got {n})")
    out = copy.deepcopy(data)
    motors = out.get("motors") or [
        {k: getattr(m, k) for k in ("name", "R_ohm", "km_nm_a", "ce_v_s", "J_kgm2", "ku")}
        for m in TABLE1[1:]
    ]
    out["motors"] = [dict(motors[i % len(motors)], name=f"M{i + 1}") for i in range(n)]
    init = dict(out.get("initial", {}))
    theta = init.get("theta_rad") or list(PAPER_THETA0)
    init["theta_rad"] = [theta[i % len(theta)] for i in range(n)]
    for key in ("omega_rad_s", "current_a"):
        if init.get(key):
            init[key] = [init[key][i % len(init[key])] for i in range(n)]
    out["initial"] = init
    return out
