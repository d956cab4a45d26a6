"""Scenario presets shipped with canflock (TOML data files)."""

from importlib import resources


def names() -> list[str]:
    """Names of the shipped presets (file names without .toml)."""
    root = resources.files(__name__)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))
