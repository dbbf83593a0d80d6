"""A licence as a dataset card's front matter writes it (Hugging Face licence ids).

Sources declare the licence of the data they read; the card combines them."""

from __future__ import annotations

import re
from dataclasses import dataclass

from pipelines.contracts.errors import DatasetError

LICENCE_ID_RE = re.compile(r"^[a-z0-9][a-z0-9.+\-]*$")


@dataclass(frozen=True)
class Licence:
    """A licence as the card's front matter writes it (Hugging Face ids)."""

    id: str  # `license`: a Hugging Face licence id ("cc-by-4.0"), "other" or "unknown"
    name: str | None = None  # `license_name` (with "other")
    link: str | None = None  # `license_link`
    text: str = ""  # one sentence for the Licence section

    @classmethod
    def coerce(cls, value, source: str) -> Licence:
        """From a licence id string, a mapping (license, license_name, license_link, text) or a Licence."""
        if isinstance(value, Licence):
            lic = value
        elif isinstance(value, str):
            lic = cls(value.strip().lower(), text=f"declared by the dataset's builder for its `{source}` recordings")
        elif isinstance(value, dict):
            unknown = set(value) - {"license", "license_name", "license_link", "text"}
            if unknown or "license" not in value:
                raise DatasetError(f"licence of source '{source}': expected a licence id or a mapping with keys "
                                   f"license, license_name, license_link, text; got {value!r}")
            lic = cls(str(value["license"]).strip().lower(), value.get("license_name"), value.get("license_link"),
                      value.get("text") or f"declared by the dataset's builder for its `{source}` recordings")
        else:
            raise DatasetError(f"licence of source '{source}': expected a licence id string, got {value!r}")
        if not LICENCE_ID_RE.match(lic.id):
            raise DatasetError(f"licence of source '{source}': {lic.id!r} is not a Hugging Face licence id "
                               "(lower case, e.g. cc-by-4.0, cc-by-nc-sa-3.0, mit, other)")
        if lic.id == "other" and not lic.name:
            raise DatasetError(f"licence of source '{source}': 'other' needs a license_name (and a license_link)")
        return lic
