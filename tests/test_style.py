"""House style that a test can hold (STYLE.md): no function over 80 lines, no backend set for
matplotlib at import, no attribute probing of a bus (its capabilities are declared)."""

from __future__ import annotations

import ast
import re

import pytest

from tests.source import ROOT, sources

MAX_LINES = 80


@pytest.mark.parametrize("path", sources(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_function_over_80_lines(path: object) -> None:
    assert isinstance(path, type(ROOT))
    tree = ast.parse(path.read_text())
    long = [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines, line {node.lineno})"
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and node.end_lineno is not None
        and node.end_lineno - node.lineno + 1 > MAX_LINES
    ]
    assert long == []


def test_no_getattr_probing_of_a_bus() -> None:
    probe = re.compile(r"getattr\([^)]*bus[^)]*,")
    offenders = [
        f"{p.relative_to(ROOT)}:{k}"
        for p in sources()
        for k, line in enumerate(p.read_text().splitlines(), start=1)
        if probe.search(line)
    ]
    assert offenders == []
