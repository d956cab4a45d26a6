"""The documentation site: docs/reference/scenario.md and sweep.md are what the validation code
prints (regenerate them with ``python -m canflock.rig.reference scenario|sweep``), every bound
they state is the validator's, and ``mkdocs build --strict`` builds the site."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from canflock.rig import reference, scenario_file, sweep, sweep_schema
from canflock.rig.reference import Section

ROOT = Path(__file__).resolve().parents[1]
PAGES = {
    "scenario": (ROOT / "docs" / "reference" / "scenario.md", reference.scenario_markdown),
    "sweep": (ROOT / "docs" / "reference" / "sweep.md", reference.sweep_markdown),
}


@pytest.mark.parametrize("name", list(PAGES))
def test_the_reference_in_docs_is_what_the_validation_code_prints(name: str) -> None:
    page, markdown = PAGES[name]
    assert page.read_text() == markdown(), (
        f"docs/reference/{name}.md is out of date: "
        f"python -m canflock.rig.reference {name} > docs/reference/{name}.md"
    )


def test_the_generator_prints_a_page_and_refuses_other_arguments(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert reference.main(["sweep"]) == 0
    assert capsys.readouterr().out == reference.sweep_markdown()
    assert reference.main(["nope"]) == 2
    assert "usage" in capsys.readouterr().err


def _parts(text: str) -> dict[str, str]:
    """{table heading: its text up to the next table heading} of a reference page."""
    found = re.split(r"^## (.*)$", text, flags=re.M)
    return {found[k].strip("`"): found[k + 1] for k in range(1, len(found) - 1, 2)}


def _keys(data: dict[str, Any], prefix: str = "") -> list[tuple[str, str, Any]]:
    """(table path, key, value) of every key of parsed TOML; arrays of tables as their path."""
    out = []
    for key, value in data.items():
        if isinstance(value, dict):
            out += _keys(value, f"{prefix}{key}.")
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for item in value:
                out += _keys(item, f"{prefix}{key}.")
        else:
            out.append((prefix.rstrip("."), key, value))
    return out


def test_the_scenario_page_has_every_table_of_the_parser_in_its_order() -> None:
    tops = list(dict.fromkeys(s.path.split(".")[0] for s in reference.scenario_sections()))
    assert tops == list(scenario_file.SECTIONS[1:])
    assert "| `extends` |" in _parts(reference.scenario_markdown())["Top level"]


@pytest.mark.parametrize("preset", scenario_file.preset_names())
def test_every_key_of_a_shipped_preset_is_in_the_scenario_page(preset: str) -> None:
    parts = _parts(reference.scenario_markdown())
    text = scenario_file._read_toml(preset)[1]
    _, merged = scenario_file.load_raw(preset)
    for table, key, value in _keys(merged) + [
        ("", k, v) for k, v in text.items() if k == "extends"
    ]:
        heading = next(
            (h for h in (f"[{table}]", f"[[{table}]]") if h in parts),
            "Top level" if not table else "",
        )
        assert heading, f"{preset}: no section for [{table}]"
        if key == "kind" and f'### `kind = "{value}"`' in parts[heading]:
            continue
        assert f"| `{key}` |" in parts[heading], f"{preset}: {table}.{key} is not on the page"


# --- the bounds the pages state are the validator's -------------------------------------------


def _nest(sections: list[Section], section: Section, table: dict[str, Any]) -> dict[str, Any]:
    """A whole file that holds ``table`` at ``section.path`` (parents as their samples)."""
    by_path = {s.path: s for s in sections if s.kind is None}
    value: Any = [table] if section.array else table
    parts = section.path.split(".") if section.path else []
    for k in range(len(parts) - 1, 0, -1):
        parent = by_path.get(".".join(parts[:k]))
        holder = dict(parent.sample) if parent is not None else {}
        if parts[k] == "range":  # an axis takes values or a range
            holder.pop("values", None)
        holder[parts[k]] = value
        value = [holder] if parent is not None and parent.array else holder
    return {parts[0]: value} if parts else value  # type: ignore[no-any-return]


def _scenario_error(data: dict[str, Any]) -> tuple[str, str] | None:
    """(the key without indices, the reason) of the scenario's first error, or None."""
    try:
        scenario_file.rig_from_dict(data, "probe")
    except scenario_file.ScenarioFileError as exc:
        return re.sub(r"\[\d+\]", "", exc.key), exc.reason
    return None


def _sweep_error(data: dict[str, Any], tmp: Path) -> tuple[str, str] | None:
    """(where, reason) of the sweep's first error, or None."""
    path = tmp / "probe.toml"
    path.write_text(tomli_w.dumps({"base": "set-a", **data}))
    try:
        sweep.load_sweep(str(path))
    except sweep.SweepError as exc:
        return exc.where, exc.reason
    return None


def _refused(file: str, key: str, error: tuple[str, str] | None) -> bool:
    """Whether the error is about key: a scenario's names it as its key, a sweep's names it
    in its place (``axis 1 (delay) jitter_s``) or, for an inline table, its reason."""
    if error is None:
        return False
    where, reason = error
    if file == "scenario":
        return where == key or where.endswith("." + key)
    return re.search(rf"(?<![\w'])'?{re.escape(key)}'?(?![\w])", f"{where} {reason}") is not None


