"""The table of recording sources, read from the readers' own declarations.

Each reader module declares its kind as ``KIND``, a :class:`SourceKind` (spec form,
parameters and their types, how to open it, licence, citation, the card's words). The
spec parser (:mod:`pipelines.sources.spec`), ``d3nav sources`` and the dataset card read
every kind from here, so adding a source is its reader module (with its ``KIND``), its
test, and its entry in :data:`READERS`.
"""

from __future__ import annotations

from pipelines.contracts.errors import SpecError
from pipelines.sources import bdd, cityscapes, kitti, video
from pipelines.sources.base import SourceKind
from pipelines.sources.synthetic import recording as synthetic

# The reader modules, in the order ``d3nav sources`` and the spec errors list them.
READERS = (bdd, video, kitti, cityscapes, synthetic)


def _table(readers: tuple) -> dict[str, SourceKind]:
    kinds: dict[str, SourceKind] = {}
    for module in readers:
        kind = module.KIND
        if kind.name in kinds:
            raise ValueError(f"source kind '{kind.name}' declared twice (in {module.__name__})")
        kinds[kind.name] = kind
    return kinds


KINDS: dict[str, SourceKind] = _table(READERS)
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
