"""Benchmarks of the GPT world model on commaVQ's real tokens (``make bench BENCH=gpt``).

Figures, each against a baseline measured in the same run:

- ``gpt.commavq_heldout_ce``: cross-entropy (nats/token) of the GPT on commaVQ frames
  1000-1199 (trained on 0-899, checkpoint picked on 900-999); target: at least 0.2 nats
  below the count table of this run.
- ``gpt.commavq_bigram_baseline_ce``: that count table ("token given the previous frame's
  token at the same position", unigram back-off, alpha chosen on frames 900-999 after
  fitting 0-899, then refitted on 0-999), against the per-position unigram.
- ``gpt.kv_cache_speedup``: generating one frame (T tokens) after 3 context frames with
  the KV cache vs re-running the prefix for every token (ratio; frames/s in the note).
- ``gpt.train_flops_fraction``: training tokens/s x FLOPs per token (6 N + 12 n_layer
  n_embd context, :meth:`models.gpt.GPT.flops_per_token`) / this CPU's fp32 matmul
  FLOP/s (a 1024 x 1024 torch matmul timed in the same run).

Quick mode (CI) trains 12 steps, so its CE is far from the target.

Group ``gpt_synth`` (``make bench BENCH=gpt_synth``): the synthetic dataset's test split
(``work/dataset``, made by ``make dataset``; skipped when absent), through
:func:`models.gpt_eval.evaluate_dataset`, every baseline measured in the same run:

- ``gpt.traj_f1`` / ``gpt.traj_accuracy``: macro F1 and top-1 accuracy (the paper's micro
  F1) of the greedy trajectory token, judged against the best of: the most frequent
  training template, the past-token count table, and the nearest templates of the
  constant-velocity, constant-turn-rate and training-mean paths;
- ``gpt.traj_dtw``: mean DTW (metres, summed along the alignment) of the decoded predicted
  template vs the true ``traj_future``, judged against the best of constant velocity,
  constant turn rate, the training mean path, the past-token table and the most frequent
  template (ADE / FDE and the quantization floor in the note);
- ``gpt.traj_f1_mostfreq_baseline``, ``gpt.traj_dtw_mostfreq_baseline``,
  ``gpt.traj_dtw_cv_baseline``: those baselines' own values, for reference (the note of
  the last has the turning / stopping subsets);
- ``gpt.next_frame_psnr``: PSNR (dB) of the decoded greedy next frame (0.5 s ahead) vs the
  decoded ground-truth tokens, judged against copying the last input frame (the paper's
  Table 3 has the model above it);
- ``gpt.copy_last_frame_psnr``: that baseline, against copying the first input frame (1.5 s old).

- ``gpt.default_train_s``: wall time (s) of the default ``make train-gpt`` (``d3nav
  train-gpt --data work/dataset --out work/gpt-synth``, no size: the device's recipe,
  :func:`models.gpt_train.default_config`), target <= 60 min, ending with an evaluated
  ``finetune/best.pt``.

The model: ``work/gpt-synth/finetune/best.pt`` when it exists, has the dataset's
vocabulary, is newer than the dataset and was trained by this group's code (its wall time
is then read from ``bench-train.json`` beside it); otherwise the bench runs that default
command itself, timed from the outside (the agent benchmark drives with the model). The
note says which. Quick mode builds :mod:`tests.bench.quick_data`'s small dataset, trains a
``tiny`` model for a few steps and scores 12 windows: a smoke run, not a result.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from models.commavq import CommaVQRecipe, run_commavq
from models.gpt import GPT, normalise_weights, weighted_loss
from models.gpt_checkpoint import load_model
from models.gpt_data import frames_sequence
from models.gpt_sample import sample_frames
from pipelines.contracts.schema import Vocab
from tests.bench.harness import Figure, register
from tests.conftest import SHARED_DATA

REPO = Path(__file__).resolve().parents[2]
SYNTH_DATA = REPO / "work" / "dataset"
SYNTH_RUN = REPO / "work" / "gpt-synth"

log = logging.getLogger(__name__)


def matmul_flops(n: int = 1024, seconds: float = 1.0) -> float:
    """fp32 FLOP/s of an n x n torch matmul on this machine now (best of a few timed runs)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    best = 0.0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        for _ in range(5):
            a @ b
        best = max(best, 5 * 2 * n ** 3 / (time.perf_counter() - t0))
    return best


