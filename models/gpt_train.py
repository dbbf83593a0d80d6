"""Training the GPT world model on a dataset folder: the paper's two phases, the recipe
of the default synthetic build, and the command line.

``train_gpt(data_dir, out_dir, cfg)`` is the paper's two phases on a dataset folder:
pre-training on image tokens (frames-only windows, image + video loss), then
fine-tuning from the pre-trained weights with the trajectory tokens (DESIGN.md
windows, all three losses). ``main(argv)`` (``python -m models.gpt_train``) is the
command line, wired as ``d3nav train-gpt``; ``--commavq`` runs
:func:`models.commavq.run_commavq` (commaVQ's real tokens against the count-table
baselines).

One phase of training is :func:`models.gpt_loop.train` (the loop, the held-out
cross-entropy :func:`models.gpt_loop.evaluate`); checkpoints are
:mod:`models.gpt_checkpoint`; the trajectory and frame metrics and baselines
:mod:`models.traj_metrics`, :mod:`models.traj_baselines` and :mod:`models.next_frame`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from models.commavq import CommaVQRecipe, CountTable, run_commavq, unigram
from models.gpt import GPT, GPTConfig, WorldModelError, grid_of
from models.gpt_checkpoint import load_checkpoint, load_model
from models.gpt_data import (
    DatasetError,
    ShardWindows,
    check_vocab,
    dataset_quantizer,
    layout_len,
    read_info,
)
from models.gpt_loop import TrainConfig, device_dtype, evaluate, train
from models.gpt_plan import (
    GPU_TIME_S,
    TrainPlan,
    choose_gpu_size,
    fit_phase_steps,
    probe_phase,
    split_budget,
    trials_reason,
)

log = logging.getLogger(__name__)


class NonFiniteLossError(WorldModelError):
    """Raised by :func:`main` when training stopped on a NaN / inf loss."""


# ---------------------------------------------------------------- two phases on a dataset folder


@dataclass
class GPTTrainConfig:
    size: str = "XS"  # named size (models.gpt.SIZES)
    n_in: int = 3  # input frames (3 to 6)
    n_out: int = 3  # output frames (3 to 6)
    stride_s: float = 0.5  # seconds between the frames of a window (a whole number of frames at the dataset's fps)
    block_size: int = 4096  # model context (the window must fit)
    dropout: float = 0.1  # embedding, residual and attention dropout, unless set one by one below
    dropout_emb: float | None = None  # the paper's D_E (None = dropout)
    dropout_resid: float | None = None  # the paper's D_R (None = dropout)
    dropout_attn: float | None = None  # the paper's D_A (None = dropout)
    history_frames: int = 3  # GPTConfig.history_frames
    traj_history: bool = True  # GPTConfig.traj_history (the future-trajectory slot's history)
    # GPTConfig.traj_prior: the future-trajectory logits start from the training windows' count table
    # "future template given the last input frame's past template" (fit_trajectory_prior)
    traj_prior: bool = False
    # Cross-fitting of that prior in training (crossfit_trajectory_prior): with n >= 2 each training
    # window's prior row comes from the table fitted without its recording's fold (recordings dealt
    # into min(n, recordings) folds), as a test drive's comes from a table that never saw it; 0 = the
    # table of all training windows, the window itself included
    traj_prior_folds: int = 0
    train_split: str = "train"
    val_split: str = "validation"
    # train on only these recordings of the train split (None = all of them; a data-scaling run's share)
    train_recordings: list[str] | None = None
    pretrain: TrainConfig = field(default_factory=lambda: TrainConfig(loss_weights=(0.3, 0.7, 0.0)))
    finetune: TrainConfig = field(default_factory=lambda: TrainConfig(max_steps=1000, lr=3e-4, warmup_steps=50))
    # The whole run's wall-clock budget, seconds (both phases, shared by models.gpt_plan.split_budget;
    # None = each phase's own pretrain / finetune max_time_s, if any). Per invocation: a re-run resumes.
    max_time_s: float | None = None
    # Steps from the data and the budget (models.gpt_plan.fit_phase_steps): (pre-training, fine-tuning)
    # passes over each phase's training windows, fewer where the budget cannot hold them, so that each
    # learning-rate schedule ends with its phase. None = the phases' max_steps as given.
    epochs: tuple[float, float] | None = None
    # Of the budget, the fine-tuning phase's share when steps are fitted (the trajectory is learnt there).
    finetune_share: float = 0.5

    def dropouts(self) -> dict[str, float]:
        """The model's three dropout rates (GPTConfig fields)."""
        return {"dropout_emb": self.dropout if self.dropout_emb is None else self.dropout_emb,
                "dropout_resid": self.dropout if self.dropout_resid is None else self.dropout_resid,
                "dropout_attn": self.dropout if self.dropout_attn is None else self.dropout_attn}

    @classmethod
    def from_dict(cls, d: dict) -> GPTTrainConfig:
        d = dict(d)
        for k in ("pretrain", "finetune"):
            if k in d and isinstance(d[k], dict):
                d[k] = TrainConfig.from_dict(d[k])
        if d.get("epochs") is not None:
            d["epochs"] = tuple(d["epochs"])
        return cls(**d)