def _probes() -> list[tuple[str, Section, str, dict[str, Any], str]]:
    """(file, section, key, value schema, note) of every number of both files."""
    out = []
    for file, sections in (
        ("scenario", reference.scenario_sections()),
        ("sweep", reference.sweep_sections()),
    ):
        for section in sections:
            props = reference.schema(section)["properties"]
            for key, value in reference.iter_numbers(section):
                out.append((file, section, key, value, props[key].get("x-note", "")))
    return out


PROBES = _probes()


def _id(probe: tuple[str, Section, str, dict[str, Any], str]) -> str:
    file, section, key = probe[:3]
    return f"{file}:{section.title}{f'={section.kind}' if section.kind else ''}.{key}"


@pytest.mark.parametrize("probe", PROBES, ids=[_id(p) for p in PROBES])
def test_every_bound_on_the_pages_is_the_validators(
    probe: tuple[str, Section, str, dict[str, Any], str], tmp_path: Path
) -> None:
    """A value past a stated bound is refused with the key's name, the bound itself (or just
    inside it) is not (unless a note names a check against other keys); a number without a
    bound takes -1, 0 and 10^6."""
    file, section, key, value, note = probe
    sections = reference.scenario_sections() if file == "scenario" else reference.sweep_sections()
    array = value.get("type") == "array"
    bounds = value.get("items", {}) if array else value
    integer = bounds.get("type") == "integer"
    base = dict(section.alt.get(key, section.sample))

    def error(x: float) -> tuple[str, str] | None:
        v: Any = int(x) if integer else float(x)
        if array:
            default = base.get(key, value.get("default") or [])
            v = [v, *list(default)[1:]]
        table = {**({"kind": section.kind} if section.kind else {}), **base, key: v}
        data = _nest(sections, section, table)
        if file == "scenario":
            return _scenario_error(data)
        return _sweep_error(data, tmp_path)

    def delta(b: float) -> float:
        return 1 if integer else 1e-6 * max(1.0, abs(b))

    stated = [
        k for k in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum") if k in bounds
    ]
    for word in stated:
        b = bounds[word]
        outside = {"minimum": b - delta(b), "maximum": b + delta(b)}.get(word, b)
        inside = {"exclusiveMinimum": b + delta(b), "exclusiveMaximum": b - delta(b)}.get(word, b)
        assert _refused(file, key, error(outside)), f"{key} = {outside} is not refused ({word} {b})"
        if not note:
            assert not _refused(file, key, error(inside)), f"{key} = {inside}: {error(inside)}"
    if not stated and not note:
        for x in (-1, 0, 10**6):
            assert not _refused(file, key, error(x)), (
                f"{key} = {x} is refused ({error(x)}): state its bound in canflock.rig.bounds.BOUNDS"
            )


# --- the sweep model is load_sweep's ------------------------------------------------------------


def test_the_sweep_model_has_the_parsers_keys_and_choices() -> None:
    fields = [f.name for f in dataclasses.fields(sweep_schema.SweepFile)]
    assert fields == list(sweep.TOP_KEYS)
    settings = {f.name for f in dataclasses.fields(sweep_schema.AxisTable)}
    assert settings == {"kind", "label", "values", "range"} | {
        p for params in sweep.PARAMS.values() for p in params
    }
    assert typing.get_args(sweep_schema.Mode) == sweep.MODES
    assert typing.get_args(sweep_schema.AxisKind) == tuple(sweep.PARAMS)
    assert typing.get_args(sweep_schema.Jitter) == sweep.JITTER
    assert set(sweep_schema.VALUES) == set(sweep.PARAMS)
    prose = sweep_schema.kind_prose()
    assert set(sweep.PARAMS) - set(prose) - set(sweep.SINGLE_KEY) == {"key"}


@pytest.mark.parametrize("name", sweep.shipped_names())
def test_every_shipped_sweep_is_valid_under_the_sweep_model(name: str) -> None:
    text = resources.files("canflock.rig.sweeps").joinpath(f"{name}.toml").read_text()
    adapter = scenario_file._adapter(sweep_schema.SweepFile)
    adapter.validate_json(json.dumps(tomllib.loads(text)), strict=True)


@pytest.mark.parametrize(
    ("kind", "bad"),
    [("followers", 0), ("layout", "ring"), ("delay", -0.001), ("interference", 1.5), ("loss", "x")],
)
def test_the_values_of_an_axis_kind_are_checked_as_the_page_says(
    kind: str, bad: Any, tmp_path: Path
) -> None:
    axis: dict[str, Any] = {"kind": kind, "values": [bad]}
    if kind == "interference":
        axis["id"] = 0x100
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps({"base": "set-a", "axis": [axis]}))
    with pytest.raises(sweep.SweepError, match="values"):
        sweep.load_sweep(str(path))


# --- the site -------------------------------------------------------------------------------------


def test_the_site_builds_in_strict_mode(tmp_path: Path) -> None:
    pytest.importorskip("mkdocs")
    site = tmp_path / "site"
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert (site / "index.html").is_file()
    assert (site / "reference" / "scenario" / "index.html").is_file()
    assert (site / "reference" / "sweep" / "index.html").is_file()
    assert (site / "reference" / "cli" / "index.html").is_file()
