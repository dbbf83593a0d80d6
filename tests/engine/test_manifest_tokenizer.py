"""The build manifest helpers: finding a dataset's own tokenizer in its build cache."""

from __future__ import annotations

import hashlib
import json


def test_dataset_tokenizer_is_found_by_its_hash(tmp_path):
    from pipelines.manifest import dataset_tokenizer

    ds = tmp_path / "elsewhere" / "dataset"
    (ds / "meta").mkdir(parents=True)
    assert dataset_tokenizer(ds) is None  # no build beside it
    wd = tmp_path / "work"
    ours, other = (wd / "cache" / "tokenizer" / k / "tokenizer" / "checkpoint.pt" for k in ("k1", "k2"))
    for p, data in ((ours, b"ours"), (other, b"other")):
        p.parent.mkdir(parents=True)
        p.write_bytes(data)
    sha = hashlib.sha256(b"ours").hexdigest()
    # the manifest describes a later build of the same workdir, with another tokenizer
    (wd / "manifest.json").write_text(json.dumps({"stages": [{"name": "tokenizer", "runs": [
        {"key": "k2", "status": "ran"}]}]}))
    (ds / "meta" / "build.json").write_text(json.dumps({"config": {"build": {"workdir": str(wd)}}}))
    (ds / "meta" / "info.json").write_text(json.dumps({"tokenizer": {"sha256": sha}}))
    assert dataset_tokenizer(ds) == ours
    (ds / "meta" / "info.json").write_text(json.dumps({"tokenizer": {"sha256": "0" * 64}}))
    assert dataset_tokenizer(ds) is None
    (ds / "meta" / "info.json").write_text(json.dumps({}))  # no hash named: the manifest's
    assert dataset_tokenizer(ds) == other
