"""File-system helpers shared by the cache, the dataset export and publishing."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path


def fsync_tree(root: Path) -> None:
    """fsync every file under ``root`` (so a rename that follows publishes complete files)."""
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            fd = os.open(os.path.join(dirpath, f), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def replace_dir(tmp: Path, dest: Path, nonce: str) -> None:
    """Move the complete folder ``tmp`` to ``dest``, replacing what is there.

    The old ``dest`` is renamed aside first and restored if the final rename fails, so
    ``dest`` is always either the old content or the new one, never a mix.
    """
    if not (dest.exists() or dest.is_symlink()):
        os.rename(tmp, dest)
        return
    aside = dest.with_name(f".old-{dest.name}-{nonce}")
    os.rename(dest, aside)
    try:
        os.rename(tmp, dest)
    except OSError:
        os.rename(aside, dest)
        raise
    if aside.is_dir() and not aside.is_symlink():
        shutil.rmtree(aside, ignore_errors=True)
    else:
        aside.unlink(missing_ok=True)


def sha256_file(path: str | Path, block: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in ``block``-byte pieces (checkpoints, shards, uploads)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(block), b""):
            h.update(chunk)
    return h.hexdigest()