def train_tokens_per_s(model: GPT, batch: torch.Tensor, comp: torch.Tensor, steps: int = 4) -> float:
    """Tokens/s of forward + backward + AdamW steps of ``model`` on one batch (after a warm-up step)."""
    model = GPT(model.cfg)  # a fresh copy, so the trained weights are untouched
    model.train()
    opt = model.configure_optimizer(0.1, 1e-3, (0.9, 0.95), "cpu")
    w = normalise_weights((0.1, 0.9, 0.0))

    def step():
        loss, _ = weighted_loss(model(batch[:, :-1]), batch[:, 1:], comp[:, 1:].long(), w)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch[:, :-1].numel() / (time.perf_counter() - t0)


@torch.no_grad()
def generation_times(model: GPT, prefix: torch.Tensor, repeats: int = 1) -> tuple[float, float]:
    """Seconds to generate one frame after ``prefix`` with and without the KV cache."""
    out = []
    for cache in (True, False):
        sample_frames(model, prefix, 1, use_cache=cache, generator=torch.Generator().manual_seed(0))  # warm-up
        t0 = time.perf_counter()
        for _ in range(repeats):
            sample_frames(model, prefix, 1, use_cache=cache, generator=torch.Generator().manual_seed(0))
        out.append((time.perf_counter() - t0) / repeats)
    return out[0], out[1]


GPT_SOURCES = ["models/gpt.py", "models/gpt_train.py", "models/gpt_loop.py", "models/gpt_checkpoint.py",
               "models/commavq.py", "models/gpt_data.py", "models/gpt_sample.py"]


@register("gpt", figures=["gpt.commavq_heldout_ce", "gpt.commavq_bigram_baseline_ce", "gpt.kv_cache_speedup",
                          "gpt.train_flops_fraction"], sources=GPT_SOURCES, needs=["commavq"])
