"""Placing a built dataset at ``build.output``: an atomic copy that never replaces another
dataset (or anything that is not a d3nav dataset) unless asked to."""

from __future__ import annotations

import json
import logging
import shutil
import uuid
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.fsutil import fsync_tree, replace_dir
from pipelines.dataset.layout import DATASET_FOLDER, INFO_FILE

log = logging.getLogger(__name__)


def _dataset_root(folder: Path) -> Path | None:
    folder = Path(folder)
    if (folder / INFO_FILE).is_file():
        return folder
    if (folder / DATASET_FOLDER / INFO_FILE).is_file():
        return folder / DATASET_FOLDER
    return None


def dataset_id(root: Path) -> str | None:
    try:
        return json.loads((root / INFO_FILE).read_text()).get("dataset_id")
    except (OSError, json.JSONDecodeError):
        return None


def export_dataset(stage_output_dir: str | Path, dest: str | Path, overwrite: bool = False) -> Path:
    """Copy a built dataset folder to ``dest`` atomically; returns ``dest``.

    ``stage_output_dir``: the shards stage's ``dataset/`` output (or the folder above it).
    The copy goes to a temporary sibling of ``dest`` (``.tmp-<name>-<nonce>``), is
    fsynced, and is renamed into place, so ``dest`` is either the old content or the
    complete new dataset, never a half-copied one. An existing ``dest`` that is empty
    or holds the same dataset (same ``dataset_id``) is replaced; one holding another
    dataset or other files raises :class:`DatasetError` unless ``overwrite=True``.
    """
    src = _dataset_root(Path(stage_output_dir))
    if src is None:
        raise DatasetError(f"{stage_output_dir}: not a built dataset (no meta/info.json; expected the shards "
                           "stage's dataset/ output)")
    dest = Path(dest).absolute()
    src_abs = src.absolute()
    if dest == src_abs or src_abs in dest.parents or dest in src_abs.parents:
        raise DatasetError(f"cannot export {src} to {dest}: one folder contains the other")
    if dest.exists():
        # overwrite replaces another d3nav dataset, never a file or a folder of other things
        # (a mistyped build.output must not delete someone's files)
        if dest.is_file() or dest.is_symlink():
            raise DatasetError(f"{dest} exists and is not a folder; refusing to replace it (choose another "
                               "build.output)")
        if any(dest.iterdir()):
            other = _dataset_root(dest)
            theirs = dataset_id(other) if other is not None else None
            if other is None or other != dest:
                raise DatasetError(f"{dest} is not empty and holds no d3nav dataset; refusing to replace it, even "
                                   "with overwrite (empty it yourself, or choose another build.output)")
            if theirs != dataset_id(src) and not overwrite:
                raise DatasetError(f"{dest} holds another dataset (dataset_id {theirs}, this build's is "
                                   f"{dataset_id(src)}); pass overwrite=True / --overwrite to replace it")
    dest.parent.mkdir(parents=True, exist_ok=True)
    nonce = uuid.uuid4().hex[:8]
    tmp = dest.with_name(f".tmp-{dest.name}-{nonce}")
    try:
        shutil.copytree(src, tmp)
        fsync_tree(tmp)
        replace_dir(tmp, dest, nonce)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("dataset exported to %s", dest)
    return dest
