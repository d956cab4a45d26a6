"""Sweep files of ``canflock experiment``: a base scenario, the axes to vary, how to run them.

A sweep file (TOML)::

    name = "delay-controllers"    # default: the file name
    description = "..."
    base = "set-a"                # a preset or a scenario file (relative to the sweep file)
    mode = "virtual"              # virtual | realtime | vcan, or modes = ["virtual", "realtime"]
    repetitions = 3               # repetition r runs with seed + r (bus.faults.seed, scenario.seed)
    seed = 0
    duration_s = 4.0              # scenario.duration_s of every point (default: the base's)
    zip = false                   # true: pair the axes (equal lengths); false: cartesian product
    rrd = false                   # one .rrd per point and mode (of repetition 0)
    max_utilization = 1.5         # optional: points whose modelled bus utilization is higher
                                  # are listed but not run (a saturated bus, see sim_bus.analysis)

    [set]                         # fixed overrides, as --set: nested tables or dotted keys
    controller.k2 = 30.0

    [[axis]]                      # an axis: a scenario key and its values ...
    key = "bus.faults.loss"
    values = [0.0, 0.05, 0.1]     # or range = {start = 0.0, stop = 0.2, num = 5} (both ends)
    label = "loss"                # its column in the tables (default: the key, or the kind)

    [[axis]]                      # ... or a shorthand for what needs more than one key
    kind = "delay"
    values = [0.0, 0.001, 0.002]

Shorthand kinds (``kind = ...``; the column is named as in brackets unless ``label`` says):

- ``delay`` [delay_s]: added delay d per frame and receiver (bus.faults.delay); ``jitter_s``
  and ``jitter = "uniform" | "normal"`` add a fixed jitter to every value.
- ``jitter`` [jitter_s]: jitter w on top of the delay d (of a delay axis, else the axis's
  ``delay_s``, default 0): uniform (``distribution``, the default) draws from [d, d + w],
  normal has mean d and standard deviation w (truncated at 0); w = 0 is the fixed delay d.
- ``interference`` [interference_share]: a node outside the rig taking this share of the
  bandwidth with identifier ``id`` (its priority: lower wins) and ``dlc`` bytes (default 8),
  as TrueTime's interference example; share 0 is none.
- ``controller`` [controller]: named controller tables, ``values = [{name = "apf", kind =
  "apf", k = 30.0, d = 0.45, d1 = 0.1125}, ...]``; keys not given keep the base's value
  (another ``kind`` drops the old kind's gains, as ``--set controller.kind=...`` does).
- ``set`` [set]: named override sets, ``values = [{name = "x", set = {bus.fd = true}}, ...]``.
- ``followers`` [followers]: the number of followers (Table 1's motors repeated).
- ``layout`` [layout]: "classic" (State + StateAux, bus.fd = false) or "fd" (StateFD,
  bus.fd = true).
- ``loss``, ``error_rate``, ``bitrate``, ``data_bitrate``, ``control_hz``, ``reference_hz``:
  the one key each stands for (bus.faults.loss, bus.faults.error_rate, bus.bitrate,
  bus.data_bitrate, rates.control_hz, network.reference_hz).

Every point's rig is built when the sweep is planned (``canflock.studies.experiments.plan``), so
a bad key or value is reported as ``sweep.toml: axis 2 key 'x': reason`` before anything runs.
A point's id is a hash of its resolved overrides; the sweep's hash covers what is not in the
points (the base scenario's content and the seed): a run is done when ``results.jsonl`` has
its point id, mode and repetition under the same sweep hash.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from canflock.rig import scenario_file
from canflock.rig.file_errors import Collected, FileError
from canflock.rig.scenario_file import did_you_mean

MODES = ("virtual", "realtime", "vcan")
MEASURED = ("realtime", "vcan")  # modes on the real clock: sequential, loop lateness measured
FORMAT = 1  # of results.jsonl; part of the sweep hash
TOP_KEYS = (
    "name", "description", "base", "mode", "modes", "repetitions", "seed", "duration_s", "zip",
    "rrd", "max_utilization", "set", "axis",
)  # fmt: skip
SINGLE_KEY = {
    "loss": "bus.faults.loss",
    "error_rate": "bus.faults.error_rate",
    "bitrate": "bus.bitrate",
    "data_bitrate": "bus.data_bitrate",
    "control_hz": "rates.control_hz",
    "reference_hz": "network.reference_hz",
}
PARAMS: dict[str, tuple[str, ...]] = {
    "key": ("key",),
    "delay": ("jitter", "jitter_s"),
    "jitter": ("distribution", "delay_s"),
    "interference": ("id", "dlc"),
    "controller": (),
    "set": (),
    "followers": (),
    "layout": (),
    **{k: () for k in SINGLE_KEY},
}
LABELS = {"delay": "delay_s", "jitter": "jitter_s", "interference": "interference_share"}
JITTER = ("uniform", "normal")
RESERVED = ("point", "label", "mode", "rep", "seed", "status", "error", "J", "flagged", "flag")
RESERVED_PREFIXES = ("J_", "latency_", "bound_", "loop_lateness_", "t_track", "t_sync")


class SweepError(FileError):
    """A sweep that cannot run: ``source: where: reason`` (exit code 2); with several
    errors, one such line each (``errors``)."""


@dataclass(frozen=True)
class Axis:
    """One axis. values: as the tables show them (numbers, strings, the names of sets);
    sets: per value, the overrides of a ``set`` or ``controller`` axis."""

    index: int
    kind: str
    label: str
    values: tuple[Any, ...]
    key: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    sets: tuple[tuple[tuple[str, Any], ...], ...] = ()

    @property
    def origin(self) -> str:
        """``axis 2`` or ``axis 2 (delay)``: where an override comes from, for messages."""
        return f"axis {self.index}" + ("" if self.kind == "key" else f" ({self.kind})")


@dataclass(frozen=True)
class Sweep:
    """A parsed, structurally valid sweep file (``experiment_plan.plan`` builds its points)."""

    source: str
    path: Path | None
    name: str
    description: str
    base: str
    base_label: str
    base_data: dict[str, Any]
    modes: tuple[str, ...]
    repetitions: int
    seed: int
    duration_s: float | None
    zip: bool
    rrd: bool
    max_utilization: float | None
    fixed: tuple[tuple[str, Any], ...]
    axes: tuple[Axis, ...]

    @property
    def hash(self) -> str:
        """What every run depends on that is not in its point: base content, seed, format."""
        return digest({"v": FORMAT, "base": self.base_data, "seed": self.seed}, 12)

    @property
    def n_points(self) -> int:
        """Points of the expansion (before max_utilization)."""
        if self.zip:
            return len(self.axes[0].values) if self.axes else 1
        return math.prod(len(a.values) for a in self.axes)


# --- values ------------------------------------------------------------------------------------


def shown(value: Any) -> str:
    """A value as one short piece of text (tables, labels)."""
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (str, int)):
        return str(value)
    return json.dumps(value, sort_keys=True, default=str)


def toml_literal(value: Any) -> str:
    """``value`` in TOML syntax (for ``scenario_file.apply_overrides``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, Mapping):
        items = (f"{_toml_key(str(k))} = {toml_literal(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    return json.dumps(str(value))  # a TOML date or time: as its text


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def digest(obj: Any, n: int) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def flatten(table: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """Dotted keys of nested tables (a quoted key with dots counts as dotted too)."""
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from flatten(value, path + ".")
        else:
            yield path, value


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


# --- parsing -----------------------------------------------------------------------------------


def shipped_names() -> list[str]:
    """Names of the sweeps shipped in ``canflock.rig.sweeps``."""
    root = resources.files("canflock.rig.sweeps")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _read(source: str) -> tuple[str, Path | None, dict[str, Any]]:
    path = Path(source)
    if not path.exists() and source in shipped_names():
        text = resources.files("canflock.rig.sweeps").joinpath(f"{source}.toml").read_text()
        label, where = f"sweep {source}", None
    else:
        if path.is_dir():
            raise SweepError(source, "", "is a folder, not a sweep file")
        if not path.is_file():
            names = ", ".join(shipped_names())
            raise SweepError(source, "", f"no such file or shipped sweep (shipped: {names})")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise SweepError(source, "", f"cannot be read ({exc})") from None
        label, where = str(path), path
    try:
        return label, where, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(label, "", f"is not valid TOML ({exc})") from None


class _Fields:
    """The top-level keys of a sweep file, each read with its type checked."""

    def __init__(self, label: str, raw: dict[str, Any], errors: Collected[SweepError]) -> None:
        self.label, self.raw = label, raw
        for key in raw:
            if key not in TOP_KEYS:
                hint = did_you_mean(key, TOP_KEYS)
                with errors.check():
                    raise SweepError(
                        label, key, f"unknown key (known: {', '.join(TOP_KEYS)}){hint}"
                    )

    def get(self, key: str, kind: type | tuple[type, ...], default: Any, what: str) -> Any:
        value = self.raw.get(key, default)
        bad_bool = isinstance(value, bool) and kind is not bool and value is not default
        if value is not default and (not isinstance(value, kind) or bad_bool):
            raise SweepError(self.label, key, f"must be {what}")
        return value

    def positive(self, key: str, what: str, default: Any = None) -> float | None:
        value = self.get(key, (int, float), default, what)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise SweepError(self.label, key, f"must be > 0 (got {value})")
        return None if value is None else float(value)

    def count(self, key: str, default: int, low: int, given: int | None = None) -> int:
        value = self.get(key, int, default, f"an integer >= {low}")
        value = given if given is not None else value
        if value < low:
            raise SweepError(self.label, key, f"must be >= {low} (got {value})")
        return int(value)


def load_sweep(
    source: str, *, modes: tuple[str, ...] | None = None, repetitions: int | None = None
) -> Sweep:
    """Parse and check a sweep file or shipped sweep; ``modes`` and ``repetitions`` replace
    the file's. Raises SweepError. ``experiment_plan.plan`` builds (and checks) the points."""
    label, path, raw = _read(source)
    errors = Collected(SweepError)  # every error of the file at once, item by item
    f = _Fields(label, raw, errors)
    base, base_label = "", label
    base_data: dict[str, Any] = {}
    with errors.check():
        base = f.get("base", str, None, "a preset name or a scenario file (a string)")
        if base is None:
            raise SweepError(label, "base", "missing (a preset name or a scenario file)")
        base_label, base_data = _base(label, path, base)
    chosen: tuple[str, ...] = ("virtual",)
    with errors.check():
        chosen = _modes(label, raw, modes)
    reps = seed = 1
    with errors.check():
        reps = f.count("repetitions", 1, 1, repetitions)
    with errors.check():
        seed = f.count("seed", 0, 0)
    duration = max_util = None
    with errors.check():
        duration = f.positive("duration_s", "a number of seconds > 0")
    with errors.check():
        max_util = f.get("max_utilization", (int, float), None, "a number > 0")
        if max_util is not None and not max_util > 0:
            raise SweepError(label, "max_utilization", f"must be > 0 (got {max_util})")
    fixed: dict[str, Any] = {}
    with errors.check():
        fixed = f.get("set", dict, {}, "a table of overrides ([set])")
    axes: tuple[Axis, ...] = ()
    with errors.check():
        axes = _axes(label, f.get("axis", list, [], "an array of tables ([[axis]])"), errors)
    zipped = False
    with errors.check():
        zipped = f.get("zip", bool, False, "true or false")
        if zipped and len({len(a.values) for a in axes}) > 1:
            lens = ", ".join(f"axis {a.index}: {len(a.values)}" for a in axes)
            raise SweepError(label, "zip", f"zipped axes need equal lengths ({lens})")
    default_name = path.stem if path is not None else source
    name, description, rrd = default_name, "", False
    with errors.check():
        name = f.get("name", str, default_name, "a string")
    with errors.check():
        description = f.get("description", str, "", "a string")
    with errors.check():
        rrd = f.get("rrd", bool, False, "true or false")
    errors.raise_any()
    return Sweep(
        source=label,
        path=path,
        name=name,
        description=description,
        base=base,
        base_label=base_label,
        base_data=base_data,
        modes=chosen,
        repetitions=reps,
        seed=seed,
        duration_s=duration,
        zip=zipped,
        rrd=rrd,
        max_utilization=None if max_util is None else float(max_util),
        fixed=tuple(flatten(fixed)),
        axes=axes,
    )


def _base(label: str, path: Path | None, base: str) -> tuple[str, dict[str, Any]]:
    """(label, data) of the base scenario; a relative path is relative to the sweep file."""
    base_source = base
    if path is not None and base not in scenario_file.preset_names():
        candidate = Path(base)
        if not candidate.is_absolute():
            base_source = str(path.parent / candidate)
    try:
        return scenario_file.load_raw(base_source)
    except scenario_file.ScenarioFileError as exc:
        raise SweepError(label, f"base {base!r}", str(exc)) from None


def _modes(label: str, raw: dict[str, Any], modes: tuple[str, ...] | None) -> tuple[str, ...]:
    """The modes of the file (``mode`` or ``modes``), or the ones given instead."""
    if "mode" in raw and "modes" in raw:
        raise SweepError(label, "modes", "give mode or modes, not both")
    file_modes = raw.get("modes", [raw["mode"]] if "mode" in raw else ["virtual"])
    if not isinstance(file_modes, list) or not file_modes:
        raise SweepError(label, "modes", f"must be a non-empty array of {', '.join(MODES)}")
    chosen = tuple(modes) if modes else tuple(file_modes)
    for m in chosen:
        if m not in MODES:
            hint = did_you_mean(m, MODES)
            raise SweepError(
                label, "mode", f"unknown mode {m!r} (choose from {', '.join(MODES)}){hint}"
            )
    if len(set(chosen)) != len(chosen):
        raise SweepError(label, "modes", "a mode is listed twice")
    return chosen


def _axes(label: str, axes_raw: list[Any], errors: Collected[SweepError]) -> tuple[Axis, ...]:
    """The axes, each checked (each one's first error collected in ``errors``), with labels
    that are unique and name no result column."""
    axes: list[Axis] = []
    for k, a in enumerate(axes_raw):
        with errors.check():
            axes.append(_axis(label, k + 1, a))
    seen: dict[str, int] = {}
    for ax in axes:
        with errors.check():
            if ax.label in RESERVED or ax.label.startswith(RESERVED_PREFIXES):
                raise SweepError(
                    label, f"axis {ax.index}", f"label {ax.label!r} names a result column"
                )
            if ax.label in seen:
                raise SweepError(
                    label,
                    f"axis {ax.index}",
                    f"label {ax.label!r} is used by axis {seen[ax.label]}",
                )
            seen[ax.label] = ax.index
    return tuple(axes)


def _axis(label: str, index: int, raw: Any) -> Axis:
    where = f"axis {index}"
    if not isinstance(raw, dict):
        raise SweepError(label, where, "must be a table ([[axis]])")
    kind = raw.get("kind", "key" if "key" in raw else None)
    if kind is None:
        raise SweepError(label, where, "needs key = ... or kind = ...")
    if kind not in PARAMS:
        hint = did_you_mean(kind, PARAMS)
        raise SweepError(
            label, f"{where} kind", f"unknown kind {kind!r} ({', '.join(PARAMS)}){hint}"
        )
    key = raw.get("key")
    if kind == "key":
        if not isinstance(key, str) or not [p for p in key.split(".") if p]:
            raise SweepError(
                label, where, "key must be a dotted scenario key, e.g. rates.control_hz"
            )
        where = f"{where} key {key!r}"
    else:
        where = f"{where} ({kind})"
    allowed = ("kind", "label", "values", "range", *PARAMS[kind])
    for k in raw:
        if k not in allowed:
            hint = did_you_mean(k, allowed)
            raise SweepError(
                label, where, f"unknown setting {k!r} (allowed: {', '.join(allowed)}){hint}"
            )
    values = _values(label, where, raw)
    params = {k: raw[k] for k in PARAMS[kind] if k in raw and k != "key"}
    sets: tuple[tuple[tuple[str, Any], ...], ...] = ()
    if kind in ("controller", "set"):
        values, sets = _named_sets(label, where, kind, values)
    else:
        _check_values(label, where, kind, values, params)
    name = raw.get("label", key if kind == "key" else LABELS.get(kind, kind))
    if not isinstance(name, str) or not name:
        raise SweepError(label, f"{where} label", "must be a non-empty string")
    return Axis(index, kind, name, tuple(values), key if kind == "key" else None, params, sets)


def _values(label: str, where: str, raw: dict[str, Any]) -> list[Any]:
    if ("values" in raw) == ("range" in raw):
        raise SweepError(label, where, "give values = [...] or range = {start, stop, num}")
    if "values" in raw:
        values = raw["values"]
        if not isinstance(values, list) or not values:
            raise SweepError(label, f"{where} values", "must be a non-empty array")
        return values
    r = raw["range"]
    if not isinstance(r, dict) or set(r) != {"start", "stop", "num"}:
        raise SweepError(label, f"{where} range", "must be {start = x, stop = y, num = n}")
    if not (_number(r["start"]) and _number(r["stop"])):
        raise SweepError(label, f"{where} range", "start and stop must be numbers")
    num = r["num"]
    if not isinstance(num, int) or isinstance(num, bool) or num < 1:
        raise SweepError(label, f"{where} range", "num must be an integer >= 1")
    start, stop = float(r["start"]), float(r["stop"])
    step = (stop - start) / (num - 1) if num > 1 else 0.0
    out = [float(f"{start + k * step:.12g}") for k in range(num)]
    if (
        isinstance(r["start"], int)
        and isinstance(r["stop"], int)
        and all(x.is_integer() for x in out)
    ):
        return [int(x) for x in out]
    return out


def _named_sets(
    label: str, where: str, kind: str, values: list[Any]
) -> tuple[list[str], tuple[tuple[tuple[str, Any], ...], ...]]:
    names: list[str] = []
    sets = []
    for k, v in enumerate(values):
        at = f"{where} values[{k}]"
        if not isinstance(v, dict) or not isinstance(v.get("name"), str) or not v["name"]:
            raise SweepError(label, at, 'must be a table with a name = "..."')
        if v["name"] in names:
            raise SweepError(label, at, f"name {v['name']!r} is used twice")
        names.append(v["name"])
        if kind == "controller":
            body = {k2: x for k2, x in v.items() if k2 != "name"}
            sets.append(tuple(flatten(body, "controller.")))
        else:
            extra = set(v) - {"name", "set"}
            if extra or not isinstance(v.get("set"), dict):
                raise SweepError(label, at, 'must be {name = "...", set = {key = value, ...}}')
            sets.append(tuple(flatten(v["set"])))
    return names, tuple(sets)


def _check_values(
    label: str, where: str, kind: str, values: list[Any], params: dict[str, Any]
) -> None:
    for k, v in enumerate(values):
        at = f"{where} values[{k}]"
        if kind == "followers":
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise SweepError(label, at, f"must be an integer >= 1 (got {v!r})")
        elif kind == "layout":
            if v not in ("classic", "fd"):
                raise SweepError(label, at, f'must be "classic" or "fd" (got {v!r})')
        elif kind in ("delay", "jitter", "interference") and not (_number(v) and v >= 0):
            raise SweepError(label, at, f"must be a number >= 0 (got {v!r})")
        elif kind in SINGLE_KEY and not _number(v):
            raise SweepError(label, at, f"must be a number (got {v!r})")
    if kind == "interference":
        fid = params.get("id")
        if not isinstance(fid, int) or isinstance(fid, bool) or not 0 <= fid <= 0x7FF:
            raise SweepError(label, f"{where} id", "needs the interfering frame's id (0..0x7FF)")
        dlc = params.get("dlc", 8)
        if not isinstance(dlc, int) or isinstance(dlc, bool) or not 0 <= dlc <= 8:
            raise SweepError(label, f"{where} dlc", "must be 0..8")
        if any(v > 1 for v in values):
            raise SweepError(label, f"{where} values", "a share of the bandwidth is 0..1")
    for key in ("jitter", "distribution"):
        if key in params and params[key] not in JITTER:
            raise SweepError(label, f"{where} {key}", f"must be {' or '.join(JITTER)}")
    for key in ("jitter_s", "delay_s"):
        if key in params and not (_number(params[key]) and params[key] >= 0):
            raise SweepError(label, f"{where} {key}", "must be a number >= 0")
