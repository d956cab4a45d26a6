"""Dependencies point one way: nodes -> sim_bus -> protocol; nodes -> control (STYLE.md)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names)
ALLOWED = {
    "protocol": {"canflock.protocol", "cantools", "numpy"},
    "control": {"canflock.control", "numpy", "numba"},
    "sim_bus": {"canflock.sim_bus", "can", "numpy"},
}
# I/O the pure packages must not touch even though it is in the standard library
FORBIDDEN_STDLIB = {
    "control": {"time", "socket", "os", "io", "pathlib", "subprocess", "threading", "asyncio"},
    "protocol": {"time", "socket", "subprocess", "threading", "asyncio"},
}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_packages_import_only_what_their_layer_allows() -> None:
    problems = []
    for package, allowed in ALLOWED.items():
        for path in (ROOT / package).rglob("*.py"):
            for name in imports(path):
                top = name.split(".")[0]
                if top in STDLIB and top != "canflock":
                    if top in FORBIDDEN_STDLIB.get(package, set()):
                        problems.append(f"{path.relative_to(ROOT)} imports {name} (I/O)")
                    continue
                if not any(name == a or name.startswith(a + ".") for a in allowed):
                    problems.append(f"{path.relative_to(ROOT)} imports {name}")
    assert problems == []
