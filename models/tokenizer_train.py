"""Training and evaluating the VQ-VAE frame tokenizer on ``frames.npy`` memmaps.

    python -m models.tokenizer_train --frames work/cache/ingest/<key>/frames ... \\
        --importance work/cache/importance/<key>/importance ... --out work/tokenizer
    python -m models.tokenizer_train eval --checkpoint work/tokenizer/vqvae-<sha>.pt --frames DIR ...
    python -m models.tokenizer_train export --checkpoint work/tokenizer/vqvae-<sha>.pt --out DIR

Data: each recording is a folder holding ``frames.npy`` uint8 (N, 128, 256, 3) (the
``ingest`` stage's output) and, for importance weighting, a folder holding
``importance.npy`` float16 (N, 128, 256). Frames are read from the memmaps batch by
batch (never held in memory); frames of another size or with 1 / 4 channels go through
:func:`models.vqvae.prepare_frames`.

Training (:func:`train_tokenizer`): AdamW with linear warm-up and cosine decay, gradient
clipping, the importance-weighted squared error of :func:`models.vqvae.reconstruction_loss`
(weights = importance ** ``importance_power``, 0.5 by default) plus the quantizer's
commitment loss; the same weights steer the codebook's EMA k-means
(``importance_codebook``). Batches are a function of (seed, step) — epoch permutations
of all frames — and the quantizer's random draws use a generator seeded by (seed, step),
so a run resumed from its state file gives the same bytes as an uninterrupted one. The
state (model, optimizer, step, history) is written atomically to
``<work_dir>/train_state.pt`` every ``ckpt_every`` steps. A non-finite loss or gradient
stops training with :class:`~models.vqvae_config.TrainingDivergedError`, leaving the last good
state file untouched.

Outputs in ``out_dir``: ``vqvae-<sha256[:16]>.pt`` (weights + config, named by the
file's sha256), ``vqvae-<sha256[:16]>.json`` (sha256, config, steps, metrics, data) and
``vqvae-<sha256[:16]>-recon.png`` (originals above reconstructions).

CPU budget of the default config (``cpu`` preset: 0.36 GFLOP to encode a frame, 0.87
GFLOP encode + decode; batch 8; 600 steps = 4800 frames seen, 2.7 passes over the 6 x 300
synthetic training frames): about a quarter of a CPU-second per step on one thread, so
``make dataset``'s tokenizer takes minutes. One torch thread: on a busy small CPU two
threads were many times slower. Larger configs (``preset('gpu')``, batch 32, 20k+ steps) are for
accelerators.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from models.vqvae_config import TokenizerError, TrainingDivergedError, VQVAEConfig, preset
from pipelines.contracts.schema import FRAME_HEIGHT, FRAME_WIDTH

if TYPE_CHECKING:  # torch is imported inside the functions that train or evaluate
    from models.vqvae import VQVAE

log = logging.getLogger(__name__)

STATE_NAME = "train_state.pt"


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings; the model's architecture is :class:`VQVAEConfig`."""

    steps: int = 600  # CPU default: minutes on one core (see the module docstring)
    batch_size: int = 8  # frames per step
    lr: float = 2e-3  # AdamW peak learning rate
    warmup_steps: int = 50  # linear warm-up from lr / 10
    min_lr_frac: float = 0.05  # cosine decay down to lr * min_lr_frac at the last step
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # max global gradient norm
    importance_weighting: bool = True  # weight the reconstruction error by the importance map
    importance_codebook: bool = True  # ... and the codebook's EMA k-means (needs importance_weighting)
    # loss weight = importance ** power: 1 = the map itself; 0.5 flattens it (floor 0.05 ->
    # 0.22), which on a small budget learns the whole frame faster and still wins the
    # masked metric (see tests/bench/bench_tokenizer.py)
    importance_power: float = 0.5
    gradient_weight: float = 0.0  # weight of the image-gradient term of reconstruction_loss
    hflip: bool = False  # random horizontal flips (off: traffic drives on one side)
    seed: int = 0
    ckpt_every: int = 100  # steps between state files (resume points)
    log_every: int = 50
    eval_frames: int = 256  # validation frames evaluated at the end (evenly spaced)
    eval_batch: int = 32
    grid_frames: int = 4  # frames in the reconstruction grid PNG

    def __post_init__(self):
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "eval_batch"):
            if getattr(self, name) < 1:
                raise TokenizerError(f"tokenizer training: {name}={getattr(self, name)} must be >= 1")
        if not 0.0 < self.importance_power <= 4.0:
            raise TokenizerError(f"tokenizer training: importance_power={self.importance_power} must lie in (0, 4]")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TokenizerError(f"tokenizer training: lr={self.lr} must be a positive number")


