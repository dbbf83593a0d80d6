"""Training, checkpoints, evaluation and baselines of the GPT world model.

``train(...)`` is the loop (one phase): AdamW with linear warm-up and cosine decay,
gradient clipping, bf16 (fp16 + loss scaling on CUDA without bf16) autocast on CUDA,
fp32 on CPU, checkpoints of plain dicts (``torch.save``; read back with
``weights_only=True``) holding the model config, the train config, the weights, the
optimizer, the step and the data sampler's position, so a resumed run continues
exactly as the uninterrupted one would have. Held-out evaluation every
``eval_interval`` steps keeps ``best.pt``; ``patience`` stops early. A non-finite loss
or gradient stops the run without writing: ``last.pt`` stays the last good state and
the result says so. Under ``torchrun`` (``WORLD_SIZE`` > 1) it runs DDP (NCCL on
CUDA, gloo on CPU), each rank on its own share of the windows; rank 0 evaluates and
writes.

``train_gpt(data_dir, out_dir, cfg)`` is the paper's two phases on a dataset folder:
pre-training on image tokens (frames-only windows, image + video loss), then
fine-tuning from the pre-trained weights with the trajectory tokens (DESIGN.md
windows, all three losses). ``run_commavq(...)`` trains on commaVQ's real tokens and
compares with the count-table baselines. ``main(argv)`` (``python -m models.gpt_train``)
is the command line; the lead wires it as ``d3nav train-gpt``.

Metrics: cross-entropy per component and perplexity (:func:`evaluate`); trajectory
macro precision / recall / F1 (:func:`traj_prf`); DTW between decoded and true future
paths (:func:`dtw`, :func:`mean_dtw`) with the most-frequent-template and
constant-velocity baselines; predicted-frame PSNR through a ``decode`` callable
(:func:`predicted_frame_psnr`); frames/s of trajectory prediction and of next-frame
generation (:func:`throughput`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from models.gpt import (
    COMPONENTS,
    GPT,
    ConfigMismatchError,
    GPTConfig,
    WorldModelError,
    normalise_weights,
    sample_frames,
    sample_trajectory,
    weighted_loss,
)
from models.gpt_data import (
    ShardWindows,
    TokenArrayWindows,
    VocabMismatchError,
    WindowSampler,
    check_vocab,
    iterate_batches,
    layout_len,
    read_info,
)
from pipelines.contracts.schema import Vocab

log = logging.getLogger(__name__)


class NonFiniteLossError(WorldModelError):
    """Raised by :func:`main` when training stopped on a NaN / inf loss."""


# ---------------------------------------------------------------- configs


@dataclass
class TrainConfig:
    max_steps: int = 2000  # optimizer steps of this phase
    batch_size: int = 16  # windows per micro-batch and rank
    grad_accum: int = 1  # micro-batches per step (effective batch = batch_size * grad_accum * ranks)
    lr: float = 6e-4  # peak learning rate (nanoGPT's GPT-2 small value)
    min_lr_frac: float = 0.1  # cosine decays to lr * min_lr_frac (Chinchilla)
    warmup_steps: int = 100  # linear warm-up from 0
    weight_decay: float = 0.1  # AdamW, on matrices only
    beta1: float = 0.9
    beta2: float = 0.95  # GPT-3 / nanoGPT: steadier with small batches than 0.999
    grad_clip: float = 1.0  # clip the global gradient norm (0 = off)
    loss_weights: tuple[float, float, float] = (0.2, 0.4, 0.4)  # image, video, traj; traj per token ~100x heavier
    eval_interval: int = 200  # steps between held-out evaluations
    eval_batches: int | None = None  # None = the whole held-out source
    eval_batch_size: int = 32
    checkpoint_interval: int = 200  # steps between last.pt writes (also written at each eval and at the end)
    patience: int | None = None  # evaluations without improvement before stopping early (None = never)
    max_time_s: float | None = None  # wall-clock budget of one invocation (a resume continues)
    seed: int = 0  # data order and dropout are functions of (seed, step, rank)
    device: str = "auto"  # auto = cuda:LOCAL_RANK when CUDA is present, else cpu
    dtype: str = "auto"  # auto = bf16 on CUDA with bf16, fp16 on older CUDA, fp32 on CPU; or fp32 / bf16 / fp16
    threads: int | None = None  # torch intra-op threads on CPU (None = leave torch's choice)
    progress: bool = True  # tqdm bar on rank 0
    shuffle_buffer: int = 4096  # windows held for shuffling a streamed (Parquet) source

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        if "loss_weights" in d:
            d["loss_weights"] = tuple(d["loss_weights"])
        return cls(**d)


@dataclass
class TrainResult:
    status: str  # "done" | "early_stopped" | "time_budget" | "nan"
    step: int
    best_val: float | None
    best_step: int | None
    message: str
    elapsed_s: float
    tokens_per_s: float
    last_checkpoint: str | None
    best_checkpoint: str | None
    history: list[dict] = field(default_factory=list)


# ---------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, state: dict) -> None:
    """Atomic write: a crash never leaves a half-written file under the final name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """A checkpoint written by :func:`save_checkpoint` (plain dicts; ``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise WorldModelError(f"{path}: no such checkpoint")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a corrupt file here
        raise WorldModelError(f"{path}: not a readable GPT checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ck, dict):
        raise WorldModelError(f"{path}: not a GPT checkpoint (holds a {type(ck).__name__}, expected a dict)")
    for k in ("model_config", "model"):
        if k not in ck:
            raise WorldModelError(f"{path}: not a GPT checkpoint (no {k!r})")
    return ck


def load_model(path: str | Path, device="cpu") -> GPT:
    """The model of a checkpoint, in eval mode."""
    ck = load_checkpoint(path)
    model = GPT(GPTConfig.from_dict(ck["model_config"]))
    model.load_state_dict(ck["model"])
    return model.to(device).eval()


def check_arch(want: GPTConfig, ck_cfg: dict, path: Path) -> None:
    """Raise :class:`ConfigMismatchError` naming both sides when the shapes differ."""
    have = GPTConfig.from_dict(ck_cfg)
    diff = want.arch_diff(have)
    if diff:
        sides = ", ".join(f"{k}: requested {a} vs checkpoint {b}" for k, (a, b) in diff.items())
        raise ConfigMismatchError(f"{path} was trained with a different model ({sides}); use another --out "
                                  f"folder or the checkpoint's size")


# ---------------------------------------------------------------- evaluation


@torch.no_grad()
def evaluate(model: torch.nn.Module, source, weights, batch_size: int = 32, max_batches: int | None = None,
             device="cpu", autocast=contextlib.nullcontext) -> dict:
    """Cross-entropy per component, their convex combination and perplexity on ``source``.

    Returns ``{"image", "video", "traj"}`` mean CE in nats (None when absent), ``loss``
    (the training objective), ``ce`` (mean over all scored tokens), ``ppl`` = exp(ce),
    and the token count per component (``n_image`` ...).
    """
    was = model.training
    model.eval()
    w = normalise_weights(weights)
    sums = torch.zeros(3, 2, dtype=torch.float64)
    for x, c in iterate_batches(source, batch_size, max_batches):
        x, c = x.to(device), c.to(device)
        with autocast():
            logits = model(x[:, :-1])
        _, parts = weighted_loss(logits, x[:, 1:], c[:, 1:].long(), w.to(device))
        sums += torch.stack([parts[k].cpu() for k in COMPONENTS])
    model.train(was)
    out: dict = {}
    present = sums[:, 1] > 0
    for i, k in enumerate(COMPONENTS):
        out[k] = float(sums[i, 0] / sums[i, 1]) if present[i] else None
        out[f"n_{k}"] = int(sums[i, 1])
    ws = w.double() * present
    out["loss"] = float(sum(ws[i] * sums[i, 0] / sums[i, 1] for i in range(3) if present[i]) / ws.sum()) \
        if ws.sum() > 0 else None
    n = float(sums[:, 1].sum())
    out["ce"] = float(sums[:, 0].sum() / n) if n else None
    out["ppl"] = math.exp(out["ce"]) if out["ce"] is not None else None
    return out


# ---------------------------------------------------------------- the loop


def _dist() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")), world


def _device_dtype(cfg: TrainConfig, local_rank: int) -> tuple[torch.device, torch.dtype]:
    if cfg.device == "auto":
        dev = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        dev = torch.device(cfg.device)
    names = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
    if cfg.dtype == "auto":
        if dev.type == "cuda":
            dt = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        else:
            dt = torch.float32
    elif cfg.dtype in names:
        dt = names[cfg.dtype]
    else:
        raise WorldModelError(f"dtype {cfg.dtype!r}: expected auto, {', '.join(names)}")
    return dev, dt


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``lr`` over ``warmup_steps``, cosine to ``lr * min_lr_frac`` at ``max_steps``."""
    if step <= cfg.warmup_steps:
        return cfg.lr * step / max(1, cfg.warmup_steps)
    frac = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.max_steps - cfg.warmup_steps))
    lo = cfg.lr * cfg.min_lr_frac
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * frac))


