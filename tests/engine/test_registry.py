"""Content fingerprints: copying, moving or touching a recording's files re-runs nothing;
changing a byte does; the content hash of an unchanged file is read once."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

from pipelines.registry import MEMO_FILE, HashMemo, fingerprint_files
from tests.engine.toy import toy_pipeline
from tests.sources.test_kitti import make_kitti


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


def _fp(root: Path, memo=None, use_mtime: bool = False) -> str:
    return fingerprint_files(_files(root), root, use_mtime, memo)


def test_copied_touched_and_renamed_trees_keep_their_fingerprint(tmp_path):
    a = make_kitti(tmp_path / "a", n=4)
    fp = _fp(a)
    cp_a = shutil.copytree(a, tmp_path / "cp-a")  # copy2: mtimes kept (cp -a)
    cp_r = shutil.copytree(a, tmp_path / "cp-r", copy_function=shutil.copyfile)  # new mtimes (cp -r)
    for f in _files(cp_r):
        os.utime(f, ns=(1_000_000_000, 1_000_000_000))  # surely other mtimes than the original's
    assert _fp(cp_a) == _fp(cp_r) == fp
    moved = cp_a.rename(tmp_path / "renamed")
    assert _fp(moved) == fp
    # mtimes count only when asked for
    assert _fp(cp_r, use_mtime=True) != _fp(a, use_mtime=True)
    # one changed byte (same size) changes the fingerprint
    png = sorted((cp_r / "image_0").iterdir())[2]
    data = bytearray(png.read_bytes())
    data[-20] ^= 0xFF
    png.write_bytes(bytes(data))
    assert _fp(cp_r) != fp


def test_the_memo_reads_an_unchanged_tree_once(tmp_path, caplog):
    a = make_kitti(tmp_path / "a", n=4)
    memo_path = tmp_path / "memo.json"
    first = HashMemo(memo_path)
    fp = _fp(a, first)
    assert first.read_bytes == sum(f.stat().st_size for f in _files(a))
    first.save()
    again = HashMemo(memo_path)
    assert _fp(a, again) == fp and again.read_bytes == 0  # nothing re-read
    touched = _files(a)[0]
    os.utime(touched, ns=(5_000_000_000, 5_000_000_000))
    third = HashMemo(memo_path)
    assert _fp(a, third) == fp and third.read_bytes == touched.stat().st_size  # only the touched file
    # a same-size edit that keeps the mtime is a known blind spot of any (size, mtime) memo;
    # a changed mtime is enough to re-read
    memo_path.write_text("{not json")
    with caplog.at_level(logging.WARNING, logger="pipelines.registry"):
        broken = HashMemo(memo_path)
    assert "unreadable" in caplog.text
    assert _fp(a, broken) == fp and broken.read_bytes > 0


def _config(workdir: Path, spec: str):
    from pipelines.config import load_config

    recs = [spec] + [f"synthetic:seed={i},frames=5" for i in (1, 2, 3)]
    base = [f"build.workdir={workdir}", "build.workers=1", f"recordings={json.dumps(recs)}",
            'splits.train=["drive", "synth-s0001"]', 'splits.validation=["synth-s0002"]',
            'splits.test=["synth-s0003"]']
    return load_config(None, base, toy_pipeline().config_classes())


def test_a_copied_recording_folder_rebuilds_with_every_stage_cached(tmp_path):
    from pipelines.runner import build

    src = make_kitti(tmp_path / "drive", n=4)
    work = tmp_path / "work"
    first = build(toy_pipeline(), _config(work, f"kitti:{src}?id=drive"), base_dir=tmp_path)
    assert first.ok and (work / "cache" / MEMO_FILE).is_file()
    for name, copy in (("cp-a", shutil.copy2), ("cp-r", shutil.copyfile)):
        dst = shutil.copytree(src, tmp_path / name, copy_function=copy)
        again = build(toy_pipeline(), _config(work, f"kitti:{dst}?id=drive"), base_dir=tmp_path)
        assert again.ok
        assert {o.status for o in again.outcomes} == {"cached"}, name
    # a changed frame re-runs what reads the recording
    png = sorted((src / "image_0").iterdir())[1]
    data = bytearray(png.read_bytes())
    data[-20] ^= 0xFF
    png.write_bytes(bytes(data))
    changed = build(toy_pipeline(), _config(work, f"kitti:{src}?id=drive"), base_dir=tmp_path)
    ran = {o.task.label for o in changed.outcomes if o.status == "ran"}
    assert "gen[drive]" in ran and "gen[synth-s0001]" not in ran
