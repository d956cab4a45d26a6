"""Report prose as templates: Jinja2 templates shipped beside each study, filled from data.

Every markdown report of canflock (``canflock reproduce``'s report.md, a sweep's report.md, the
fault campaign's faults.md) is a template file (``*.md.j2``) in its study's package, rendered
from a plain data structure the study computes (findings, rows, tables). Numbers are formatted
in the template with the ``fmt`` filter and Python's format specifications::

    J1 = {{ best.J1 | fmt(".4f") }}

The environment is strict: an undefined name is an error, never an empty string. Blocks keep
no stray whitespace (``trim_blocks``, ``lstrip_blocks``) and a file's final newline is kept.
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Any

import jinja2


def _fmt(value: Any, spec: str = "") -> str:
    return format(value, spec)


@cache
def environment() -> jinja2.Environment:
    """The Jinja2 environment of every canflock report (see the module docstring)."""
    env = jinja2.Environment(
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )
    env.filters["fmt"] = _fmt
    return env


def template(package: str, name: str) -> jinja2.Template:
    """The template file ``name`` of ``package`` (e.g. ``canflock.studies.reproduce``)."""
    text = resources.files(package).joinpath(name).read_text(encoding="utf-8")
    return environment().from_string(text)


def render(package: str, name: str, **data: Any) -> str:
    """The template ``name`` of ``package`` filled from ``data``."""
    return template(package, name).render(**data)
