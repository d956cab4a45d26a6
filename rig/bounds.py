"""The bounds of every number the scenario and sweep files' checks limit (``BOUNDS``) and the
prose of their classes' docstrings (``field_prose``): what the reference pages
(``canflock.rig.reference``) and the motors' object dictionary (``canflock.rig.device``: its
gains' and limits' descriptions) both state, in one place. Apart from the page generator, so
that a motor process reads them without it and without the sweep file's schemas.
"""

from __future__ import annotations

import re
from typing import Any

from canflock.control.controllers import CONTROLLERS
from canflock.control.load import LOADS
from canflock.control.metrics import MetricsConfig
from canflock.control.plants import MotorParams, PlantModel
from canflock.control.reference import REFERENCES
from canflock.control.scenario import Rates, Scenario
from canflock.control.topology import Topology
from canflock.control.variation import COMPONENTS
from canflock.rig.rig import Network
from canflock.sim_bus.config import BusConfig, BusOff, Delay, Faults, Interference


def schema_keywords(spec: str) -> tuple[dict[str, Any], str]:
    """JSON Schema keywords and the note of a bound: ``> 0``, ``>= 1``, ``[0, 1)``, ``each > 0``
    (every element of an array), then optionally ``; prose`` for a check against other keys."""
    spec, _, note = (s.strip() for s in spec.partition(";"))
    each = spec.startswith("each ")
    spec = spec.removeprefix("each ").strip()
    out: dict[str, Any] = {}
    if spec:
        interval = re.fullmatch(r"([\[(])\s*(\S+),\s*(\S+)\s*([\])])", spec)
        if interval:
            lo, a, b, hi = interval.groups()
            out["minimum" if lo == "[" else "exclusiveMinimum"] = _num(a)
            out["maximum" if hi == "]" else "exclusiveMaximum"] = _num(b)
        else:
            op, value = re.fullmatch(r"(>=|>|<=|<)\s*(\S+)", spec).groups()  # type: ignore[union-attr]
            word = {">=": "minimum", ">": "exclusiveMinimum", "<=": "maximum"}
            out[word.get(op, "exclusiveMaximum")] = _num(value)
    return ({"items": out} if each else out), note


def _num(text: str) -> int | float:
    try:
        return int(text, 0)
    except ValueError:
        return float(text)


#: the bounds of every number the checks limit (class -> key -> bound; see ``schema_keywords``)
BOUNDS: dict[type, dict[str, str]] = {
    Scenario: {"duration_s": "> 0; at least one control period", "seed": ">= 0"},
    MotorParams: {
        "R_ohm": "> 0", "km_nm_a": "> 0", "ce_v_s": ">= 0", "J_kgm2": "> 0", "ku": "> 0",
    },
    PlantModel: {"inductance_h": "> 0; RK4 stable at R/L with rates.substeps"},
    Topology: {"weight": ">= 0", "follower_coupling": ">= 0"},
    Rates: {"control_hz": "> 0", "substeps": ">= 1"},
    MetricsConfig: {
        "weight": "> 0", "horizon_s": "> 0; <= scenario.duration_s", "bands_rad": "each > 0",
        "steady_window_s": "> 0", "eta": "> 0",
    },
    COMPONENTS["sinusoid"]: {"motors": "each >= 1; <= the number of followers"},
    COMPONENTS["step"]: {"time_s": ">= 0", "motors": "each >= 1; <= the number of followers"},
    COMPONENTS["random_walk"]: {
        "sigma": ">= 0", "seed": ">= 0", "interval_s": "> 0",
        "motors": "each >= 1; <= the number of followers",
    },
    LOADS["step"]: {"time_s": ">= 0", "motors": "each >= 1; <= the number of followers"},
    LOADS["sinusoid"]: {"motors": "each >= 1; <= the number of followers"},
    REFERENCES["sine"]: {"frequency_rad_s": "> 0"},
    REFERENCES["multisine"]: {"frequencies_rad_s": "each > 0; one per amplitude"},
    REFERENCES["trapezoid"]: {"v_max_rad_s": "> 0", "a_max_rad_s2": "> 0"},
    REFERENCES["scurve"]: {"duration_s": "> 0"},
    CONTROLLERS["open_loop"]: {"u_max": "> 0"},
    CONTROLLERS["apf"]: {
        "k": "> 0", "d": "> 0; > every initial error with the dead zone", "d1": "> 0; < d",
        "rho2": "> 0", "u_max": "> 0",
    },
    CONTROLLERS["apf_smc"]: {
        "k1": "> 0", "d": "> 0; > every initial error with the dead zone", "d1": "> 0; < d",
        "k2": "> 0", "c": "> 0", "rho2": "> 0", "phi": "> 0", "u_max": "> 0",
    },
    CONTROLLERS["pid"]: {"kp": "> 0", "ki": ">= 0", "kd": ">= 0", "u_max": "> 0"},
    **{
        CONTROLLERS[kind]: {
            "kp": "> 0", "ki": ">= 0", "kd": ">= 0", "kc": ">= 0", "kcd": ">= 0", "u_max": "> 0",
        }
        for kind in ("cross_coupling", "relative_coupling")
    },
    BusConfig: {
        "bitrate": "[10000, 100000000]", "data_bitrate": "<= 100000000; >= bitrate",
        "tx_queue": ">= 1",
    },
    Faults: {"loss": "[0, 1]", "error_rate": "[0, 1)", "seed": ">= 0"},
    Delay: {
        "value_s": ">= 0", "low_s": ">= 0", "high_s": ">= 0; >= low_s (uniform)",
        "mean_s": ">= 0", "std_s": ">= 0", "edges_s": "each >= 0; increasing (histogram)",
        "weights": "each >= 0; a positive sum (histogram)",
    },
    Interference: {
        "arbitration_id": "[0, 0x7FF]", "dlc": "[0, 8]",
        "period_s": "> 0; exactly one of period_s and share", "share": "(0, 1]",
        "start_s": ">= 0", "stop_s": "; >= start_s",
    },
    BusOff: {"at_s": ">= 0", "recover_after_s": ">= 0"},
    Network: {
        "reference_hz": "(0, 10000]", "state_divider": ">= 1", "aux_divider": ">= 1",
        "heartbeat_ms": "[10, 10000]", "extrapolate_s": "(0, 10]", "stop_gain": "(0, 1000]",
        "start_timeout_s": "[1, 3600]", "spin_us": "[0, 1000]",
        "drive_hold_periods": "[0, 1000]", "rt_priority": "[0, 99]",
    },
}  # fmt: skip


