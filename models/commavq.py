"""The GPT on commaVQ's real tokens (:func:`run_commavq`) and the count-table baselines it
is compared with, fitted in the same run (per-position unigram, "token given the
previous frame's token at the same position").
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from models.gpt import GPTConfig, WorldModelError, grid_of
from models.gpt_checkpoint import load_model
from models.gpt_data import TokenArrayWindows, VocabMismatchError
from models.gpt_loop import TrainConfig, evaluate, train
from pipelines.contracts.schema import Vocab

# ---------------------------------------------------------------- count-table baselines


def unigram(tokens: np.ndarray, vocab: int, add: float = 1.0) -> np.ndarray:
    """Add-``add`` smoothed unigram distribution (V,) of the tokens."""
    u = np.bincount(np.asarray(tokens).ravel(), minlength=vocab).astype(np.float64) + add
    return u / u.sum()


def per_position_unigram_ce(tokens: np.ndarray, fit: slice, test: slice, vocab: int, add: float = 1.0) -> float:
    """Mean nats of the test frames under a per-position add-``add`` unigram fitted on the fit frames."""
    tr, te = np.asarray(tokens)[fit], np.asarray(tokens)[test]
    counts = np.stack([np.bincount(tr[:, j], minlength=vocab) for j in range(tr.shape[1])]).astype(np.float64) + add
    p = counts / counts.sum(1, keepdims=True)
    return float(-np.log(p[np.arange(te.shape[1])[None], te]).mean())


class CountTable:
    """p(x | c) for c = the previous frame's token at the same position, with unigram back-off.

    ``p(x | c) = (n(c, x) + alpha * u(x)) / (n(c) + alpha)`` where ``n`` counts the
    (previous-frame token, token) pairs at the same position in the fit frames and
    ``u`` is their add-one unigram (an unseen ``c`` gives ``u``).
    """

    def __init__(self, vocab: int, alpha: float = 30.0):
        self.vocab, self.alpha = vocab, alpha
        self.counts = np.zeros((vocab, vocab), dtype=np.float64)
        self.uni = np.full(vocab, 1.0 / vocab)

    def fit(self, tokens: np.ndarray) -> CountTable:
        """``tokens``: (N, T) consecutive frames; pairs (frame f-1, frame f) for f in 1..N-1."""
        t = np.asarray(tokens)
        self.counts[:] = 0
        np.add.at(self.counts, (t[:-1].ravel(), t[1:].ravel()), 1.0)
        self.uni = unigram(t, self.vocab)
        return self

    def fit_pairs(self, prev: np.ndarray, cur: np.ndarray) -> CountTable:
        """Fit on (previous-frame token, token) pairs at the same position: ``prev`` and ``cur``
        of one shape (e.g. (W, F - 1, T) of windows' frames 0..F-2 and 1..F-1)."""
        prev, cur = np.asarray(prev).ravel(), np.asarray(cur).ravel()
        self.counts[:] = 0
        np.add.at(self.counts, (prev, cur), 1.0)
        self.uni = unigram(np.concatenate([prev, cur]), self.vocab)
        return self

    def prob(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        n = self.counts.sum(1)
        return (self.counts[prev, cur] + self.alpha * self.uni[cur]) / (n[prev] + self.alpha)

    def ce(self, tokens: np.ndarray, start: int, stop: int) -> float:
        """Mean nats of frames [start, stop) of ``tokens``, each given frame f - 1 (start >= 1)."""
        t = np.asarray(tokens)
        if start < 1:
            raise WorldModelError("the count table scores a frame given the one before it: start must be >= 1")
        return float(-np.log(self.prob(t[start - 1: stop - 1].ravel(), t[start:stop].ravel())).mean())


def choose_alpha(tokens: np.ndarray, fit_stop: int, val_stop: int, vocab: int,
                 grid: tuple[float, ...] = (1, 3, 10, 20, 30, 50, 100)) -> tuple[float, dict]:
    """Back-off weight of :class:`CountTable` with the least CE on frames [fit_stop, val_stop)
    when fitted on [0, fit_stop): the baseline is tuned on training frames only."""
    table = CountTable(vocab).fit(np.asarray(tokens)[:fit_stop])
    scores = {}
    for a in grid:
        table.alpha = a
        scores[a] = table.ce(tokens, fit_stop, val_stop)
    return min(scores, key=scores.get), scores


def windows_count_table_ce(train_frames: np.ndarray, val_frames: np.ndarray, test_frames: np.ndarray,
                           n_in: int, vocab: int, grid: tuple[float, ...] = (1, 3, 10, 30, 100, 300)) -> dict:
    """The count table of a dataset's windows: fitted on every consecutive frame pair of the
    training windows ``train_frames`` (W, F, T), the back-off weight chosen on the
    validation windows' output frames, and scored (mean nats per token) on the test
    windows' output frames ``[n_in, F)``, each given the window frame before it: the tokens
    a GPT's teacher-forced ``video`` CE scores on the same windows."""

    def out_pairs(fr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fr = np.asarray(fr, np.int64)
        return fr[:, n_in - 1:-1], fr[:, n_in:]

    tr = np.asarray(train_frames, np.int64)
    table = CountTable(vocab).fit_pairs(tr[:, :-1], tr[:, 1:])
    scores = {}
    for a in grid:
        table.alpha = a
        p, c = out_pairs(val_frames)
        scores[a] = float(-np.log(table.prob(p.ravel(), c.ravel())).mean())
    table.alpha = min(scores, key=scores.get)
    p, c = out_pairs(test_frames)
    return {"ce": float(-np.log(table.prob(p.ravel(), c.ravel())).mean()), "alpha": table.alpha,
            "val_ce_by_alpha": scores, "n_tokens": int(c.size)}


# ---------------------------------------------------------------- commaVQ: real tokens


@dataclass
class CommaVQRecipe:
    """Training on commaVQ's (1200, 128) tokens within a CPU budget of 15 min (``train.max_time_s``;
    measured figures in the docstring of :func:`run_commavq`). Frames [0, fit_stop) train, [fit_stop, train_stop) pick the checkpoint (early
    stopping), [train_stop, N) are the held-out test (never used to choose anything)."""

    fit_stop: int = 900  # frames 0-899 fit the model
    train_stop: int = 1000  # frames 900-999: held-out part of the training frames for early stopping
    frames: int = 4  # window: 1 + history_frames frames, so the last frame sees a 3-frame history
    size: str = "cpu"  # 4 layers x 128 wide, 4 heads: ~0.95 M parameters for 0.1 M training tokens
    history_frames: int = 3  # same-cell tokens of the last 3 frames (GPTConfig)
    dropout: float = 0.1  # embedding and residual dropout (attention dropout off: it forces the slow math kernel on CPU)
    loss_weights: tuple[float, float, float] = (0.1, 0.9, 0.0)  # first frame (no history) vs the rest; no trajectories
    train: TrainConfig = field(default_factory=lambda: TrainConfig(
        max_steps=400, batch_size=16, lr=3e-3, warmup_steps=30, weight_decay=0.1, eval_interval=25,
        checkpoint_interval=25, patience=4, max_time_s=900.0, eval_batch_size=50, threads=2))


def run_commavq(tokens_path: str | Path, out_dir: str | Path, recipe: CommaVQRecipe | None = None,
                resume: bool = False) -> dict:
    """Train the GPT on commaVQ frames 0-999 and report held-out CE on frames 1000-1199.

    Baselines in the same run, fitted on frames 0-999: the per-position unigram and the
    count table of "token given the previous frame's token at the same position" with
    unigram back-off (its ``alpha`` chosen on frames 900-999 after fitting on 0-899).
    The model sees every test frame with the ``frames - 1`` frames before it as context,
    as the table sees frame f - 1.

    ``history_frames`` matters: without it (a plain GPT that must find the previous
    frames' cell through attention) the same budget ends near the unigram. Measured
    figures: ``tests/bench/RESULTS.md`` (group ``gpt``).
    """
    recipe = recipe or CommaVQRecipe()
    out_dir = Path(out_dir)
    tokens_path = Path(tokens_path)
    if not tokens_path.is_file():
        raise WorldModelError(f"{tokens_path}: not found; expected commaVQ tokens, a .npy of (frames, 128) integers")
    try:
        tokens = np.load(tokens_path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise WorldModelError(f"{tokens_path}: not a readable .npy array ({e}); expected commaVQ tokens, "
                              "(frames, 128) integers") from None
    if not isinstance(tokens, np.ndarray) or tokens.ndim != 2:
        raise WorldModelError(f"{tokens_path}: expected (frames, T) tokens, got "
                              f"{getattr(tokens, 'shape', type(tokens).__name__)}")
    if not np.issubdtype(tokens.dtype, np.integer):
        raise WorldModelError(f"{tokens_path}: tokens are {tokens.dtype}; expected integers")
    n, t = tokens.shape
    if n < recipe.train_stop + recipe.frames:
        raise WorldModelError(f"{tokens_path}: {n} frames; the recipe trains on frames [0, {recipe.fit_stop}), "
                              f"selects on [{recipe.fit_stop}, {recipe.train_stop}) and tests after that, so it "
                              f"needs at least {recipe.train_stop + recipe.frames} frames")
    v_img = 1024
    if tokens.min() < 0 or tokens.max() >= v_img:
        raise VocabMismatchError(f"{tokens_path}: token values [{tokens.min()}, {tokens.max()}] vs commaVQ's V_img=1024")
    vocab = Vocab(image_vocab=v_img, traj_vocab=0)
    grid_h, grid_w = grid_of({}, t)
    f = recipe.frames
    model_cfg = GPTConfig.from_size(recipe.size, image_vocab=v_img, traj_vocab=0, tokens_per_frame=t, grid_h=grid_h,
                                    grid_w=grid_w, traj_slots=False, block_size=f * (t + 1), max_frames=f,
                                    dropout_emb=recipe.dropout, dropout_resid=recipe.dropout, dropout_attn=0.0,
                                    history_frames=recipe.history_frames)
    train_src = TokenArrayWindows(tokens, vocab, f, 0, recipe.fit_stop, n_in=1)
    val_src = TokenArrayWindows(tokens, vocab, f, recipe.fit_stop, recipe.train_stop, last_only=True)
    test_src = TokenArrayWindows(tokens, vocab, f, recipe.train_stop, n, last_only=True)
    tcfg = dataclasses.replace(recipe.train, loss_weights=recipe.loss_weights)

    t0 = time.perf_counter()
    alpha, alpha_scores = choose_alpha(tokens, recipe.fit_stop, recipe.train_stop, v_img)
    table = CountTable(v_img, alpha).fit(tokens[: recipe.train_stop])
    bigram = table.ce(tokens, recipe.train_stop, n)
    ppu = per_position_unigram_ce(tokens, slice(0, recipe.train_stop), slice(recipe.train_stop, n), v_img)
    t_base = time.perf_counter() - t0

    result = train(model_cfg, tcfg, train_src, val_src, out_dir, resume=resume)
    if result.best_checkpoint is None:
        raise WorldModelError(f"commaVQ training wrote no checkpoint: {result.message}")
    model = load_model(result.best_checkpoint)
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    test = evaluate(model, test_src, recipe.loss_weights, tcfg.eval_batch_size)
    val = evaluate(model, val_src, recipe.loss_weights, tcfg.eval_batch_size)
    return {
        "model_ce": test["ce"], "model_ppl": test["ppl"], "model_val_ce": val["ce"],
        "bigram_ce": bigram, "bigram_alpha": alpha, "bigram_alpha_scores": {str(k): v for k, v in alpha_scores.items()},
        "per_position_unigram_ce": ppu, "margin": bigram - test["ce"],
        "steps": result.step, "best_step": result.best_step, "status": result.status, "message": result.message,
        "train_s": result.elapsed_s, "baseline_s": t_base, "tokens_per_s": result.tokens_per_s,
        "params": model.num_params(), "flops_per_token": model.flops_per_token(train_src.seq_len - 1),
        "seq_len": train_src.seq_len, "model_config": model_cfg.to_dict(), "train_config": dataclasses.asdict(tcfg),
        "history": result.history, "test_tokens": test["n_video"] + test["n_image"], "checkpoint": result.best_checkpoint,
    }
