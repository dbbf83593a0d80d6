"""The licences, citations and words of the recording sources (each reader declares its
own, :class:`pipelines.sources.base.SourceKind`), and the dataset's licence combined from
them (a dataset carries the licence of its sources).

synthetic → CC-BY-4.0, kitti → CC-BY-NC-SA-3.0, cityscapes → ``other`` (the Cityscapes
terms); ``bdd`` and ``video`` recordings are the user's, whose licence is declared with
``licences={"bdd": "cc-by-nc-4.0"}`` (a Hugging Face licence id, or a mapping
``{"license": "other", "license_name": ..., "license_link": ...}``); undeclared, the card
says ``unknown`` and :func:`pipelines.dataset.card_check.check_card` with
``for_publish=True`` refuses it. Recordings of several licences give ``license: other``
naming each.
"""

from __future__ import annotations

from pipelines.contracts.licence import Licence


def _kind(source: str):
    """The declaration of a source kind (None for a kind this version does not know, e.g.
    from an older build record). Each reader declares its licence, citation and words."""
    from pipelines.sources.kinds import KINDS

    return KINDS.get(source)


def source_licence(source: str) -> Licence | None:
    """The licence a source's data carry; None for the user's own recordings (declared per build)."""
    kind = _kind(source)
    return None if kind is None else kind.licence


def source_citation(source: str) -> str | None:
    """The reference the card gives for a source's recordings, if any."""
    kind = _kind(source)
    return None if kind is None else kind.citation


def source_words(source: str, default: str) -> str:
    """The card's words for a source's recordings (``default`` for an unknown kind)."""
    kind = _kind(source)
    return default if kind is None else kind.words


def licences_for(sources: list[str], declared: dict | None = None) -> tuple[Licence, dict[str, Licence]]:
    """(the dataset's licence, {source: licence}) for the source kinds of its recordings."""
    declared = dict(declared or {})
    per: dict[str, Licence] = {}
    for s in sorted(set(sources)):
        if s in declared:
            per[s] = Licence.coerce(declared[s], s)
        elif (lic := source_licence(s)) is not None:
            per[s] = lic
        else:
            per[s] = Licence("unknown", text=f"the `{s}` recordings are the builder's own and their licence was "
                                             f"not declared (declare it: licences={{'{s}': ID}}, "
                                             f"d3nav publish --license {s}=ID)")
    kinds = {(lic.id, lic.name) for lic in per.values()}
    if len(kinds) == 1:
        return next(iter(per.values())), per
    if any(lic.id == "unknown" for lic in per.values()):
        return Licence("unknown", text="some sources have no declared licence"), per
    return Licence("other", name="mixed-source-licences",
                   text="the recordings come from sources with different licences; each recording keeps "
                        "its source's licence and the most restrictive one governs the dataset as a whole"), per