def read_train_config(path: str | Path) -> GPTTrainConfig:
    """A :class:`GPTTrainConfig` from a JSON file (e.g. a run's ``recipe.json``); a
    :class:`WorldModelError` naming the file when it is missing, not JSON, or has unknown keys."""
    path = Path(path)
    if not path.is_file():
        raise WorldModelError(f"{path}: no such training config (a JSON GPTTrainConfig, e.g. a run's recipe.json)")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise WorldModelError(f"{path}: not JSON ({e}); expected a GPTTrainConfig") from None
    if not isinstance(d, dict):
        raise WorldModelError(f"{path}: holds a {type(d).__name__}; expected a JSON object of GPTTrainConfig fields")
    try:
        return GPTTrainConfig.from_dict(d)
    except TypeError as e:  # unknown or missing fields
        known = ", ".join(f.name for f in dataclasses.fields(GPTTrainConfig))
        raise WorldModelError(f"{path}: {e}; GPTTrainConfig fields: {known}") from None


class PhaseInputs:
    """The model configs and window sources of the two phases of one run on a dataset folder
    (sources are opened once and shared by the planner and the training)."""

    PHASES = ("pretrain", "finetune")

    def __init__(self, data_dir: str | Path, out_dir: str | Path, cfg: GPTTrainConfig):
        self.data_dir, self.out_dir, self.cfg = Path(data_dir), Path(out_dir), cfg
        self.info = read_info(data_dir)
        grid_h, grid_w = grid_of(self.info.info, self.info.tokens_per_frame)
        self.need = layout_len("full", cfg.n_in, cfg.n_out, self.info.tokens_per_frame)
        if self.need > cfg.block_size:
            from models.gpt import ContextTooLongError

            raise ContextTooLongError(f"a window of {cfg.n_in}+{cfg.n_out} frames of T={self.info.tokens_per_frame} "
                                      f"is {self.need} tokens, longer than the block size {cfg.block_size}")
        self.base = GPTConfig.from_size(cfg.size, image_vocab=self.info.vocab.image_vocab,
                                        traj_vocab=self.info.vocab.traj_vocab,
                                        tokens_per_frame=self.info.tokens_per_frame, grid_h=grid_h, grid_w=grid_w,
                                        block_size=cfg.block_size, max_frames=max(16, cfg.n_in + cfg.n_out),
                                        history_frames=cfg.history_frames, traj_history=cfg.traj_history,
                                        traj_prior=cfg.traj_prior,
                                        **cfg.dropouts())
        self._windows: dict = {}

    def model_config(self, phase: str) -> GPTConfig:
        """Phase 1: frames-only windows (no trajectory slots); phase 2: DESIGN.md windows with them."""
        return dataclasses.replace(self.base, traj_slots=phase == "finetune")

    def train_config(self, phase: str) -> TrainConfig:
        return self.cfg.pretrain if phase == "pretrain" else self.cfg.finetune

    def windows(self, split: str, phase: str):
        """The windows of ``split`` for ``phase`` (None for an absent validation split)."""
        layout = "frames" if phase == "pretrain" else "full"
        key = (split, layout)
        if key not in self._windows:
            try:
                self._windows[key] = ShardWindows(self.data_dir, split, self.cfg.n_in, self.cfg.n_out,
                                                  self.cfg.stride_s, layout,
                                                  block_size=self.need if layout == "full" else None,
                                                  cache_dir=self.out_dir / "token_cache",
                                                  recordings=(self.cfg.train_recordings
                                                              if split == self.cfg.train_split else None))
            except WorldModelError as e:
                if split != self.cfg.val_split or "no shards named" not in str(e):
                    raise
                log.warning("%s: no %s split, training without held-out evaluation", self.data_dir, split)
                self._windows[key] = None
            w = self._windows[key]
            if w is not None and w.count() == 0:
                frames = w.frames_by_recording()
                longest = max((len(v) for v in frames.values()), default=0)
                what = (f"{self.cfg.n_in}+{self.cfg.n_out} frames {self.cfg.stride_s:g} s apart "
                        f"({(self.cfg.n_in + self.cfg.n_out - 1) * w.step + 1} consecutive frames"
                        + (", with valid trajectory tokens" if layout == "full" else "") + ")")
                msg = (f"{self.data_dir}: the {split} split has no full window of {what}; its "
                       f"{len(frames)} recording(s) have at most {longest} frames. Use fewer or closer frames "
                       f"(--n-in, --n-out, --stride) or longer recordings")
                if split != self.cfg.val_split:
                    raise DatasetError(msg)
                log.warning("%s: training without held-out evaluation", msg)
                self._windows[key] = None
        return self._windows[key]

    def sources(self, phase: str):
        return self.windows(self.cfg.train_split, phase), self.windows(self.cfg.val_split, phase)

    def templates(self):
        """(K, N, 2) metres: the dataset's trajectory templates (for smoothed trajectory targets)."""
        quant = dataset_quantizer(self.data_dir, self.info.vocab.traj_vocab)
        return quant.templates.reshape(quant.K, -1, 2)


