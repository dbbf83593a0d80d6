"""The data-scaling curve (models.scaling): nested shares of the training drives, the same
budget per frame, every share scored on the test split, and its files."""

from __future__ import annotations

import dataclasses
import json

import pytest

from models.gpt import WorldModelError
from models.gpt_data import DatasetError, ShardWindows
from models.gpt_loop import TrainConfig
from models.gpt_train import GPTTrainConfig, read_train_config
from models.scaling import nested_shares, scaling_curve
from tests.models.test_gpt import write_dataset


def test_shares_are_nested_and_independent_of_the_order():
    recs = [f"r{i}" for i in range(8)]
    a = nested_shares(recs, (0.125, 0.5, 1.0), seed=3)
    assert [len(v) for v in a.values()] == [1, 4, 8]
    assert a[0.5][:1] == a[0.125] and a[1.0][:4] == a[0.5] and sorted(a[1.0]) == recs
    assert nested_shares(recs[::-1], (0.125, 0.5, 1.0), seed=3) == a
    with pytest.raises(WorldModelError, match=r"in \(0, 1\]"):
        nested_shares(recs, (0.0, 1.0))
    with pytest.raises(WorldModelError, match="no training recordings"):
        nested_shares([], (1.0,))


def test_training_on_a_share_reads_only_its_recordings(tmp_path):
    write_dataset(tmp_path / "ds", {"a": ("train", 20), "b": ("train", 20), "v": ("validation", 12)})
    all_ = ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1, "frames")
    one = ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1, "frames", recordings=["b"])
    assert 0 < one.count() == sum(1 for _ in one) < all_.count()
    with pytest.raises(DatasetError, match=r"no recording\(s\) \['zz'\]"):
        ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1, "frames", recordings=["zz"])


def test_the_curve_trains_each_share_on_its_budget_and_scores_the_test_split(tmp_path):
    from tests.models.test_gpt_eval import write_dataset as write_with_templates

    write_with_templates(tmp_path / "ds", {**{f"t{i}": ("train", [1, 2, 3] * 8) for i in range(4)},
                                           "v": ("validation", [1, 2] * 8), "x": ("test", [2, 3] * 8)},
                         t=8, grid=(2, 4))
    t = dict(batch_size=2, eval_batch_size=4, progress=False, warmup_steps=1, max_steps=10)
    recipe = GPTTrainConfig(size="tiny", n_in=3, n_out=3, stride_s=0.1, block_size=64, dropout=0.0, epochs=(1.0, 1.0),
                            pretrain=TrainConfig(**t, loss_weights=(0.3, 0.7, 0.0)), finetune=TrainConfig(**t))
    out = tmp_path / "curve"
    res = scaling_curve(tmp_path / "ds", out, (0.25, 0.5, 1.0), recipe, full_budget_s=120.0)
    rows = res["rows"]
    assert [r["recordings"] for r in rows] == [1, 2, 4]
    assert [r["budget_s"] for r in rows] == pytest.approx([30.0, 60.0, 120.0])  # same budget per frame
    for r in rows:
        cfg = read_train_config(out / f"share-{r['recordings']}of4" / "recipe.json")
        assert len(cfg.train_recordings) == r["recordings"] and cfg.max_time_s == pytest.approx(r["budget_s"])
        assert r["test_windows"] > 0 and r["dtw_m"] >= 0 and r["traj_ce"] > 0 and r["image_ce"] > 0
    # one epoch of each phase: the bigger share trains more steps
    assert rows[0]["steps"][1] < rows[2]["steps"][1]
    # the past-token table is fitted on the share's own drives (all four drives are alike in length)
    assert [r["baseline_train_windows"] for r in rows] == [rows[0]["baseline_train_windows"] * n for n in (1, 2, 4)]
    from models.gpt_eval import evaluate_dataset

    with pytest.raises(WorldModelError, match=r"none of the training recordings \['zz'\]"):
        evaluate_dataset(out / "share-1of4" / "finetune" / "best.pt", tmp_path / "ds", None, "test", 3, 3, 0.1,
                         frames=False, speed_repeats=1, train_recordings=["zz"])
    assert json.loads((out / "scaling.json").read_text())["rows"][2]["recordings"] == 4
    assert (out / "scaling.png").stat().st_size > 1000
    with pytest.raises(WorldModelError, match="needs a budget"):
        scaling_curve(tmp_path / "ds", out, (1.0,), dataclasses.replace(recipe, max_time_s=None))
    # the dataset report shows the curve of its own dataset only
    from pipelines.contracts.errors import DatasetError as ReportError
    from pipelines.report import _scaling_section

    (tmp_path / "scaling").mkdir()
    (tmp_path / "scaling" / "scaling.json").write_text((out / "scaling.json").read_text())
    page = _scaling_section(tmp_path / "ds", None)
    assert "data scaling" in page and "<img" in page and page.count("<tr>") >= 4
    assert _scaling_section(tmp_path / "other", None) is None
    with pytest.raises(ReportError, match="no such scaling result"):
        _scaling_section(tmp_path / "ds", tmp_path / "missing.json")
