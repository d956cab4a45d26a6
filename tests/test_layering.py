"""Dependencies point one way (STYLE.md): an allowed-imports table over every package, no
package imports the command line, and no import cycle between modules, counting imports
inside functions and under TYPE_CHECKING."""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.source import PACKAGES, ROOT, sources

STDLIB = set(sys.stdlib_module_names)
#: what each package may import besides the standard library: canflock packages (by folder)
#: and third-party distributions (by top-level module). Lower layers first.
ALLOWED: dict[str, set[str]] = {
    "protocol": {"cantools", "numpy", "canopen"},  # canopen.objectdictionary only (below)
    "control": {"numpy", "numba"},
    "sim_bus": {"can", "numpy"},
    "rig": {"protocol", "control", "sim_bus", "pydantic", "tomli_w"},
    "recording": {"protocol", "numpy", "rerun", "rerun_bindings", "pyarrow", "matplotlib"},
    "nodes": {
        "protocol", "control", "sim_bus", "rig", "recording",
        "can", "numpy", "zenoh", "rerun", "tomli_w", "setproctitle", "canopen",
    },
    "studies": {
        "protocol", "control", "sim_bus", "rig", "recording", "nodes", "host",
        "can", "numpy", "matplotlib", "jinja2", "tomli_w",
    },
    "host": {"sim_bus"},
    "cli": {
        "protocol", "control", "sim_bus", "rig", "recording", "nodes", "studies", "host",
        "can", "numpy", "rich", "rerun",
    },
    "api": {
        "protocol", "control", "sim_bus", "rig", "recording", "nodes", "studies",
        "can", "numpy", "zenoh", "rerun", "pyarrow", "matplotlib", "jinja2", "tomli_w", "pydantic",
    },
}  # fmt: skip
#: standard-library I/O that the pure packages must not touch
FORBIDDEN_STDLIB = {
    "control": {"time", "socket", "os", "io", "pathlib", "subprocess", "threading", "asyncio"},
    "protocol": {"time", "socket", "subprocess", "threading", "asyncio"},
    "rig": {"time", "socket", "subprocess", "threading", "asyncio"},
}
#: the one module of a pure package that touches files, and why
IO_EXCEPTIONS = {
    "control/compiled.py": "writes the generated kernel modules that numba compiles and caches "
    "(numba's cache=True writes beside every compiled file already)",
}


def module_name(path: Path) -> str:
    """canflock.<package>.<module> of a source file."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["canflock", *parts])


def imports(path: Path) -> Iterator[str]:
    """Every module a file imports, anywhere in it (functions and TYPE_CHECKING included);
    ``from canflock.x import y`` gives canflock.x.y when y is a module of ours."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else None
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against the file's package
                pkg = (package or module_name(path)).split(".")
                base = ".".join([*pkg[: len(pkg) - node.level + 1], *([base] if base else [])])
            yield base
            for alias in node.names:
                yield f"{base}.{alias.name}"


MODULES = {module_name(p): p for p in sources()}


def ours(name: str) -> str | None:
    """The canflock module ``name`` refers to (itself or its package), None if not ours."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def package_of(module: str) -> str:
    return module.split(".")[1]


def test_every_package_is_in_the_table() -> None:
    assert set(ALLOWED) == set(PACKAGES)


@pytest.mark.parametrize("package", PACKAGES)
def test_packages_import_only_what_their_layer_allows(package: str) -> None:
    problems = []
    for path in (ROOT / package).rglob("*.py"):
        rel = path.relative_to(ROOT)
        for name in set(imports(path)):
            top = name.split(".")[0]
            if top == "canflock":
                mod = ours(name)
                if mod is None:
                    continue  # a name imported from a module, already checked as the module
                dep = package_of(mod)
                if dep != package and dep not in ALLOWED[package]:
                    problems.append(f"{rel} imports {mod} ({dep} is not allowed here)")
            elif top in STDLIB or top == "__future__":
                if top in FORBIDDEN_STDLIB.get(package, set()) and str(rel) not in IO_EXCEPTIONS:
                    problems.append(f"{rel} imports {name} (I/O in a pure package)")
            elif top not in ALLOWED[package]:
                problems.append(f"{rel} imports {name}")
    assert sorted(set(problems)) == []


def test_protocol_imports_only_the_pure_part_of_canopen() -> None:
    """canopen.objectdictionary builds and writes dictionaries; the rest of canopen (network,
    SDO, NMT) is I/O, for the nodes."""
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in (ROOT / "protocol").rglob("*.py")
        for name in imports(path)
        if name.split(".")[0] == "canopen"
        and not (name + ".").startswith("canopen.objectdictionary.")
    ]
    assert offenders == []


def test_no_package_imports_the_command_line() -> None:
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in sources()
        if path.relative_to(ROOT).parts[0] != "cli"
        for name in imports(path)
        if name == "canflock.cli" or name.startswith("canflock.cli.")
    ]
    assert offenders == []


def test_no_package_imports_the_example_plugins() -> None:
    """examples/ is a user's package: canflock finds it by entry points, never by import."""
    examples = {p.name for p in (ROOT / "examples").iterdir() if (p / "src").is_dir()}
    names = {
        d.name for e in examples for d in (ROOT / "examples" / e / "src").iterdir() if d.is_dir()
    }
    assert names  # the example package is there to be found
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in sources()
        for name in imports(path)
        if name.split(".")[0] in names
    ]
    assert offenders == []


