"""The package's source tree, for the tests that read it (layering, style, no shell)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: every folder that installs as a canflock package, lowest layer first
PACKAGES = (
    "protocol", "control", "sim_bus", "rig", "recording", "nodes", "studies", "host", "cli", "api",
)  # fmt: skip


def sources() -> list[Path]:
    """Every Python file of the package."""
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
