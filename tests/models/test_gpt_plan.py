"""Training sized to the device and a budget that always ends with a usable model
(models.gpt_plan, models.gpt_train): the budget rule, the GPU size choice, the plan
printed before training, and the bad input of a too-small budget or a missing GPU."""

from __future__ import annotations

import json

import pytest
import torch

from models.gpt_checkpoint import load_checkpoint
from models.gpt_loop import DeviceError, TrainConfig, device_dtype
from models.gpt_plan import BudgetError, PhaseTiming, choose_gpu_size, split_budget
from models.gpt_train import GPTTrainConfig, cpu_recipe, default_config, main, train_gpt
from tests.models.test_gpt import write_dataset


def _phase(name="p", steps=100, step_s=1.0, eval_s=5.0, every=25, peak=None) -> PhaseTiming:
    return PhaseTiming(name, steps, every, step_s, eval_s, peak)


def test_budget_is_shared_by_the_estimates_with_a_minimum_each():
    a, b = _phase("pretrain", steps=100, step_s=1.0), _phase("finetune", steps=300, step_s=1.0)
    assert a.estimate_s == 100 + 4 * 5 and b.estimate_s == 300 + 12 * 5
    s = split_budget(240.0, [a, b])
    assert s[0] == pytest.approx(240 * 120 / 480) and s[1] == pytest.approx(240 - s[0])
    # a budget barely above both minimums: the first phase keeps room for the second's minimum
    tight = a.minimum_s + b.minimum_s + 1.0
    s = split_budget(tight, [a, b])
    assert s[0] >= a.minimum_s and tight - s[0] >= b.minimum_s - 1e-9


def test_the_largest_gpu_size_that_fits_memory_and_time_is_chosen():
    gib = 2**30

    def probe(size):
        if size == "XL":
            raise torch.cuda.OutOfMemoryError("CUDA out of memory")
        if size == "L":
            return [_phase(step_s=0.1, peak=79 * gib)]  # over 90 % of 80 GiB
        if size == "M":
            return [_phase(steps=3000, step_s=2.0)]  # 100 min > 60 min
        return [_phase(steps=3000, step_s=0.5, peak=20 * gib)]

    size, trials = choose_gpu_size(probe, 80 * gib, time_s=3600)
    assert size == "S" and [t.size for t in trials] == ["XL", "L", "M", "S"]
    assert [t.fits for t in trials] == [False, False, False, True]
    assert "out of memory" in trials[0].why and "GiB" in trials[1].why and "min" in trials[2].why
    # nothing fits: the smallest, which the budget cuts short
    size, trials = choose_gpu_size(lambda s: [_phase(steps=10_000, step_s=5.0)], 80 * gib, time_s=3600)
    assert size == "XS" and not any(t.fits for t in trials)


def test_default_on_a_cpu_is_the_cpu_recipe(tmp_path):
    cfg, why = default_config(tmp_path, tmp_path / "run", "cpu")
    assert cfg == cpu_recipe() and cfg.max_time_s is not None and cfg.max_time_s <= 3600 and "CPU" in why


def _long_cfg(budget: float | None) -> GPTTrainConfig:
    """Far more steps than the budget allows (the budget must end both phases)."""
    t = dict(max_steps=100_000, batch_size=2, eval_interval=50_000, checkpoint_interval=50_000, progress=False,
             eval_batch_size=4, warmup_steps=1)
    return GPTTrainConfig(size="tiny", n_in=3, n_out=3, stride_s=0.1, block_size=64, max_time_s=budget,
                          pretrain=TrainConfig(**t, loss_weights=(0.3, 0.7, 0.0)), finetune=TrainConfig(**t))


