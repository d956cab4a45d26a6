"""The reproduction's findings and report: templates filled from data, on a short reproduction
(every run of the plan, 2 s each) and on made-up data; the package's modules import no cycle."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import pytest
from matplotlib.figure import Figure

from canflock.studies import figures
from canflock.studies.report import render
from canflock.studies.reproduce import design
from canflock.studies.reproduce import figures as rf
from canflock.studies.reproduce import findings as fd
from canflock.studies.reproduce import report as rr
from canflock.studies.reproduce import runs as rp

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_reproduce_report")

PACKAGE = Path(rp.__file__).parent
SECTIONS = (
    "# canflock reproduction of the paper's simulation section",
    "## Experiment 2: J (paper: J1 = 0.009 for APF+SMC, J2 = 0.075 for APF)",
    "## Experiment 2: convergence (s) and chattering",
    "## Experiment 1: fixed parameters",
    "## Baselines (set A rig, 10 s, sync reading stop)",
    "## Robustness check (APF+SMC, sgn)",
    "## Findings: what does not hold as printed",
    "## Figures",
)
RERUN = "## The same run in the rig's rerun view"


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> rp.Reproduction:
    """Every run of the plan, shortened to 2 s and simulated (no files)."""
    runs = [dataclasses.replace(r, scenario=r.scenario.replace(duration_s=2.0)) for r in rp.plan()]
    rp.run_all(runs)
    return rp.Reproduction(runs, tmp_path_factory.mktemp("short"))


def test_every_finding_has_a_template_and_renders_one_paragraph(short: rp.Reproduction) -> None:
    assert list(fd.templates()) == list(fd.FINDINGS)
    found = fd.findings(short)
    assert [f.title for f in found] == [t["title"] for t in fd.templates().values()]
    for f in found:
        assert f.text and "\n" not in f.text and "{" not in f.text and "}" not in f.text
        assert "  " not in f.text  # the TOML line continuations leave one space
        assert f.as_dict() == {"title": f.title, "text": f.text, "numbers": f.numbers}


def test_a_finding_is_filled_from_its_numbers_with_the_reports_formats() -> None:
    numbers = {"distance": 0.0104, "set": "A", "reading": "b1", "sync_reading": "stop"}
    f = fd.fill("closest", {**numbers, "J1": 0.00891, "J2": 0.07458}, {})
    assert f.text == (
        "Closest to (J1, J2) = (0.009, 0.075): set A, variation reading b1, sync reading stop: "
        "J1 = 0.0089, J2 = 0.0746 (largest log ratio 0.010). The results table has every "
        "combination."
    )
    numbers = {"max_error_apf_set_a_rad": {"b1/paper": 0.4171}, "d": 0.45}
    text = fd.fill("dead_zone", numbers, {"kept": {"b1/paper": 0.4171}, "lost": {}}).text
    assert "(d = 0.45) the largest APF error is 0.417 rad where the loop holds (b1/paper)" in text
    assert "the error drifts to 0.00 rad (none)." in text
    settle = {k: math.inf for k in ("apf_t005_s", "apf_t001_s", "exp1_t005_s", "exp1_t001_s")}
    text = fd.fill("apf_settling", {"zeta": [0.1, 0.085], "smc_t001_s": 0.2061, **settle}, {}).text
    assert "zeta = 0.085-0.100 for set A" in text and "0.05 rad after never s" in text
    assert text.endswith("APF+SMC: 0.01 rad after 0.206 s.")


def test_the_formats_say_never_and_inf() -> None:
    assert [fd.sig(x) for x in (None, math.inf, math.nan, 0.12345, 2.0)] == [
        "never",
        "never",
        "never",
        "0.123",
        "2",
    ]
    assert fd.sig(3.37259, 4) == "3.373"
    assert [fd.cost(x) for x in (math.inf, 0.00891, 9.99994, 127.3)] == [
        "inf",
        "0.0089",
        "9.9999",
        "127",
    ]


def test_every_table_of_the_report_has_a_row_per_run_and_a_cell_per_column(
    short: rp.Reproduction,
) -> None:
    data = rr.report_data(short, fd.findings(short))
    sizes = {"exp2_J": 12, "exp2_convergence": 36, "exp1": 12, "baselines": 25, "robustness": 12}
    assert {name: len(data[name]) for name in sizes} == sizes
    text = rr.report(short, data["findings"])
    assert text == render(rr.PACKAGE, rr.TEMPLATE, **data)
    headings = [line for line in text.splitlines() if line.startswith(("# ", "## "))]
    assert headings == list(SECTIONS)
    tables = [b for b in text.split("\n\n") if b.startswith("|")]
    assert len(tables) == len(sizes)
    for table in tables:
        lines = table.splitlines()
        assert {line.count("|") for line in lines} == {lines[0].count("|")}
    assert data["featured"] == [] and data["recording"] is None  # no figures, no recording
    assert RERUN not in text and text.endswith("A selection:\n\n")


def test_draw_all_draws_every_figure_of_every_set_and_reading(
    short: rp.Reproduction, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every figure built from its runs, at its path; not rendered (half a second each, 89 of
    them): test_reproduce_figures.py renders and sizes each kind, CI runs `./dev reproduce`."""
    built: dict[Path, int] = {}

    def keep(fig: Figure, path: Path) -> Path:
        assert fig.axes and all(ax.has_data() for ax in fig.axes), path
        built[path.relative_to(short.out)] = len(fig.axes)
        return path

    monkeypatch.setattr(figures, "save", keep)
    files = rf.draw_all(short)
    expected = {
        *(
            Path("figures", "exp1", f"{s}-{form}", spec.file)
            for s in design.SETS
            for form in design.B_FORMS
            for spec in rf.EXP1
        ),
        *(
            Path("figures", "exp2", f"{s}-{reading}", spec.file)
            for s in design.SETS
            for reading in design.EXP2_READINGS
            for spec in rf.EXP2
        ),
        *(Path("figures", "extra", file) for file, _ in rf.EXTRAS),
    }
    assert len(files) == len(built) == len(expected) == 89 and set(built) == expected
    assert {Path(rel) for rel, _ in rr.FEATURED} <= expected  # the report's selection