def bench_gpt(quick: bool) -> list[Figure]:
    path = SHARED_DATA / "commavq" / "tokens.npy"
    if not path.is_file():
        log.warning("gpt benchmark skipped: %s is absent (reference data lives outside the repo)", path)
        return []
    torch.set_num_threads(2)
    recipe = CommaVQRecipe()
    if quick:
        recipe = dataclasses.replace(recipe, train=dataclasses.replace(
            recipe.train, max_steps=12, eval_interval=6, checkpoint_interval=6, patience=None, max_time_s=300.0))
    recipe = dataclasses.replace(recipe, train=dataclasses.replace(recipe.train, progress=False))
    with tempfile.TemporaryDirectory(prefix="bench_gpt_") as tmp:
        r = run_commavq(path, tmp, recipe)
        model = load_model(r["checkpoint"])
    figs = []
    margin_note = (f"GPT '{recipe.size}' ({r['params'] / 1e6:.2f} M parameters, {r['seq_len']}-token windows of "
                   f"{recipe.frames} frames), {r['steps']} steps ({r['status']}; best at step {r['best_step']}) in "
                   f"{r['train_s']:.0f} s on this CPU; trained on frames 0-899, checkpoint chosen on 900-999, scored "
                   f"on 1000-1199 with {recipe.frames - 1} frames of context; baseline = the count table of this run "
                   f"(target = its CE - 0.2 nats){'; QUICK mode: 12 steps' if quick else ''}")
    figs.append(Figure("gpt.commavq_heldout_ce", r["model_ce"], "nats",
                       baselines={"count table": r["bigram_ce"], "per-position unigram": r["per_position_unigram_ce"]},
                       better="lower", target=r["bigram_ce"] - 0.2, target_op="<=", note=margin_note))
    figs.append(Figure("gpt.commavq_bigram_baseline_ce", r["bigram_ce"], "nats", baseline=r["per_position_unigram_ce"],
                       baseline_name="per-position unigram",
                       note=f"previous-frame same-position count table, add-one unigram back-off with alpha="
                            f"{r['bigram_alpha']} (chosen on frames 900-999), fitted on 0-999, scored on 1000-1199"))

    tokens = np.load(path)
    seq, comp = frames_sequence(Vocab(1024, 0), tokens[1000 - recipe.frames + 1: 1001], 1)
    prefix = torch.from_numpy(seq[: (recipe.frames - 1) * (tokens.shape[1] + 1)])[None]
    t_cached, t_full = generation_times(model, prefix, repeats=1)
    figs.append(Figure("gpt.kv_cache_speedup", t_full / t_cached, "x", baseline=1.0, baseline_name="uncached",
                       target=2.0, target_op=">=",
                       note=f"one {tokens.shape[1]}-token frame after {recipe.frames - 1} context frames, batch 1: "
                            f"{1 / t_cached:.2f} frames/s cached vs {1 / t_full:.3f} frames/s re-running the prefix"))

    batch = torch.from_numpy(np.stack([frames_sequence(Vocab(1024, 0), tokens[s: s + recipe.frames], 1)[0]
                                       for s in range(0, 16 * 7, 7)]))
    cb = torch.from_numpy(np.stack([frames_sequence(Vocab(1024, 0), tokens[s: s + recipe.frames], 1)[1]
                                    for s in range(0, 16 * 7, 7)]))
    peak = matmul_flops(seconds=0.3 if quick else 1.0)
    tps = train_tokens_per_s(model, batch, cb, steps=2 if quick else 4)
    fpt = model.flops_per_token(batch.shape[1] - 1)
    figs.append(Figure("gpt.train_flops_fraction", tps * fpt / peak, "fraction", baseline=1.0,
                       baseline_name="fp32 matmul peak",
                       note=f"{tps:.0f} training tokens/s x {fpt / 1e6:.2f} MFLOP/token = {tps * fpt / 1e9:.1f} GFLOP/s "
                            f"vs a 1024x1024 matmul's {peak / 1e9:.0f} GFLOP/s (batch 16 x {batch.shape[1] - 1} "
                            f"tokens, fp32, 2 threads)"))
    return figs


CODE_TAG = "bench-code.txt"  # beside the run: the code fingerprint of the group that trained it
TRAIN_RECORD = "bench-train.json"  # beside the run: the command that trained it and its wall time


def _reusable_checkpoint(ckpt: Path, data: Path, run: Path = SYNTH_RUN, group: str = "gpt_synth") -> str | None:
    """Why ``ckpt`` cannot be reused for ``data`` (None = it can): it must exist, have been
    trained by this benchmark on the current code (its group's code fingerprint), be a
    fine-tuned model with the dataset's vocabulary and be newer than the dataset."""
    from models.gpt import GPTConfig, WorldModelError
    from models.gpt_checkpoint import load_checkpoint
    from models.gpt_data import check_vocab, read_info
    from tests.bench.provenance import code_fingerprint

    if not ckpt.is_file():
        return f"{ckpt} does not exist"
    tag = run / CODE_TAG
    if not tag.is_file() or tag.read_text().strip() != code_fingerprint(group):
        return f"{ckpt} was trained by other code than this commit's (no or another {CODE_TAG})"
    info = read_info(data)
    try:
        cfg = GPTConfig.from_dict(load_checkpoint(ckpt)["model_config"])
        check_vocab(info.vocab, info.tokens_per_frame, cfg, str(data), str(ckpt))
    except WorldModelError as e:
        return str(e)
    if not cfg.traj_slots:
        return f"{ckpt} is a pre-training checkpoint"
    if ckpt.stat().st_mtime < (data / "meta" / "info.json").stat().st_mtime:
        return f"{ckpt} is older than {data}/meta/info.json (trained on another build)"
    return None