def test_a_budget_ends_with_an_evaluated_phase_two_checkpoint_and_a_rerun_resumes(tmp_path):
    write_dataset(tmp_path / "ds", {"a": ("train", 12), "b": ("validation", 8)})
    budget = 4.0
    out = train_gpt(tmp_path / "ds", tmp_path / "run", _long_cfg(budget))
    assert out["pretrain"]["status"] == "time_budget" and out["finetune"]["status"] == "time_budget"
    assert len(out["cut_short"]) == 2 and out["cut_short"][0].startswith("pretrain: wall-clock budget")
    assert out["elapsed_s"] < budget + 2.0, "the phases overran their budget"
    for phase in ("pretrain", "finetune"):
        r = out[phase]
        assert r["step"] > 1 and r["history"][-1]["step"] == r["step"], f"{phase}'s last step was not evaluated"
        assert load_checkpoint(tmp_path / "run" / phase / "best.pt")["step"] == r["best_step"]
    assert out["heldout"]["traj"] is not None and out["plan"]["phases"][1]["name"] == "finetune"
    # a re-run resumes phase 2 (phase 1 is closed once phase 2 has started)
    step = out["finetune"]["step"]
    again = train_gpt(tmp_path / "ds", tmp_path / "run", _long_cfg(3.0))
    assert again["pretrain"]["status"] == "closed" and again["finetune"]["step"] > step


