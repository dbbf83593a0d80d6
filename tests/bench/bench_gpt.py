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

Quick mode (CI) trains a few dozen steps, so its CE is far from the target.
The synthetic-dataset figures (trajectory macro F1, DTW against the most-frequent and
constant-velocity baselines, next-frame PSNR) need the dataset and the tokenizer's
decoder, which do not exist yet; their functions are in ``models/gpt_train.py`` and
tested on small inputs.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import time

import numpy as np
import torch

from models.gpt import GPT, normalise_weights, sample_frames, weighted_loss
from models.gpt_data import frames_sequence
from models.gpt_train import CommaVQRecipe, load_model, run_commavq
from pipelines.schema import Vocab
from tests.bench.harness import Figure, register
from tests.conftest import SHARED_DATA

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


@register("gpt")
def bench_gpt(quick: bool) -> list[Figure]:
    path = SHARED_DATA / "commavq" / "tokens.npy"
    if not path.is_file():
        log.warning("gpt benchmark skipped: %s is absent (reference data lives outside the repo)", path)
        return []
    torch.set_num_threads(2)
    recipe = CommaVQRecipe()
    if quick:
        recipe = dataclasses.replace(recipe, train=dataclasses.replace(
            recipe.train, max_steps=30, eval_interval=10, checkpoint_interval=10, patience=None, max_time_s=300.0))
    recipe = dataclasses.replace(recipe, train=dataclasses.replace(recipe.train, progress=False))
    with tempfile.TemporaryDirectory(prefix="bench_gpt_") as tmp:
        r = run_commavq(path, tmp, recipe)
        model = load_model(r["checkpoint"])
    figs = []
    margin_note = (f"GPT '{recipe.size}' ({r['params'] / 1e6:.2f} M parameters, {r['seq_len']}-token windows of "
                   f"{recipe.frames} frames), {r['steps']} steps ({r['status']}; best at step {r['best_step']}) in "
                   f"{r['train_s']:.0f} s on this CPU; trained on frames 0-899, checkpoint chosen on 900-999, scored "
                   f"on 1000-1199 with {recipe.frames - 1} frames of context; baseline = the count table of this run "
                   f"(target = its CE - 0.2 nats){'; QUICK mode: a few dozen steps' if quick else ''}")
    figs.append(Figure("gpt.commavq_heldout_ce", r["model_ce"], "nats", baseline=r["bigram_ce"],
                       baseline_name="count table", target=r["bigram_ce"] - 0.2, target_op="<=", note=margin_note))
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
    peak = matmul_flops()
    tps = train_tokens_per_s(model, batch, cb, steps=2 if quick else 4)
    fpt = model.flops_per_token(batch.shape[1] - 1)
    figs.append(Figure("gpt.train_flops_fraction", tps * fpt / peak, "fraction", baseline=1.0,
                       baseline_name="fp32 matmul peak",
                       note=f"{tps:.0f} training tokens/s x {fpt / 1e6:.2f} MFLOP/token = {tps * fpt / 1e9:.1f} GFLOP/s "
                            f"vs a 1024x1024 matmul's {peak / 1e9:.0f} GFLOP/s (batch 16 x {batch.shape[1] - 1} "
                            f"tokens, fp32, 2 threads)"))
    return figs
