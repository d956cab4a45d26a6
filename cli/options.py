"""What every parser of the ``canflock`` command shares: ``-v``/``-q`` on each of them, "did
you mean" for a misspelt choice, and the old spellings of options kept as hidden aliases.

One meaning has one spelling across the subcommands (``tests/test_cli_options.py`` walks every
parser to hold it); an option renamed to that spelling keeps working under its old name, with
a one-line deprecation note on stderr (``deprecated_alias``).
"""

from __future__ import annotations

import argparse
import difflib
import sys
from collections.abc import Sequence
from typing import Any

#: the old spelling -> the one it was renamed to (0.2.0)
DEPRECATED = {"--zenoh": "--connect", "--motors": "--followers", "--scenario": "SCENARIO"}


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` with ``-v``/``-q`` (its subcommands' parsers too: they are made
    of this class) and "did you mean" in an invalid choice's error."""

    def __init__(self, *args: Any, verbosity_dest: str = "verbosity", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        add_verbosity_args(self, dest=verbosity_dest)

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        choices = action.choices
        if choices is None or value in choices:
            return
        names = [str(c) for c in choices]
        text = f"invalid choice: {value!r} (choose from {', '.join(map(repr, names))})"
        close = difflib.get_close_matches(str(value), names, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise argparse.ArgumentError(action, text + hint)


class _Verbosity(argparse.Action):
    """``-v`` adds one to the verbosity, ``-q`` takes one off (both repeatable)."""

    def __init__(self, option_strings: Sequence[str], dest: str, step: int = 1, **kw: Any):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)
        self.step = step

    def __call__(self, parser: Any, ns: argparse.Namespace, values: Any, opt: Any = None) -> None:
        setattr(ns, self.dest, getattr(ns, self.dest, 0) + self.step)


def add_verbosity_args(p: argparse.ArgumentParser, dest: str) -> None:
    """``-v``/``--verbose`` and ``-q``/``--quiet``, repeatable, counted into ``dest``."""
    p.add_argument(
        "-v", "--verbose", action=_Verbosity, dest=dest, step=1,
        help="more diagnostics on stderr (repeatable: -vv also from python-can and zenoh)",
    )  # fmt: skip
    p.add_argument(
        "-q", "--quiet", action=_Verbosity, dest=dest, step=-1,
        help="fewer diagnostics: warnings only (-qq: errors only)",
    )  # fmt: skip


def verbosity(args: argparse.Namespace) -> int:
    """The sum of the ``-v`` (+1) and ``-q`` (-1) given before and after the subcommand (a
    subcommand's parser starts a namespace of its own, so the two are kept apart)."""
    return int(getattr(args, "verbosity_main", 0)) + int(getattr(args, "verbosity", 0))


class _Deprecated(argparse.Action):
    """An old spelling: warns on stderr, then does what the new one does."""

    def __init__(self, option_strings: Sequence[str], dest: str, new: argparse.Action, **kw: Any):
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, **kw)
        self.new = new

    def __call__(self, parser: Any, ns: argparse.Namespace, values: Any, opt: Any = None) -> None:
        name = "/".join(self.new.option_strings) or self.new.metavar or self.new.dest.upper()
        print(f"canflock: {opt} is deprecated, use {name}", file=sys.stderr)
        if isinstance(self.new, argparse._AppendAction):
            setattr(ns, self.dest, [*(getattr(ns, self.dest, None) or []), values])
        else:
            setattr(ns, self.dest, values)


def deprecated_alias(p: argparse.ArgumentParser, old: str, dest: str) -> None:
    """``old`` as a hidden alias of the argument whose destination is ``dest``."""
    new = next(a for a in p._actions if a.dest == dest and not isinstance(a, _Deprecated))
    nargs = new.nargs if new.option_strings else None  # a positional SCENARIO: one value
    alias = p.add_argument(old, action=_Deprecated, dest=dest, new=new, nargs=nargs,
                           metavar=new.metavar)  # fmt: skip
    alias.type = new.type  # e.g. int: converted as the new spelling's values are


class KeepGiven(argparse._StoreAction):
    """An optional positional (nargs="?") that does not overwrite a value its deprecated
    option spelling gave (argparse sets an absent positional to its default at the end)."""

    def __call__(self, parser: Any, ns: argparse.Namespace, values: Any, opt: Any = None) -> None:
        if values is self.default and getattr(ns, self.dest, None) is not None:
            return
        setattr(ns, self.dest, values)
