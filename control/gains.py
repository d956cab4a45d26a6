"""The parameters of a controller that a running law may change: its gains.

A controller's parameters are a frozen dataclass (``canflock.control.plugins``); the fields
that are numbers are its gains, which a drive user may read and set at run time (the motor's
object 0x2200, ``Law.set_parameter``). The others stay what the scenario says:

- ``float`` (and ``int``) fields are gains; an ``int`` field takes integral values only;
- an optional number (``float | None``) is a gain too, unset (None) read and written as NaN:
  what unset means is the controller's (``u_max`` unset: no saturation; ``rho2`` unset: the
  continuity value);
- ``bool`` fields are left out: a switch of the law's form (``dead_zone``), not a gain;
- strings and choices (``switching``, ``kind``) are left out: not numbers.

A new value is checked as the scenario's own is: the parameter class is built again with it
(``dataclasses.replace``), so its ``__post_init__`` (``ParamError``) is the one check.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, NamedTuple

from canflock.control.errors import ParamError


class Gain(NamedTuple):
    """One settable parameter: its field name, value (NaN: unset) and kind."""

    name: str
    value: float
    optional: bool  # None allowed: written and read as NaN
    integer: bool  # an int field: integral values only


def _kinds(params: object) -> dict[str, tuple[str, bool]]:
    """{field: (what it is, optional)}: "float", "int", "bool", "other" (kind excluded)."""
    cls = type(params)
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # a plugin's annotation that does not resolve: judge by the value
        hints = {}
    out: dict[str, tuple[str, bool]] = {}
    for f in dataclasses.fields(params):  # type: ignore[arg-type]
        if f.name == "kind":
            continue
        hint = hints.get(f.name)
        members: tuple[Any, ...] = (hint,)
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            members = typing.get_args(hint)
        optional = type(None) in members
        members = tuple(m for m in members if m is not type(None))
        if hint is None:  # no usable annotation: the value's own type
            members = (type(getattr(params, f.name)),)
        if bool in members:
            out[f.name] = ("bool", optional)
        elif members and all(m in (float, int) for m in members):
            out[f.name] = ("float" if float in members else "int", optional)
        else:
            out[f.name] = ("other", optional)
    return out


def gains(params: object) -> tuple[Gain, ...]:
    """The settable parameters of a controller's parameters, in field order."""
    out = []
    for name, (kind, optional) in _kinds(params).items():
        if kind in ("float", "int"):
            v = getattr(params, name)
            out.append(Gain(name, math.nan if v is None else float(v), optional, kind == "int"))
    return tuple(out)


def fixed(params: object) -> dict[str, str]:
    """{field: why it is not a gain} of the parameters left out (``kind`` aside)."""
    why = {
        "bool": "a switch of the law's form, not a gain: set it in the scenario",
        "other": "not a number: set it in the scenario",
    }
    return {name: why[k] for name, (k, _) in _kinds(params).items() if k in why}


def with_gain(params: object, name: str, value: float) -> Any:
    """The parameters with gain ``name`` set to ``value``, checked as a scenario's are:
    ParamError (keyed ``name``) for a value the controller refuses, one that is not finite
    (NaN unsets an optional gain) or a name that is not a gain."""
    found = {g.name: g for g in gains(params)}
    g = found.get(name)
    if g is None:
        reason = fixed(params).get(name, "no such parameter")
        raise ParamError(name, f"not a settable gain of {type(params).__name__} ({reason})")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParamError(name, f"must be a number (got {value!r})")
    new: float | int | None = float(value)
    if math.isnan(value) and g.optional:
        new = None
    elif not math.isfinite(value):
        raise ParamError(name, f"must be a finite number (got {value})")
    elif g.integer:
        if not float(value).is_integer():
            raise ParamError(name, f"must be an integer (got {value})")
        new = int(value)
    try:
        return dataclasses.replace(params, **{name: new})  # type: ignore[type-var]
    except ParamError:
        raise
    except (ValueError, TypeError) as exc:  # a plugin's own check that raised another error
        raise ParamError(name, str(exc)) from None
