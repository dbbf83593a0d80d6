"""One training phase of the GPT world model: :func:`train`, its config and the held-out
cross-entropy (:func:`evaluate`).

``train(...)`` is the loop: AdamW with linear warm-up and cosine decay, gradient
clipping, bf16 (fp16 + loss scaling on CUDA without bf16) autocast on CUDA, fp32 on
CPU, checkpoints (:mod:`models.gpt_checkpoint`) holding the model config, the train
config, the weights, the optimizer, the step and the data sampler's position, so a
resumed run continues exactly as the uninterrupted one would have. Held-out evaluation
every ``eval_interval`` steps keeps ``best.pt`` (by the figure ``select_by`` names);
``patience`` stops early. A non-finite
loss or gradient stops the run without writing: ``last.pt`` stays the last good state
and the result says so. Under ``torchrun`` (``WORLD_SIZE`` > 1) it runs DDP (NCCL on
CUDA, gloo on CPU), each rank on its own share of the windows; rank 0 evaluates and
writes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
import torch.nn.functional as F

from models.gpt import (
    COMPONENTS,
    GPT,
    GPTConfig,
    WorldModelError,
    normalise_weights,
    template_soft_targets,
    weighted_loss,
)
from models.gpt_checkpoint import check_arch, load_checkpoint, save_checkpoint
from models.gpt_data import VocabMismatchError, WindowSampler, iterate_batches

log = logging.getLogger(__name__)

# A phase under a wall-clock budget keeps this many times its longest held-out evaluation
# in hand for the last one (evaluation time varies a little with the machine's load).
EVAL_MARGIN = 1.25

# The held-out figures that can choose best.pt (TrainConfig.select_by; keys of evaluate()).
SELECT_BY = ("loss", "future_traj")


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
    # The held-out figure that keeps best.pt and counts patience (SELECT_BY): "loss" (the
    # training objective) or "future_traj" (CE of the future-trajectory token alone; windows
    # without one, as in the frames-only pre-training, fall back to "loss"). Why: in the loss
    # the future token is 1 of the 7 trajectory targets of a window; the 6 past slots are
    # nearly fixed by the frames, so the loss can fall while the future prediction does not.
    select_by: str = "loss"
    max_time_s: float | None = None  # wall-clock budget of one invocation (a resume continues)
    seed: int = 0  # data order and dropout are functions of (seed, step, rank)
    device: str = "auto"  # auto = cuda:LOCAL_RANK when CUDA is present, else cpu
    dtype: str = "auto"  # auto = bf16 on CUDA with bf16, fp16 on older CUDA, fp32 on CPU; or fp32 / bf16 / fp16
    threads: int | None = None  # torch intra-op threads on CPU (None = leave torch's choice)
    progress: bool = True  # on rank 0: a bar in a terminal, a log line every ~10 s otherwise (pipelines.progress)
    shuffle_buffer: int = 4096  # windows held for shuffling a streamed (Parquet) source
    # Trajectory targets smoothed over the geometric neighbours of the true template
    # (models.gpt.template_soft_targets): the share of each target moved to them (0 = one-hot
    # targets) and the kernel's width, metres of mean waypoint distance. Needs the templates.
    traj_smoothing: float = 0.0
    traj_smoothing_m: float = 1.0
    # Share of the input image tokens replaced by random codes in each training window (the
    # targets stay clean; :func:`corrupt_image_inputs`): 0 = none.
    image_noise: float = 0.0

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
    best_val: float | None  # the held-out figure TrainConfig.select_by names, at best_step
    best_step: int | None
    message: str
    elapsed_s: float
    tokens_per_s: float
    last_checkpoint: str | None
    best_checkpoint: str | None
    history: list[dict] = field(default_factory=list)


# ---------------------------------------------------------------- input noise


def corrupt_image_inputs(tokens: torch.Tensor, components: torch.Tensor, share: float, image_vocab: int,
                         generator: torch.Generator | None = None) -> torch.Tensor:
    """A copy of the input ids ``tokens`` (B, L) with a ``share`` of the image tokens (those
    whose ``components`` (B, L) are image or video) replaced by uniformly random codes in
    [0, ``image_vocab``); trajectory and structural tokens are kept.

    Why: with 40 training drives the model can tell each training window by its exact image
    tokens and learn its future trajectory by heart (top-1 accuracy 0.44 on the training
    windows that stop for a cause, 0.00 on the test drives' while the past-token table reads
    off the stop with 0.23). Noisy codes make the exact tokens unreliable, so what the
    trajectory tokens say counts for more, and image predictions must hold up when a cell
    differs from anything seen (a denoising objective; the targets are the clean tokens).
    """
    if not 0.0 <= share < 1.0:
        raise WorldModelError(f"image_noise {share} must be in [0, 1)")
    is_img = (components == 0) | (components == 1)
    hit = is_img & (torch.rand(tokens.shape, generator=generator, device=tokens.device) < share)
    noise = torch.randint(0, image_vocab, tokens.shape, generator=generator, device=tokens.device)
    return torch.where(hit, noise.to(tokens.dtype), tokens)


# ---------------------------------------------------------------- evaluation


@torch.no_grad()
def evaluate(model: torch.nn.Module, source, weights, batch_size: int = 32, max_batches: int | None = None,
             device="cpu", autocast=contextlib.nullcontext) -> dict:
    """Cross-entropy per component, their convex combination and perplexity on ``source``.

    Returns ``{"image", "video", "traj"}`` mean CE in nats (None when absent), ``loss``
    (the training objective), ``ce`` (mean over all scored tokens), ``ppl`` = exp(ce),
    and the token count per component (``n_image`` ...). The future-trajectory token (the
    target after each BOS_TRAJ; one per ``full`` window, also inside ``traj``) on its own:
    ``future_traj`` (its CE over the whole vocabulary, as in the loss), ``future_traj_acc``
    (top-1 among the K trajectory ids, as decoding chooses) and ``n_future_traj``.
    """
    was = model.training
    model.eval()
    w = normalise_weights(weights)
    sums = torch.zeros(3, 2, dtype=torch.float64)
    fut = torch.zeros(3, dtype=torch.float64)  # future-trajectory CE sum, correct top-1, count
    mcfg = getattr(model, "cfg", None)
    v = mcfg.vocab if getattr(mcfg, "traj_slots", 0) else None
    for x, c in iterate_batches(source, batch_size, max_batches):
        x, c = x.to(device), c.to(device)
        with autocast():
            logits = model(x[:, :-1])
        _, parts = weighted_loss(logits, x[:, 1:], c[:, 1:].long(), w.to(device))
        sums += torch.stack([parts[k].cpu() for k in COMPONENTS])
        if v is not None:
            at = x[:, :-1] == v.bos_traj
            if bool(at.any()):
                lf, tgt = logits[at].float(), x[:, 1:][at]
                top = lf[:, v.traj_offset:v.traj_offset + v.traj_vocab].argmax(-1) + v.traj_offset
                fut += torch.tensor([float(F.cross_entropy(lf, tgt, reduction="sum")),
                                     float((top == tgt).sum()), float(at.sum())], dtype=torch.float64)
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
    n_fut = int(fut[2])
    out["future_traj"] = float(fut[0] / n_fut) if n_fut else None
    out["future_traj_acc"] = float(fut[1] / n_fut) if n_fut else None
    out["n_future_traj"] = n_fut
    return out


# ---------------------------------------------------------------- the loop


def _dist() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")), world


class DeviceError(WorldModelError):
    """A device asked for that this machine does not have (e.g. ``--device cuda`` without a GPU)."""


def device_dtype(cfg: TrainConfig, local_rank: int) -> tuple[torch.device, torch.dtype]:
    """The torch device and autocast dtype of ``cfg`` (``auto``: CUDA when present); a
    :class:`DeviceError` for a device this machine lacks."""
    if cfg.device == "auto":
        dev = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(cfg.device)
        except RuntimeError as e:
            raise DeviceError(f"device {cfg.device!r}: {e}; expected auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"device {cfg.device!r} asked for, but torch sees no CUDA GPU on this machine "
                              f"(torch {torch.__version__}, CUDA build {torch.version.cuda}); use --device cpu or auto")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DeviceError(f"device {cfg.device!r} asked for, but this machine has {torch.cuda.device_count()} "
                              f"CUDA GPU(s)")
    elif dev.type != "cpu":
        raise DeviceError(f"device {cfg.device!r}: expected auto, cpu, cuda or cuda:N")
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
          callback: Callable[[int, GPT, dict], None] | None = None, data_id: str | None = None,
          eval_reserve_s: float = 0.0, traj_templates=None, traj_prior=None,
          traj_prior_folds=None) -> TrainResult:
    """Train one phase; ``out_dir`` receives ``last.pt`` and ``best.pt``.

    ``train_source`` / ``val_source``: window sources of :mod:`models.gpt_data` whose
    items are (tokens (L,), components (L,)); ``val_source`` may be None (no evaluation,
    ``best.pt`` = last). ``init_from``: a checkpoint whose weights start this phase (its
    architecture must match) when ``out_dir`` holds no ``last.pt`` to resume.
    ``callback(step, model, metrics)`` runs after every step (progress hooks, tests).
    ``data_id``: identity of the training data (the dataset's ``dataset_id``), kept in the
    checkpoints; resuming a checkpoint written for other data is refused.
    ``traj_templates``: (K, N, 2) metres, the dataset's trajectory templates; needed when
    ``cfg.traj_smoothing`` > 0 and the model has trajectory slots (the soft targets of
    :func:`models.gpt.template_soft_targets`; the held-out loss stays one-hot).
    ``traj_prior``: (K, K) log-probabilities, the trajectory prior of a model with
    ``traj_prior`` and trajectory slots (:func:`models.gpt_train.fit_trajectory_prior`); set
    when the phase starts (after ``init_from``), not on resume (the checkpoint holds it).
    ``traj_prior_folds``: (F, K, K), the cross-fitted priors the training windows' folds
    index (a ``train_source`` whose items carry a fold; :func:`models.gpt_train.crossfit_trajectory_prior`);
    set on every start, resumes included (checkpoints do not hold them). Evaluation and
    inference use ``traj_prior``.

    ``cfg.max_time_s`` ends the phase before the budget is spent: training stops once the
    time left is less than one held-out evaluation (``eval_reserve_s``, the planner's
    estimate, or the longest evaluation measured so far if longer, times
    :data:`EVAL_MARGIN`), and a phase stopped by the budget ends with that evaluation, so
    ``best.pt`` exists and has been evaluated.
    """
    out_dir = Path(out_dir)
    if cfg.select_by not in SELECT_BY:
        raise WorldModelError(f"select_by={cfg.select_by!r}: best.pt is chosen by one of {', '.join(SELECT_BY)}")
    rank, local_rank, world = _dist()
    ddp = world > 1
    dev, dt = device_dtype(cfg, local_rank)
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
    soft = None
    if cfg.traj_smoothing > 0 and model_cfg.traj_slots and model_cfg.traj_vocab:
        if traj_templates is None:
            raise WorldModelError(f"traj_smoothing={cfg.traj_smoothing} needs the dataset's trajectory templates "
                                  f"(meta/trajectory_templates.parquet); none were given")
        soft = template_soft_targets(traj_templates, cfg.traj_smoothing, cfg.traj_smoothing_m)
        if soft.shape[0] != model_cfg.traj_vocab:
            raise VocabMismatchError(f"{soft.shape[0]} trajectory templates for a model with K={model_cfg.traj_vocab}")
        soft = soft.to(dev)
    traj_offset = model_cfg.vocab.traj_offset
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
        was_select = ck.get("train_config", {}).get("select_by", "loss")
        if was_select != cfg.select_by:
            raise WorldModelError(f"{last_path} kept best.pt by select_by={was_select!r}, this config asks for "
                                  f"{cfg.select_by!r}: the best figures are not comparable; keep {was_select!r} to "
                                  f"resume, or train into a new --out folder")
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
    if step == 0 and model.traj_prior_logp is not None and model_cfg.traj_slots:
        if traj_prior is None:
            raise WorldModelError("the model has a trajectory prior (traj_prior=True) but none was given: fit it "
                                  "on the training windows (models.gpt_train.fit_trajectory_prior)")
        model.set_traj_prior(traj_prior)
    if getattr(train_source, "fold_of", None) is not None:
        if traj_prior_folds is None:
            raise WorldModelError("the training windows carry cross-fitting folds but no cross-fitted priors were "
                                  "given (traj_prior_folds)")
        model.set_traj_prior_folds(traj_prior_folds)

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

    eval_s = [float(eval_reserve_s)]  # the longest held-out evaluation so far (seconds; the estimate until measured)

    def held_out(train_loss: float) -> float:
        """Evaluate on ``val_source`` (rank 0), keep ``best.pt``; the held-out loss (every rank)."""
        nonlocal best_val, best_step, since_best
        t_ev = time.perf_counter()
        ev = evaluate(raw, val_source, weights, cfg.eval_batch_size, cfg.eval_batches, dev, autocast) if is_main else {}
        val = bcast(ev.get("loss", float("nan")) if is_main else 0.0)
        picked = ev.get(cfg.select_by)
        score = bcast((picked if picked is not None else ev.get("loss", float("nan"))) if is_main else 0.0)
        history.append({"step": step, "train_loss": train_loss, **ev})
        if best_val is None or score < best_val:
            best_val, best_step, since_best = score, step, 0
            write(best_path)
        else:
            since_best += 1
        eval_s[0] = max(eval_s[0], time.perf_counter() - t_ev)
        fut = (f", future trajectory CE {ev['future_traj']:.4f} top-1 {ev['future_traj_acc']:.3f}"
               if is_main and ev.get("future_traj") is not None else "")
        log.info("step %d: train %.4f, held-out %.4f%s (best %s %.4f at %d)", step, train_loss, val, fut,
                 cfg.select_by if picked is not None or not is_main else "loss", best_val, best_step)
        return val

    bar = None
    if is_main and cfg.progress:
        from pipelines.progress import progress_bar

        bar = progress_bar(cfg.max_steps, "gpt", "step", initial=step, dynamic_ncols=True)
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
            x, c, *fold = sampler.next_batch()
            x, c = x.to(dev, non_blocking=True), c.to(dev, non_blocking=True).long()
            fold = fold[0].to(dev) if fold else None
            sync = (not ddp) or micro == cfg.grad_accum - 1
            ctx = contextlib.nullcontext() if sync else model.no_sync()
            with ctx:
                inp = x[:, :-1]
                if cfg.image_noise > 0:
                    inp = corrupt_image_inputs(inp, c[:, :-1], cfg.image_noise, model_cfg.image_vocab)
                with autocast():
                    logits = model(inp, prior_fold=fold)
                loss, _ = weighted_loss(logits, x[:, 1:], c[:, 1:], weights.to(dev), soft, traj_offset)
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
            metrics["val"] = held_out(loss_v)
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
        # stop while one more evaluation still fits in the budget (do_eval: this step's is done)
        reserve = eval_s[0] * EVAL_MARGIN if val_source is not None else 0.0
        out_of_time = cfg.max_time_s is not None and time.perf_counter() - t0 + reserve > cfg.max_time_s
        if bcast(float(out_of_time)) > 0 and step < cfg.max_steps:
            status = "time_budget"
            message = (f"wall-clock budget of {cfg.max_time_s:.0f} s reached at step {step} of {cfg.max_steps} "
                       f"(keeping {reserve:.0f} s for the last held-out evaluation)")
            if val_source is not None and not do_eval:
                held_out(loss_v)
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
