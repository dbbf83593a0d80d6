"""The real-frame segmenter recipe (``make segmenter``): batches that mix real and synthetic
frames in a set share, the ``--camvid`` command line, and the build's choice of default
checkpoint (the real-frame model, else the synthetic-only one)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from autolabel.segmentation.train import (
    DEFAULT_OUT,
    DEFAULT_TRAIN,
    REAL_MIN_SIZE,
    REAL_OUT,
    REAL_SHARE,
    Sample,
    TrainConfig,
    batch_pools,
    draw_batch,
    parse_args,
    real_recipe,
)
from pipelines.contracts.errors import ConfigError, D3navError


def _samples(n_real: int, n_synth: int) -> list[Sample]:
    z = np.zeros((2, 2), np.uint16)
    return [Sample(np.zeros((2, 2, 3), np.uint8), z, np.zeros(0, np.int64), real=k < n_real)
            for k in range(n_real + n_synth)]


def test_batches_draw_the_real_share_deterministically():
    samples = _samples(10, 90)  # real frames are 10 % of the frames
    cfg = TrainConfig(real_share=0.75, batch_size=2)
    pools = batch_pools(samples, cfg)
    assert [len(p) for p in pools] == [10, 90]
    draws = [draw_batch(np.random.default_rng(3), pools, cfg) for _ in range(2)]
    assert draws[0] == draws[1]  # deterministic from the generator
    rng = np.random.default_rng(0)
    picked = [k for _ in range(2000) for k in draw_batch(rng, pools, cfg)]
    share = np.mean([samples[k].real for k in picked])
    assert abs(share - 0.75) < 0.03, share  # not the 10 % a uniform draw gives
    assert all(len(set(draw_batch(rng, pools, cfg))) == 2 for _ in range(200))  # distinct frames


def test_uniform_draws_without_a_share_or_with_one_domain():
    cfg = TrainConfig(batch_size=2)
    assert len(batch_pools(_samples(5, 5), cfg)) == 1
    one = batch_pools(_samples(0, 8), TrainConfig(real_share=0.75))
    assert len(one) == 1 and len(one[0]) == 8  # all synthetic: drawn uniformly (and logged)
    # the uniform draw is the one the synthetic recipe always made (its checkpoints stay reproducible)
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    assert draw_batch(a, one, cfg) == [int(k) for k in b.choice(8, size=2, replace=False)]
    with pytest.raises(ConfigError, match="real_share"):
        TrainConfig(real_share=1.5)  # refused before any frame is read


def test_a_used_up_domain_does_not_stall_the_batch():
    samples = _samples(1, 5)
    for share in (1.0, 0.0):
        cfg = TrainConfig(real_share=share, batch_size=3)
        batch = draw_batch(np.random.default_rng(0), batch_pools(samples if share else _samples(5, 1), cfg), cfg)
        assert len(set(batch)) == 3  # one frame of the asked-for domain, the rest from the other


def test_mixed_training_tags_real_frames_and_resumes_exactly(tmp_path, monkeypatch):
    """CamVid-layout frames are the real pool, synthetic ones the other; a run interrupted after
    its partial checkpoint and resumed gives the uninterrupted run's weights."""
    from autolabel.segmentation import train as T
    from autolabel.segmentation.train import RunConfig, train_segmenter
    from pipelines.sources.spec import open_recording
    from tests.autolabel.test_segmentation import (
        TINY,
        TINY_ARCH,
        assert_same_weights,
        train_interrupted,
    )
    from tests.sources.test_camvid import write_tree

    root = write_tree(tmp_path / "cv")
    cfg = TrainConfig(train=(f"camvid:{root}?split=train&seq=0001TP", TINY), heldout=(), arch=TINY_ARCH,
                      min_size=128, max_size=256, steps=4, warmup_steps=1, real_share=0.5)
    seen = []
    pools = T.batch_pools
    monkeypatch.setattr(T, "batch_pools", lambda s, c: seen.append([x.real for x in s]) or pools(s, c))
    run = dict(cache_dir=str(tmp_path / "src"), threads=1, progress=False, eval_every=2, checkpoint_every=2)
    full = train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "a.pt"), **run))
    assert seen[0] == [True] * 3 + [False] * 6  # the three CamVid frames, then the six synthetic ones
    train_interrupted(monkeypatch, cfg, RunConfig(out=str(tmp_path / "b.pt"), **run))
    resumed = train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "b.pt"), **run))
    assert_same_weights(tmp_path / "a.pt", tmp_path / "b.pt")
    assert resumed["history"] == full["history"]