def train(model_cfg: GPTConfig, cfg: TrainConfig, train_source, val_source, out_dir: str | Path,
          init_from: str | Path | None = None, resume: bool = True,
          callback: Callable[[int, GPT, dict], None] | None = None, data_id: str | None = None) -> TrainResult:
    """Train one phase; ``out_dir`` receives ``last.pt`` and ``best.pt``.

    ``train_source`` / ``val_source``: window sources of :mod:`models.gpt_data` whose
    items are (tokens (L,), components (L,)); ``val_source`` may be None (no evaluation,
    ``best.pt`` = last). ``init_from``: a checkpoint whose weights start this phase (its
    architecture must match) when ``out_dir`` holds no ``last.pt`` to resume.
    ``callback(step, model, metrics)`` runs after every step (progress hooks, tests).
    ``data_id``: identity of the training data (the dataset's ``dataset_id``), kept in the
    checkpoints; resuming a checkpoint written for other data is refused.
    """
    out_dir = Path(out_dir)
    rank, local_rank, world = _dist()
    ddp = world > 1
    dev, dt = _device_dtype(cfg, local_rank)
    if ddp and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    is_main = rank == 0
    weights = normalise_weights(cfg.loss_weights)
    src_vocab = getattr(train_source, "vocab", None)
    if src_vocab is not None and (src_vocab.image_vocab, src_vocab.traj_vocab) != (model_cfg.image_vocab,
                                                                                   model_cfg.traj_vocab):
        raise VocabMismatchError(f"training windows use V_img={src_vocab.image_vocab}, K={src_vocab.traj_vocab} but "
                                 f"the model has V_img={model_cfg.image_vocab}, K={model_cfg.traj_vocab}")
    seq_len = getattr(train_source, "seq_len", None)
    if seq_len is not None and seq_len - 1 > model_cfg.block_size:
        raise WorldModelError(f"training windows of {seq_len} tokens need block_size >= {seq_len - 1}, the model "
                              f"has {model_cfg.block_size}")

    torch.manual_seed(cfg.seed)
    model = GPT(model_cfg).to(dev)
    opt = model.configure_optimizer(cfg.weight_decay, cfg.lr, (cfg.beta1, cfg.beta2), dev.type)
    scaler = torch.amp.GradScaler("cuda", enabled=(dev.type == "cuda" and dt == torch.float16))
    sampler = WindowSampler(train_source, cfg.batch_size, cfg.seed, rank, world, shuffle_buffer=cfg.shuffle_buffer)
    step, best_val, best_step, since_best, history = 0, None, None, 0, []
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"

    if resume and last_path.is_file():
        ck = load_checkpoint(last_path, map_location=dev)
        check_arch(model_cfg, ck["model_config"], last_path)
        if data_id is not None and ck.get("data_id") not in (None, data_id):
            raise WorldModelError(f"{last_path} was trained on dataset {ck['data_id']}, not on this one ({data_id}): "
                                  f"train into a new --out folder (or remove {out_dir}) to start over")
        if data_id is not None and ck.get("data_id") is None:
            log.warning("%s does not record the dataset it was trained on; resuming without checking", last_path)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        if "scaler" in ck and scaler.is_enabled():
            scaler.load_state_dict(ck["scaler"])
        sampler.load_state_dict(ck["sampler"][rank] if rank < len(ck["sampler"]) else ck["sampler"][0])
        step, best_val, best_step = int(ck["step"]), ck.get("best_val"), ck.get("best_step")
        since_best, history = int(ck.get("since_best", 0)), list(ck.get("history", []))
        if ck.get("finished"):
            log.info("%s: phase already finished at step %d", last_path, step)
            return TrainResult(ck.get("status", "done"), step, best_val, best_step, "already finished", 0.0, 0.0,
                               str(last_path), str(best_path) if best_path.is_file() else None, history)
        log.info("resumed %s at step %d", last_path, step)
    elif init_from is not None:
        ck = load_checkpoint(init_from, map_location=dev)
        check_arch(model_cfg, ck["model_config"], Path(init_from))
        model.load_state_dict(ck["model"])
        log.info("initialised from %s (step %s)", init_from, ck.get("step"))

    raw = model
    if ddp:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    autocast = (lambda: torch.autocast(device_type=dev.type, dtype=dt)) if dt != torch.float32 else contextlib.nullcontext

    def sampler_states() -> list[dict]:
        if not ddp:
            return [sampler.state_dict()]
        states: list = [None] * world
        dist.all_gather_object(states, sampler.state_dict())
        return states

    def state(status: str, finished: bool) -> dict:
        d = {"model_config": model_cfg.to_dict(), "train_config": dataclasses.asdict(cfg), "model": raw.state_dict(),
             "optimizer": opt.state_dict(), "step": step, "best_val": best_val, "best_step": best_step,
             "since_best": since_best, "history": history, "status": status, "finished": finished,
             "data_id": data_id}
        if scaler.is_enabled():
            d["scaler"] = scaler.state_dict()
        return d

    def write(path: Path, status: str = "running", finished: bool = False) -> None:
        states = sampler_states()  # collective: every rank calls it
        if is_main:
            d = state(status, finished)
            d["sampler"] = states
            save_checkpoint(path, d)

    def bcast(x: float) -> float:
        if not ddp:
            return x
        t = torch.tensor([x], dtype=torch.float64, device=dev)
        dist.broadcast(t, 0)
        return float(t.item())

    bar = None
    if is_main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_steps, initial=step, unit="step", desc="gpt", dynamic_ncols=True)
    t0 = time.perf_counter()
    tokens_seen, status, message = 0, "done", ""
    model.train()
    while step < cfg.max_steps:
        step += 1
        lr = lr_at(step, cfg)
        for g in opt.param_groups:
            g["lr"] = lr
        torch.manual_seed(cfg.seed * 1_000_003 + step * 131 + rank)  # dropout as a function of (seed, step, rank)
        loss_acc = torch.zeros((), device=dev)
        for micro in range(cfg.grad_accum):
            x, c = sampler.next_batch()
            x, c = x.to(dev, non_blocking=True), c.to(dev, non_blocking=True).long()
            sync = (not ddp) or micro == cfg.grad_accum - 1
            ctx = contextlib.nullcontext() if sync else model.no_sync()
            with ctx:
                with autocast():
                    logits = model(x[:, :-1])
                loss, _ = weighted_loss(logits, x[:, 1:], c[:, 1:], weights.to(dev))
                scaler.scale(loss / cfg.grad_accum).backward()
            loss_acc += loss.detach() / cfg.grad_accum
            tokens_seen += x.numel() * world
        if ddp:
            dist.all_reduce(loss_acc)
            loss_acc /= world
        scaler.unscale_(opt)
        gnorm = torch.nn.utils.clip_grad_norm_(raw.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
        loss_v, gnorm_v = float(loss_acc), float(gnorm)
        if not (math.isfinite(loss_v) and math.isfinite(gnorm_v)):
            good = load_checkpoint(last_path)["step"] if last_path.is_file() else None
            status = "nan"
            message = (f"non-finite loss {loss_v} (gradient norm {gnorm_v}) at step {step}: stopped without saving; "
                       + (f"{last_path} keeps the last good state (step {good})" if good is not None
                          else "no checkpoint had been written yet"))
            log.error(message)
            step -= 1
            break
        scaler.step(opt)
        scaler.update()
        opt.zero_grad(set_to_none=True)
        metrics = {"loss": loss_v, "lr": lr, "grad_norm": gnorm_v}

        do_eval = val_source is not None and (step % cfg.eval_interval == 0 or step == cfg.max_steps)
        if do_eval:
            ev = evaluate(raw, val_source, weights, cfg.eval_batch_size, cfg.eval_batches, dev, autocast) if is_main else {}
            val = bcast(ev.get("loss", float("nan")) if is_main else 0.0)
            history.append({"step": step, "train_loss": loss_v, **ev})
            metrics["val"] = val
            if best_val is None or val < best_val:
                best_val, best_step, since_best = val, step, 0
                write(best_path)
            else:
                since_best += 1
            log.info("step %d: train %.4f, held-out %.4f (best %.4f at %d)", step, loss_v, val, best_val, best_step)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss_v:.3f}", lr=f"{lr:.2e}", **({"val": f"{metrics['val']:.3f}"} if do_eval else {}))
        if (do_eval or step % cfg.checkpoint_interval == 0) and step < cfg.max_steps:
            write(last_path)
        if callback is not None:
            callback(step, raw, metrics)

        if cfg.patience is not None and since_best >= cfg.patience:
            status, message = "early_stopped", f"no held-out improvement in {since_best} evaluations"
            break
        out_of_time = cfg.max_time_s is not None and time.perf_counter() - t0 > cfg.max_time_s
        if bcast(float(out_of_time)) > 0 and step < cfg.max_steps:
            status, message = "time_budget", f"wall-clock budget of {cfg.max_time_s} s spent at step {step}"
            break

    if status != "nan":
        finished = status in ("done", "early_stopped")
        write(last_path, status, finished)
        if val_source is None and is_main:
            save_checkpoint(best_path, {**load_checkpoint(last_path)})
        message = message or f"finished {step} steps"
    if bar is not None:
        bar.close()
    elapsed = time.perf_counter() - t0
    return TrainResult(status, step, best_val, best_step, message, elapsed, tokens_seen / max(elapsed, 1e-9),
                       str(last_path) if last_path.is_file() else None,
                       str(best_path) if best_path.is_file() else None, history)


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


