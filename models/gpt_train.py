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
from dataclasses import dataclass, field
from pathlib import Path

import torch.distributed as dist

from models.commavq import CommaVQRecipe, run_commavq
from models.gpt import GPTConfig, WorldModelError, grid_of
from models.gpt_checkpoint import load_checkpoint, load_model
from models.gpt_data import ShardWindows, check_vocab, layout_len, read_info
from models.gpt_loop import TrainConfig, evaluate, train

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
    dropout: float = 0.1  # embedding, residual and attention dropout
    history_frames: int = 3  # GPTConfig.history_frames
    train_split: str = "train"
    val_split: str = "validation"
    pretrain: TrainConfig = field(default_factory=lambda: TrainConfig(loss_weights=(0.3, 0.7, 0.0)))
    finetune: TrainConfig = field(default_factory=lambda: TrainConfig(max_steps=1000, lr=3e-4, warmup_steps=50))

    @classmethod
    def from_dict(cls, d: dict) -> GPTTrainConfig:
        d = dict(d)
        for k in ("pretrain", "finetune"):
            if k in d and isinstance(d[k], dict):
                d[k] = TrainConfig.from_dict(d[k])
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


def train_gpt(data_dir: str | Path, out_dir: str | Path, cfg: GPTTrainConfig | None = None) -> dict:
    """Pre-train on image tokens, then fine-tune with trajectory tokens (the paper's two phases).

    ``out_dir/pretrain/`` and ``out_dir/finetune/`` hold each phase's checkpoints; a
    re-run resumes the unfinished phase. Returns a summary dict (both phases' results and
    held-out metrics of the final model).
    """
    cfg = cfg or GPTTrainConfig()
    out_dir = Path(out_dir)
    info = read_info(data_dir)
    grid_h, grid_w = grid_of(info.info, info.tokens_per_frame)
    need = layout_len("full", cfg.n_in, cfg.n_out, info.tokens_per_frame)
    if need > cfg.block_size:
        from models.gpt import ContextTooLongError

        raise ContextTooLongError(f"a window of {cfg.n_in}+{cfg.n_out} frames of T={info.tokens_per_frame} is {need} "
                                  f"tokens, longer than the block size {cfg.block_size}")
    base = GPTConfig.from_size(cfg.size, image_vocab=info.vocab.image_vocab, traj_vocab=info.vocab.traj_vocab,
                               tokens_per_frame=info.tokens_per_frame, grid_h=grid_h, grid_w=grid_w,
                               block_size=cfg.block_size, max_frames=max(16, cfg.n_in + cfg.n_out),
                               dropout_emb=cfg.dropout, dropout_resid=cfg.dropout, dropout_attn=cfg.dropout,
                               history_frames=cfg.history_frames)
    summary: dict = {"data_dir": str(data_dir), "config": dataclasses.asdict(cfg)}

    def windows(split: str, layout: str):
        try:
            return ShardWindows(data_dir, split, cfg.n_in, cfg.n_out, cfg.stride_s, layout,
                                block_size=need if layout == "full" else None, cache_dir=out_dir / "token_cache")
        except WorldModelError as e:
            if split == cfg.val_split and "no shards named" in str(e):
                log.warning("%s: no %s split, training without held-out evaluation", data_dir, split)
                return None
            raise

    # phase 1: frames-only windows, image + video loss
    pre_cfg = dataclasses.replace(base, traj_slots=False)
    for p in (out_dir / "pretrain" / "last.pt", out_dir / "finetune" / "last.pt"):
        if p.is_file():
            ck_cfg = GPTConfig.from_dict(load_checkpoint(p)["model_config"])
            check_vocab(info.vocab, info.tokens_per_frame, ck_cfg, f"dataset {info.root}/meta/info.json",
                        f"checkpoint {p}")
    data_id = info.info.get("dataset_id")
    r1 = train(pre_cfg, cfg.pretrain, windows(cfg.train_split, "frames"), windows(cfg.val_split, "frames"),
               out_dir / "pretrain", data_id=data_id)
    summary["pretrain"] = dataclasses.asdict(r1)
    if r1.status == "nan" or r1.status == "time_budget":
        summary["status"] = r1.status
        return summary

    # phase 2: DESIGN.md windows with trajectory tokens, all three losses
    fine_cfg = dataclasses.replace(base, traj_slots=True)
    val = windows(cfg.val_split, "full")
    r2 = train(fine_cfg, cfg.finetune, windows(cfg.train_split, "full"), val, out_dir / "finetune",
               init_from=r1.best_checkpoint, data_id=data_id)
    summary["finetune"] = dataclasses.asdict(r2)
    summary["status"] = r2.status
    if val is not None and r2.best_checkpoint:
        model = load_model(r2.best_checkpoint)
        summary["heldout"] = evaluate(model, val, cfg.finetune.loss_weights, cfg.finetune.eval_batch_size)
    return summary


