"""The content-addressed store of stage outputs.

Layout under ``<workdir>/cache/``::

    <stage>/<key>/<output name>/...   a finished run: plain files (Parquet, PNG, NPZ, JSON, NPY)
    <stage>/<key>/_stage.json         its StageResult (counts, metrics, models, provenance)
    <stage>/.tmp-<key>-<nonce>/       a run in progress (renamed to <key>/ when complete)
    <stage>/.work-<key>/              scratch a stage keeps across restarts (checkpoints)

A finished run appears by one ``rename`` of a complete folder, so an interrupted build
never leaves a half-written output that looks complete; stale ``.tmp-*`` folders are
removed at the start of the next build.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from pathlib import Path

from pipelines.engine import StageResult
from pipelines.fsutil import fsync_tree

log = logging.getLogger(__name__)

RESULT_FILE = "_stage.json"


class Cache:
    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def exists(self, stage: str, key: str) -> bool:
        return (self.path(stage, key) / RESULT_FILE).is_file()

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
        """Write the result file into ``tmp``, then move it into place atomically."""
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