def test_a_budget_too_small_is_refused_at_start_with_the_minimum(tmp_path, capsys):
    write_dataset(tmp_path / "ds", {"a": ("train", 12), "b": ("validation", 8)})
    with pytest.raises(BudgetError, match=r"too small for one step and one held-out evaluation.*at least --max-time"):
        train_gpt(tmp_path / "ds", tmp_path / "run", _long_cfg(0.001))
    assert not list((tmp_path / "run").rglob("*.pt")), "a refused run wrote a checkpoint"
    rc = main(["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run2"), "--size", "tiny", "--stride", "0.1",
               "--max-time", "0.001", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--max-time 0.001 s is too small" in err and "give at least --max-time" in err
    assert not list((tmp_path / "run2").rglob("*.pt"))


def test_main_prints_the_plan_before_training(tmp_path, capsys):
    write_dataset(tmp_path / "ds", {"a": ("train", 12), "b": ("validation", 8)})
    rc = main(["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--size", "tiny", "--stride", "0.1",
               "--pretrain-steps", "2", "--finetune-steps", "2", "--batch-size", "2", "--no-progress"])
    cap = capsys.readouterr()
    assert rc == 0
    plan = cap.err[cap.err.index("plan: GPT size tiny"):]
    assert "pretrain: 2 steps x" in plan and "finetune: 2 steps x" in plan and "estimated" in plan
    assert f"{tmp_path / 'run'}/finetune/" in plan
    summary = json.loads(cap.out)
    assert summary["status"] == "done" and summary["plan"]["size"] == "tiny"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_a_gpu_asked_for_without_one_is_refused(tmp_path, capsys):
    with pytest.raises(DeviceError, match="no CUDA GPU"):
        device_dtype(TrainConfig(device="cuda"), 0)
    with pytest.raises(DeviceError, match="expected auto, cpu, cuda"):
        device_dtype(TrainConfig(device="tpu"), 0)
    write_dataset(tmp_path / "ds", {"a": ("train", 12)})
    assert main(["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--device", "cuda",
                 "--no-progress"]) == 2
    assert "torch sees no CUDA GPU" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_steps_are_fitted_to_the_data_and_to_each_phases_share_of_the_budget():
    from models.gpt_plan import fit_phase_steps

    a, b = _phase("pretrain", step_s=1.0, eval_s=5.0), _phase("finetune", step_s=2.0, eval_s=4.0)
    # small data, ample budget: the epochs decide
    f = fit_phase_steps([a, b], [100, 40], (2.0, 4.0), [16, 16], 10_000.0, (0.25, 0.75))
    assert [x.steps for x in f] == [13, 10] and [x.limited_by for x in f] == ["data", "data"]
    # more data in the same budget: each phase gets what its share holds, evaluations included
    f = fit_phase_steps([a, b], [100_000, 40_000], (2.0, 4.0), [16, 16], 1000.0, (0.25, 0.75))
    assert [x.limited_by for x in f] == ["budget", "budget"]
    for x, t, share in zip(f, (a, b), (0.25, 0.75), strict=True):
        evals = -(-x.steps // x.eval_interval)
        assert x.steps * t.step_s + (evals + 1.25) * t.eval_s <= share * 1000.0
        assert x.steps * t.step_s >= 0.8 * share * 1000.0 - 8 * t.eval_s  # the share is used, not wasted
        assert 5 <= evals <= 7
    # twice the budget: about twice the steps
    g = fit_phase_steps([a, b], [100_000, 40_000], (2.0, 4.0), [16, 16], 2000.0, (0.25, 0.75))
    assert 1.9 < g[1].steps / f[1].steps < 2.2
    # no epochs: the configured steps, still cut to the budget
    assert [x.steps for x in fit_phase_steps([a, b], [1, 1], None, [1, 1], None, (0.5, 0.5))] == [100, 100]
    with pytest.raises(ValueError, match="sum to 1"):
        fit_phase_steps([a, b], [1, 1], (1.0, 1.0), [1, 1], 100.0, (0.5, 0.6))


def test_a_fitted_run_resumes_with_the_steps_it_started_with(tmp_path):
    import dataclasses

    from models.gpt_train import read_train_config

    write_dataset(tmp_path / "ds", {"a": ("train", 30), "b": ("validation", 12)})
    cfg = dataclasses.replace(_long_cfg(None), epochs=(1.0, 2.0))
    out = train_gpt(tmp_path / "ds", tmp_path / "run", cfg)
    saved = read_train_config(tmp_path / "run" / "recipe.json")
    n_pre, n_fine = saved.pretrain.max_steps, saved.finetune.max_steps
    assert out["finetune"]["step"] == n_fine and out["pretrain"]["step"] == n_pre
    fitted = {f["name"]: f for f in out["plan"]["fitted"]}
    # 1 and 2 passes over each phase's windows in batches of 2
    assert n_pre == fitted["pretrain"]["data_steps"] and n_fine == fitted["finetune"]["data_steps"]
    assert n_fine == -(-2 * fitted["finetune"]["windows"] // 2) and fitted["finetune"]["windows"] > 0
    # a re-run asked for more epochs keeps the started run's schedule
    again = train_gpt(tmp_path / "ds", tmp_path / "run", dataclasses.replace(cfg, epochs=(5.0, 5.0)))
    assert again["finetune"]["message"] == "already finished" and again["finetune"]["step"] == n_fine


def test_the_window_count_matches_iteration(tmp_path):
    from models.gpt_data import ShardWindows

    write_dataset(tmp_path / "ds", {"a": ("train", 30), "c": ("train", 17)})
    for layout in ("frames", "full"):
        w = ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1, layout)
        assert w.count() == sum(1 for _ in w) > 0


def test_sizes_carry_their_learning_rates_and_three_dropouts(tmp_path):
    import dataclasses

    from models.gpt_train import SIZE_LR, PhaseInputs, gpu_recipe

    for size in ("XS", "S", "M", "L", "XL"):
        r = gpu_recipe(size)
        assert r.pretrain.lr == SIZE_LR[size] and r.finetune.lr == pytest.approx(SIZE_LR[size] / 2)
    assert SIZE_LR["XS"] > SIZE_LR["S"] > SIZE_LR["M"] > SIZE_LR["L"] > SIZE_LR["XL"]
    with pytest.raises(ValueError, match="unknown model size"):
        gpu_recipe("XXL")
    # D_E, D_R, D_A reach the model one by one; unset ones fall back to `dropout`
    write_dataset(tmp_path / "ds", {"a": ("train", 12)})
    cfg = dataclasses.replace(_long_cfg(None), dropout=0.05, dropout_emb=0.1, dropout_attn=0.2)
    mc = PhaseInputs(tmp_path / "ds", tmp_path / "run", cfg).model_config("finetune")
    assert (mc.dropout_emb, mc.dropout_resid, mc.dropout_attn) == (0.1, 0.05, 0.2)