@dataclass
class TrainResult:
    """What :func:`train_tokenizer` produced."""

    checkpoint: Path
    sha256: str
    info: dict
    model: VQVAE
    recon_png: Path | None = None
    history: list[dict] = field(default_factory=list)


# ---------------------------------------------------------------- data


def _npy(folder_or_file: str | Path, name: str) -> Path:
    p = Path(folder_or_file)
    return p / name if p.is_dir() else p


class FrameSet:
    """Frames (and optional importance maps) of several recordings, read from memmaps.

    ``frames_dirs``: folders with ``frames.npy`` (or the files); ``importance_dirs``:
    folders with ``importance.npy`` aligned with them, or None. ``ranges``: per
    recording, the ``(start, stop)`` frame range to use (None = all).
    """

    def __init__(self, frames_dirs: Sequence[str | Path], importance_dirs: Sequence[str | Path] | None = None,
                 ranges: Sequence[tuple[int, int]] | None = None):
        if importance_dirs is not None and len(importance_dirs) != len(frames_dirs):
            raise TokenizerError(f"{len(frames_dirs)} frame folders but {len(importance_dirs)} importance folders")
        self.names: list[str] = []
        self.frames: list[np.ndarray] = []
        self.weights: list[np.ndarray | None] = []
        for k, fd in enumerate(frames_dirs):
            fp = _npy(fd, "frames.npy")
            if not fp.is_file():
                raise TokenizerError(f"{fp} does not exist (expected the ingest stage's frames.npy)")
            f = np.load(fp, mmap_mode="r")
            if f.ndim not in (3, 4) or (f.ndim == 4 and f.shape[-1] not in (1, 3, 4)):
                raise TokenizerError(f"{fp} has shape {f.shape}: expected (N, H, W[, C]) images, C in 1, 3, 4")
            w = None
            if importance_dirs is not None:
                wp = _npy(importance_dirs[k], "importance.npy")
                if not wp.is_file():
                    raise TokenizerError(f"{wp} does not exist (expected the importance stage's importance.npy)")
                w = np.load(wp, mmap_mode="r")
                if w.ndim != 3 or w.shape[0] != f.shape[0]:
                    raise TokenizerError(f"{wp} has shape {w.shape}: expected ({f.shape[0]}, H, W), one map per frame of {fp}")
            self.names.append(str(fd))
            self.frames.append(f)
            self.weights.append(w)
        self.ranges = [tuple(r) for r in ranges] if ranges is not None else [(0, len(f)) for f in self.frames]
        counts = [b - a for a, b in self.ranges]
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        if self.offsets[-1] == 0:
            raise TokenizerError("no frames to train or evaluate on (empty recordings)")

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def has_weights(self) -> bool:
        return all(w is not None for w in self.weights)

    def locate(self, i: int) -> tuple[int, int]:
        r = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return r, self.ranges[r][0] + int(i - self.offsets[r])

    def get(self, positions: Sequence[int]) -> tuple[np.ndarray, np.ndarray | None]:
        """uint8 (B, 128, 256, 3) frames and float32 (B, 128, 256) maps (or None)."""
        from models.vqvae import prepare_frames

        frames, maps = [], []
        for i in positions:
            r, j = self.locate(int(i))
            frames.append(prepare_frames(np.asarray(self.frames[r][j])))
            if self.has_weights:
                maps.append(_prepare_map(np.asarray(self.weights[r][j], np.float32)))
        return np.concatenate(frames), (np.stack(maps) if self.has_weights else None)


