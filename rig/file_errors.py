"""Errors of a file the user wrote (a scenario, a sweep), all of them at once.

``FileError`` is one error, ``source: where: reason``, or several, one such line each
(``errors``; ``source``, ``where`` and ``reason`` are the first one's). ``Collected(kind)``
gathers the errors of one file item by item (``with collected.check(): ...``) and raises them
together (``raise_any``), as one ``kind``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from typing import Generic, Self, TypeVar


class FileError(ValueError):
    """One error of a file, or several (see the module docstring)."""

    def __init__(self, source: str, where: str, reason: str, errors: Iterable[Self] = ()) -> None:
        self.source = source
        self.where = where
        self.reason = reason
        self.errors: tuple[Self, ...] = tuple(errors) or (self,)
        super().__init__("\n".join(e.line for e in self.errors) if errors else self.line)

    @property
    def line(self) -> str:
        where, reason = self.where, self.reason
        return f"{self.source}: {where}: {reason}" if where else f"{self.source}: {reason}"

    @classmethod
    def of(cls, errors: Iterable[Self]) -> Self:
        """One error for them all (the only one, when there is one)."""
        flat = [e for many in errors for e in many.errors]
        if len(flat) == 1:
            return flat[0]
        return cls(flat[0].source, flat[0].where, flat[0].reason, flat)


E = TypeVar("E", bound=FileError)


class Collected(Generic[E]):
    """The errors of one file, collected (``check``) and raised together (``raise_any``)."""

    def __init__(self, kind: type[E]) -> None:
        self.kind = kind
        self.found: list[E] = []

    @contextlib.contextmanager
    def check(self) -> Iterator[None]:
        try:
            yield
        except FileError as exc:
            if not isinstance(exc, self.kind):
                raise
            self.found.extend(exc.errors)

    def raise_any(self) -> None:
        if self.found:
            raise self.kind.of(self.found)
