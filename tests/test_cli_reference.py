"""docs/reference/cli.md is what the parsers print: regenerate it with
``python -m canflock.cli.reference > docs/reference/cli.md``."""

from __future__ import annotations

from pathlib import Path

from canflock.cli import reference
from canflock.cli.main import COMMANDS

PAGE = Path(__file__).resolve().parents[1] / "docs" / "reference" / "cli.md"


def test_the_cli_reference_in_docs_is_the_parsers_help() -> None:
    text = reference.markdown()
    assert PAGE.read_text() == text, (
        "docs/reference/cli.md is out of date: "
        "python -m canflock.cli.reference > docs/reference/cli.md"
    )


def test_every_subcommand_and_nested_one_has_a_section() -> None:
    text = reference.markdown()
    for name in COMMANDS:
        assert f"## `canflock {name}`\n" in text, name
    assert "## `canflock bus serve`\n" in text and "## `canflock scenario check`\n" in text
    assert "(unavailable:" not in text  # no subcommand failed to import