def plan_training(data_dir: str | Path, out_dir: str | Path, cfg: GPTTrainConfig, reason: str = "",
                  inputs: PhaseInputs | None = None) -> TrainPlan:
    """The run's :class:`models.gpt_plan.TrainPlan`: both phases timed on the device (a few
    steps on a throwaway model; nothing is written)."""
    inputs = inputs or PhaseInputs(data_dir, out_dir, cfg)
    phases = [probe_phase(ph, inputs.model_config(ph), inputs.train_config(ph), *inputs.sources(ph))
              for ph in PhaseInputs.PHASES]
    dev, dt = device_dtype(cfg.finetune, int(os.environ.get("LOCAL_RANK", "0")))
    params = GPT(inputs.model_config("finetune")).num_params()
    return TrainPlan(cfg.size, params, str(dev), str(dt).replace("torch.", ""), cfg.finetune.batch_size, phases,
                     str(out_dir), reason or f"size {cfg.size} as configured", cfg.max_time_s)


RECIPE_FILE = "recipe.json"  # in a run's --out: the config it trains with, steps as fitted


def prepare_run(data_dir: str | Path, out_dir: str | Path, cfg: GPTTrainConfig, reason: str = "",
                inputs: PhaseInputs | None = None) -> tuple[GPTTrainConfig, TrainPlan]:
    """The config a run trains with and its plan, both phases timed on the device.

    With ``cfg.epochs`` the phases' steps are fitted to the data and the budget
    (:func:`models.gpt_plan.fit_phase_steps`: each phase's epochs over its training windows,
    fewer where its share of ``max_time_s`` cannot hold them; warm-up at most a tenth of
    them; evaluations and checkpoints spread over the phase). A run that has started
    keeps the steps fitted when it started (its ``recipe.json``), so a resumed run
    follows the same learning-rate schedule as an uninterrupted one."""
    out_dir = Path(out_dir)
    inputs = inputs or PhaseInputs(data_dir, out_dir, cfg)
    started = any((out_dir / ph / "last.pt").is_file() for ph in PhaseInputs.PHASES)
    saved = out_dir / RECIPE_FILE
    if cfg.epochs is not None and started and saved.is_file():
        first = read_train_config(saved)
        cfg = dataclasses.replace(cfg, pretrain=_steps_of(cfg.pretrain, first.pretrain),
                                  finetune=_steps_of(cfg.finetune, first.finetune))
        log.info("%s: resuming with the steps fitted when the run started (%d + %d)", saved,
                 cfg.pretrain.max_steps, cfg.finetune.max_steps)
        return cfg, plan_training(data_dir, out_dir, cfg, reason, inputs)
    plan = plan_training(data_dir, out_dir, cfg, reason, inputs)
    if cfg.epochs is None:
        return cfg, plan
    world = int(os.environ.get("WORLD_SIZE", "1"))
    tcs = [inputs.train_config(ph) for ph in PhaseInputs.PHASES]
    windows = [inputs.windows(cfg.train_split, ph).count() for ph in PhaseInputs.PHASES]
    fitted = fit_phase_steps(plan.phases, windows, cfg.epochs, [tc.batch_size * tc.grad_accum * world for tc in tcs],
                             cfg.max_time_s, (1.0 - cfg.finetune_share, cfg.finetune_share))
    new = [dataclasses.replace(tc, max_steps=f.steps, eval_interval=f.eval_interval, checkpoint_interval=f.eval_interval,
                               warmup_steps=min(tc.warmup_steps, max(1, f.steps // 10)))
           for tc, f in zip(tcs, fitted, strict=True)]
    cfg = dataclasses.replace(cfg, pretrain=new[0], finetune=new[1])
    plan.phases = [dataclasses.replace(p, steps=f.steps, eval_interval=f.eval_interval)
                   for p, f in zip(plan.phases, fitted, strict=True)]
    plan.fitted = fitted
    return cfg, plan


def _steps_of(tc: TrainConfig, first: TrainConfig) -> TrainConfig:
    return dataclasses.replace(tc, max_steps=first.max_steps, eval_interval=first.eval_interval,
                               checkpoint_interval=first.checkpoint_interval, warmup_steps=first.warmup_steps)


def train_gpt(data_dir: str | Path, out_dir: str | Path, cfg: GPTTrainConfig | None = None,
              plan: TrainPlan | None = None) -> dict:
    """Pre-train on image tokens, then fine-tune with trajectory tokens (the paper's two phases).

    ``out_dir/pretrain/`` and ``out_dir/finetune/`` hold each phase's checkpoints; a
    re-run resumes the unfinished phase (once phase 2 has started, phase 1 is closed).
    ``cfg.max_time_s`` is the whole run's budget (:mod:`models.gpt_plan`): refused before
    anything is written when smaller than one step and one evaluation per phase; phase 2
    always runs and ends with an evaluated ``best.pt``. ``plan``: the run's plan when the
    caller has made one (else it is made here when a budget is set). Returns a summary
    dict: both phases' results, ``cut_short`` (what the budget stopped), ``plan`` and the
    held-out metrics of ``finetune/best.pt``.
    """
    cfg = cfg or GPTTrainConfig()
    out_dir = Path(out_dir)
    inputs = PhaseInputs(data_dir, out_dir, cfg)
    info = inputs.info
    for p in (out_dir / "pretrain" / "last.pt", out_dir / "finetune" / "last.pt"):
        if p.is_file():
            ck_cfg = GPTConfig.from_dict(load_checkpoint(p)["model_config"])
            check_vocab(info.vocab, info.tokens_per_frame, ck_cfg, f"dataset {info.root}/meta/info.json",
                        f"checkpoint {p}")
    if plan is None and (cfg.max_time_s is not None or cfg.epochs is not None):
        cfg, plan = prepare_run(data_dir, out_dir, cfg, inputs=inputs)
        inputs.cfg = cfg  # the fitted steps (the model configs do not depend on them)
        log.info("%s", plan.describe())
    if plan is not None:
        plan.check_budget()
    if int(os.environ.get("RANK", "0")) == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / RECIPE_FILE).write_text(json.dumps(dataclasses.asdict(cfg), indent=1) + "\n")
    t0 = time.perf_counter()
    summary: dict = {"data_dir": str(data_dir), "config": dataclasses.asdict(cfg), "cut_short": [],
                     "plan": plan.to_dict() if plan else None}
    shares = split_budget(cfg.max_time_s, plan.phases) if (plan and cfg.max_time_s is not None) else None
    data_id = info.info.get("dataset_id")

    def phase_cfg(phase: str, budget: float | None) -> TrainConfig:
        tc = inputs.train_config(phase)
        return tc if budget is None else dataclasses.replace(tc, max_time_s=budget)

    def reserve(i: int) -> float:
        return plan.phases[i].eval_s if plan else 0.0

    # phase 1: frames-only windows, image + video loss (closed once phase 2 has started)
    init_from = None
    if (out_dir / "finetune" / "last.pt").is_file():
        summary["pretrain"] = {"status": "closed", "message": f"phase 2 has started in {out_dir / 'finetune'}; "
                                                              f"phase 1 is not resumed"}
    else:
        r1 = train(inputs.model_config("pretrain"), phase_cfg("pretrain", shares[0] if shares else None),
                   *inputs.sources("pretrain"), out_dir / "pretrain", data_id=data_id, eval_reserve_s=reserve(0))
        summary["pretrain"] = dataclasses.asdict(r1)
        if r1.status == "nan":
            summary["status"] = r1.status
            return summary
        if r1.status == "time_budget":
            summary["cut_short"].append(f"pretrain: {r1.message}")
        init_from = r1.best_checkpoint or r1.last_checkpoint

    # phase 2: DESIGN.md windows with trajectory tokens, all three losses; always runs
    budget2 = None
    if cfg.max_time_s is not None:
        left = cfg.max_time_s - (time.perf_counter() - t0)
        budget2 = max(left, plan.phases[1].minimum_s)
        if left < plan.phases[1].minimum_s:
            summary["cut_short"].append(f"finetune: only {left:.0f} s of the budget were left, it runs for its "
                                        f"minimum of {plan.phases[1].minimum_s:.0f} s (one step, one evaluation)")
    train_src, val = inputs.sources("finetune")
    prior = folds = None
    resumed = (out_dir / "finetune" / "last.pt").is_file()  # a resumed phase has the prior in last.pt
    if cfg.traj_prior and (not resumed or cfg.traj_prior_folds >= 2):
        prior, summary["traj_prior"] = fit_trajectory_prior(train_src, val, info.vocab.traj_vocab)
        log.info("trajectory prior: the count table of %d training windows, back-off %g (validation CE %s)",
                 summary["traj_prior"]["train_windows"], summary["traj_prior"]["alpha"],
                 summary["traj_prior"]["val_ce"])
        if cfg.traj_prior_folds >= 2:
            folds, fold_of = crossfit_trajectory_prior(train_src, info.vocab.traj_vocab, cfg.traj_prior_folds,
                                                       summary["traj_prior"]["alpha"])
            if folds is not None:
                train_src.fold_of = fold_of
            summary["traj_prior"]["folds"] = 0 if folds is None else int(folds.shape[0])
    r2 = train(inputs.model_config("finetune"), phase_cfg("finetune", budget2), train_src, val, out_dir / "finetune",
               init_from=init_from, data_id=data_id, eval_reserve_s=reserve(1),
               traj_templates=inputs.templates() if cfg.finetune.traj_smoothing > 0 else None, traj_prior=prior,
               traj_prior_folds=folds)
    summary["finetune"] = dataclasses.asdict(r2)
    summary["status"] = r2.status
    if r2.status == "time_budget":
        summary["cut_short"].append(f"finetune: {r2.message}")
    if val is not None and r2.best_checkpoint:
        summary["heldout"] = _heldout(r2, val, cfg.finetune)
    summary["elapsed_s"] = time.perf_counter() - t0
    return summary


# back-off weights of the trajectory prior's count table tried on the validation windows
PRIOR_ALPHAS = (0.3, 1.0, 3.0, 10.0, 30.0, 100.0)


def fit_trajectory_prior(train_src: ShardWindows, val_src: ShardWindows | None, k: int,
                         alphas: tuple[float, ...] = PRIOR_ALPHAS) -> tuple[torch.Tensor, dict]:
    """The trajectory prior of :class:`models.gpt.GPT` (``traj_prior``): (K, K) float32,
    :func:`past_template_table` of the (last input frame's past template, future template)
    pairs of the training windows, its back-off weight chosen on the validation windows."""
    past, fut = train_src.trajectory_pairs()
    if past.size == 0:
        raise DatasetError(f"{train_src.info.root}: the {train_src.split} split has no window with valid trajectory "
                           f"tokens to fit the trajectory prior on")
    vp, vf = val_src.trajectory_pairs() if val_src is not None else (np.zeros(0, np.int64),) * 2
    logp, info = past_template_table(past, fut, vp, vf, k, alphas)
    return torch.from_numpy(logp.astype(np.float32)), info


def crossfit_trajectory_prior(train_src: ShardWindows, k: int, n_folds: int,
                              alpha: float) -> tuple[torch.Tensor | None, dict[str, int] | None]:
    """Cross-fitted trajectory priors for training: (F, K, K) float32, table ``f`` the
    :func:`past_template_table` (back-off ``alpha``, the full prior's) of the training windows
    whose recordings are not in fold ``f``, and {recording id: fold} (sorted recordings dealt
    round-robin into F = min(``n_folds``, recordings) folds).

    Why: the full table has counted every training window, so on a training window it is
    right more often than it can be on a new drive (consecutive windows of one drive share
    their templates); a correction learnt on top of it learns to trust that in-sample table.
    Fitted without the window's own drive, the prior a training window sees is as good as
    the one a test window sees. (None, None) with fewer than two recordings (logged): no
    fold could leave a drive out."""
    past, fut, rids = train_src.trajectory_pairs_by_recording()
    names = sorted(set(rids.tolist()))
    if len(names) < 2:
        log.warning("trajectory prior: %d training recording(s), so no recording can be left out of its own "
                    "table; training uses the table of all windows (traj_prior_folds=%d ignored)", len(names), n_folds)
        return None, None
    f = min(n_folds, len(names))
    fold_of = {r: i % f for i, r in enumerate(names)}
    fold = np.asarray([fold_of[r] for r in rids], np.int64)
    empty = np.zeros(0, np.int64)
    tables = [past_template_table(past[fold != i], fut[fold != i], empty, empty, k, (alpha,))[0] for i in range(f)]
    log.info("trajectory prior: cross-fitted over %d folds of %d training recordings", f, len(names))
    return torch.from_numpy(np.stack(tables).astype(np.float32)), fold_of


def past_template_table(past: np.ndarray, fut: np.ndarray, val_past: np.ndarray, val_fut: np.ndarray, k: int,
                        alphas: tuple[float, ...] = PRIOR_ALPHAS) -> tuple[np.ndarray, dict]:
    """(K, K) float64, row ``p`` = log p(future template | past template ``p``): the count
    table of the (past, future) template pairs ``past``, ``fut`` (W,) int in [0, K) with
    back-off to the future templates' add-one unigram (:class:`models.commavq.CountTable`),
    its back-off weight the one of ``alphas`` with the least cross-entropy on the pairs
    ``val_past``, ``val_fut`` (the largest when there are none: the smoothest table). Also
    returns what was chosen and why (``alpha``, ``val_ce`` {alpha: nats}, ``train_windows``,
    ``val_windows``)."""
    table = CountTable(k).fit_pairs(past, fut)
    table.uni = unigram(fut, k)  # back off to the future templates' frequencies (not the pooled pair tokens')
    scores: dict[float, float] = {}
    for a in alphas:
        table.alpha = a
        if np.size(val_past):
            scores[a] = float(-np.log(table.prob(val_past, val_fut)).mean())
    table.alpha = min(scores, key=scores.get) if scores else max(alphas)
    n = table.counts.sum(1, keepdims=True)
    logp = np.log((table.counts + table.alpha * table.uni[None]) / (n + table.alpha))
    return logp, {"alpha": table.alpha, "val_ce": {str(a): round(v, 4) for a, v in scores.items()},
                  "train_windows": int(np.size(past)), "val_windows": int(np.size(val_past))}


def _heldout(result, val, tc: TrainConfig) -> dict:
    """The held-out metrics of the phase's best.pt: the loop's own evaluation of it when that
    covered the whole split (no second pass over it), else a full evaluation."""
    if tc.eval_batches is None:
        for h in result.history:
            if h.get("step") == result.best_step:
                return {k: v for k, v in h.items() if k not in ("step", "train_loss")}
    model = load_model(result.best_checkpoint)
    return evaluate(model, val, tc.loss_weights, tc.eval_batch_size)


# ---------------------------------------------------------------- recipes and the device's default


# Peak learning rate of phase 1 per size (phase 2 fine-tunes at half of it): for XS-XL the rates GPT-3
# used at about the same depth and width (Brown et al. 2020, Table 2.1: 6e-4 at 12 x 768, 3e-4 at
# 24 x 1024, 2.5e-4 at 24 x 1536, 2e-4 at 24 x 2048), higher for the narrow sizes; the CPU sizes' rates
# were tuned on the default synthetic build.
SIZE_LR = {"tiny": 2e-3, "cpu": 2e-3, "XS": 1e-3, "S": 6e-4, "M": 3e-4, "L": 2.5e-4, "XL": 2e-4}
# Dropouts (embedding D_E, residual D_R, attention D_A) of the GPU recipe per size; none on a CPU
# (see cpu_recipe).
SIZE_DROPOUT = {"XS": (0.1, 0.1, 0.1), "S": (0.1, 0.1, 0.1), "M": (0.1, 0.1, 0.1), "L": (0.1, 0.1, 0.1),
                "XL": (0.1, 0.1, 0.1)}


def cpu_recipe(quick: bool = False) -> GPTTrainConfig:
    """The CPU recipe, the default of ``d3nav train-gpt`` on a CPU: size ``cpu`` (4 layers x
    128, ~1.0 M parameters), windows of 3 + 3 frames 0.5 s apart (783 tokens), batches of 16.

    **Steps scale with the data and the budget** (``epochs``, :func:`prepare_run`): 2.5
    passes over the pre-training windows, then 4 over the fine-tuning windows, each phase
    fewer where its share of the budget (``max_time_s``, default 30 min; fine-tuning, where
    the trajectory is learnt, gets 75 %) cannot hold them, so every learning-rate schedule
    ends with its phase. On the default synthetic build (6 train recordings, 1050 + 570
    windows) that is about 164 + 143 steps, ~10 min on this 2-core machine (see
    ``tests/bench/RESULTS.md`` group ``gpt_synth``); on the world-model build (40 train
    recordings) under ``make world-model``'s hour the budget decides.

    No dropout: attention dropout makes PyTorch's CPU attention fall back to the math kernel
    (8x slower per step, measured) and the steps are too few to need it; held-out selection
    of ``best.pt`` on the validation split guards against over-fitting (on the default build
    with 350 fine-tuning steps the held-out loss was best at step 100 and rose after it).
    Fine-tuning weights the trajectory loss 0.6 (its tokens are 0.9 % of a window), hands the
    future-trajectory slot the input frames' past-trajectory tokens (``traj_history``) and
    replaces half of the input image tokens by random codes (``image_noise`` 0.5).
    Chosen on the world-model build's validation drives (fine-tuning 950 steps from one
    pre-trained checkpoint): without noise the model
    learnt the training drives' stops from their exact image tokens and on new drives predicted
    driving on through every stop (DTW 72 m against constant velocity's 12 m on the stop windows,
    top-1 accuracy 0.00 there); with noise 0.25 24 m and 0.21, with 0.5 6.6 m and 0.28, overall
    DTW 25.5 → 21.4 → 20.8 m, accuracy 0.046 → 0.063 → 0.088. The history alone changed little
    (overall DTW 28.5 m, stops 80 m). Geometric label smoothing (``traj_smoothing`` 0.5, with
    embedding and residual dropout 0.1) on top of noise 0.25 gave the best overall figures
    (DTW 18.5 m, accuracy 0.095, image CE 5.75 against 5.86) but stops at 17.6 m, worse than
    constant velocity; it is not in the recipe, and noise 0.5 with it was not tried.
    The future-trajectory logits start from the training windows' past-template count table
    (``traj_prior``, :func:`fit_trajectory_prior`): with the recipe above and no prior the model
    read top-1 0.131 on the test drives where that table alone reads 0.145, and on the windows
    in which the ego stands still it predicted driving on (DTW 43 m against constant velocity's
    0.3 m), so the network now learns the correction to the table (``models.gpt`` module doc).
    In training that table is cross-fitted over 10 folds of the training drives
    (``traj_prior_folds``, :func:`crossfit_trajectory_prior`): a training window's prior never
    counted its own drive, as a test window's never did.
    Pre-training's held-out evaluations read 8 batches (256 windows) of the validation split,
    fine-tuning's the whole split (it chooses the model that is evaluated). Fine-tuning keeps
    the ``best.pt`` whose future-trajectory token has the least validation CE (``select_by``
    ``future_traj``), not the least total loss: in that loss the future token is 1 of 7
    trajectory targets, and on the validation drives the run chosen by the loss (step 636)
    read future CE 4.184 nats and top-1 0.076 where its last step (950) read 4.169 and 0.099.
    ``quick``: size ``tiny``, a few fixed steps (benchmark smoke runs). The same recipe as a
    file: ``d3nav train-gpt --data work/dataset --out work/gpt-synth --config recipe.json``
    with these fields (every run writes its own ``<out>/recipe.json``).
    """
    common = dict(batch_size=16, weight_decay=0.1, eval_batch_size=32, seed=0, progress=False)
    if quick:
        common.update(batch_size=4)
        return GPTTrainConfig(size="tiny", dropout=0.0, history_frames=3, max_time_s=300,
                              pretrain=TrainConfig(max_steps=3, lr=2e-3, warmup_steps=1, loss_weights=(0.3, 0.7, 0.0),
                                                   eval_interval=3, checkpoint_interval=3, eval_batches=1, **common),
                              finetune=TrainConfig(max_steps=8, lr=2e-3, warmup_steps=2, loss_weights=(0.1, 0.3, 0.6),
                                                   eval_interval=4, checkpoint_interval=4, eval_batches=1,
                                                   select_by="future_traj", **common))
    lr = SIZE_LR["cpu"]
    return GPTTrainConfig(size="cpu", n_in=3, n_out=3, stride_s=0.5, dropout=0.0, history_frames=3, max_time_s=1800,
                          traj_prior=True, traj_prior_folds=10, epochs=(2.5, 4.0), finetune_share=0.75,
                          pretrain=TrainConfig(max_steps=150, lr=lr, warmup_steps=10, loss_weights=(0.3, 0.7, 0.0),
                                               eval_interval=50, checkpoint_interval=50, eval_batches=8, **common),
                          finetune=TrainConfig(max_steps=150, lr=lr / 2, warmup_steps=10, loss_weights=(0.1, 0.3, 0.6),
                                               eval_interval=25, checkpoint_interval=25, image_noise=0.5,
                                               select_by="future_traj", **common))


def gpu_recipe(size: str = "XS") -> GPTTrainConfig:
    """The GPU recipe: 2000 pre-training + 1000 fine-tuning steps of 16 windows at the size's
    learning rate (:data:`SIZE_LR`, fine-tuning at half) and dropouts (:data:`SIZE_DROPOUT`),
    bf16 where supported, within :data:`models.gpt_plan.GPU_TIME_S`."""
    if size not in SIZE_LR:
        raise WorldModelError(f"unknown model size {size!r}; known: {list(SIZE_LR)}")
    d_e, d_r, d_a = SIZE_DROPOUT.get(size, (0.1, 0.1, 0.1))
    lr = SIZE_LR[size]
    return GPTTrainConfig(size=size, max_time_s=GPU_TIME_S, dropout_emb=d_e, dropout_resid=d_r, dropout_attn=d_a,
                          pretrain=TrainConfig(max_steps=2000, lr=lr, loss_weights=(0.3, 0.7, 0.0)),
                          finetune=TrainConfig(max_steps=1000, lr=lr / 2, warmup_steps=50))


def default_config(data_dir: str | Path, out_dir: str | Path, device: str = "auto") -> tuple[GPTTrainConfig, str]:
    """The device's default run and why: on a CPU :func:`cpu_recipe`; on a GPU
    :func:`gpu_recipe` at the largest size that fits the GPU's memory and
    :data:`models.gpt_plan.GPU_TIME_S` (each candidate probed on the dataset's windows)."""
    dev, _ = device_dtype(TrainConfig(device=device), int(os.environ.get("LOCAL_RANK", "0")))
    if dev.type == "cpu":
        return cpu_recipe(), "the CPU recipe (no GPU here; --size to choose another)"
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise WorldModelError("under torchrun, give --size (every rank must train the same size; the automatic "
                              "choice probes one GPU)")

    def probe(size: str) -> list:
        cfg = _on_device(gpu_recipe(size), device)
        inputs = PhaseInputs(data_dir, out_dir, cfg)
        return [probe_phase(ph, inputs.model_config(ph), inputs.train_config(ph), *inputs.sources(ph))
                for ph in PhaseInputs.PHASES]

    memory = torch.cuda.get_device_properties(dev).total_memory
    size, trials = choose_gpu_size(probe, memory)
    return gpu_recipe(size), trials_reason(size, trials, GPU_TIME_S)


def _on_device(cfg: GPTTrainConfig, device: str) -> GPTTrainConfig:
    return dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, device=device),
                               finetune=dataclasses.replace(cfg.finetune, device=device))


