"""No shell is ever spawned and no input is ever executed: a walk over the package's syntax
trees. Processes start from argument lists (``subprocess`` without ``shell=True``, never
``os.system``/``os.popen``); scenario and sweep files are TOML data; the one ``exec`` compiles
the codec's decoders from the package's own DBC, whose names it checks are identifiers."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.source import ROOT, sources

ALLOWED_EXEC = {("protocol/codec.py", "_compile_factory")}
SHELLS = {
    ("os", "system"), ("os", "popen"), ("os", "execl"), ("os", "execlp"), ("os", "spawnl"),
    ("subprocess", "getoutput"), ("subprocess", "getstatusoutput"), ("pty", "spawn"),
}  # fmt: skip


def offences(path: Path, rel: str | None = None) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    rel = rel or path.relative_to(ROOT).as_posix()
    out: list[str] = []
    funcs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]

    def enclosing(node: ast.AST) -> str:
        for f in funcs:
            if any(child is node for child in ast.walk(f)):
                return f.name
        return "<module>"

    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        for kw in node.keywords:
            if kw.arg == "shell" and not (
                isinstance(kw.value, ast.Constant) and kw.value.value is False
            ):
                out.append(f"{rel}:{node.lineno}: shell={ast.unparse(kw.value)}")
        if (
            isinstance(f, ast.Attribute)
            and isinstance(f.value, ast.Name)
            and (f.value.id, f.attr) in SHELLS
        ):
            out.append(f"{rel}:{node.lineno}: {f.value.id}.{f.attr}")
        if isinstance(f, ast.Name) and f.id in ("eval", "exec", "compile"):
            if f.id == "compile" or (rel, enclosing(node)) in ALLOWED_EXEC:
                continue
            out.append(f"{rel}:{node.lineno}: {f.id}()")
    return out


def test_the_walk_finds_what_it_looks_for(tmp_path: Path) -> None:
    bad = tmp_path / "probe.py"
    bad.write_text("import os, subprocess\nos.system('x')\nsubprocess.run('x', shell=True)\n"
                   "eval('1')\n")  # fmt: skip
    assert len(offences(bad, "nodes/probe.py")) == 3


@pytest.mark.parametrize("path", sources(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_shell_and_no_exec_of_input(path: Path) -> None:
    assert offences(path) == []


def test_scenario_and_sweep_files_are_read_as_toml_data() -> None:
    for name in ("rig/scenario_file.py", "rig/sweep.py"):
        text = (ROOT / name).read_text()
        assert "tomllib" in text, name
        for risky in ("yaml.load(", "pickle.load", "runpy", "importlib.import_module("):
            assert risky not in text, f"{name} uses {risky}"
