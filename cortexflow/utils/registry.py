"""Registries: the one list of the named options of a concept (flows, constraints, methods, backends, units).

The pipeline schema, the command line's choices and the documentation's tables are
all derived from a registry (``tests/test_docs_registries.py`` checks the tables), so
an option is added in one place.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .check import check_option

__all__ = ["Registry", "Entry"]


@dataclass(frozen=True)
class Entry:
    """One named option: what it makes (a class, a factory or a value) and one line of help."""

    name: str
    target: Any
    summary: str


class Registry:
    """An ordered, read-only set of named options of one concept.

    Parameters
    ----------
    concept : str
        What the options are, for messages ("flow", "backend", ...).
    entries : iterable of (name, target, summary)
    """

    def __init__(self, concept: str, entries):
        self.concept = concept
        self._entries = {}
        for name, target, summary in entries:
            if name in self._entries:
                raise ValueError(f"Registry({concept!r}): {name!r} registered twice")
            self._entries[name] = Entry(name, target, summary)

    @property
    def names(self) -> tuple:
        return tuple(self._entries)

    def __contains__(self, name) -> bool:
        return name in self._entries

    def __iter__(self):
        """The names, in order (a registry reads like the tuple of its names)."""
        return iter(self._entries)

    def entries(self):
        """The :class:`Entry` objects, in order."""
        return list(self._entries.values())

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, name, where: str = "") -> Entry:
        """The entry called ``name``; ``ValueError`` listing the known names otherwise."""
        check_option(self.concept, name, self.names, where)
        return self._entries[name]

    def help(self) -> str:
        """One line for the command line's ``--help``: ``name (summary), ...``."""
        return "; ".join(f"{e.name}: {e.summary}" for e in self.entries())

    def markdown(self) -> str:
        """The documentation's table of the options (checked against docs/ by the tests)."""
        rows = [f"| {self.concept} | what it is |", "|---|---|"]
        rows += [f"| `{e.name}` | {e.summary} |" for e in self.entries()]
        return "\n".join(rows)
