"""``d3nav build SPEC [SPEC ...]`` without a config: the split plan (whole recordings
first, then time blocks ``clip=START-END`` at least the trajectory horizon apart), the
clip parameter every kind takes, and ingest keeping only a clip's frames."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.contracts.errors import ConfigError, SpecError
from pipelines.sources.spec import parse_spec
from pipelines.split_plan import plan_splits, spec_of


def test_clip_is_a_parameter_of_every_kind_and_round_trips():
    s = parse_spec("kitti:seq/06?clip=2.5-30&id=k6")
    assert s.clip == (2.5, 30.0) and s.id == "k6" and not s.params
    assert parse_spec(s.to_text()) == s
    s = parse_spec("synthetic:seed=3,frames=50,clip=0-2")
    assert s.clip == (0.0, 2.0) and dict(s.params) == {"seed": "3", "frames": "50"}
    assert parse_spec(s.to_text()) == s
    for bad in ("kitti:x?clip=5-2", "kitti:x?clip=3", "kitti:x?clip=a-b", "kitti:x?clip=-1-2"):
        with pytest.raises(SpecError, match="clip .* must be START-END"):
            parse_spec(bad)
    with pytest.raises(SpecError, match="given twice"):
        parse_spec("kitti:x?clip=0-1&clip=1-2")


def _blocks(planned):
    return {p.split: parse_spec(p.spec).clip for p in planned}


def test_one_recording_becomes_three_time_blocks_a_horizon_apart():
    planned, how = plan_splits([("kitti:seq/06", "06", 60.0)], horizon_s=4.0)
    b = _blocks(planned)
    assert [p.id for p in planned] == ["06-train", "06-validation", "06-test"]
    assert b["train"] == (0.0, pytest.approx(0.7 * 52)) and b["test"][1] == 60.0
    assert b["validation"][0] == pytest.approx(b["train"][1] + 4.0)
    assert b["test"][0] == pytest.approx(b["validation"][1] + 4.0)
    assert b["validation"][1] - b["validation"][0] == pytest.approx(0.15 * 52)
    assert "time blocks of one recording" in how and "no window or path crosses a split" in how


def test_two_recordings_and_three_or_more():
    planned, how = plan_splits([("kitti:a", "a", 100.0), ("kitti:b", "b", 30.0)], horizon_s=4.0)
    assert [(p.id, p.split) for p in planned] == [("a", "train"), ("b-validation", "validation"),
                                                  ("b-test", "test")]
    assert parse_spec(planned[0].spec).clip is None
    b = _blocks(planned)
    assert b["validation"] == (0.0, 13.0) and b["test"] == (17.0, 30.0)
    planned, how = plan_splits([(f"kitti:{c}", c, 10.0) for c in "abcd"])
    assert [(p.id, p.split) for p in planned] == [("a", "train"), ("b", "train"), ("c", "validation"),
                                                  ("d", "test")]
    assert all(parse_spec(p.spec).clip is None and parse_spec(p.spec).id == p.id for p in planned)
    assert how.startswith("whole recordings")


def test_a_recording_too_short_to_cut_trains_whole_and_bad_paths_are_refused(tmp_path):
    planned, how = plan_splits([("kitti:a", "a", 9.0)], horizon_s=4.0)
    assert [(p.id, p.split, parse_spec(p.spec).clip) for p in planned] == [("a", "train", None)]
    assert "lasts 9.0 s, too short to cut into train and validation and test blocks" in how
    assert "(needs at least 14 s)" in how and "no validation or test split" in how
    (tmp_path / "clip.mp4").write_bytes(b"x")
    (tmp_path / "notes.txt").write_text("x")
    assert spec_of(str(tmp_path / "clip.mp4")) == f"video:{tmp_path / 'clip.mp4'}"
    assert spec_of("kitti:../seq") == "kitti:../seq"
    with pytest.raises(ConfigError, match="is not a video file"):
        spec_of(str(tmp_path / "notes.txt"))
    with pytest.raises(ConfigError, match="no such file"):
        spec_of(str(tmp_path / "missing.mp4"))


def test_build_from_one_spec_ingests_each_block_only(tmp_path):
    from pipelines.cli import _planned
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages.ingest import INDEX_FILE, Ingest

    p = Pipeline([Ingest()])
    cfg = load_config(None, [f"build.workdir={tmp_path / 'w'}", "build.workers=1"], p.config_classes())
    cfg = _planned(["synthetic:seed=1,frames=200,width=256,height=128"], cfg, tmp_path)
    clips = {parse_spec(r.spec).id: parse_spec(r.spec).clip for r in cfg.recordings}
    dur, free = 19.9, 19.9 - 8.0  # 200 frames at 10 Hz: 19.9 s from the first to the last
    assert clips == {"synth-s0001-train": (0.0, round(0.7 * free, 3)),
                     "synth-s0001-validation": (round(0.7 * free + 4, 3), round(0.85 * free + 4, 3)),
                     "synth-s0001-test": (round(0.85 * free + 8, 3), dur)}
    assert cfg.splits.train == ("synth-s0001-train",) and cfg.splits.test == ("synth-s0001-test",)
    report = build(p, cfg, base_dir=tmp_path)
    assert report.ok
    import pyarrow.parquet as pq

    t0 = None
    for rid, (lo, hi) in clips.items():
        t = pq.read_table(report.output_dir("ingest", rid) / "frames" / INDEX_FILE).to_pydict()
        ts = (np.asarray(t["timestamp_ns"]) - (t0 if t0 is not None else t["timestamp_ns"][0])) / 1e9
        t0 = t0 if t0 is not None else t["timestamp_ns"][0]
        assert ts.min() >= lo - 1e-6 and ts.max() < hi + 0.1 and len(ts) == pytest.approx((hi - lo) * 10, abs=1)
    # each block is its own recording, with its own fingerprint
    assert len({e.fingerprint for e in report.registry.entries}) == 3


def test_workdir_puts_the_dataset_there_too(tmp_path):
    from pipelines.cli import default_config_path, workdir_overrides
    from pipelines.config import load_config
    from pipelines.stages import default_pipeline

    classes = default_pipeline().config_classes()
    cfg = load_config(default_config_path(), workdir_overrides(tmp_path / "runs"), classes)
    assert cfg.build.workdir == str(tmp_path / "runs") and cfg.build.output == str(tmp_path / "runs" / "dataset")
    cfg = load_config(default_config_path(), [*workdir_overrides(tmp_path / "runs"), "build.output=/data/ds"], classes)
    assert cfg.build.output == "/data/ds"
    assert load_config(default_config_path(), [], classes).build.output == "work/dataset"  # make dataset as before
