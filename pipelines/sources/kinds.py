"""The table of recording sources, read from the readers' own declarations.

Each reader module declares its kind as ``KIND``, a :class:`SourceKind` (spec form,
parameters and their types, how to open it, licence, citation, the card's words). The
spec parser (:mod:`pipelines.sources.spec`), ``d3nav sources`` and the dataset card read
every kind from here. The readers are found by walking this package, so adding a source
is one module (with its ``KIND``) plus its test.
"""

from __future__ import annotations

import importlib
import pkgutil

import pipelines.sources as _package
from pipelines.contracts.errors import SpecError
from pipelines.sources.base import SourceKind

# Modules of the package that are not readers and import this one (never walked).
_NOT_READERS = ("pipelines.sources.kinds", "pipelines.sources.spec")


def _find_readers() -> list:
    """Every module of ``pipelines.sources`` that declares a ``KIND``, in declared order."""
    found = []
    for info in pkgutil.walk_packages(_package.__path__, _package.__name__ + "."):
        if info.name in _NOT_READERS:
            continue
        module = importlib.import_module(info.name)
        if isinstance(getattr(module, "KIND", None), SourceKind):
            found.append(module)
    return sorted(found, key=lambda m: (m.KIND.order, m.KIND.name))


def _table(readers: list) -> dict[str, SourceKind]:
    kinds: dict[str, SourceKind] = {}
    for module in readers:
        kind = module.KIND
        if kind.name in kinds:
            raise ValueError(f"source kind '{kind.name}' declared twice (in {module.__name__})")
        kinds[kind.name] = kind
    return kinds


# The reader modules, in the order ``d3nav sources`` and the spec errors list them.
READERS = tuple(_find_readers())
KINDS: dict[str, SourceKind] = _table(list(READERS))
# kind -> one-line description, for the CLI's help.
SOURCES: dict[str, str] = {name: kind.help for name, kind in KINDS.items()}


def source_kinds() -> dict[str, SourceKind]:
    """Every source kind by name, in :data:`READERS` order."""
    return dict(KINDS)


def source_kind(name: str) -> SourceKind:
    """The declaration of source kind ``name``; :class:`SpecError` for an unknown kind."""
    kind = KINDS.get(name)
    if kind is None:
        raise SpecError(
            f"unknown recording kind '{name}'; known kinds: {', '.join(sorted(KINDS))}"
        )
    return kind
