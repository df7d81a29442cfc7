"""A registry: named entries of one kind, looked up by the name a config or a user gives.

The model families (`structrl.models.registry`) and the exploration methods
(`structrl.exploration`) are registries. Each is filled with its built-in entries where it is
defined; an extension adds its own with `register` when its module is imported. A lookup of a
name that is not there is a one-line ValueError naming the known entries (and the closest one).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Mapping
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Entries of one `kind` (a phrase for messages, e.g. "model family") by name."""

    def __init__(self, kind: str, entries: Mapping[str, T]) -> None:
        self.kind = kind
        self._entries: dict[str, T] = dict(entries)

    def __getitem__(self, name: str) -> T:
        try:
            return self._entries[name]
        except KeyError:
            close = difflib.get_close_matches(str(name), self._entries, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown {self.kind} {name!r}{hint}; known: {', '.join(self.names())}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def items(self) -> list[tuple[str, T]]:
        return list(self._entries.items())

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def register(self, name: str, entry: T) -> T:
        """Add `entry` under `name` (a name is registered once); returns the entry."""
        if not name or not isinstance(name, str):
            raise ValueError(f"a {self.kind} needs a non-empty name, got {name!r}")
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        self._entries[name] = entry
        return entry

    def unregister(self, name: str) -> T:
        """Remove and return the entry `name` (e.g. one a test registered for itself)."""
        entry = self[name]
        del self._entries[name]
        return entry
