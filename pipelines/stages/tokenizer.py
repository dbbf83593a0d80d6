"""The ``tokenizer`` stage (global, train split only): the VQ-VAE frame tokenizer.

Inputs ``frames``, ``importance``. Trains the VQ-VAE (:mod:`models.tokenizer_train`) or pins ``tokenizer.checkpoint`` verified by
``tokenizer.sha256``; fine-tunes from ``tokenizer.init_checkpoint`` when given. The last
``holdout_frac`` of every train recording is held out for the validation metrics (the
validation split itself is not an input, so adding a validation recording never
retrains). Resumes from its state file in the stage's scratch folder. Output
``tokenizer/``: ``checkpoint.pt`` (weights + config), ``info.json`` ({sha256, variant,
T, V_img, grid, config, train_config, training_steps, validation_metrics, ...}),
``recon.png`` (held-out originals above reconstructions). TorchScript exports are not
part of the output (their bytes depend on the process's name-mangling counter); make them
with :func:`models.vqvae.export_torchscript`. The default 600 steps take minutes on one
core (one torch thread, ``tokenizer.threads``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from models.tokenizer_train import TrainConfig  # torch-free configs
from models.vqvae_config import VQVAEConfig
from pipelines.contracts.errors import ConfigError, D3navError
from pipelines.engine import Stage, StageResult

log = logging.getLogger(__name__)

# Files this stage writes.
RUN_INFO = "info.json"  # sha256, variant, T, V_img, grid, configs, steps, validation metrics
CHECKPOINT_FILE = "checkpoint.pt"  # the VQ-VAE weights + config


@dataclass(frozen=True)
class TokenizerConfig:
    """``tokenizer:`` section. Train (default) or pin a checkpoint by sha256.

    In the build, ``train.seed`` is replaced by the stage's seed (derived from ``build.seed``).
    """

    model: VQVAEConfig = field(default_factory=VQVAEConfig)  # architecture (the cpu preset by default)
    train: TrainConfig = field(default_factory=TrainConfig)  # optimisation
    checkpoint: str | None = None  # pin: an existing checkpoint file instead of training
    sha256: str | None = None  # required with `checkpoint`: its sha256 (hex)
    init_checkpoint: str | None = None  # fine-tune from this checkpoint (same model config)
    init_sha256: str | None = None  # required with `init_checkpoint`
    holdout_frac: float = 0.1  # tail of each train recording held out for the validation metrics
    # torch threads while training; fixed because the checkpoint's bytes depend on it. 1 by
    # default: on a shared 2-core machine 2 threads ran 13x slower than 1 (OpenMP waiting on
    # busy cores); raise it on a free machine.
    threads: int = 1

    def __post_init__(self):
        if self.checkpoint and not self.sha256:
            raise ConfigError("tokenizer.sha256", "is required with tokenizer.checkpoint (pin the file by its "
                                                  "sha256, e.g. `sha256sum checkpoint.pt`)")
        if self.init_checkpoint and not self.init_sha256:
            raise ConfigError("tokenizer.init_sha256", "is required with tokenizer.init_checkpoint")
        if self.checkpoint and self.init_checkpoint:
            raise ConfigError("tokenizer.init_checkpoint", "cannot be combined with tokenizer.checkpoint (pinning)")
        if not 0.0 <= self.holdout_frac < 1.0:
            raise ConfigError("tokenizer.holdout_frac", f"expected a value in [0, 1), got {self.holdout_frac}")
        if self.threads < 1:
            raise ConfigError("tokenizer.threads", f"expected >= 1, got {self.threads}")


def _resolve(path: str, base: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else (Path(base) / p)


class Tokenizer(Stage):
    """Train (or pin) the VQ-VAE frame tokenizer on the train split."""

    name = "tokenizer"
    version = "1"
    scope = "global"
    inputs = ("frames", "importance")
    outputs = ("tokenizer",)
    splits = ("train",)
    Config = TokenizerConfig
    uses_torch = True
    description = "VQ-VAE frame tokenizer trained on the train split (or a pinned checkpoint)"

    def run(self, ctx) -> StageResult:
        import torch

        from models.tokenizer_train import (
            FrameSet,
            evaluate,
            split_holdout,
            tokenizer_info,
            train_tokenizer,
            write_recon_grid,
        )
        from models.vqvae import load_checkpoint

        cfg: TokenizerConfig = ctx.config
        frames = ctx.inputs("frames")
        imps = ctx.inputs("importance")
        ids = sorted(frames)
        if not ids:
            raise D3navError("stage 'tokenizer': the train split has no recordings")
        fdirs = [frames[r] for r in ids]
        idirs = [imps[r] for r in ids] if cfg.train.importance_weighting else None
        out = ctx.output("tokenizer")
        threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        warnings = []
        try:
            train_r, held_r = split_holdout(fdirs, cfg.holdout_frac)
            if sum(b - a for a, b in held_r) == 0:
                warnings.append("no frames held out (holdout_frac too small for these recordings): "
                                "the validation metrics are on training frames")
                train_r, held_r = None, None
            if cfg.checkpoint:
                src = _resolve(cfg.checkpoint, ctx.base_dir)
                model, meta = load_checkpoint(src, cfg.sha256, expect=cfg.model)
                shutil.copyfile(src, out / CHECKPOINT_FILE)
                held = FrameSet(fdirs, [imps[r] for r in ids], held_r)
                metrics = evaluate(model, held, cfg.train.eval_frames, cfg.train.eval_batch)
                sha, steps = cfg.sha256.lower(), int(meta.get("steps", 0))
                info = tokenizer_info(model.cfg, sha, steps, metrics, meta.get("train_config"),
                                      {"pinned": str(src), "holdout_frac": cfg.holdout_frac, "recordings": ids})
            else:
                tcfg = dataclasses.replace(cfg.train, seed=ctx.seed % (2**31))
                init = _resolve(cfg.init_checkpoint, ctx.base_dir) if cfg.init_checkpoint else None
                res = train_tokenizer(
                    fdirs, idirs, ctx.scratch / "final", tcfg, None, model_cfg=cfg.model,
                    val_importance_dirs=[imps[r] for r in ids], work_dir=ctx.scratch, resume=True,
                    init_checkpoint=init, init_sha256=cfg.init_sha256, train_ranges=train_r, val_ranges=held_r,
                    bar=lambda it, total=None, desc="": ctx.bar(it, total=total, desc=desc, unit="step"),
                )
                shutil.copyfile(res.checkpoint, out / CHECKPOINT_FILE)
                model, sha, steps = res.model, res.sha256, tcfg.steps
                metrics = res.info["validation_metrics"]
                held = FrameSet(fdirs, None, held_r)
                info = tokenizer_info(model.cfg, sha, steps, metrics, dataclasses.asdict(tcfg),
                                      {"holdout_frac": cfg.holdout_frac, "recordings": ids,
                                       "train_frames": res.info.get("train_frames"), "history": res.history,
                                       **({"init_sha256": cfg.init_sha256} if init else {})})
            write_recon_grid(model, held, out / "recon.png", cfg.train.grid_frames)
        finally:
            torch.set_num_threads(threads)
        (out / RUN_INFO).write_text(json.dumps(info, indent=1, sort_keys=True))
        flat = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
        if flat.get("codebook_usage", 1.0) < 0.5:
            warnings.append(f"only {flat['codebook_usage']:.0%} of the {model.cfg.codebook_size} codes occur "
                            "in the held-out frames")
        return StageResult(counts={"recordings": len(ids), "training_steps": steps},
                           metrics={f"validation_{k}": v for k, v in flat.items()},
                           models={"tokenizer": sha}, warnings=warnings)
