"""Dataset card templates rendered from a build's manifest.

``default.md`` is a :class:`string.Template` (standard library, no jinja2): ``${name}``
fields are filled by :func:`pipelines.dataset.card_render.render_card` with text generated from the
build (``meta/info.json``, ``meta/recordings.parquet``, the manifest); a literal
dollar sign is written ``$$``. Every field must be filled (``Template.substitute``
raises on a missing one) and :func:`pipelines.dataset.card_check.check_card` rejects a rendered card
with an empty section or placeholder text.
"""

from __future__ import annotations

import string
from importlib import resources

TEMPLATES = ("default",)


def template(name: str = "default") -> string.Template:
    """The card template ``dataset_cards/<name>.md`` as a :class:`string.Template`."""
    if name not in TEMPLATES:
        raise ValueError(f"unknown dataset card template {name!r}; known: {list(TEMPLATES)}")
    return string.Template(resources.files(__name__).joinpath(f"{name}.md").read_text(encoding="utf-8"))


def fields(name: str = "default") -> list[str]:
    """The ``${field}`` names of a template, in order of first appearance."""
    out: list[str] = []
    for m in template(name).pattern.finditer(template(name).template):
        f = m.group("braced") or m.group("named")
        if f and f not in out:
            out.append(f)
    return out