# ---------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    """``python -m models.gpt_train --data DIR --out DIR`` (two phases on a dataset) or
    ``--commavq tokens.npy --out DIR`` (the real-token run); prints a JSON summary."""
    ap = argparse.ArgumentParser(prog="python -m models.gpt_train",
                                 description="Train the GPT world model: the two phases on a dataset folder (--data) "
                                             "or the real-token run on commaVQ (--commavq). Prints a JSON summary; "
                                             "a re-run with the same --out resumes.",
                                 epilog="examples:\n  python -m models.gpt_train --data build/dataset --out runs/gpt "
                                        "--size XS\n  python -m models.gpt_train --commavq ../shared/data/commavq/"
                                        "tokens.npy --out runs/commavq\n  torchrun --nproc_per_node 2 -m "
                                        "models.gpt_train --data build/dataset --out runs/gpt",
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="dataset folder (meta/info.json, data/<split>-*.parquet)")
    src.add_argument("--commavq", type=Path, help="commaVQ tokens.npy, (frames, 128) int")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint folder (a re-run resumes)")
    ap.add_argument("--size", default=None,
                    help="model size: tiny, cpu, XS, S, M, L, XL (default: chosen for the device, the CPU recipe on a "
                         "CPU, the largest size that fits on a GPU; commaVQ: cpu)")
    ap.add_argument("--n-in", type=int, default=None, help="input frames (default 3)")
    ap.add_argument("--n-out", type=int, default=None, help="output frames (default 3)")
    ap.add_argument("--stride", type=float, default=None, help="seconds between window frames (default 0.5)")
    ap.add_argument("--pretrain-steps", type=int, default=None,
                    help="phase 1 steps (with --finetune-steps: steps as given instead of fitted to the data and "
                         "the budget)")
    ap.add_argument("--finetune-steps", type=int, default=None, help="phase 2 steps (see --pretrain-steps)")
    ap.add_argument("--steps", type=int, default=None, help="commaVQ: max steps")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--max-time", type=float, default=None,
                    help="wall-clock budget of the whole run (both phases), seconds; each phase ends with an "
                         "evaluated best.pt (default: the recipe's; the CPU recipe 1800)")
    ap.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda or cuda:N")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--config", type=Path, help="JSON file of GPTTrainConfig fields (--data) to start from")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    is_main = int(os.environ.get("RANK", "0")) == 0

    def tune(tc: TrainConfig, steps: int | None, max_time: float | None = None) -> TrainConfig:
        upd = {k: v for k, v in (("max_steps", steps), ("batch_size", args.batch_size), ("lr", args.lr),
                                 ("max_time_s", max_time)) if v is not None}
        return dataclasses.replace(tc, device=args.device, progress=not args.no_progress, **upd)

    try:
        if args.commavq is not None:
            r = CommaVQRecipe()
            r = dataclasses.replace(r, train=tune(r.train, args.steps, args.max_time),
                                    **({"size": args.size} if args.size else {}))
            summary = run_commavq(args.commavq, args.out, r, resume=True)
            summary.pop("history", None)
        else:
            if args.config:
                cfg, reason = read_train_config(args.config), f"the recipe of {args.config}"
            elif args.size:
                cfg, reason = GPTTrainConfig(size=args.size), f"size {args.size} as asked (--size)"
            else:
                cfg, reason = default_config(args.data, args.out, args.device)
            if args.size and args.config:
                cfg, reason = dataclasses.replace(cfg, size=args.size), f"{reason}, size {args.size} (--size)"
            shape = {k: v for k, v in (("n_in", args.n_in), ("n_out", args.n_out), ("stride_s", args.stride),
                                       ("max_time_s", args.max_time)) if v is not None}
            if args.pretrain_steps is not None or args.finetune_steps is not None:
                shape["epochs"] = None  # steps as given, not fitted to the data and the budget
            cfg = dataclasses.replace(cfg, pretrain=tune(cfg.pretrain, args.pretrain_steps),
                                      finetune=tune(cfg.finetune, args.finetune_steps), **shape)
            cfg, plan = prepare_run(args.data, args.out, cfg, reason)
            if is_main:
                print(plan.describe(), file=sys.stderr, flush=True)
            summary = train_gpt(args.data, args.out, cfg, plan=plan)
            if is_main and summary.get("cut_short"):
                print("cut short by the budget:\n  " + "\n  ".join(summary["cut_short"]), file=sys.stderr)
    except WorldModelError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if is_main:
        print(json.dumps(summary, indent=1, default=str))
    return 3 if summary.get("status") == "nan" else 0


if __name__ == "__main__":
    sys.exit(main())