def test_camvid_command_line_is_the_real_recipe(tmp_path):
    listed = []

    def specs(root, split):
        listed.append((root, split))
        return [f"camvid:{root}?split={split}&seq=A", f"camvid:{root}?split={split}&seq=B"][: 2 if split == "train" else 1]

    cfg, run = parse_args(["--camvid", str(tmp_path)], specs)
    assert listed == [(str(tmp_path.resolve()), "train"), (str(tmp_path.resolve()), "val")]
    assert cfg.train[:2] == (f"camvid:{tmp_path}?split=train&seq=A", f"camvid:{tmp_path}?split=train&seq=B")
    assert cfg.train[2:] == DEFAULT_TRAIN and cfg.heldout == (f"camvid:{tmp_path}?split=val&seq=A",)
    assert (cfg.min_size, cfg.real_share, run.out) == (REAL_MIN_SIZE, REAL_SHARE, REAL_OUT)
    assert cfg == real_recipe(cfg.train[:2], cfg.heldout)
    # explicit flags win; --train replaces the synthetic seeds, --heldout the val drive
    cfg, run = parse_args(["--camvid", str(tmp_path), "--train", "synthetic:seed=3", "--heldout", "synthetic:seed=4",
                           "--real-share", "0.5", "--min-size", "300", "--out", str(tmp_path / "m.pt")], specs)
    assert cfg.train[2:] == ("synthetic:seed=3",) and cfg.heldout == ("synthetic:seed=4",)
    assert (cfg.real_share, cfg.min_size, run.out) == (0.5, 300, str(tmp_path / "m.pt"))
    # without --camvid: the synthetic-only recipe, unchanged
    cfg, run = parse_args([])
    assert (cfg.train, cfg.min_size, cfg.real_share, run.out) == (DEFAULT_TRAIN, 256, None, DEFAULT_OUT)
    listed.clear()
    parse_args(["--camvid", str(tmp_path), "--no-heldout"], specs)
    assert listed == [(str(tmp_path.resolve()), "train")]  # val/ is not needed, so not listed
    with pytest.raises(ConfigError, match="camvid"):
        parse_args(["--camvid", str(tmp_path)])  # no way to list the folder
    with pytest.raises(ConfigError, match="real training recordings"):
        real_recipe((), ())


def test_camvid_folder_lists_one_recording_per_drive(tmp_path):
    from pipelines.sources.camvid import camvid_specs
    from tests.sources.test_camvid import write_tree

    write_tree(tmp_path / "cv")
    assert camvid_specs(tmp_path / "cv", "train") == [f"camvid:{tmp_path / 'cv'}?split=train&seq=0001TP",
                                                      f"camvid:{tmp_path / 'cv'}?split=train&seq=0006R0"]
    with pytest.raises(D3navError, match="val"):
        camvid_specs(tmp_path / "cv", "val")
    (tmp_path / "cv" / "test").mkdir()
    with pytest.raises(D3navError, match="empty"):
        camvid_specs(tmp_path / "cv", "test")


def test_build_prefers_the_real_frame_segmenter_then_the_synthetic_one(tmp_path):
    from autolabel.segmentation.checkpoints import SYNTHETIC_CHECKPOINT, preferred_checkpoint
    from pipelines.stages.segmentation import (
        DEFAULT_CHECKPOINT,
        SegmentationConfig,
        default_checkpoint,
    )

    cfg = SegmentationConfig()

    def chosen() -> Path:  # the build and d3nav eval-segmentation make one choice
        assert default_checkpoint(cfg, tmp_path) == preferred_checkpoint(tmp_path)
        return default_checkpoint(cfg, tmp_path)

    assert chosen() == tmp_path / DEFAULT_CHECKPOINT  # neither: the one to train
    (tmp_path / SYNTHETIC_CHECKPOINT).parent.mkdir(parents=True)
    (tmp_path / SYNTHETIC_CHECKPOINT).write_bytes(b"synthetic")
    assert chosen() == tmp_path / SYNTHETIC_CHECKPOINT
    (tmp_path / DEFAULT_CHECKPOINT).write_bytes(b"real")
    assert chosen() == tmp_path / DEFAULT_CHECKPOINT
    # a default set by the user has no fall-back: a missing file stays missing
    own = SegmentationConfig(default_checkpoint="mine.pt")
    (tmp_path / DEFAULT_CHECKPOINT).unlink()
    assert default_checkpoint(own, tmp_path) == tmp_path / "mine.pt"
