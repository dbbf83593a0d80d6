"""Small datasets degrade gracefully: K is chosen from the number of train paths unless
pinned (and the vocabulary, info.json and the card follow it), too few paths for the floor
of K is refused with the numbers, and window settings that leave a split without a single
window are reported by the build with the numbers and a suggestion."""

from __future__ import annotations

import json

import pytest

from models.gpt_train import GPTTrainConfig
from models.trajectory_quantizer import MIN_PATHS_PER_TEMPLATE, TemplateError, k_for_paths
from pipelines.contracts.errors import StageFailed
from pipelines.contracts.schema import GPT_WINDOW
from pipelines.dataset.card_sections import models_section
from tests.pipelines.test_dataset import dataset_config, dataset_pipeline, run_build


def test_k_follows_the_number_of_paths_within_its_bounds():
    assert k_for_paths(1920)[0] == 1920 // MIN_PATHS_PER_TEMPLATE == 96
    k, why = k_for_paths(86)
    assert k == 16 and "floor 16" in why and "86 train paths" in why
    k, why = k_for_paths(100_000)
    assert k == 256 and "ceiling" in why
    with pytest.raises(TemplateError, match=r"has 10 valid paths, fewer than the floor of K \(16 templates\)"):
        k_for_paths(10)
    with pytest.raises(TemplateError, match="k_min"):
        k_for_paths(100, k_min=8, k_max=4)


def test_an_unpinned_k_is_chosen_from_the_train_paths_and_the_card_says_why(tmp_path):
    report, ds = run_build(tmp_path / "w", ["trajectory_quantizer.k=null", "trajectory_quantizer.k_min=4"])
    info = json.loads((ds / "meta" / "info.json").read_text())
    tq = info["trajectory_templates"]
    n_paths = tq["fit_counts"]["total"]
    assert info["K"] == tq["K"] == k_for_paths(n_paths, k_min=4)[0]
    assert info["token_ids"]["traj_vocab"] == info["K"] and info["token_ids"]["traj_offset"] == info["V_img"]
    assert tq["k_choice"]["rule"] == "from_paths" and f"{n_paths} train paths" in tq["k_choice"]["why"]
    card = models_section(info, {"stages": []})  # the card's Models section
    assert f"K = {info['K']} templates" in card and f"K is {tq['k_choice']['why']}" in card
    assert "pin it with `trajectory_quantizer.k`" in card
    # pinned: K as given, and the card says it was set
    _, ds2 = run_build(tmp_path / "w2", ["trajectory_quantizer.k=8"])
    info2 = json.loads((ds2 / "meta" / "info.json").read_text())
    assert info2["K"] == 8 and info2["trajectory_templates"]["k_choice"]["rule"] == "pinned"
    assert "K set by `trajectory_quantizer.k=8`" in models_section(info2, {"stages": []})


def test_fewer_train_paths_than_the_floor_of_k_is_refused_with_the_numbers(tmp_path):
    from pipelines.runner import build

    p = dataset_pipeline()
    cfg = dataset_config(tmp_path / "w", ["trajectory_quantizer.k=null", "trajectory_quantizer.k_min=100000",
                                          "trajectory_quantizer.k_max=100000"], p)
    with pytest.raises(StageFailed, match=r"trajectory_quantizer.*valid paths, fewer than the floor of K "
                                          r"\(100000 templates\).*k_min"):
        build(p, cfg)
    assert not (tmp_path / "w" / "cache" / "shards").exists() or not any((tmp_path / "w" / "cache" / "shards").rglob(
        "info.json"))


def test_a_split_without_a_window_is_reported_with_the_numbers(tmp_path):
    report, ds = run_build(tmp_path / "w", ["shards.window_frames=500"])
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["splits"]["train"]["windows"] == 0
    msg = next(w for w in info["warnings"] if w.startswith("split 'train' has no training window"))
    longest = info["splits"]["train"]["longest_window_run"]
    assert f"{info['splits']['train']['rows']} frames in 4 recording(s) (the longest 120 frames)" in msg
    assert f"the longest stretch of those {longest} frames, and a window needs 500" in msg
    assert "a recording needs at least 580 frames (58.0 s at 10 fps)" in msg  # 2 x 4 s x 10 fps + 500
    assert "shorten trajectories.horizon_s or shards.window_frames" in msg
    shards = next(o for o in report.outcomes if o.task.stage == "shards")
    assert msg in shards.result.warnings
    # 100 frames: runs of 12 valid frames exist, but none as long as the world model's default window
    _, ds2 = run_build(tmp_path / "w2", [], frames=100)
    info2 = json.loads((ds2 / "meta" / "info.json").read_text())
    train = info2["splits"]["train"]
    assert train["windows"] >= 1 and 12 <= train["longest_window_run"] < 26
    assert any(w.startswith("split 'train':") and "shorter than the world model's default window of 3 + 3 frames "
               "0.5 s apart (26 frames)" in w for w in info2["warnings"])


def test_the_reported_default_window_is_the_trainers():
    c = GPTTrainConfig()
    assert (c.n_in, c.n_out, c.stride_s) == GPT_WINDOW
