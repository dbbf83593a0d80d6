"""Stages ``importance`` (per recording), ``tokenizer`` (global) and ``image_tokens`` (per recording).

``importance`` — :class:`Importance`, inputs RAW + ``frames``; or :class:`ImportanceFromLabels`,
inputs ``frames``, ``depth``, ``segmentation`` (same name and output; a pipeline holds one
of them). Output ``importance/``:

``importance.npy``  float16 (N, 128, 256) maps in [floor, 1] (:mod:`autolabel.importance`)
``formula.json``    the formula text and parameters (for the dataset card)
``figure.png``      three frames beside their maps (the paper's Figure 2)

:class:`Importance` takes the recording's own labels (``rec.semantic(i)``, ``rec.depth(i)``,
or depth from disparity and ``Camera.bf``), mapped to 128x256 with the frames' crop plan
(nearest neighbour); provenance ``source-provided``. :class:`ImportanceFromLabels` reads
``depth/depth_128x256.npy`` float16 metres (0 = invalid) and
``segmentation/semantic_128x256.npy`` uint8, both (N, 128, 256).

``tokenizer`` — global, train split only; inputs ``frames``, ``importance``. Trains the
VQ-VAE (:mod:`models.tokenizer_train`) or pins ``tokenizer.checkpoint`` verified by
``tokenizer.sha256``; fine-tunes from ``tokenizer.init_checkpoint`` when given. The last
``holdout_frac`` of every train recording is held out for the validation metrics (the
validation split itself is not an input, so adding a validation recording never
retrains). Resumes from its state file in the stage's scratch folder. Output
``tokenizer/``: ``checkpoint.pt`` (weights + config), ``info.json`` ({sha256, variant,
T, V_img, grid, config, train_config, training_steps, validation_metrics, ...}),
``recon.png`` (held-out originals above reconstructions). TorchScript exports are not
part of the output (their bytes depend on the process's name-mangling counter); make them
with :func:`models.vqvae.export_torchscript`. The default 600 steps: 135-240 s on the shared
2-core machine (one torch thread, ``tokenizer.threads``).

``image_tokens`` — per recording; inputs ``frames``, ``tokenizer``. Output
``image_tokens/``: ``tokens.npy`` uint16 (N, T), row-major over the grid, values in
[0, V_img); ``info.json`` ({T, V_img, grid, variant, tokenizer_sha256, frames}).
Metrics: reconstruction PSNR / RMSE / a1 on every ``eval_stride``-th frame, codebook
usage and perplexity of the recording's tokens. 300 frames: encoding 1-2 s on one core
(180-300 frames/s, batch 32), plus the reconstructions of the evaluated frames.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from autolabel.importance import (
    ImportanceParams,
    figure,
    formula,
    ground_mask,
    importance_map,
    with_ground,
)
from models.tokenizer_train import TrainConfig  # torch-free configs
from models.vqvae_config import VQVAEConfig
from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import ConfigError, D3navError
from pipelines.engine import RAW, Stage, StageResult

log = logging.getLogger(__name__)

FIGURE_FRAMES = 3


# ---------------------------------------------------------------- importance


@dataclass(frozen=True)
class ImportanceConfig(ImportanceParams):
    """``importance:`` section of :class:`Importance`: the map's parameters plus label handling."""

    # Frames whose mask has no road pixel (the bdd palette has no road class): background
    # pixels on the road plane (autolabel.importance.ground_mask, from the depth and the
    # camera's height and pitch) count as road. Needs depth and a known camera height.
    ground_from_depth: bool = True
    ground_tol_m: float = 0.2  # |height above the road plane| below this (+1 % of depth) is ground


def _write_importance(ctx, maps_iter, n: int, params: ImportanceParams, frames: np.ndarray,
                      labels: dict | None = None) -> dict:
    """Write importance.npy, formula.json and figure.png; returns summary metrics."""
    import cv2

    out = ctx.output("importance")
    arr = np.lib.format.open_memmap(out / "importance.npy", mode="w+", dtype=np.float16, shape=(n, 128, 256))
    total, high = 0.0, 0
    for k, m in enumerate(ctx.bar(maps_iter, total=n, desc="importance")):
        arr[k] = m.astype(np.float16)
        total += float(m.mean())
        high += int((m >= 0.5).sum())
    arr.flush()
    pick = np.unique(np.linspace(0, n - 1, min(FIGURE_FRAMES, n)).round().astype(int)) if n else []
    if n:
        img = figure(np.asarray(frames[pick]), np.asarray(arr[pick], np.float32))
        cv2.imwrite(str(out / "figure.png"), np.ascontiguousarray(img[:, :, ::-1]))
    del arr
    (out / "formula.json").write_text(json.dumps({**formula(params), **({"labels": labels} if labels else {})},
                                                 indent=1, sort_keys=True))
    return {"mean_importance": total / max(n, 1), "fraction_ge_0_5": high / max(n * 128 * 256, 1)}