def made_up(recording: dict[str, object] | None) -> str:
    """report.md.j2 filled with one made-up row per table."""
    finding = fd.Finding("A title", "A text.", {})
    return render(
        rr.PACKAGE,
        rr.TEMPLATE,
        paper=design.PAPER,
        j_columns=["J1 / J2 (stop)"],
        exp2_J=[["A", "b1", "paper", "10 s", "0.0089 / 0.0746"]],
        closest={"set": "A", "reading": "b1", "sync_reading": "stop", "J1": 0.0089, "J2": 0.07},
        exp2_convergence=[["c"] * 8],
        exp1=[["c"] * 8],
        baselines=[["c"] * 7],
        robustness=[["c"] * 9],
        findings=[finding, finding],
        featured=[{"path": "figures/x.png", "caption": "X"}],
        recording=recording,
    )


def test_the_report_template_renders_every_section_from_made_up_data() -> None:
    text = made_up(
        {"rrd": "r.rrd", "png": None, "problem": "no adapter", "hz": 100.0, "drawn": None}
    )
    for heading in (*SECTIONS, RERUN):
        assert f"\n{heading}\n\n" in f"\n{text}"
    assert "| set | reading | b form | horizon | J1 / J2 (stop) |\n|---|---|---|---|---|\n" in text
    assert "(J1 = 0.0089, J2 = 0.0700)." in text
    assert text.count("### A title\n\nA text.\n\n") == 2
    assert "**X** (`figures/x.png`)\n\n![X](figures/x.png)\n\n" in text
    assert "(`canflock snapshot` failed: no adapter); open the recording with `rerun r.rrd`" in text
    assert text.endswith("`rerun r.rrd`.\n\n") and "\n\n\n" not in text
    shot = made_up(
        {"rrd": "r.rrd", "png": "figures/r.png", "problem": None, "hz": 100.0, "drawn": None}
    )
    assert "at 100 Hz;" in shot and shot.endswith("rerun view](figures/r.png)\n\n")
    assert RERUN not in made_up(None)


def _imports(path: Path) -> set[str]:
    """The modules of canflock.studies.reproduce that ``path`` imports, anywhere in it."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "canflock.studies.reproduce":
                names.update(a.name for a in node.names)
            elif node.module.startswith("canflock.studies.reproduce."):
                names.add(node.module.rsplit(".", 1)[1])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("canflock.studies.reproduce."):
                    names.add(alias.name.rsplit(".", 1)[1])
    return names


def test_the_modules_of_the_reproduction_import_no_cycle_and_only_runs_imports_them_all() -> None:
    graph = {p.stem: _imports(p) for p in PACKAGE.glob("*.py")}
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, f"import cycle: {' -> '.join((*path, module))}"
        if module not in done:
            for name in graph.get(module, set()):
                visit(name, (*path, module))
            done.add(module)

    for module in graph:
        visit(module, ())
    assert not any("runs" in names for names in graph.values())
    assert graph["design"] == set()
    figures = (PACKAGE.parent / "figures.py").read_text()
    assert "canflock.studies.reproduce" not in figures  # the shared plotting helpers