def run_training(data: Path, run: Path, group: str, command: str, extra: list[str], why: str) -> tuple[dict, float]:
    """Run ``d3nav train-gpt --data data --out run [extra]`` as a user would (a fresh ``run``:
    a non-reusable one is never resumed), timed from the outside; tag ``run`` with ``group``'s
    code fingerprint and record ``command`` and the wall time beside it. (summary, seconds)."""
    from tests.bench.provenance import code_fingerprint

    if run.exists():
        shutil.rmtree(run)
    cmd = [sys.executable, "-m", "pipelines.cli", "train-gpt", "--data", str(data), "--out", str(run), *extra,
           "--no-progress"]
    log.info("%s: %s (%s)", group, " ".join(cmd), why)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "2"})
    train_s = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"d3nav train-gpt failed ({r.returncode}): {r.stderr[-2000:]}")
    summary = json.loads(r.stdout)
    if not (run / "finetune" / "best.pt").is_file():
        raise RuntimeError(f"d3nav train-gpt wrote no fine-tuned checkpoint: status {summary.get('status')}")
    steps = f"{summary['pretrain']['step']} + {summary['finetune']['step']}"
    (run / CODE_TAG).write_text(code_fingerprint(group) + "\n")
    (run / TRAIN_RECORD).write_text(json.dumps({"command": command, "wall_s": train_s, "steps": steps,
                                                "plan": summary.get("plan")}, indent=1) + "\n")
    return summary, train_s


@register("gpt_synth", figures=["gpt.default_train_s", "gpt.traj_f1", "gpt.traj_accuracy", "gpt.traj_f1_mostfreq_baseline", "gpt.traj_dtw",
                                "gpt.traj_dtw_mostfreq_baseline", "gpt.traj_dtw_cv_baseline", "gpt.next_frame_psnr",
                                "gpt.copy_last_frame_psnr"],
          # only when the test split has windows with a stop for a visible cause ahead (the
          # dataset's cause column; the quick smoke data has none)
          optional=["gpt.stop_cause_dtw_ratio_vs_cv"],
          # not tests/bench/quick_data.py: the quick (smoke) input never makes a stored figure
          sources=[*GPT_SOURCES, "models/gpt_eval.py", "models/eval_windows.py", "models/next_frame.py",
                   "models/traj_metrics.py", "models/traj_baselines.py", "models/trajectory_quantizer.py",
                   "models/vqvae.py", "models/vqvae_config.py"])