class Importance(Stage):
    """Importance maps from the recording's own labels (source-provided)."""

    name = "importance"
    version = "1"
    inputs = (RAW, "frames")
    outputs = ("importance",)
    Config = ImportanceConfig
    description = "importance maps: class weights x depth fall-off, a margin around objects"

    def run(self, ctx) -> StageResult:
        import pyarrow.parquet as pq

        from autolabel.frames import CropPlan, apply_crop_nearest

        cfg: ImportanceConfig = ctx.config
        params = ImportanceParams(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ImportanceParams)})
        fdir = ctx.input("frames")
        cam = json.loads((fdir / "camera.json").read_text())
        plan = CropPlan(**cam["crop_plan"])
        k128 = cam["camera_128x256"]
        height, pitch = cam.get("camera_height_m"), cam.get("camera_pitch_rad") or 0.0
        ground_ok = cfg.ground_from_depth and height is not None
        src = pq.read_table(fdir / "index.parquet", columns=["source_index"]).column("source_index").to_numpy()
        frames = np.load(fdir / "frames.npy", mmap_mode="r")
        rec = ctx.open_recording()
        bf = (cam.get("source_camera") or {}).get("bf")
        seen = {"semantic": 0, "depth": 0, "depth_from_disparity": 0, "ground_from_depth": 0}

        def maps():
            for i in src:
                sem = rec.semantic(int(i))
                depth = rec.depth(int(i))
                if depth is None and bf:
                    disp = rec.disparity(int(i))
                    if disp is not None:
                        with np.errstate(divide="ignore", invalid="ignore"):
                            depth = np.where(disp > 0, np.float32(bf) / np.where(disp > 0, disp, 1), 0)
                        seen["depth_from_disparity"] += 1
                if sem is not None:
                    seen["semantic"] += 1
                    sem = apply_crop_nearest(np.asarray(sem, np.uint8), plan)
                else:
                    sem = np.zeros((plan.out_h, plan.out_w), np.uint8)  # all background
                if depth is not None:
                    seen["depth"] += 1
                    depth = apply_crop_nearest(np.asarray(depth, np.float32), plan)
                    if ground_ok and not (sem == CLASS_ID["road"]).any():
                        g = ground_mask(depth, k128["fx"], k128["fy"], k128["cx"], k128["cy"], height, pitch,
                                        cfg.ground_tol_m)
                        sem = with_ground(sem, g)
                        seen["ground_from_depth"] += 1
                yield importance_map(sem, depth, params)

        labels = {"ground_from_depth": cfg.ground_from_depth, "ground_tol_m": cfg.ground_tol_m,
                  "rule": "frames whose mask has no road pixel: background pixels on the road plane "
                          "(from depth, camera height and pitch) are road"}
        metrics = _write_importance(ctx, maps(), len(src), params, frames, labels)
        n = len(src)
        warnings, prov = [], {}
        prov["importance"] = "source-provided"
        prov["importance.semantic"] = "source-provided" if seen["semantic"] == n else (
            "absent (all background)" if seen["semantic"] == 0 else "source-provided (partial)")
        if seen["depth"] == 0:
            prov["importance.depth"] = "absent (no_depth_falloff: class weights alone)"
        else:
            how = "disparity and Camera.bf" if seen["depth_from_disparity"] else "depth"
            prov["importance.depth"] = f"source-provided ({how})" + ("" if seen["depth"] == n else ", partial")
        if seen["ground_from_depth"]:
            prov["importance.road"] = "ground plane from depth and camera height (weights-free)"
        if seen["semantic"] < n:
            warnings.append(f"{n - seen['semantic']} of {n} frames have no source semantic mask: "
                            "their importance uses the background weight")
        if seen["depth"] < n:
            warnings.append(f"{n - seen['depth']} of {n} frames have no source depth: "
                            f"their importance uses the class weights alone (no_depth_falloff={params.no_depth_falloff})")
        return StageResult(counts={"frames": n, "with_semantic": seen["semantic"], "with_depth": seen["depth"],
                                   "road_from_depth": seen["ground_from_depth"]},
                           metrics=metrics, provenance=prov, warnings=warnings)


