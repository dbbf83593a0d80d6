"""Containment: a recording spec cannot reach outside the folder it names.

Path parameters (``calib``, ``csv``) given as *relative* paths are resolved against the
recording folder (for a file kind such as ``video``: the file's folder) and must stay
inside it after following symlinks, else :class:`SpecError` naming the parameter
(:func:`param_path`). An *absolute* parameter path is the user's explicit choice and is
used as given. Readers apply the same rule to the files they discover by listing a
folder (:func:`resolve_inside`, :func:`list_inside`): a file inside the recording folder
that is a symlink to somewhere outside it is refused with a :class:`SourceError`.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from pipelines.contracts.errors import SourceError, SpecError
from pipelines.sources.base import SpecView

log = logging.getLogger(__name__)


def _is_inside(real: Path, root_real: Path) -> bool:
    return real == root_real or root_real in real.parents


def resolve_inside(path: Path | str, root: Path | str, what: str = "file") -> Path:
    """Resolve ``path`` (symlinks followed) and check it lies inside ``root``.

    Returns the resolved path. Raises :class:`SourceError` naming the file when it
    escapes ``root`` (e.g. a symlink inside the recording folder pointing outside it).
    """
    path, root = Path(path), Path(root)
    real, root_real = path.resolve(), root.resolve()
    if not _is_inside(real, root_real):
        raise SourceError(
            path,
            f"{what} resolves to {real}, outside the recording folder "
            f"{root_real}; copy it into the folder instead of linking to it",
        )
    return real


def list_inside(
    folder: Path, root: Path, suffixes: tuple[str, ...], what: str = "file"
) -> list[Path]:
    """Files in ``folder`` whose name ends with one of ``suffixes``, sorted by name.

    ``folder`` itself and every symlinked entry must resolve inside ``root``
    (:func:`resolve_inside`); entries that are not files are skipped.
    """
    resolve_inside(folder, root, what=f"folder of {what}s")
    out: list[Path] = []
    with os.scandir(folder) as it:
        for e in it:
            if not e.name.endswith(suffixes):
                continue
            if e.is_symlink():
                resolve_inside(e.path, root, what=what)
            if e.is_file():
                out.append(Path(e.path))
    out.sort(key=lambda p: p.name)
    return out


def param_path(spec: SpecView, key: str, folder: Path) -> Path | None:
    """Parameter ``key`` as a path: relative ones resolved in ``folder`` and kept inside it."""
    value = spec.get(key)
    if value is None:
        return None
    p = Path(value).expanduser()
    if p.is_absolute():
        log.info(
            "spec %s: parameter %s=%s is an absolute path, used as given", spec.kind, key, value
        )
        return p
    real, root_real = (folder / p).resolve(), folder.resolve()
    if not _is_inside(real, root_real):
        raise SpecError(
            f"parameter '{key}={value}' of spec {spec.to_text()!r} resolves to {real}, outside the "
            f"recording folder {root_real}; a relative path must stay inside that folder "
            "(give an absolute path to use a file elsewhere)"
        )
    return real
