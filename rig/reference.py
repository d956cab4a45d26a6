"""The scenario and sweep file references, generated from the validation code: the JSON Schema
of the pydantic validators (types, defaults, choices), the bounds that the dataclasses' checks
enforce and the prose of their docstrings, one Markdown page per file format.

    python -m canflock.rig.reference scenario > docs/reference/scenario.md
    python -m canflock.rig.reference sweep > docs/reference/sweep.md

The JSON Schema of a dataclass has no bounds (its ``__post_init__`` checks them, with messages
that name the key), so ``BOUNDS`` (``canflock.rig.bounds``, which the motors' object
dictionary reads too) states them once, in JSON Schema's words, and
``tests/test_docs_reference.py`` holds every one against the validator: a value past a bound
must be refused with the key's name, the bound itself (or just inside it) accepted, and a
number without a stated bound must take -1, 0 and 10^6. The same test fails when a page in
docs/ is not what this writes.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from canflock.control.controllers import CONTROLLERS
from canflock.control.load import LOADS
from canflock.control.metrics import MetricsConfig
from canflock.control.plants import TABLE1, MotorParams, PlantModel
from canflock.control.reference import REFERENCES
from canflock.control.scenario import Initial, Rates, Scenario
from canflock.control.topology import Topology
from canflock.control.variation import COMPONENTS, Variation
from canflock.rig import scenario_file, sweep, sweep_schema
from canflock.rig.bounds import BOUNDS, field_prose, schema_keywords
from canflock.rig.rig import Leader, Network
from canflock.sim_bus.config import BusConfig, BusOff, Delay, Faults, Interference


@dataclass(frozen=True)
class Section:
    """One table of a file: its dotted path (``bus.faults``), the class that validates it and
    what the page needs besides.

    array: an array of tables (``[[motors]]``); kind: the ``kind`` this class is chosen by;
    keys: only these fields (``[scenario]`` is four of the Scenario's); sample: a valid table
    (required keys) for the bound checks, alt: another one per key (``period_s`` and ``share``
    exclude each other); note: prose the docstrings do not hold.
    """

    path: str
    cls: type
    array: bool = False
    kind: str | None = None
    keys: tuple[str, ...] | None = None
    sample: Mapping[str, Any] = field(default_factory=dict)
    alt: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    note: str = ""

    @property
    def title(self) -> str:
        return f"[[{self.path}]]" if self.array else f"[{self.path}]"


_MOTOR = {k: getattr(TABLE1[1], k) for k in ("name", "R_ohm", "km_nm_a", "ce_v_s", "J_kgm2", "ku")}
_GAINS = {"k": 30.0, "k1": 30.0, "d": 0.45, "d1": 0.1125, "k2": 20.0, "c": 20.0}
_SAMPLES: dict[str, dict[str, Any]] = {  # valid tables of the classes with required keys
    "sinusoid": {"target": "b", "amplitude": 1.0},
    "step": {"target": "b", "time_s": 1.0, "amplitude": 1.0},
    "random_walk": {"target": "b", "sigma": 0.1},
}
_LOAD_SAMPLES: dict[str, dict[str, Any]] = {
    "step": {"time_s": 1.0, "torque_nm": 1.0},
    "sinusoid": {"torque_nm": 1.0},
}
_REFERENCE_SAMPLES: dict[str, dict[str, Any]] = {
    "multisine": {"amplitudes_rad": [1.0], "frequencies_rad_s": [1.0]},
    "step": {"amplitude_rad": 0.1},
    "ramp": {"slope_rad_s": 0.1},
    "trapezoid": {"distance_rad": 1.0, "v_max_rad_s": 1.0, "a_max_rad_s2": 1.0},
    "scurve": {"distance_rad": 1.0, "duration_s": 2.0},
}


def _required(cls: type, sample: Mapping[str, Any]) -> dict[str, Any]:
    """The keys of sample that cls requires."""
    return {
        f.name: sample[f.name]
        for f in dataclasses.fields(cls)
        if f.name in sample and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    }  # fmt: skip


def scenario_sections() -> list[Section]:
    """Every table of a scenario file, in the order of ``scenario_file.SECTIONS``."""
    out = [
        Section("scenario", Scenario, keys=scenario_file.SCENARIO_KEYS),
        Section("plant", PlantModel, kind="dc_motor"),
        Section(
            "motors", MotorParams, array=True, sample=_MOTOR,
            note="One table per follower, in order (M1, M2, ...); without any, the followers "
            "are Table 1's M1..M4.",
        ),
        Section("variation", Variation),
    ]  # fmt: skip
    out += [
        Section("variation.components", cls, array=True, kind=kind, sample=_SAMPLES[kind])
        for kind, cls in COMPONENTS.items()
    ]
    out += [
        Section("load", cls, array=True, kind=kind, sample=_LOAD_SAMPLES[kind])
        for kind, cls in LOADS.items()
    ]
    out += [
        Section("reference", cls, kind=kind, sample=_REFERENCE_SAMPLES.get(kind, {}))
        for kind, cls in REFERENCES.items()
    ]
    out.append(Section("topology", Topology))
    out += [
        Section("controller", cls, kind=kind, sample=_required(cls, _GAINS))
        for kind, cls in CONTROLLERS.items()
    ]
    out += [
        Section("rates", Rates),
        Section(
            "initial", Initial, sample={"omega_rad_s": [0.0] * 4, "current_a": [0.0] * 4},
            note="Every array has one value per follower (omega_rad_s and current_a may be "
            "left empty: zeros).",
        ),
        Section("metrics", MetricsConfig),
        Section("bus", BusConfig),
        Section("bus.faults", Faults),
        Section(
            "bus.faults.delay", Delay,
            sample={"kind": "histogram", "edges_s": [0.0, 0.001], "weights": [1.0]},
        ),
        Section(
            "bus.faults.interference", Interference, array=True,
            sample={"arbitration_id": 0x100, "share": 0.1},
            alt={"period_s": {"arbitration_id": 0x100}},
        ),
        Section("bus.faults.bus_off", BusOff, array=True, sample={"node": "motor1", "at_s": 1.0}),
        Section("network", Network),
        Section(
            "leader", Leader,
            note="`[leader.controller]` is a controller table as `[controller]` (default: "
            '`kind = "pid"` with its defaults), the law of a `motor` leader.',
        ),
        Section(
            "leader.motor", MotorParams, sample=_MOTOR,
            note="The leader's motor, as a `[[motors]]` table (default: Table 1's M0).",
        ),
    ]  # fmt: skip
    return out


def sweep_sections() -> list[Section]:
    """The top level and ``[[axis]]`` of a sweep file."""
    return [
        Section("", sweep_schema.SweepFile, sample={"base": "set-a"}),
        Section(
            "axis", sweep_schema.AxisTable, array=True,
            sample={"key": "rates.control_hz", "values": [1000.0]},
            alt={
                "jitter_s": {"kind": "delay", "values": [0.0]},
                "delay_s": {"kind": "jitter", "values": [0.0]},
                "id": {"kind": "interference", "values": [0.1]},
                "dlc": {"kind": "interference", "values": [0.1], "id": 0x100},
            },
        ),
        Section("axis.range", sweep_schema.Range, sample={"start": 1.0, "stop": 2.0, "num": 2}),
    ]  # fmt: skip


# --- the schema of a section ---------------------------------------------------------------------


def schema(section: Section) -> dict[str, Any]:
    """JSON Schema of the section's class, with ``BOUNDS`` merged into its properties and
    ``$ref`` resolved (``x-note``: a bound against other keys)."""
    full = scenario_file._adapter(section.cls).json_schema()
    props: dict[str, Any] = {}
    for name, raw in full.get("properties", {}).items():
        if section.keys is not None and name not in section.keys:
            continue
        prop = _resolve(raw)
        made = _factory_default(section.cls, name)
        if "default" not in prop and made is not None:
            prop["default"] = made
        spec = BOUNDS.get(section.cls, {}).get(name)
        if spec is not None:
            extra, note = schema_keywords(spec)
            target = _value_schema(prop)
            for key, value in extra.items():
                if key == "items":
                    target.setdefault("items", {}).update(value)
                else:
                    target[key] = value
            if note:
                prop["x-note"] = note
        props[name] = prop
    return {
        "description": full.get("description", ""),
        "properties": props,
        "required": [r for r in full.get("required", []) if r in props],
    }


def _factory_default(cls: type, name: str) -> Any:
    """The value of a plain ``default_factory`` (``dict``, ``list``), else None."""
    for f in dataclasses.fields(cls):
        if f.name == name and f.default_factory in (dict, list, tuple):
            return f.default_factory()
    return None


def _resolve(node: Any) -> Any:
    """A copy of a schema with every ``$ref`` (a table of its own) as ``x-table``."""
    if isinstance(node, dict):
        if "$ref" in node:
            return {"type": "object", "x-table": node["$ref"].rsplit("/", 1)[-1]}
        return {k: _resolve(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_resolve(v) for v in node]
    return node


def _value_schema(prop: dict[str, Any]) -> dict[str, Any]:
    """The non-null member of an optional (``anyOf`` with null), else prop itself."""
    for member in prop.get("anyOf", []):
        if member.get("type") != "null":
            return member
    return prop


def is_table(prop: Mapping[str, Any]) -> bool:
    """A sub-table or an array of tables of a class: its own section, not a row."""
    value = _value_schema(dict(prop))
    items = value.get("items", {})
    members = [value, items, *items.get("anyOf", [])]
    return any("x-table" in m for m in members)


def rows(section: Section) -> list[dict[str, str]]:
    """The section's keys: name, type, default, allowed values, description (Markdown)."""
    s = schema(section)
    names = [n for n, p in s["properties"].items() if not is_table(p)]
    if section.kind is not None:
        names = [n for n in names if n != "kind"]
    prose: dict[str, str] = {}
    for klass in section.cls.__mro__:  # a subclass's own prose first, then its bases'
        if dataclasses.is_dataclass(klass) and klass.__doc__:
            doc = inspect.cleandoc(klass.__doc__)
            for key, text in field_prose(doc, list(s["properties"]))[1].items():
                prose.setdefault(key, text)
    out = []
    for name in names:
        prop = s["properties"][name]
        out.append(
            {
                "key": f"`{name}`",
                "type": type_name(prop),
                "default": "required" if name in s["required"] else _default(prop),
                "allowed": allowed(prop),
                "description": prose.get(name, ""),
            }
        )
    return out


def type_name(prop: Mapping[str, Any]) -> str:
    """``float``, ``int``, ``string``, ``bool``, ``array of float``, ``float or int`` ..."""
    if "anyOf" in prop:
        names = [type_name(m) for m in prop["anyOf"] if m.get("type") != "null"]
        return " or ".join(dict.fromkeys(names))
    kind = prop.get("type")
    if kind == "array":
        items = prop.get("items")
        return "array" if not items else f"array of {type_name(items)}"
    if kind is None:
        return "any"
    return {"number": "float", "integer": "int", "string": "string", "boolean": "bool"}.get(
        kind, "table" if kind == "object" else str(kind)
    )


def _default(prop: Mapping[str, Any]) -> str:
    if "default" not in prop:
        return ""
    value = prop["default"]
    return "unset" if value is None else f"`{toml_value(value)}`"


def toml_value(value: Any) -> str:
    """A default in TOML syntax (``sweep.toml_literal``; floats keep their decimal point)."""
    return sweep.toml_literal(value)


def _number(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) and not x.is_integer() else str(int(x))


def allowed(prop: Mapping[str, Any]) -> str:
    """The choices (enum, const) or the range of a key, from its schema."""
    value = _value_schema(dict(prop))
    parts: list[str] = []
    if "enum" in value:
        parts.append(", ".join(f"`{toml_value(v)}`" for v in value["enum"]))
    elif "const" in value:
        parts.append(f"`{toml_value(value['const'])}`")
    rng = _range(value)
    if rng:
        parts.append(rng)
    items = value.get("items")
    if isinstance(items, dict):
        inner = allowed(items)
        if inner:
            parts.append(f"each {inner}")
    note = prop.get("x-note")
    if note:
        parts.append(note)
    return "; ".join(parts)


def _range(s: Mapping[str, Any]) -> str:
    lo = ("[", s["minimum"]) if "minimum" in s else ("(", s.get("exclusiveMinimum"))
    hi = ("]", s["maximum"]) if "maximum" in s else (")", s.get("exclusiveMaximum"))
    if lo[1] is not None and hi[1] is not None:
        return f"{lo[0]}{_number(lo[1])}, {_number(hi[1])}{hi[0]}"
    if lo[1] is not None:
        return f"{'>=' if lo[0] == '[' else '>'} {_number(lo[1])}"
    if hi[1] is not None:
        return f"{'<=' if hi[0] == ']' else '<'} {_number(hi[1])}"
    return ""


# --- Markdown ---------------------------------------------------------------------------------


def _cell(text: str) -> str:
    """text in a table cell: pipes outside code spans escaped."""
    parts = re.split(r"(`[^`]*`)", text)
    return "".join(p if p.startswith("`") else p.replace("|", "\\|") for p in parts)


def _table(section: Section) -> str:
    body = rows(section)
    if not body:
        return "No keys of its own.\n"
    head = "| key | type | default | allowed | description |\n| --- | --- | --- | --- | --- |\n"
    lines = [
        "| " + " | ".join(_cell(r[c]) for c in ("key", "type", "default", "allowed",
                                                  "description")) + " |"
        for r in body
    ]  # fmt: skip
    return head + "\n".join(lines) + "\n"


def _intro(section: Section) -> str:
    s = schema(section)
    intro, _ = field_prose(s["description"], list(s["properties"]))
    if section.keys is not None:  # a part of the class: its docstring is about the whole
        intro = ""
    subs = [n for n, p in s["properties"].items() if is_table(p)]
    parts = [intro] if intro else []
    if subs and section.path:
        shown = ", ".join(f"`{section.path}.{n}`" for n in subs)
        parts.append(f"Its sub-tables: {shown} (below).")
    if section.note:
        parts.append(section.note)
    return "\n\n".join(parts)


def _kind_heading(section: Section, first: bool) -> str:
    default = ""
    if section.path in ("reference", "plant") and first:
        default = " (the default)"
    return f'### `kind = "{section.kind}"`{default}\n'


def page(title: str, head: str, sections: list[Section], top: str = "") -> str:
    """A reference page: the head, then one part per table (the kinds of a table under it)."""
    out = [f"# {title}\n\n{head}\n"]
    if top:
        out.append(top)
    seen: set[str] = set()
    for section in sections:
        heading = section.title if section.path else "Top level"
        if section.kind is None:
            text = f"## `{heading}`\n" if section.path else "## Top level\n"
            intro = _intro(section)
            out.append(text + ("\n" + intro + "\n" if intro else "") + "\n" + _table(section))
            continue
        first = section.path not in seen
        if first:
            seen.add(section.path)
            kinds = ", ".join(f"`{s.kind}`" for s in sections if s.path == section.path)
            choose = {"reference": "default: `sine`", "plant": "default: `dc_motor`"}.get(
                section.path, "required"
            )
            lead = f"## `{heading}`\n\n`kind` ({choose}) chooses one of {kinds}"
            if section.path in _PLUGIN_TABLES:
                what, group, page, builtin = _PLUGIN_TABLES[section.path]
                lead += (
                    f" ({builtin}), or names a {what} plugin: an entry point of the group "
                    f"`{group}` or `module:attribute` (see {page}); the other keys are its "
                    "parameters"
                )
            out.append(lead + ".\n")
        intro = _intro(section)
        part = _kind_heading(section, first)
        out.append(part + ("\n" + intro + "\n" if intro else "") + "\n" + _table(section))
    return "\n".join(out)


#: the tables whose kind may name a plugin: (what, entry-point group, page, the built-ins)
_PLUGIN_TABLES = {
    "controller": (
        "controller", "canflock.controllers", "[Write your own controller](../controllers.md)",
        "the built-in laws",
    ),
    "plant": (
        "plant", "canflock.plants", "[Write your own plant](../plants.md)", "the paper's DC motor",
    ),
    "reference": (
        "reference profile", "canflock.references",
        "[a reference profile](../plants.md#a-reference-profile)", "the shipped profiles",
    ),
}  # fmt: skip


def scenario_markdown() -> str:
    """docs/reference/scenario.md."""
    presets = ", ".join(f"`{n}`" for n in scenario_file.preset_names())
    head = (
        "Generated from the validation code by `python -m canflock.rig.reference scenario`: "
        "every table and key of a scenario file (TOML), with its type, default, allowed values "
        "and meaning. All tables are optional; the defaults are the paper's rig with set A. "
        "Types are checked strictly (an integer is accepted where a float is expected, nothing "
        "else is converted), unknown keys are errors, and every constraint is checked before "
        "anything runs (`canflock scenario check FILE`). A key left out takes its default; "
        "*unset* means the key is left out (TOML has no null)."
    )
    top = (
        "## Top level\n\n| key | type | default | allowed | description |\n"
        "| --- | --- | --- | --- | --- |\n"
        f"| `extends` | string | unset | a preset: {presets}; or a path | Start from that "
        "scenario (a path as given, else relative to this file): the tables here "
        "override its keys, a table with another `kind` replaces its table |\n"
    )
    return page("Scenario file reference", head, scenario_sections(), top)


def sweep_markdown() -> str:
    """docs/reference/sweep.md."""
    head = (
        "Generated from the validation code by `python -m canflock.rig.reference sweep`: "
        "every key of a sweep file of `canflock experiment` (TOML). Shipped sweeps: "
        + ", ".join(f"`{n}`" for n in sweep.shipped_names())
        + ". Every point's scenario is built and checked when the sweep is planned, so a bad "
        "key or value is reported before anything runs."
    )
    kinds = "\n".join(
        "| " + " | ".join(_cell(c) for c in row) + " |" for row in sweep_schema.kind_rows()
    )
    tail = (
        "\n## Axis kinds\n\n"
        "An axis with `key` varies that scenario key (`kind` may be left out); the other kinds "
        "are shorthands for what needs more than one key. Column: the axis's column in the "
        "tables, unless `label` names another.\n\n"
        "| kind | column | settings | values | meaning |\n| --- | --- | --- | --- | --- |\n"
        + kinds + "\n"
    )  # fmt: skip
    return page("Sweep file reference", head, sweep_sections()) + tail


def iter_numbers(section: Section) -> Iterator[tuple[str, dict[str, Any]]]:
    """(key, value schema) of the section's number-valued keys (scalars and arrays of them)."""
    for name, prop in schema(section)["properties"].items():
        if is_table(prop) or (section.kind is not None and name == "kind"):
            continue
        value = _value_schema(prop)
        inner = value.get("items", value) if value.get("type") == "array" else value
        if inner.get("type") in ("number", "integer"):
            yield name, value


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    pages = {"scenario": scenario_markdown, "sweep": sweep_markdown}
    if len(args) != 1 or args[0] not in pages:
        print("usage: python -m canflock.rig.reference scenario|sweep", file=sys.stderr)
        return 2
    sys.stdout.write(pages[args[0]]())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