def bench_gpt_synth(quick: bool) -> list[Figure]:
    from models.gpt_eval import evaluate_dataset
    from models.gpt_train import cpu_recipe, train_gpt

    if quick:  # a smoke run on the small quick dataset, never the reported figures
        from tests.bench.quick_data import quick_dataset

        data = quick_dataset()
    else:
        data = SYNTH_DATA
        if not (data / "meta" / "info.json").is_file():
            log.warning("gpt_synth benchmark skipped: %s is absent (make dataset)", data)
            return []
    torch.set_num_threads(2)
    recipe = cpu_recipe(quick)
    ckpt = SYNTH_RUN / "finetune" / "best.pt"
    why = "quick mode" if quick else _reusable_checkpoint(ckpt, data)
    train_s = None
    with tempfile.TemporaryDirectory(prefix="bench_gpt_synth_") as tmp:
        if why is None:
            rec = json.loads((SYNTH_RUN / TRAIN_RECORD).read_text()) if (SYNTH_RUN / TRAIN_RECORD).is_file() else {}
            train_s = rec.get("wall_s")
            source = (f"reused {ckpt.relative_to(REPO)} (dataset vocabulary, newer than the dataset; trained by "
                      f"`{rec.get('command', '?')}` in {train_s or float('nan'):.0f} s)")
        elif quick:
            t0 = time.perf_counter()
            train_gpt(data, Path(tmp), recipe)
            train_s = time.perf_counter() - t0
            ckpt = Path(tmp) / "finetune" / "best.pt"
            source = f"QUICK recipe (train_gpt in-process, not the default command), {train_s:.0f} s"
        else:
            # the default `make train-gpt` (d3nav train-gpt with no size: the device's recipe), into
            # work/gpt-synth (the agent benchmark drives with it), timed from the outside
            command = "d3nav train-gpt --data work/dataset --out work/gpt-synth"
            summary, train_s = run_training(data, SYNTH_RUN, "gpt_synth", command, [], why)
            cut = "; cut short: " + " / ".join(summary["cut_short"]) if summary.get("cut_short") else ""
            plan = summary.get("plan") or {}
            source = (f"trained in this run ({why}) by `{command}` (the default of make train-gpt): "
                      f"{summary['pretrain']['step']} + {summary['finetune']['step']} steps, {train_s:.0f} s wall "
                      f"(its plan estimated {plan.get('estimate_s', float('nan')):.0f} s){cut}")
        from pipelines.manifest import dataset_tokenizer

        res = evaluate_dataset(ckpt, data, dataset_tokenizer(data), "test", recipe.n_in, recipe.n_out, recipe.stride_s,
                               max_windows=12 if quick else None, speed_repeats=1 if quick else 3, threads=2)
    tr, sub, nf, sp = res["traj"], res["subsets"], res["next_frame"], res["speed"]
    mc = res["model_config"]
    head = (f"test split ({', '.join(res['recordings'])}; {res['windows']} windows of {recipe.n_in}+{recipe.n_out} "
            f"frames {recipe.stride_s} s apart), model '{recipe.size}' ({mc['n_layer']} layers x {mc['n_embd']}), "
            f"{source}{'; QUICK mode: a smoke run' if quick else ''}")

    def dtw_line(name: str) -> str:
        s = sub[name]
        return (f"{name} (n={s['n']}): model {s['model']:.1f}, mostfreq {s['mostfreq']:.1f}, cv {s['cv']:.1f}, "
                f"ctrv {s['ctrv']:.1f}, past-table {s['past_table']:.1f}, mean path {s['mean_path']:.1f} m"
                if s["n"] else f"{name}: none")

    subsets_note = (f"DTW on subsets ({sub['definition']}): " + "; ".join(dtw_line(k) for k in
                    ("turning", "stopping", "turning_or_stopping", "cause_stop", "cause_turn", "cause_free")
                    if k in sub))
    others = (f"ground-truth template (quantization floor) {tr['oracle_template']['dtw_m']:.1f} m; ADE / FDE model "
              f"{tr['model']['ade_m']:.2f} / {tr['model']['fde_m']:.2f} m, constant velocity {tr['cv']['ade_m']:.2f} / "
              f"{tr['cv']['fde_m']:.2f} m, constant turn rate {tr['ctrv']['ade_m']:.2f} / {tr['ctrv']['fde_m']:.2f} m")
    speed = (f"{sp['traj_per_s_batch1']:.1f} trajectory predictions/s at batch 1 ({sp['traj_per_s_batched']:.0f}/s "
             f"batched)" + (f", {sp['frames_per_s_batch1']:.2f} next frames/s at batch 1 "
                            f"({sp['frames_per_s_batched']:.1f}/s batched)" if "frames_per_s_batch1" in sp else "")
             + f" (batch 1 on {sp['threads_batch1']} torch thread(s), batched on {sp['threads_batched']})")
    # every competitor scored on the same windows: paths by DTW, tokens by F1 / accuracy (a path
    # baseline's token is its nearest template)
    dtw_comp = {"constant velocity": tr["cv"]["dtw_m"], "constant turn rate": tr["ctrv"]["dtw_m"],
                "training mean path": tr["mean_path"]["dtw_m"], "past-token table": tr["past_table"]["dtw_m"],
                "most frequent template": tr["mostfreq"]["dtw_m"]}

    def token_comp(key: str) -> dict[str, float]:
        return {"most frequent template": tr["mostfreq"][key], "past-token table": tr["past_table"][key],
                "constant velocity's nearest template": tr["cv"][f"{key}_nearest_template"],
                "constant turn rate's nearest template": tr["ctrv"][f"{key}_nearest_template"],
                "training mean path's nearest template": tr["mean_path"][f"{key}_nearest_template"]}

    figs = []
    if train_s is not None:
        figs.append(Figure("gpt.default_train_s", train_s, "s", target=3600.0, target_op="<=", better="lower",
                           note=f"wall time of the default `make train-gpt` on this machine after `make dataset` (the "
                                f"device's recipe, its plan's probe included), ending with an evaluated "
                                f"finetune/best.pt; {source}"))
    figs += [
        Figure("gpt.traj_f1", tr["model"]["f1"], "macro F1", baselines=token_comp("f1"), better="higher",
               note=f"{head}; greedy template after one KV-cached pass over the input frames; {speed}"),
        Figure("gpt.traj_accuracy", tr["model"]["accuracy"], "top-1 accuracy", baselines=token_comp("accuracy"),
               better="higher",
               note=f"{head}; top-1 template accuracy (the paper's micro F1 = precision); greedy template"),
        Figure("gpt.traj_f1_mostfreq_baseline", tr["mostfreq"]["f1"], "macro F1",
               note=f"template {tr['mostfreq']['template']}, the most frequent future template of the training windows"),
        Figure("gpt.traj_dtw", tr["model"]["dtw_m"], "m", baselines=dtw_comp, better="lower",
               note=f"{head}; decoded template vs the row's traj_future (8 waypoints, 4 s); {others}"),
        Figure("gpt.traj_dtw_mostfreq_baseline", tr["mostfreq"]["dtw_m"], "m",
               note="the most frequent training template's path, on the same windows"),
        Figure("gpt.traj_dtw_cv_baseline", tr["cv"]["dtw_m"], "m",
               note=f"last step of the row's traj_past (the causal odometry's past path) repeated; {subsets_note}"),
    ]
    stop = sub.get("cause_stop")
    if stop and stop["n"] and stop["cv"]:
        figs.append(Figure(
            "gpt.stop_cause_dtw_ratio_vs_cv", stop["model"] / stop["cv"], "x", target=0.8, target_op="<=",
            better="lower", baselines={"constant turn rate / constant velocity": stop["ctrv"] / stop["cv"],
                                       "past-token table / constant velocity": stop["past_table"] / stop["cv"]},
            note=f"{head}; DTW of the model over constant velocity's on the {stop['n']} test windows with a stop "
                 f"for a visible cause ahead (the dataset's cause column: a pedestrian crossing or a vehicle "
                 f"standing in the way within the 4 s horizon): model {stop['model']:.1f} m, constant velocity "
                 f"{stop['cv']:.1f} m. Target from #22: at least 20 % better than constant velocity"))
    if nf.get("skipped") is None:
        m, c = nf["model"], nf["copy_last"]
        figs.append(Figure("gpt.next_frame_psnr", m["psnr_db"], "dB",
                           baselines={"copy last input frame": c["psnr_db"]}, better="higher",
                           note=f"{nf['sampling']} first output frame ({nf['horizon_s']:.1f} s after the last input "
                                f"frame) decoded by the dataset's tokenizer vs its decoded ground-truth tokens (RMSE "
                                f"{m['rmse']:.4f} vs {c['rmse']:.4f}; token accuracy {m['token_accuracy']:.3f} vs "
                                f"{c['token_accuracy']:.3f}); {speed}"))
        cf = nf.get("copy_first")
        figs.append(Figure("gpt.copy_last_frame_psnr", c["psnr_db"], "dB",
                           baseline=cf["psnr_db"] if cf else None,
                           baseline_name=f"copy first input frame ({cf['age_s']:.1f} s old)" if cf else None,
                           note="decoded last input frame vs the decoded ground-truth tokens of the next frame"))
    else:
        log.warning("gpt_synth: next-frame figures skipped: %s", nf["skipped"])
    return figs
