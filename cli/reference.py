"""The CLI reference, generated from the argparse parsers themselves: every subcommand's
``--help`` (nested ones too, e.g. ``canflock bus serve``) as one Markdown page, so that the
documentation cannot drift from the code.

    python -m canflock.cli.reference > docs/reference/cli.md

``tests/test_cli_reference.py`` fails when the page in docs/ is not what this writes.
"""

from __future__ import annotations

import argparse
import os
import sys

WIDTH = 100  # the help's line width, fixed: the page must not depend on the terminal


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    """(name, parser) of the subcommands of ``parser``, in the order they were added."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return list(action.choices.items())
    return []


def _walk(prog: str, parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    out = [(prog, parser)]
    for name, sub in _subcommands(parser):
        out += _walk(f"{prog} {name}", sub)
    return out


def markdown() -> str:
    """The whole reference page."""
    from canflock.cli.main import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH + 2)  # argparse leaves two columns free
    try:
        pages = _walk("canflock", build_parser())
        blocks = [f"## `{prog}`\n\n```text\n{p.format_help().rstrip()}\n```\n" for prog, p in pages]
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    head = (
        "# Command-line reference\n\n"
        "Generated from the parsers by `python -m canflock.cli.reference`: every subcommand's "
        "`--help`.\nExit codes everywhere: 0 success, 1 the job ran and failed, 2 wrong usage "
        "or configuration (nothing ran).\n\n"
    )
    return head + "\n".join(blocks)


def main() -> int:
    sys.stdout.write(markdown())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
