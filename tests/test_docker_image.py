"""The container image copies every package folder the project installs: a folder added to
pyproject.toml's package-dir and not to docker/Dockerfile fails the image build (pip cannot find
it), which only the container rig in CI would show. The compose files: every service has a
healthcheck and waits for the ones it depends on to be healthy, with today's options."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_the_dockerfile_copies_every_package_folder() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    folders = set(project["tool"]["setuptools"]["package-dir"].values())
    copied = set(re.findall(r"^COPY (\w+)/ \1/$", (ROOT / "docker/Dockerfile").read_text(), re.M))
    assert folders - copied == set(), "add COPY lines to docker/Dockerfile"
    ignore = (ROOT / ".dockerignore").read_text()
    assert all(f"{f}/" in ignore for f in folders), ".dockerignore's comment names them"


class _ComposeLoader(yaml.SafeLoader):
    """YAML with compose's merge tags (``!reset``, ``!override``) read as plain values."""


for _tag in ("!reset", "!override"):
    _ComposeLoader.add_constructor(
        _tag,
        lambda loader, node: (
            loader.construct_mapping(node, deep=True)
            if isinstance(node, yaml.MappingNode)
            else loader.construct_sequence(node, deep=True)
            if isinstance(node, yaml.SequenceNode)
            else (None if node.value in ("", "~", "null") else loader.construct_scalar(node))
        ),
    )


def _compose(name: str) -> dict[str, Any]:
    data = _ComposeLoader((ROOT / "docker" / name).read_text()).get_single_data()
    assert isinstance(data, dict)
    return data


@pytest.mark.parametrize("name", ["compose.yaml", "compose.vcan.yaml"])
def test_every_service_has_a_healthcheck_and_waits_on_conditions(name: str) -> None:
    services = _compose("compose.yaml")["services"]
    for service, override in _compose(name)["services"].items():
        if override is None:  # !reset null: the service is removed
            services.pop(service, None)
        else:
            services[service] = {**services.get(service, {}), **override}
    problems = []
    for service, spec in services.items():
        test = (spec.get("healthcheck") or {}).get("test")
        if not test or test[0] not in ("CMD", "CMD-SHELL"):
            problems.append(f"{service}: no healthcheck")
        depends = spec.get("depends_on", {})
        if not isinstance(depends, dict):
            problems.append(f"{service}: depends_on without conditions: {depends}")
            continue
        for other, how in depends.items():
            if other not in services:
                problems.append(f"{service}: depends on {other}, which is not a service")
            elif (how or {}).get("condition") not in (
                "service_healthy",
                "service_completed_successfully",
            ):
                problems.append(f"{service}: depends on {other} without a condition")
    assert problems == []


def test_no_service_uses_a_deprecated_option() -> None:
    from canflock.cli.options import DEPRECATED

    for name in ("compose.yaml", "compose.vcan.yaml"):
        for service, spec in _compose(name)["services"].items():
            used = set((spec or {}).get("command", [])) & set(DEPRECATED)
            assert used == set(), f"{name}: {service} uses {used}"
