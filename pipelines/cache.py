"""The content-addressed store of stage outputs.

Layout under ``<workdir>/cache/``::

    <stage>/<key>/<output name>/...   a finished run: plain files (Parquet, PNG, NPZ, JSON, NPY)
    <stage>/<key>/_stage.json         its StageResult (counts, metrics, models, provenance)
    <stage>/<key>/_files.json         every output file's size in bytes (written before _stage.json)
    <stage>/.tmp-<key>-<nonce>/       a run in progress (renamed to <key>/ when complete)
    <stage>/.work-<key>/              scratch a stage keeps across restarts (checkpoints)

A finished run appears by one ``rename`` of a complete folder, so an interrupted build
never leaves a half-written output that looks complete; stale ``.tmp-*`` folders are
removed at the start of the next build. A finished run whose files no longer have the sizes
recorded in ``_files.json`` (truncated or deleted afterwards) is not a cache hit: the
build says which file and runs the stage again.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.fsutil import fsync_tree
from pipelines.engine import StageResult

log = logging.getLogger(__name__)

RESULT_FILE = "_stage.json"
FILES_FILE = "_files.json"


class Cache:
    def __init__(self, root: Path):
        self.root = Path(root)
        self._damaged: set[Path] = set()

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def exists(self, stage: str, key: str) -> bool:
        """A finished run of ``stage`` / ``key`` whose files are all there with their recorded sizes."""
        d = self.path(stage, key)
        if not (d / RESULT_FILE).is_file():
            return False
        problem = self.damage(d)
        if problem and d not in self._damaged:
            self._damaged.add(d)
            log.warning("cache %s/%s: %s; the stage runs again", stage, key, problem)
        return problem is None

    @staticmethod
    def damage(run_dir: Path) -> str | None:
        """What is wrong with the files of a finished run (None when they match ``_files.json``;
        runs from before it was written are taken as they are)."""
        listing = run_dir / FILES_FILE
        if not listing.is_file():
            return None
        try:
            sizes = json.loads(listing.read_text())
        except (OSError, json.JSONDecodeError):
            return f"{listing} is unreadable"
        for rel, size in sizes.items():
            f = run_dir / rel
            try:
                got = f.stat().st_size
            except OSError:
                return f"{f} is missing"
            if got != size:
                return f"{f} has {got} bytes, {size} were written (truncated or overwritten)"
        return None

    def result(self, stage: str, key: str) -> StageResult:
        data = json.loads((self.path(stage, key) / RESULT_FILE).read_text())
        return StageResult.coerce(data)

    def begin(self, stage: str, key: str) -> Path:
        tmp = self.root / stage / f".tmp-{key}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        return tmp

    def scratch(self, stage: str, key: str) -> Path:
        p = self.root / stage / f".work-{key}"
        p.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self, stage: str, key: str, tmp: Path, result: StageResult) -> Path:
        """Write the file sizes and the result file into ``tmp``, then move it into place atomically."""
        sizes = {str(p.relative_to(tmp)): p.stat().st_size for p in sorted(tmp.rglob("*"))
                 if p.is_file() and p.name not in (RESULT_FILE, FILES_FILE)}
        (tmp / FILES_FILE).write_text(json.dumps(sizes, indent=0, sort_keys=True))
        (tmp / RESULT_FILE).write_text(json.dumps(result.to_dict(), indent=1, sort_keys=True))
        fsync_tree(tmp)
        final = self.path(stage, key)
        if final.exists():
            # A previous (or forced) run: replace it. The old copy is renamed aside first
            # so there is never a moment where a complete-looking folder is half-written.
            old = final.with_name(f".old-{key}-{uuid.uuid4().hex[:8]}")
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
            self._damaged.discard(final)
        else:
            try:
                os.rename(tmp, final)
            except OSError:
                # Another process finished the same key first; same key means same bytes.
                shutil.rmtree(tmp, ignore_errors=True)
        work = self.root / stage / f".work-{key}"
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
        return final

    def abort(self, tmp: Path) -> None:
        shutil.rmtree(tmp, ignore_errors=True)

    def clean_stale(self) -> int:
        """Remove leftovers of interrupted runs (``.tmp-*``, ``.old-*``)."""
        n = 0
        if not self.root.exists():
            return 0
        for stage_dir in sorted(self.root.iterdir()):
            if not stage_dir.is_dir():
                continue
            for p in sorted(stage_dir.iterdir()):
                if p.name.startswith((".tmp-", ".old-")):
                    shutil.rmtree(p, ignore_errors=True)
                    n += 1
        if n:
            log.info("removed %d unfinished outputs of an interrupted build", n)
        return n


def read_run_json(path: Path, what: str) -> dict:
    """A JSON file a stage run wrote (``what`` names it in the error); DatasetError when
    missing or not valid JSON."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing ({what})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def upstream_result(folder: Path) -> dict:
    """The StageResult an upstream output was committed with (``{}`` when unavailable)."""
    p = Path(folder).parent / RESULT_FILE
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
