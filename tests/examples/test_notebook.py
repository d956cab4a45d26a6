"""The example notebook (examples/notebooks/own-controller.ipynb) and its runner.

The default suite checks the notebook's form without running it: valid nbformat 4, no stored
outputs, and code cells that write a plugin module, simulate, run the rig for 5 s and plot.
Executing it (a minute or two: numba compiles, the rig runs in real time) is marked
``notebook``, deselected unless asked for: ``pytest -m notebook`` or ``./dev notebook``.
"""

from __future__ import annotations

import ast
import importlib.util
import math
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import nbformat
import pytest

from tests.source import ROOT

NOTEBOOKS = ROOT / "examples" / "notebooks"
NOTEBOOK = NOTEBOOKS / "own-controller.ipynb"
RUNNER = NOTEBOOKS / "run.py"
STEP = "(p, i, theta, omega, w, mem, dt)"
#: what the notebook prints: "J (lockstep) = 0.0116", "J (rig) = 0.0119", "rig exit code: 0"
J_LINE = re.compile(r"^J \((lockstep|rig)\) = (\S+?),?(?:\s|$)", re.MULTILINE)
EXIT_LINE = re.compile(r"^rig exit code: (-?\d+)$", re.MULTILINE)


def read(path: Path = NOTEBOOK) -> nbformat.NotebookNode:
    nb: nbformat.NotebookNode = nbformat.read(  # type: ignore[no-untyped-call]
        path, as_version=nbformat.NO_CONVERT
    )
    return nb


def code_cells(nb: nbformat.NotebookNode) -> list[str]:
    return [c.source for c in nb.cells if c.cell_type == "code"]


def runner() -> ModuleType:
    spec = importlib.util.spec_from_file_location("notebook_runner", RUNNER)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_notebook_is_valid_nbformat_4_with_its_outputs_cleared() -> None:
    nb = read()
    assert nb.nbformat == 4
    nbformat.validate(nb)
    assert nb.metadata.kernelspec.name == "python3"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, cell.source[:60]
    first = nb.cells[0]
    assert first.cell_type == "markdown" and first.source.startswith("# ")
    assert "canflock" in first.source


def test_a_cell_writes_the_controller_plugin_module() -> None:
    written = [s for s in code_cells(read()) if s.startswith("%%writefile ")]
    assert len(written) == 1
    first, _, module = written[0].partition("\n")
    path = Path(first.split(maxsplit=1)[1])
    assert path.suffix == ".py"
    tree = ast.parse(module)  # a module of its own, parsed (not imported: no numba here)
    steps = [
        f
        for f in tree.body
        if isinstance(f, ast.FunctionDef)
        and tuple(a.arg for a in f.args.args) == tuple(STEP.strip("()").split(", "))
    ]
    assert len(steps) == 1  # the step: a module-level function with the seven parameters
    dataclasses = [
        c
        for c in tree.body
        if isinstance(c, ast.ClassDef)
        and any("dataclass" in ast.unparse(d) for d in c.decorator_list)
    ]
    assert len(dataclasses) == 1
    assigned = {
        t.id: ast.unparse(n.value)
        for n in tree.body
        if isinstance(n, ast.Assign)
        for t in n.targets
        if isinstance(t, ast.Name)
    }
    assert assigned["PLUGIN"].startswith("ControllerPlugin(")
    assert f"step={steps[0].name}" in assigned["PLUGIN"]
    assert f"params={dataclasses[0].name}" in assigned["PLUGIN"]
    code = "\n".join(code_cells(read()))
    assert f'"controller.kind={path.stem}:PLUGIN"' in code  # the scenario names the module
    assert "sys.path.insert(0, str(PLUGINS))" in code  # importable here and in the nodes


def test_the_code_simulates_runs_the_rig_for_5_s_and_plots() -> None:
    code = "\n".join(code_cells(read()))
    assert re.search(r'api\.load\("set-a", \[KIND\]\)', code)
    assert "api.simulate(loaded)" in code and ".summary()" in code
    assert re.search(r"api\.run_rig\(on_rig, [^,]+, 5\.0, zenoh=False\)", code)
    assert "assert result.exit_code == 0" in code
    assert "api.read_run(result.run)" in code
    assert code.count("plt.subplots(") >= 2 and code.count("plt.show()") >= 2
    assert sorted(re.findall(r'f"J \((lockstep|rig)\) = \{', code)) == ["lockstep", "rig"]


def test_the_runner_has_a_help_and_an_out_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        runner().main(["--help"])
    assert exit_.value.code == 0
    usage = capsys.readouterr().out
    assert "--out" in usage and "--timeout" in usage and "NOTEBOOK" in usage


def test_the_runner_refuses_a_notebook_that_is_not_there(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        runner().main(["--out", str(tmp_path), str(tmp_path / "none.ipynb")])
    assert exit_.value.code == 2 and "no such notebook" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.notebook
def test_the_notebook_runs_and_prints_a_finite_j_and_exit_code_0(
    tmp_path: Path,
) -> None:
    proc = subprocess.run(
        [sys.executable, str(RUNNER), "--out", str(tmp_path), str(NOTEBOOK)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    executed = read(tmp_path / NOTEBOOK.name)
    outputs = [o for c in executed.cells if c.cell_type == "code" for o in c.outputs]
    assert [o for o in outputs if o.output_type == "error"] == []
    text = "".join(o.text for o in outputs if o.output_type == "stream" and o.name == "stdout")
    J = dict(J_LINE.findall(text))
    assert set(J) == {"lockstep", "rig"}, text
    assert all(math.isfinite(float(v)) and float(v) > 0 for v in J.values()), J
    assert EXIT_LINE.findall(text) == ["0"], text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # the two figures, inline
    assert (
        tmp_path / NOTEBOOK.stem / "runs" / "own-controller" / "plugins" / "my_law.py"
    ).is_file()