class ImportanceFromLabels(Stage):
    """Importance maps from the ``depth`` and ``segmentation`` stages' 128x256 labels."""

    name = "importance"
    version = "2-labels"  # 2: road from depth + camera height where the semantic map has no road
    inputs = ("frames", "depth", "segmentation")
    outputs = ("importance",)
    Config = ImportanceConfig
    description = "importance maps: class weights x depth fall-off, a margin around objects"

    def run(self, ctx) -> StageResult:
        cfg: ImportanceConfig = ctx.config
        params = ImportanceParams(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ImportanceParams)})
        cam = json.loads((ctx.input("frames") / "camera.json").read_text())
        k128 = cam["camera_128x256"]
        height, pitch = cam.get("camera_height_m"), cam.get("camera_pitch_rad") or 0.0
        ground_ok = cfg.ground_from_depth and height is not None
        frames = np.load(ctx.input("frames") / "frames.npy", mmap_mode="r")
        dpath = ctx.input("depth") / "depth_128x256.npy"
        spath = ctx.input("segmentation") / "semantic_128x256.npy"
        depth = np.load(dpath, mmap_mode="r")
        sem = np.load(spath, mmap_mode="r")
        n = len(frames)
        for p, a in ((dpath, depth), (spath, sem)):
            if a.shape != (n, 128, 256):
                raise D3navError(f"{p} has shape {a.shape}: expected ({n}, 128, 256), one map per frame")
        road = [0]

        def maps():
            for k in range(n):
                s_k, d_k = np.asarray(sem[k]), np.asarray(depth[k], np.float32)
                if ground_ok and not (s_k == CLASS_ID["road"]).any():
                    g = ground_mask(d_k, k128["fx"], k128["fy"], k128["cx"], k128["cy"], height, pitch,
                                    cfg.ground_tol_m)
                    s_k = with_ground(s_k, g)
                    road[0] += 1
                yield importance_map(s_k, d_k, params)

        labels = {"ground_from_depth": cfg.ground_from_depth, "ground_tol_m": cfg.ground_tol_m,
                  "rule": "frames whose mask has no road pixel: background pixels on the road plane "
                          "(from the estimated depth, camera height and pitch) are road"}
        metrics = _write_importance(ctx, maps(), n, params, frames, labels)
        prov = {"importance": "derived from the depth and segmentation stages"}
        if road[0]:
            prov["importance.road"] = "ground plane from the depth stage and camera height (weights-free)"
        return StageResult(counts={"frames": n, "road_from_depth": road[0]}, metrics=metrics, provenance=prov)


# ---------------------------------------------------------------- tokenizer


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
                shutil.copyfile(src, out / "checkpoint.pt")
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
                shutil.copyfile(res.checkpoint, out / "checkpoint.pt")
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
        (out / "info.json").write_text(json.dumps(info, indent=1, sort_keys=True))
        flat = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
        if flat.get("codebook_usage", 1.0) < 0.5:
            warnings.append(f"only {flat['codebook_usage']:.0%} of the {model.cfg.codebook_size} codes occur "
                            "in the held-out frames")
        return StageResult(counts={"recordings": len(ids), "training_steps": steps},
                           metrics={f"validation_{k}": v for k, v in flat.items()},
                           models={"tokenizer": sha}, warnings=warnings)


# ---------------------------------------------------------------- image tokens


@dataclass(frozen=True)
class ImageTokensConfig:
    batch_size: int = 32  # frames per encoder call (fixed: part of the determinism contract)
    eval_stride: int = 5  # reconstruction metrics on every n-th frame (0 = none)


class ImageTokens(Stage):
    """Encode every frame of a recording to T tokens."""

    name = "image_tokens"
    version = "1"
    inputs = ("frames", "tokenizer")
    outputs = ("image_tokens",)
    Config = ImageTokensConfig
    uses_torch = True
    description = "every frame encoded by the tokenizer to T codebook indices"

    def run(self, ctx) -> StageResult:
        import torch

        from models.tokenizer_train import reconstruct
        from models.vqvae import ReconMetrics, load_checkpoint, prepare_frames, to_model

        cfg: ImageTokensConfig = ctx.config
        tdir = ctx.input("tokenizer")
        tinfo = json.loads((tdir / "info.json").read_text())
        model, _ = load_checkpoint(tdir / "checkpoint.pt", tinfo["sha256"])
        mc = model.cfg
        if mc.codebook_size > 65536:
            raise D3navError(f"codebook of {mc.codebook_size} codes does not fit uint16 tokens")
        frames = np.load(ctx.input("frames") / "frames.npy", mmap_mode="r")
        n = len(frames)
        out = ctx.output("image_tokens")
        tokens = np.lib.format.open_memmap(out / "tokens.npy", mode="w+", dtype=np.uint16, shape=(n, mc.tokens))
        acc = ReconMetrics(mc.codebook_size)
        b = max(1, cfg.batch_size)
        with torch.no_grad():
            for a in ctx.bar(range(0, n, b), total=(n + b - 1) // b, desc="encode", unit="batch"):
                batch = prepare_frames(np.asarray(frames[a:a + b]))
                t = model.encode_indices(to_model(batch)).numpy()
                tokens[a:a + len(t)] = t.astype(np.uint16)
                acc.counts += np.bincount(t.ravel(), minlength=mc.codebook_size)
        tokens.flush()
        del tokens
        metrics = {}
        if cfg.eval_stride > 0 and n:
            sel = np.arange(0, n, cfg.eval_stride)
            ev = prepare_frames(np.asarray(frames[sel]))
            _, rec = reconstruct(model, ev, b)
            acc.add(ev, rec)
        res = acc.result()
        metrics = {k: float(v) for k, v in res.items() if k != "frames" and (cfg.eval_stride > 0 or k in
                                                                             ("codebook_usage", "perplexity"))}
        info = {"T": mc.tokens, "V_img": mc.codebook_size, "grid": list(mc.grid), "variant": mc.variant,
                "tokenizer_sha256": tinfo["sha256"], "frames": n, "dtype": "uint16", "layout": "row-major (h w)"}
        (out / "info.json").write_text(json.dumps(info, indent=1, sort_keys=True))
        return StageResult(counts={"frames": n, "tokens": n * mc.tokens}, metrics=metrics,
                           models={"tokenizer": tinfo["sha256"]})