def _prepare_map(w: np.ndarray) -> np.ndarray:
    """An importance map of another size gets the frames' resize + crop (linear, [0, 1])."""
    w = np.nan_to_num(w, nan=0.0)
    if w.shape != (FRAME_HEIGHT, FRAME_WIDTH):
        from autolabel.frames import apply_crop, crop_plan

        h, wd = w.shape
        plan = crop_plan(wd, h, fy=float(max(h, wd)), cy=(h - 1) / 2.0, pitch_rad=None)
        w = apply_crop(w, plan)
    return np.clip(w, 0.0, 1.0).astype(np.float32)


def _step_seed(seed: int, step: int, what: str) -> int:
    return int(hashlib.sha256(f"{what}:{seed}:{step}".encode()).hexdigest()[:15], 16)


def batch_positions(n: int, batch: int, seed: int, step: int) -> np.ndarray:
    """Frame positions of one step: consecutive slices of per-epoch permutations."""
    pos = np.arange(step * batch, (step + 1) * batch, dtype=np.int64)
    out = np.empty(batch, np.int64)
    for epoch in np.unique(pos // n):
        perm = np.random.default_rng(_step_seed(seed, int(epoch), "epoch")).permutation(n)
        sel = pos // n == epoch
        out[sel] = perm[pos[sel] % n]
    return out


def evenly(n: int, k: int) -> np.ndarray:
    """min(n, k) evenly spaced positions in [0, n)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def split_holdout(frames_dirs: Sequence, frac: float) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Per recording (train range, held-out tail range) holding out the last ``frac`` of frames."""
    train, held = [], []
    for fd in frames_dirs:
        n = int(np.load(_npy(fd, "frames.npy"), mmap_mode="r").shape[0])
        k = int(math.floor(n * frac)) if frac > 0 else 0
        k = max(0, min(k, n - 1))  # at least one training frame per recording
        train.append((0, n - k))
        held.append((n - k, n))
    return train, held


# ---------------------------------------------------------------- training


def lr_at(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (0.1 + 0.9 * step / max(cfg.warmup_steps, 1))
    t = (step - cfg.warmup_steps) / max(cfg.steps - cfg.warmup_steps, 1)
    return cfg.lr * (cfg.min_lr_frac + (1 - cfg.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def _fresh_model(cfg: VQVAEConfig, seed: int) -> VQVAE:
    import torch

    from models.vqvae import VQVAE

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return VQVAE(cfg)


def _state_bytes(model, opt, step: int, history: list, run_sum: dict, identity: dict) -> bytes:
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                "history": history, "run_sum": run_sum, "identity": identity}, buf)
    return buf.getvalue()


def train_tokenizer(frames_dirs: Sequence[str | Path], importance_dirs: Sequence[str | Path] | None,
                    out_dir: str | Path, cfg: TrainConfig | None = None, val=None, *,
                    model_cfg: VQVAEConfig | None = None, val_importance_dirs: Sequence | None = None,
                    work_dir: str | Path | None = None, resume: bool = True,
                    init_checkpoint: str | Path | None = None, init_sha256: str | None = None,
                    train_ranges: Sequence[tuple[int, int]] | None = None,
                    val_ranges: Sequence[tuple[int, int]] | None = None,
                    bar: Callable | None = None, progress: bool = False) -> TrainResult:
    """Train a tokenizer; see the module docstring.

    ``frames_dirs`` / ``importance_dirs``: the train split's recordings (importance may
    be None when ``cfg.importance_weighting`` is off). ``val``: held-out frame folders
    (with ``val_importance_dirs`` for the masked RMSE), or a float in (0, 1) to hold out
    that tail fraction of every train recording, or None: the train folders restricted to
    ``val_ranges`` (per recording ``(start, stop)``; None = metrics on the training frames),
    with ``val_importance_dirs`` (default ``importance_dirs``) for the masked RMSE.
    ``train_ranges``: the frames to train on per recording (None = all). ``init_checkpoint``: fine-tune from these weights (its config must equal
    ``model_cfg``). ``work_dir`` holds the resumable state (default ``out_dir/.train``).
    ``bar(iterable, total=, desc=)``: a progress-bar wrapper (``progress=True``: :func:`pipelines.progress.track`).
    """
    import torch

    from models.vqvae import (
        check_config,
        checkpoint_bytes,
        read_checkpoint,
        reconstruction_loss,
        to_model,
        write_atomic,
    )

    cfg = cfg or TrainConfig()
    out_dir = Path(out_dir)
    work = Path(work_dir) if work_dir is not None else out_dir / ".train"
    work.mkdir(parents=True, exist_ok=True)
    if cfg.importance_weighting and importance_dirs is None:
        raise TokenizerError("importance_weighting is on but no importance folders were given "
                             "(pass importance_dirs or set importance_weighting=false)")
    if isinstance(val, float):
        if not 0.0 < val < 1.0:
            raise TokenizerError(f"val={val}: a held-out fraction must lie in (0, 1)")
        train_ranges, val_ranges = split_holdout(frames_dirs, val)
        val_dirs, val_imp = list(frames_dirs), importance_dirs
    elif val is None:
        val_dirs = list(frames_dirs)
        val_imp = val_importance_dirs if val_importance_dirs is not None else importance_dirs
        val_ranges = val_ranges or train_ranges
    else:
        val_dirs, val_imp = list(val), val_importance_dirs
    data = FrameSet(frames_dirs, importance_dirs if cfg.importance_weighting else None, train_ranges)

    init_meta: dict = {}
    if init_checkpoint is not None:
        ck = read_checkpoint(init_checkpoint, init_sha256)
        found = VQVAEConfig.from_dict(ck["config"])
        if model_cfg is not None:
            check_config(found, model_cfg, init_checkpoint)
        model_cfg = found
        init_meta = {"init_checkpoint": str(init_checkpoint),
                     "init_sha256": init_sha256 or hashlib.sha256(Path(init_checkpoint).read_bytes()).hexdigest()}
    model_cfg = model_cfg or VQVAEConfig()
    model = _fresh_model(model_cfg, cfg.seed)
    if init_checkpoint is not None:
        model.load_state_dict(ck["state_dict"])
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(0.9, 0.99), weight_decay=cfg.weight_decay)
    identity = {"model": model_cfg.to_dict(), "train": dataclasses.asdict(cfg), "frames": len(data),
                "recordings": data.names, **init_meta}
    step, history, run_sum = 0, [], {}
    state_path = work / STATE_NAME
    if resume and state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        if st.get("identity") != json.loads(json.dumps(identity)):
            raise TokenizerError(f"{state_path} belongs to another training run (other config or data); "
                                 "use another out_dir / work_dir or resume=False")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        step, history, run_sum = int(st["step"]), list(st["history"]), dict(st.get("run_sum") or {})
        log.info("resuming tokenizer training from %s at step %d", state_path, step)
    last_good = step if state_path.is_file() else None

    steps = range(step, cfg.steps)
    if bar is None and progress:
        from pipelines.progress import track

        bar = lambda it, total=None, desc="": track(it, total=total, desc=desc, unit="step")  # noqa: E731
    it = bar(steps, total=cfg.steps - step, desc="train tokenizer") if bar else steps
    model.train()
    t0, first = time.perf_counter(), step
    for step in it:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, step)
        pos = batch_positions(len(data), cfg.batch_size, cfg.seed, step)
        frames, maps = data.get(pos)
        x = to_model(frames)
        w = torch.from_numpy(maps) if maps is not None else None
        if w is not None and cfg.importance_power != 1.0:
            w = w.pow(cfg.importance_power)
        if cfg.hflip:
            flip = np.random.default_rng(_step_seed(cfg.seed, step, "flip")).random(len(pos)) < 0.5
            fl = torch.from_numpy(flip)
            x = torch.where(fl[:, None, None, None], x.flip(-1), x)
            if w is not None:
                w = torch.where(fl[:, None, None], w.flip(-1), w)
        gen = torch.Generator().manual_seed(_step_seed(cfg.seed, step, "vq"))
        x_hat, vq_loss, info = model(x, gen, w if cfg.importance_codebook else None)
        rec, parts = reconstruction_loss(x, x_hat, w, cfg.gradient_weight)
        loss = rec + vq_loss
        where = (f"last good state: {state_path} (step {last_good})" if last_good is not None
                 else "no state file was written yet")
        if not torch.isfinite(loss):
            raise TrainingDivergedError(f"tokenizer training stopped: loss is {float(loss.detach())} at step {step}; "
                                        f"{where}. Lower train.lr or check the frames/importance inputs")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        if not torch.isfinite(gnorm):
            raise TrainingDivergedError(f"tokenizer training stopped: gradient norm is {float(gnorm)} at step "
                                        f"{step}; {where}. Lower train.lr")
        opt.step()
        for k, v in {"loss": float(loss.detach()), **parts, "vq": float(vq_loss.detach()),
                     "perplexity": float(info.perplexity)}.items():
            run_sum[k] = run_sum.get(k, 0.0) + v
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            n = (done - 1) % cfg.log_every + 1
            rec_ = {"step": done, **{k: v / n for k, v in run_sum.items()},
                    "restarts": int(model.quantizer.restarts)}
            history.append(rec_)
            run_sum = {}
            log.info("tokenizer step %d/%d loss %.4f mse %.4f ppl %.0f (%.2f s/step)", done, cfg.steps,
                     rec_["loss"], rec_["mse"], rec_["perplexity"], (time.perf_counter() - t0) / max(done - first, 1))
        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            write_atomic(state_path, _state_bytes(model, opt, done, history, run_sum, identity))
            last_good = done
    model.eval()

    val_set = FrameSet(val_dirs, val_imp, val_ranges)
    metrics = evaluate(model, val_set, cfg.eval_frames, cfg.eval_batch)
    info_meta = {"steps": cfg.steps, "train_frames": len(data), "history": history,
                 "validation": metrics, "train_config": dataclasses.asdict(cfg), **init_meta}
    data_bytes = checkpoint_bytes(model, info_meta)
    sha = hashlib.sha256(data_bytes).hexdigest()
    out_dir.mkdir(parents=True, exist_ok=True)
    ck_path = write_atomic(out_dir / f"vqvae-{sha[:16]}.pt", data_bytes)
    info = tokenizer_info(model.cfg, sha, cfg.steps, metrics, train_config=dataclasses.asdict(cfg),
                          extra={"train_frames": len(data), "recordings": data.names, **init_meta})
    write_atomic(out_dir / f"vqvae-{sha[:16]}.json", json.dumps(info, indent=1, sort_keys=True).encode())
    png = write_recon_grid(model, val_set, out_dir / f"vqvae-{sha[:16]}-recon.png", cfg.grid_frames)
    return TrainResult(ck_path, sha, info, model, png, history)