def graph() -> dict[str, set[str]]:
    """Module -> the canflock modules it imports (a package's __init__ is not an edge)."""
    edges: dict[str, set[str]] = {}
    for mod, path in MODULES.items():
        deps = {ours(n) for n in imports(path) if n.startswith("canflock.")}
        packages = {m for m, p in MODULES.items() if p.name == "__init__.py"}
        edges[mod] = {d for d in deps if d and d != mod and d not in packages}
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles() -> None:
    assert cycles(graph()) == []


def test_the_cycle_finder_finds_cycles() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


# --- optional libraries (the extras) ------------------------------------------------------

#: the optional libraries, by top-level module (canflock.cli.extras.EXTRA_OF has their extras)
OPTIONAL = {"zenoh", "rerun", "rerun_bindings", "pyarrow", "matplotlib"}
#: the packages a core install runs (simulator, scenarios, simulated bus): never any of them
CORE = ("protocol", "control", "sim_bus", "rig")
#: the modules that import an optional library as they load (themselves, or through another
#: such module): only the commands that need the extra import them, inside their functions
LOADS_AN_EXTRA = {
    "canflock.nodes.recorder": "record and view (rerun, zenoh)",
    "canflock.recording.read": "reading an .rrd back (pyarrow)",
    "canflock.recording.overview": "an .rrd summed up for its picture (pyarrow)",
    "canflock.recording.writer": "the recorder's files and parts (rerun)",
    "canflock.recording.plot": "an .rrd drawn with matplotlib (snapshot without a Vulkan GPU)",
    "canflock.studies.reproduce.recording": "reproduce's recording.rrd (rerun)",
    "canflock.studies.figures": "reproduce's figures (matplotlib)",
    "canflock.studies.reproduce.figures": "reproduce's figures (matplotlib)",
}


def module_level_imports(path: Path) -> Iterator[str]:
    """The modules a file imports as it loads: its top-level statements (and those under a
    top-level try or if), not in functions and not under TYPE_CHECKING."""
    tree = ast.parse(path.read_text(), filename=str(path))
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            todo += node.orelse
        elif isinstance(node, ast.If | ast.Try):
            todo += [*node.body, *node.orelse, *getattr(node, "finalbody", [])]
            todo += [s for h in getattr(node, "handlers", []) for s in h.body]
        elif isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level:
            base = node.module or ""
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)


def test_the_core_packages_never_import_an_optional_library() -> None:
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for package in CORE
        for path in (ROOT / package).rglob("*.py")
        for name in imports(path)
        if name.split(".")[0] in OPTIONAL
    ]
    assert offenders == []


def test_only_the_listed_modules_import_an_optional_library_as_they_load() -> None:
    direct = {m: set(module_level_imports(p)) for m, p in MODULES.items()}
    loads = {m for m, names in direct.items() if any(n.split(".")[0] in OPTIONAL for n in names)}
    while True:  # and whoever imports one of those as it loads
        more = {m for m, names in direct.items() if {ours(n) for n in names} & loads} - loads
        if not more:
            break
        loads |= more
    assert loads == set(LOADS_AN_EXTRA)
