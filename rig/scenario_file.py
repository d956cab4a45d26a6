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
before anything runs. Presets ship in ``canflock.rig.presets``.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import functools
import json
import tomllib
from collections.abc import Mapping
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
from canflock.rig.rig import Leader, Network, NetworkError, Rig
from canflock.sim_bus.config import BusConfig

SECTIONS = (
    "extends", "scenario", "plant", "motors", "variation", "load", "reference", "topology",
    "controller", "rates", "initial", "metrics", "bus", "network", "leader",
)  # fmt: skip
SCENARIO_KEYS = ("name", "description", "duration_s", "seed")


class ScenarioFileError(ValueError):
    """A scenario that cannot be used: ``source: key: reason``."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        super().__init__(f"{source}: {key}: {reason}" if key else f"{source}: {reason}")
        self.source = source
        self.key = key
        self.reason = reason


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
        err = exc.errors()[0]
        inner = err.get("ctx", {}).get("error")
        loc = ".".join(_loc(p) for p in err["loc"]).replace(".[", "[")
        if isinstance(inner, ValueError) and hasattr(inner, "key") and hasattr(inner, "reason"):
            where = ".".join(x for x in (key, loc, inner.key) if x)
            raise ScenarioFileError(label, where, inner.reason) from None
        msg = err["msg"]
        if err["type"] == "unexpected_keyword_argument":
            msg = "unknown key"
        elif err["type"] == "missing_argument" or err["type"] == "missing":
            msg = "missing (required)"
        raise ScenarioFileError(label, ".".join(x for x in (key, loc) if x), msg) from None
    except (TypeError, ValueError) as exc:  # e.g. a TOML date where a number belongs
        raise ScenarioFileError(label, key, str(exc)) from None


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
            label, f"{key}.kind", f"unknown kind {kind!r} (choose from {', '.join(registry)})"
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
        raise ScenarioFileError(label, f"{key}.kind", str(exc)) from None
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
    """The control Scenario of parsed TOML (without ``extends``)."""
    for key in data:
        if key not in SECTIONS:
            raise ScenarioFileError(
                label, key, f"unknown section (known: {', '.join(SECTIONS[1:])})"
            )
    fields: dict[str, Any] = {}
    meta = data.get("scenario", {})
    if not isinstance(meta, dict):
        raise ScenarioFileError(label, "scenario", "must be a table")
    for key, value in meta.items():
        if key not in SCENARIO_KEYS:
            raise ScenarioFileError(label, f"scenario.{key}", "unknown key")
        types = {"name": str, "description": str, "duration_s": float, "seed": int}
        fields[key] = _validate(types[key], value, label, f"scenario.{key}")
    if "motors" in data:
        fields["motors"] = _validate(tuple[MotorParams, ...], data["motors"], label, "motors")
    simple = {
        "topology": Topology, "rates": Rates, "initial": Initial,
        "metrics": MetricsConfig,
    }  # fmt: skip
    for key, cls in simple.items():
        if key in data:
            fields[key] = _validate(cls, data[key], label, key)
    if "plant" in data:
        fields["plant"] = _plugin_table(data["plant"], plugins.PLANTS, label, "plant", "dc_motor")
    if "variation" in data:
        var = data["variation"]
        if not isinstance(var, dict):
            raise ScenarioFileError(label, "variation", "must be a table")
        comps = [
            _kind(c, COMPONENTS, label, f"variation.components[{k}]", None)
            for k, c in enumerate(_list(var.get("components", []), label, "variation.components"))
        ]
        rest = {k: v for k, v in var.items() if k != "components"}
        base = _validate(Variation, rest, label, "variation")
        fields["variation"] = Variation(reading=base.reading, components=tuple(comps))
    if "load" in data:
        fields["load"] = tuple(
            _kind(x, LOADS, label, f"load[{k}]", None)
            for k, x in enumerate(_list(data["load"], label, "load"))
        )
    if "reference" in data:
        fields["reference"] = _plugin_table(
            data["reference"], plugins.REFERENCES, label, "reference", "sine"
        )
    if "controller" in data:
        fields["controller"] = _controller(data["controller"], label, "controller")
    try:
        return Scenario(**fields)
    except ParamError as exc:
        raise ScenarioFileError(label, exc.key, exc.reason) from None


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
    """The whole Rig of parsed TOML: the scenario, its [bus] and [network] tables."""
    scenario = from_dict(data, label)
    bus = _validate(BusConfig, data["bus"], label, "bus") if "bus" in data else BusConfig()
    net = _validate(Network, data["network"], label, "network") if "network" in data else Network()
    leader = _leader(data.get("leader", {}), label)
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
            raise ScenarioFileError(label, f"leader.{key}", "unknown key")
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
