"""The keys of a sweep file as dataclasses that pydantic turns into a JSON Schema, for the sweep
reference (``python -m canflock.rig.reference sweep``).

``canflock.rig.sweep.load_sweep`` parses sweep files itself (its messages name the axis and
the key); ``tests/test_docs_reference.py`` holds these classes to it: the same keys
(``TOP_KEYS``, ``PARAMS``), the same choices (``MODES``, ``JITTER``), every shipped sweep
valid here too, and every bound below refused past it by ``load_sweep``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field

from canflock.rig import sweep

Mode = Literal["virtual", "realtime", "vcan"]
AxisKind = Literal[
    "key", "delay", "jitter", "interference", "controller", "set", "followers", "layout",
    "loss", "error_rate", "bitrate", "data_bitrate", "control_hz", "reference_hz",
]  # fmt: skip
Jitter = Literal["uniform", "normal"]
_STRICT: dict[str, Any] = {"extra": "forbid", "allow_inf_nan": False}


@dataclass(frozen=True)
class Range:
    """``range = {start = x, stop = y, num = n}``: n evenly spaced values from start to stop
    (both ends; integers when start, stop and every value are).

    start: the first value; stop: the last value; num: how many values.
    """

    start: float
    stop: float
    num: Annotated[int, Field(ge=1)]

    __pydantic_config__: ClassVar = _STRICT


@dataclass(frozen=True)
class AxisTable:
    """One axis: a scenario key and its values, or a shorthand kind (see Axis kinds below).
    Exactly one of ``values`` and ``range``; the settings a kind takes are in its row below.

    key: a dotted scenario key, e.g. `rates.control_hz` (then `kind` may be left out);
    kind: the axis kind (default: key when `key` is given); label: the axis's column in the
    tables (default: the key, or the kind's column); values: the values, a non-empty array;
    range: evenly spaced values instead of `values` ([axis.range] below); jitter: a delay
    axis: a fixed jitter on every value, drawn as this distribution; jitter_s: a delay axis:
    that jitter's width in s; distribution: a jitter axis: uniform draws from [d, d + w],
    normal has mean d and standard deviation w; delay_s: a jitter axis without a delay axis:
    the delay d in s; id: an interference axis: the interfering frame's identifier (its
    priority: lower wins); dlc: an interference axis: its data bytes.
    """

    key: str | None = None
    kind: AxisKind | None = None
    label: str | None = None
    values: list[Any] | None = None
    range: Range | None = None
    jitter: Jitter | None = None
    jitter_s: Annotated[float, Field(ge=0)] | None = None
    distribution: Jitter = "uniform"
    delay_s: Annotated[float, Field(ge=0)] = 0.0
    id: Annotated[int, Field(ge=0, le=0x7FF)] | None = None
    dlc: Annotated[int, Field(ge=0, le=8)] = 8

    __pydantic_config__: ClassVar = _STRICT


@dataclass(frozen=True, kw_only=True)
class SweepFile:
    """The top level of a sweep file: a base scenario, the axes to vary, how to run them.

    name: the sweep's name (default: the file name); description: one line of prose;
    base: the base scenario, a preset name or a scenario file (relative to the sweep file);
    mode: how every point runs: in virtual time, on the real clock (realtime) or over vcan;
    modes: several of them instead of `mode`; repetitions: runs per point and mode,
    repetition r with seed + r (bus.faults.seed, scenario.seed); seed: the seed of
    repetition 0; duration_s: scenario.duration_s of every point (default: the base's);
    zip: true pairs the axes (equal lengths), false takes their cartesian product;
    rrd: one .rrd recording per point and mode (of repetition 0); max_utilization: points
    whose modelled bus utilization is higher are listed but not run (a saturated bus);
    set: fixed overrides of every point, as `--set`: nested tables or dotted keys
    (`controller.k2 = 30.0`); axis: the axes ([[axis]] below).
    """

    name: str | None = None
    description: str = ""
    base: str
    mode: Mode = "virtual"
    modes: list[Mode] | None = None
    repetitions: Annotated[int, Field(ge=1)] = 1
    seed: Annotated[int, Field(ge=0)] = 0
    duration_s: Annotated[float, Field(gt=0)] | None = None
    zip: bool = False
    rrd: bool = False
    max_utilization: Annotated[float, Field(gt=0)] | None = None
    set: dict[str, Any] = field(default_factory=dict)
    axis: list[AxisTable] = field(default_factory=list)

    __pydantic_config__: ClassVar = _STRICT


#: the values each axis kind takes (``sweep._check_values`` and ``_named_sets``)
VALUES: dict[str, str] = {
    "key": "the key's values",
    "delay": "numbers >= 0 (s)",
    "jitter": "numbers >= 0 (s)",
    "interference": "numbers in [0, 1]",
    "controller": 'tables `{name = "...", kind = ..., gains}`',
    "set": 'tables `{name = "...", set = {key = value, ...}}`',
    "followers": "integers >= 1",
    "layout": '`"classic"`, `"fd"`',
    **{k: "numbers" for k in sweep.SINGLE_KEY},
}


def kind_prose() -> dict[str, str]:
    """{kind: its description} of the bullets of ``canflock.rig.sweep``'s docstring."""
    doc = sweep.__doc__ or ""
    out: dict[str, str] = {}
    for m in re.finditer(r"^- (.*?)(?=^- |^\s*$)", doc, re.M | re.S):
        head, _, text = m.group(1).partition(": ")
        for kind in re.findall(r"``(\w+)``", head):
            text = re.sub(r"``([^`]+)``", r"`\1`", " ".join(text.split()))
            out[kind] = text
    return out


def kind_rows() -> list[tuple[str, str, str, str, str]]:
    """(kind, column, settings, values, meaning) of every axis kind, in ``sweep.PARAMS``
    order."""
    prose = kind_prose()
    out = []
    for kind, params in sweep.PARAMS.items():
        if kind == "key":
            column, meaning = "the key", "Varies the scenario key `key`."
        else:
            column = f"`{sweep.LABELS.get(kind, kind)}`"
            meaning = (
                f"Varies `{sweep.SINGLE_KEY[kind]}`." if kind in sweep.SINGLE_KEY else prose[kind]
            )
            meaning = meaning[:1].upper() + meaning[1:] if not meaning.startswith("`") else meaning
        settings = ", ".join(f"`{p}`" for p in params if p != "key") or "-"
        out.append((f"`{kind}`", column, settings, VALUES[kind], meaning))
    return out