# --- the prose of the docstrings --------------------------------------------------------------


_SENTENCE_END = r"(?<!e\.g\.)(?<!i\.e\.)(?<=\.)\s+(?=[A-Z`])"  # a full stop, not of e.g. or i.e.


def field_prose(doc: str, names: list[str]) -> tuple[str, dict[str, str]]:
    """(the rest, {key: its description}) of a class docstring that describes its fields as
    ``key: text`` at the start of a paragraph or after ``; `` (the text runs to the next such
    key or the end of the sentence), or as a sentence that starts with the key."""
    doc = re.sub(r"``([^`]+)``", r"`\1`", doc)
    doc = re.sub(r"\bNone\b", "unset", doc)  # TOML has no null: an optional key is left out
    paragraphs = [" ".join(p.split()) for p in re.split(r"\n\s*\n", doc.strip()) if p.strip()]
    alternatives = "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))
    marker = re.compile(r"(?:^|(?<=; ))(" + alternatives + r"):\s")
    sentence_end = re.compile(_SENTENCE_END)
    prose: dict[str, str] = {}
    rest: list[str] = []
    for par in paragraphs:
        kept, pos = [], 0
        matches = list(marker.finditer(par)) if names else []
        for k, m in enumerate(matches):
            if m.start() < pos:
                continue
            kept.append(par[pos : m.start()])
            stop = matches[k + 1].start() if k + 1 < len(matches) else len(par)
            end = sentence_end.search(par, m.end(), stop)
            cut = end.start() if end else stop
            prose.setdefault(m.group(1), _sentence(par[m.end() : cut]))
            pos = cut
        kept.append(par[pos:])
        left = " ".join(x.strip() for x in kept if x.strip()).strip(" ;,")
        if left:
            rest.append(left)
    intro: list[str] = []
    for sentence in (s for par in rest for s in re.split(_SENTENCE_END, par)):
        first = re.match(r"`?(\w+)`?\s", sentence)
        if first and first.group(1) in names and first.group(1) not in prose:
            name = first.group(1)
            prose[name] = _sentence(f"`{name}`" + sentence[first.end() - 1 :])
        else:
            intro.append(sentence)
    return " ".join(intro), prose


def _sentence(text: str) -> str:
    """A description: stripped, one final full stop."""
    text = text.strip().rstrip(";,").strip()
    return text if not text or text.endswith(".") else text + "."
