"""The container image copies every package folder the project installs: a folder added to
pyproject.toml's package-dir and not to docker/Dockerfile fails the image build (pip cannot find
it), which only the container rig in CI would show."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_dockerfile_copies_every_package_folder() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    folders = set(project["tool"]["setuptools"]["package-dir"].values())
    copied = set(re.findall(r"^COPY (\w+)/ \1/$", (ROOT / "docker/Dockerfile").read_text(), re.M))
    assert folders - copied == set(), "add COPY lines to docker/Dockerfile"
    ignore = (ROOT / ".dockerignore").read_text()
    assert all(f"{f}/" in ignore for f in folders), ".dockerignore's comment names them"