def grid_of(info: dict, tokens_per_frame: int) -> tuple[int, int]:
    """Token grid: ``info["grid"]`` when the dataset states it, else the 1:2 aspect of the
    128x256 frames (T = 128 → 8 x 16, T = 512 → 16 x 32)."""
    if "grid" in info:
        h, w = (int(x) for x in info["grid"])
    else:
        h = int(round(math.sqrt(tokens_per_frame / 2)))
        w = tokens_per_frame // max(h, 1)
    if h * w != tokens_per_frame:
        raise WorldModelError(f"meta/info.json: T={tokens_per_frame} is not a {h}x{w} grid; state 'grid': [h, w]")
    return h, w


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


# ---------------------------------------------------------------- count-table baselines (commaVQ)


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


# ---------------------------------------------------------------- trajectory and frame metrics


def traj_prf(pred: np.ndarray, true: np.ndarray, n_templates: int | None = None) -> dict:
    """Macro precision / recall / F1 over templates (DESIGN.md: micro F1 = accuracy says little).

    Templates that occur in ``true`` or ``pred`` are averaged; a template never
    predicted has precision 0, one never true has recall 0 (sklearn's convention with
    ``zero_division=0``). ``accuracy`` is reported alongside.
    """
    pred, true = np.asarray(pred).ravel(), np.asarray(true).ravel()
    if pred.shape != true.shape:
        raise WorldModelError(f"{pred.size} predictions for {true.size} ground-truth tokens")
    labels = np.union1d(pred, true)
    if n_templates is not None and (labels.min(initial=0) < 0 or labels.max(initial=0) >= n_templates):
        raise WorldModelError(f"template ids outside [0, {n_templates})")
    p, r, f = [], [], []
    for k in labels:
        tp = np.sum((pred == k) & (true == k))
        npred, ntrue = np.sum(pred == k), np.sum(true == k)
        pk = tp / npred if npred else 0.0
        rk = tp / ntrue if ntrue else 0.0
        p.append(pk)
        r.append(rk)
        f.append(2 * pk * rk / (pk + rk) if pk + rk else 0.0)
    return {"precision": float(np.mean(p)), "recall": float(np.mean(r)), "f1": float(np.mean(f)),
            "accuracy": float(np.mean(pred == true)) if pred.size else 0.0, "templates": int(labels.size)}


def dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Dynamic time warping distance between paths a (N, 2) and b (M, 2): the least sum of
    Euclidean distances (metres) along a monotone alignment of their waypoints."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    n, m = cost.shape
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[n, m])


def template_paths(templates: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Decode template ids (B,) with ``templates`` (K, N, 2) → paths (B, N, 2) in metres."""
    templates = np.asarray(templates)
    if templates.ndim != 3 or templates.shape[2] != 2:
        raise WorldModelError(f"templates must be (K, N, 2), got {templates.shape}")
    ids = np.asarray(ids)
    if ids.min(initial=0) < 0 or ids.max(initial=0) >= len(templates):
        raise WorldModelError(f"template ids outside [0, {len(templates)})")
    return templates[ids]


def mean_dtw(pred_paths: np.ndarray, true_paths: np.ndarray) -> float:
    """Mean DTW (metres) over paired paths (B, N, 2)."""
    return float(np.mean([dtw(p, t) for p, t in zip(pred_paths, true_paths, strict=True)]))


def most_frequent_paths(train_ids: np.ndarray, templates: np.ndarray, n: int) -> np.ndarray:
    """Baseline: the train split's most frequent template for every one of ``n`` samples."""
    k = int(np.bincount(np.asarray(train_ids).ravel(), minlength=len(templates)).argmax())
    return np.repeat(np.asarray(templates)[k][None], n, axis=0)


def constant_velocity_paths(past: np.ndarray) -> np.ndarray:
    """Baseline: extrapolate the last past step. ``past`` (B, N, 2), oldest first, at
    t − H … t − H/N in the ego frame at t (origin = now); returns future (B, N, 2) at
    t + H/N … t + H: waypoint k = k · (0 − past[-1])."""
    past = np.asarray(past, dtype=np.float64)
    step = -past[:, -1, :]  # displacement over one waypoint interval
    k = np.arange(1, past.shape[1] + 1, dtype=np.float64)[None, :, None]
    return k * step[:, None, :]


def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 2.0) -> float:
    """PSNR in dB of images in [-1, 1] (``data_range`` = 2); inf when equal."""
    mse = float(np.mean((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(data_range ** 2 / mse)


def predicted_frame_psnr(pred_tokens: np.ndarray, target: np.ndarray,
                         decode: Callable[[np.ndarray], np.ndarray]) -> dict:
    """PSNR of decoded predicted frames against decoded ground-truth tokens (or frames).

    ``pred_tokens``: (B, T); ``target``: (B, T) tokens (decoded too, so the figure
    measures the world model, not the tokenizer) or (B, 3, H, W) frames in [-1, 1];
    ``decode(tokens (B, T)) -> images (B, 3, H, W)`` in [-1, 1] (the tokenizer's
    decoder). Returns mean and per-frame PSNR.
    """
    pred_img = np.asarray(decode(np.asarray(pred_tokens)))
    tgt = np.asarray(target)
    tgt_img = np.asarray(decode(tgt)) if tgt.ndim == 2 else tgt
    if pred_img.shape != tgt_img.shape:
        raise WorldModelError(f"decoded predictions {pred_img.shape} vs targets {tgt_img.shape}")
    per = [psnr(p, t) for p, t in zip(pred_img, tgt_img, strict=True)]
    finite = [x for x in per if math.isfinite(x)]
    return {"psnr": float(np.mean(finite)) if finite else float("inf"), "per_frame": per}


@torch.no_grad()
def throughput(model: GPT, context: torch.Tensor, what: str = "frame", n: int = 1, use_cache: bool = True,
               repeats: int = 1) -> float:
    """Frames/s of next-frame generation (``what='frame'``: ``n`` frames after ``context``)
    or predictions/s of the trajectory token (``what='traj'``), over batch and repeats."""
    fn = {"frame": lambda: sample_frames(model, context, n, temperature=1.0, use_cache=use_cache,
                                         generator=torch.Generator(device=context.device).manual_seed(0)),
          "traj": lambda: sample_trajectory(model, context, use_cache=use_cache)}[what]
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    dt = time.perf_counter() - t0
    return context.shape[0] * repeats * (n if what == "frame" else 1) / dt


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

    Measured (2-core shared CPU, load ~6, default recipe, 2026-12-12): count table
    3.755 nats (alpha 30), per-position unigram 6.579; the GPT (0.97 M parameters)
    3.212 nats after 180 steps in the 900 s budget (best held-out step 175), i.e.
    0.54 nats below the table. Ablation, same recipe with ``history_frames=0`` (a plain
    GPT that must find the previous frames' cell through attention): 6.586 nats after
    96 steps / 544 s (held-out 6.45 at step 75, where the recipe is at 3.45).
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