def tokenizer_info(mcfg: VQVAEConfig, sha: str, steps: int, metrics: dict, train_config: dict | None = None,
                   extra: dict | None = None) -> dict:
    """The ``info.json`` of a tokenizer: identity, sizes, config, steps, validation metrics."""
    return {"sha256": sha, "variant": mcfg.variant, "T": mcfg.tokens, "V_img": mcfg.codebook_size,
            "grid": list(mcfg.grid), "config": mcfg.to_dict(), "train_config": train_config,
            "training_steps": int(steps), "validation_metrics": metrics, **(extra or {})}


# ---------------------------------------------------------------- evaluation


def reconstruct(model: VQVAE, frames_u8: np.ndarray, batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(tokens (B, T) int64, reconstructions uint8 (B, 128, 256, 3)) of any images."""
    import torch

    from models.vqvae import prepare_frames, to_frames, to_model

    frames_u8 = prepare_frames(frames_u8)
    toks, recs = [], []
    with torch.no_grad():
        for a in range(0, len(frames_u8), batch):
            t = model.encode_indices(to_model(frames_u8[a:a + batch]))
            toks.append(t.numpy())
            recs.append(to_frames(model.decode_indices(t)))
    if not toks:
        return np.zeros((0, model.cfg.tokens), np.int64), np.zeros((0, FRAME_HEIGHT, FRAME_WIDTH, 3), np.uint8)
    return np.concatenate(toks), np.concatenate(recs)


def evaluate(model: VQVAE, data: FrameSet, max_frames: int = 256, batch: int = 32,
             maps: Callable[[np.ndarray], np.ndarray] | None = None) -> dict:
    """:class:`~models.vqvae.ReconMetrics` on ``max_frames`` evenly spaced frames of ``data``.

    The masked RMSE uses ``data``'s importance maps (or ``maps(positions)`` when given).
    """
    from models.vqvae import ReconMetrics

    model.eval()
    acc = ReconMetrics(model.cfg.codebook_size)
    pos = evenly(len(data), max_frames)
    for a in range(0, len(pos), batch):
        frames, w = data.get(pos[a:a + batch])
        if maps is not None:
            w = maps(pos[a:a + batch])
        toks, rec = reconstruct(model, frames, batch)
        acc.add(frames, rec, w, toks)
    return acc.result()


def write_recon_grid(model: VQVAE, data: FrameSet, path: str | Path, k: int = 4) -> Path | None:
    """PNG of ``k`` evenly spaced frames: originals (top row) above reconstructions."""
    import cv2

    from models.vqvae import write_atomic

    if k < 1:
        return None
    frames, _ = data.get(evenly(len(data), k))
    _, rec = reconstruct(model, frames)
    gap = 2
    row = lambda a: np.concatenate([np.pad(f, ((0, 0), (0, gap), (0, 0)), constant_values=255) for f in a], 1)  # noqa: E731
    grid = np.concatenate([row(frames), np.full((gap, row(frames).shape[1], 3), 255, np.uint8), row(rec)], 0)
    path = Path(path)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(grid[:, :, ::-1]))
    if not ok:  # pragma: no cover - cv2 always encodes uint8
        raise TokenizerError(f"cannot encode the reconstruction grid {path}")
    write_atomic(path, buf.tobytes())
    return path


def eval_tokenizer(checkpoint: str | Path, frames_dirs: Sequence[str | Path],
                   importance_dirs: Sequence[str | Path] | None = None, sha256: str | None = None,
                   max_frames: int = 100000, batch: int = 32) -> dict:
    """``d3nav eval-tokenizer``: metrics of a checkpoint on held-out recordings.

    ``importance_dirs``: maps computed from ground-truth labels (the same for every model
    compared) for the masked RMSE. Returns :class:`~models.vqvae.ReconMetrics` results
    plus the checkpoint's sha256 and variant.
    """
    from models.vqvae import load_checkpoint
    from pipelines.contracts.fsutil import sha256_file

    model, _ = load_checkpoint(checkpoint, sha256)
    m = evaluate(model, FrameSet(frames_dirs, importance_dirs), max_frames, batch)
    return {"checkpoint": str(checkpoint), "sha256": sha256 or sha256_file(checkpoint),
            "variant": model.cfg.variant, **m}


# ---------------------------------------------------------------- command line


def _train_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m models.tokenizer_train",
                                 description="Train the VQ-VAE frame tokenizer (d3nav train-tokenizer).")
    ap.add_argument("--frames", nargs="+", required=True, help="train recordings: folders with frames.npy")
    ap.add_argument("--importance", nargs="*", default=None, help="folders with importance.npy, one per --frames")
    ap.add_argument("--val", nargs="*", default=None, help="held-out folders with frames.npy")
    ap.add_argument("--val-importance", nargs="*", default=None, help="importance folders of --val")
    ap.add_argument("--val-frac", type=float, default=None, help="hold out this tail fraction of each train recording")
    ap.add_argument("--out", required=True, help="output folder (checkpoint named by sha256, .json, -recon.png)")
    ap.add_argument("--preset", default="cpu", help="model size: tiny, cpu (default), gpu")
    ap.add_argument("--variant", default="8x16", choices=["8x16", "16x32"])
    ap.add_argument("--steps", type=int, default=TrainConfig.steps)
    ap.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    ap.add_argument("--lr", type=float, default=TrainConfig.lr)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-importance-weighting", action="store_true")
    ap.add_argument("--init-checkpoint", default=None, help="fine-tune from this checkpoint")
    ap.add_argument("--init-sha256", default=None)
    ap.add_argument("--no-resume", action="store_true", help="ignore an existing state file")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """``python -m models.tokenizer_train [train] ...`` or ``... eval ...``; returns the exit code."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "eval":
        return eval_main(argv[1:])
    if argv and argv[0] == "export":
        return export_main(argv[1:])
    if argv and argv[0] == "train":
        argv = argv[1:]
    a = _train_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    try:
        cfg = TrainConfig(steps=a.steps, batch_size=a.batch_size, lr=a.lr, seed=a.seed,
                          importance_weighting=not a.no_importance_weighting and bool(a.importance))
        mcfg = preset(a.preset, variant=a.variant)
        val = a.val_frac if a.val_frac is not None else (a.val or None)
        res = train_tokenizer(a.frames, a.importance or None, a.out, cfg, val, model_cfg=mcfg,
                              val_importance_dirs=a.val_importance or None, resume=not a.no_resume,
                              init_checkpoint=a.init_checkpoint, init_sha256=a.init_sha256, progress=True)
    except TokenizerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"checkpoint": str(res.checkpoint), "sha256": res.sha256,
                      "validation_metrics": res.info["validation_metrics"]}, indent=1))
    return 0


def eval_main(argv: list[str]) -> int:
    import sys

    ap = argparse.ArgumentParser(prog="python -m models.tokenizer_train eval",
                                 description="Reconstruction metrics of a tokenizer checkpoint (d3nav eval-tokenizer).")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--sha256", default=None)
    ap.add_argument("--frames", nargs="+", required=True)
    ap.add_argument("--importance", nargs="*", default=None, help="ground-truth importance folders, one per --frames")
    ap.add_argument("--max-frames", type=int, default=100000)
    a = ap.parse_args(argv)
    try:
        m = eval_tokenizer(a.checkpoint, a.frames, a.importance or None, a.sha256, a.max_frames)
    except TokenizerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(m, indent=1))
    return 0


def export_main(argv: list[str]) -> int:
    import sys

    ap = argparse.ArgumentParser(prog="python -m models.tokenizer_train export",
                                 description="TorchScript encoder (image -> tokens) and decoder (tokens -> image).")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--sha256", default=None)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from models.vqvae import export_torchscript, load_checkpoint

    try:
        model, _ = load_checkpoint(a.checkpoint, a.sha256)
    except TokenizerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: str(v) for k, v in export_torchscript(model, a.out).items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