# ---------------------------------------------------------------- the synthetic dataset's recipe


def synthetic_recipe(quick: bool = False):
    """The :class:`GPTTrainConfig` of the GPT trained on the default
    synthetic build (6 train recordings of 200 frames at 10 Hz, 570 windows of 3 + 3 frames
    0.5 s apart, 783 tokens each), for a CPU budget of at most 30 min of wall time on two
    shared cores: size ``cpu`` (4 layers x 128, ~1.0 M parameters), 150 pre-training steps
    then 150 fine-tuning steps of 16 windows, each phase capped by ``max_time_s`` (10 + 15
    min). No dropout: attention dropout makes PyTorch's CPU attention fall back to the math
    kernel (8x slower per step, measured) and the data are too few for the steps it would
    cost; held-out selection of ``best.pt`` on the validation split guards against
    over-fitting (with 350 fine-tuning steps the held-out loss was best at step 100 and rose
    after it). Fine-tuning weights the trajectory loss 0.6 (its tokens are 0.9 % of a
    window). ``quick``: size ``tiny``, a few steps (benchmark smoke runs). The same recipe as
    a file: ``python -m models.gpt_train --data work/dataset --out work/gpt-synth --config
    recipe.json`` with these fields.

    It trains in minutes on a CPU; the measured time and the test-split figures are in
    ``tests/bench/RESULTS.md`` (group ``gpt_synth``).
    """
    common = dict(batch_size=16, weight_decay=0.1, eval_batch_size=32, threads=2, seed=0, progress=False)
    if quick:
        common.update(batch_size=4)
        return GPTTrainConfig(size="tiny", dropout=0.0, history_frames=3,
                              pretrain=TrainConfig(max_steps=3, lr=2e-3, warmup_steps=1, loss_weights=(0.3, 0.7, 0.0),
                                                   eval_interval=3, checkpoint_interval=3, eval_batches=1,
                                                   max_time_s=120, **common),
                              finetune=TrainConfig(max_steps=8, lr=2e-3, warmup_steps=2, loss_weights=(0.1, 0.3, 0.6),
                                                   eval_interval=4, checkpoint_interval=4, eval_batches=1,
                                                   max_time_s=180, **common))
    return GPTTrainConfig(size="cpu", n_in=3, n_out=3, stride_s=0.5, dropout=0.0, history_frames=3,
                          pretrain=TrainConfig(max_steps=150, lr=2e-3, warmup_steps=10, loss_weights=(0.3, 0.7, 0.0),
                                               eval_interval=50, checkpoint_interval=50, max_time_s=600, **common),
                          finetune=TrainConfig(max_steps=150, lr=1e-3, warmup_steps=10, loss_weights=(0.1, 0.3, 0.6),
                                               eval_interval=25, checkpoint_interval=25, max_time_s=900, **common))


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
    ap.add_argument("--size", default=None, help="model size: tiny, cpu, XS, S, M, L, XL (default XS; commaVQ: cpu)")
    ap.add_argument("--n-in", type=int, default=3)
    ap.add_argument("--n-out", type=int, default=3)
    ap.add_argument("--stride", type=float, default=0.5, help="seconds between window frames")
    ap.add_argument("--pretrain-steps", type=int, default=None)
    ap.add_argument("--finetune-steps", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None, help="commaVQ: max steps")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--max-time", type=float, default=None, help="wall-clock budget per phase, seconds")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--config", type=Path, help="JSON file of GPTTrainConfig fields (--data) to start from")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    def tune(tc: TrainConfig, steps: int | None) -> TrainConfig:
        upd = {k: v for k, v in (("max_steps", steps), ("batch_size", args.batch_size), ("lr", args.lr),
                                 ("max_time_s", args.max_time)) if v is not None}
        return dataclasses.replace(tc, device=args.device, progress=not args.no_progress, **upd)

    try:
        if args.commavq is not None:
            r = CommaVQRecipe()
            r = dataclasses.replace(r, train=tune(r.train, args.steps), **({"size": args.size} if args.size else {}))
            summary = run_commavq(args.commavq, args.out, r, resume=True)
            summary.pop("history", None)
        else:
            cfg = read_train_config(args.config) if args.config else GPTTrainConfig()
            cfg = dataclasses.replace(cfg, n_in=args.n_in, n_out=args.n_out, stride_s=args.stride,
                                      pretrain=tune(cfg.pretrain, args.pretrain_steps),
                                      finetune=tune(cfg.finetune, args.finetune_steps),
                                      **({"size": args.size} if args.size else {}))
            summary = train_gpt(args.data, args.out, cfg)
    except WorldModelError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary, indent=1, default=str))
    return 3 if summary.get("status") == "nan" else 0


if __name__ == "__main__":
    sys.exit(main())
