"""The VQ-VAE frame tokenizer: importance masking, PSNR against a downsample, codebook use, speed.

Setup (full budget; quick mode in brackets):

- data: the build's own stages (``ingest`` + ``importance``) on synthetic recordings of
  the default world (512x256 renders -> 128x256 frames): train seeds 1-6 x 300 frames
  [1-2 x 40], held-out seeds 7-8 x 300 frames [7 x 40]; renders and stage outputs are
  cached under ``work/bench/tokenizer``;
- two tokenizers with the same budget (the default ``TrainConfig``: 600 steps of 8
  frames, the ``cpu`` preset [20 steps]), one torch thread: one trained with the
  importance-weighted loss (maps from the recordings' own labels, as the build does),
  one with the plain loss; each pair trained with seeds 0, 1 and 2 [seed 0 only],
  because at this budget the masked RMSE moves by about 1-4 % from seed to seed, as much
  as the effect it measures (at edf673b the per-seed ratios read 1.001, 0.990 and
  0.992). The headline ratio is over the seeds' mean masked RMSEs; the other figures are
  the seed-0 pair's (the default ``TrainConfig.seed``);
- evaluation on every held-out frame. The masked RMSE uses importance maps computed
  from the synthetic **ground truth** (10-class semantic masks, true depth), the same
  maps for both models; intensities in [0, 1];
- baseline for PSNR: each frame area-downsampled to the token grid (16x8 pixels, 24 bits
  per cell against 10 bits per token) and upsampled back bicubically;
- real frames, reported as they are (no target): KITTI 06 frames 0-50 (grey, repeated
  to 3 channels by the KITTI reader) and the Cityscapes sample, both resized + cropped
  by the DESIGN rule (:func:`autolabel.frames.crop_plan` with their intrinsics);
  Cityscapes' masked RMSE uses its gtFine labels (no depth: invalid-depth fall-off);
- encode throughput: batches of 32 held-out frames, ``encode_indices`` on the CPU with
  one thread, next to the encoder's FLOPs per frame (torch's FLOP counter) and this
  CPU's measured float32 matmul FLOP/s (1024x1024 matrices, one thread).

Trained models are kept in ``work/bench/tokenizer/models`` (resumable state files), so a
re-run with the same budget only evaluates.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)


def _workdir() -> Path:
    from tests.conftest import REPO

    return REPO / "work" / "bench" / "tokenizer"


def _plan(quick: bool) -> dict:
    if quick:
        return {"train": (1, 2), "held": (7,), "train_frames": 40, "held_frames": 40, "steps": 20, "seeds": (0,)}
    return {"train": (1, 2, 3, 4, 5, 6), "held": (7, 8), "train_frames": 300, "held_frames": 300, "steps": 600,
            "seeds": (0, 1, 2)}


def _stage_outputs(plan: dict) -> dict[str, dict]:
    """Run ingest + importance on the bench's recordings; {id: {spec, frames, importance}}."""
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages.importance import Importance
    from pipelines.stages.ingest import Ingest

    specs, ids = [], []
    for seeds, n in ((plan["train"], plan["train_frames"]), (plan["held"], plan["held_frames"])):
        for s in seeds:
            specs.append(f"synthetic:seed={s},frames={n}")
            ids.append(f"synth-s{s:04d}")
    pipe = Pipeline([Ingest(), Importance()])
    work = _workdir()
    cfg = load_config(None, [f"build.workdir={work}", "build.workers=1", f"recordings={json.dumps(specs)}",
                             f"splits.train={json.dumps(ids)}", "splits.required=[train]"], pipe.config_classes())
    report = build(pipe, cfg, base_dir=work)
    if not report.ok:
        raise RuntimeError(f"bench data build failed: {report.failed_recordings}")
    return {rid: {"spec": spec, "frames": report.output_dir("ingest", rid) / "frames",
                  "importance": report.output_dir("importance", rid) / "importance"}
            for rid, spec in zip(ids, specs, strict=True)}


def _gt_importance(spec: str, frames_dir: Path) -> Path:
    """Importance maps from the synthetic ground truth (cached next to the frames' key)."""
    import pyarrow.parquet as pq

    from autolabel.frames import CropPlan, apply_crop_nearest
    from autolabel.importance import ImportanceParams, importance_map
    from pipelines.config import stable_hash
    from pipelines.sources.spec import open_recording, parse_spec

    out = _workdir() / "gt_importance" / f"{frames_dir.parent.name}-{stable_hash(ImportanceParams(), 12)}"
    path = out / "importance.npy"
    if path.is_file():
        return out
    cam = json.loads((frames_dir / "camera.json").read_text())
    plan = CropPlan(**cam["crop_plan"])
    src = pq.read_table(frames_dir / "index.parquet").column("source_index").to_numpy()
    rec = open_recording(parse_spec(spec), base_dir=_workdir(), cache_dir=_workdir() / "sources")
    gt = rec.ground_truth
    maps = np.stack([importance_map(apply_crop_nearest(gt.semantic(int(i)), plan),
                                    apply_crop_nearest(gt.depth(int(i)), plan)) for i in src])
    out.mkdir(parents=True, exist_ok=True)
    np.save(path, maps.astype(np.float16))
    return out


def _downsample_baseline(frames: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    import cv2

    gh, gw = grid
    return np.stack([cv2.resize(cv2.resize(f, (gw, gh), interpolation=cv2.INTER_AREA), (256, 128),
                                interpolation=cv2.INTER_CUBIC) for f in frames])


def _metrics(model, frames: np.ndarray, maps: np.ndarray | None) -> dict:
    from models.tokenizer_train import reconstruct
    from models.vqvae import ReconMetrics

    acc = ReconMetrics(model.cfg.codebook_size)
    for a in range(0, len(frames), 32):
        toks, rec = reconstruct(model, frames[a:a + 32])
        acc.add(frames[a:a + 32], rec, None if maps is None else maps[a:a + 32], toks)
    return acc.result()


def _baseline_metrics(frames: np.ndarray, maps: np.ndarray | None, grid) -> dict:
    from models.vqvae import ReconMetrics

    acc = ReconMetrics()
    for a in range(0, len(frames), 64):
        acc.add(frames[a:a + 64], _downsample_baseline(frames[a:a + 64], grid),
                None if maps is None else maps[a:a + 64])
    return acc.result()


def _real_frames(kind: str) -> tuple[np.ndarray, np.ndarray | None] | None:
    """(frames (N, 128, 256, 3), importance or None) of a shared sample, None when absent."""
    from autolabel.frames import apply_crop, apply_crop_nearest, crop_plan
    from autolabel.importance import importance_map
    from pipelines.sources.spec import open_recording, parse_spec
    from tests.conftest import SHARED_DATA

    folder = SHARED_DATA / ("kitti06" if kind == "kitti" else "cityscapes_sample")
    if not folder.exists():
        return None
    rec = open_recording(parse_spec(f"{kind}:{folder}"), base_dir=folder, cache_dir=_workdir() / "sources")
    cam = rec.camera
    plan = crop_plan(cam.width, cam.height, cam.fy, cam.cy, rec.camera_pitch_rad)
    frames, maps = [], []
    for i, img in rec.frames():
        frames.append(apply_crop(img, plan))
        sem = rec.semantic(i)
        if sem is not None:
            maps.append(importance_map(apply_crop_nearest(sem, plan), None))
    return np.stack(frames), (np.stack(maps) if len(maps) == len(frames) else None)


def _train(name: str, data: dict, train_ids: list[str], importance: bool, steps: int, seed: int = 0):
    import torch

    from models.tokenizer_train import TrainConfig, train_tokenizer
    from models.vqvae_config import preset
    from pipelines.config import stable_hash
    from tests.bench.provenance import code_fingerprint

    torch.set_num_threads(1)
    cfg = TrainConfig(steps=steps, importance_weighting=importance, eval_frames=64, seed=seed)
    fdirs = [data[r]["frames"] for r in train_ids]
    idirs = [data[r]["importance"] for r in train_ids]
    # one folder per (inputs, budget, code): changed data, config or code trains afresh, a re-run resumes
    key = stable_hash([[str(p) for p in fdirs], [str(p) for p in idirs] if importance else None, cfg,
                       preset("cpu"), code_fingerprint("tokenizer")], 12)
    t0 = time.perf_counter()
    res = train_tokenizer(fdirs, idirs, _workdir() / "models" / f"{name}-{key}", cfg, None,
                          model_cfg=preset("cpu"), resume=True)
    log.info("tokenizer %s: %d steps in %.0f s (0 if resumed at the end)", name, steps, time.perf_counter() - t0)
    return res.model


def _encode_speed(model, frames: np.ndarray) -> tuple[float, float, float]:
    """(frames/s at batch 32, encoder GFLOP per frame, matmul GFLOP/s), one thread."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from models.vqvae import to_model

    torch.set_num_threads(1)
    x = to_model(frames[:32])
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model.encode_indices(x[:1])
    gflop = fc.get_total_flops() / 1e9
    with torch.no_grad():
        model.encode_indices(x)  # warm-up
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            model.encode_indices(x)
            best = min(best, time.perf_counter() - t)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a @ b
    mm = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(5):
            a @ b
        mm = min(mm, (time.perf_counter() - t) / 5)
    return len(x) / best, gflop, 2 * 1024**3 / mm / 1e9


@register("tokenizer", figures=[
    "tokenizer.masked_rmse_ratio_im_vs_plain", "tokenizer.full_rmse_ratio_im_vs_plain",
    "tokenizer.psnr_gain_vs_downsample_db", "tokenizer.codebook_usage", "tokenizer.perplexity", "tokenizer.encode_fps",
    "tokenizer.encode_gflop_per_frame", "tokenizer.cpu_matmul_gflops"],
    optional=["tokenizer.kitti06_psnr", "tokenizer.cityscapes_psnr"],  # when ../shared/data has the samples
    sources=["models/vqvae.py", "models/vqvae_config.py", "models/tokenizer_train.py", "autolabel/importance.py",
             "autolabel/frames.py", "pipelines/stages/ingest.py", "pipelines/stages/tokenizer.py",
             "pipelines/stages/importance.py", "pipelines/stages/image_tokens.py",
             "pipelines/sources/synthetic", "pipelines/sources/kitti.py", "pipelines/sources/cityscapes.py",
             "pipelines/sources/images.py"])
def bench_tokenizer(quick: bool) -> list[Figure]:
    from models.tokenizer_train import FrameSet

    plan = _plan(quick)
    data = _stage_outputs(plan)
    train_ids = [f"synth-s{s:04d}" for s in plan["train"]]
    held_ids = [f"synth-s{s:04d}" for s in plan["held"]]
    held = FrameSet([data[r]["frames"] for r in held_ids],
                    [_gt_importance(data[r]["spec"], data[r]["frames"]) for r in held_ids])
    frames, maps = held.get(np.arange(len(held)))
    tag = "quick" if quick else "full"
    pairs = []  # (seed, importance-weighted metrics, plain metrics)
    for seed in plan["seeds"]:
        suffix = "" if seed == 0 else f"-s{seed}"
        im_s = _train(f"importance-{tag}{suffix}", data, train_ids, True, plan["steps"], seed)
        plain_s = _train(f"plain-{tag}{suffix}", data, train_ids, False, plan["steps"], seed)
        pairs.append((seed, _metrics(im_s, frames, maps), _metrics(plain_s, frames, maps)))
        if seed == 0:
            im = im_s  # the other figures are the default seed's model
    _, m_im, m_plain = pairs[0]
    masked_im = float(np.mean([a["masked_rmse"] for _, a, _ in pairs]))
    masked_plain = float(np.mean([b["masked_rmse"] for _, _, b in pairs]))
    per_seed = [a["masked_rmse"] / b["masked_rmse"] for _, a, b in pairs]
    seeds_note = ", ".join(f"seed {s}: {a['masked_rmse']:.4f} vs {b['masked_rmse']:.4f} ({r:.3f})"
                           for (s, a, b), r in zip(pairs, per_seed, strict=True))
    base = _baseline_metrics(frames, maps, im.cfg.grid)
    log.info("held-out: importance %s | plain %s | downsample %s", m_im, m_plain, base)
    fps, gflop, mm = _encode_speed(im, frames)
    budget = f"{plan['steps']} steps x 8 frames, cpu preset, {len(train_ids)} train recordings"
    if quick:
        budget += "; quick mode: the targets are for the full budget (600 steps)"
    figs = [
        Figure("tokenizer.masked_rmse_ratio_im_vs_plain", masked_im / masked_plain, "ratio",
               target=1.0, target_op="<",
               note=f"held-out masked RMSE (ground-truth importance), mean of {len(pairs)} seed(s): {masked_im:.4f} "
                    f"importance-weighted vs {masked_plain:.4f} plain at equal budget ({budget}); per seed "
                    f"{seeds_note}: importance-weighted lower in {sum(r < 1 for r in per_seed)} of {len(pairs)}, "
                    f"per-seed ratios {min(per_seed):.3f}-{max(per_seed):.3f}; seed 0's full-frame RMSE cost: "
                    f"{m_im['rmse']:.4f} vs {m_plain['rmse']:.4f} (ratio {m_im['rmse'] / m_plain['rmse']:.3f}); "
                    f"PSNR {m_im['psnr']:.2f} vs {m_plain['psnr']:.2f} dB"),
        Figure("tokenizer.full_rmse_ratio_im_vs_plain", m_im["rmse"] / m_plain["rmse"], "ratio",
               note="the full-frame price of importance weighting (> 1 = worse overall)"),
        # the gain is measured against bicubic, so the competitor's own gain is 0 dB by definition
        Figure("tokenizer.psnr_gain_vs_downsample_db", m_im["psnr"] - base["psnr"], "dB",
               baselines={"8x16 area downsample + bicubic (0 dB by definition)": 0.0}, better="higher",
               target=1.0, target_op=">=",
               note=f"importance-weighted model {m_im['psnr']:.2f} dB, plain {m_plain['psnr']:.2f} dB, downsample "
                    f"{base['psnr']:.2f} dB on {len(frames)} held-out frames; a1/a2/a3 "
                    f"{m_im['a1']:.3f}/{m_im['a2']:.3f}/{m_im['a3']:.3f} (downsample {base['a1']:.3f}/"
                    f"{base['a2']:.3f}/{base['a3']:.3f})"),
        Figure("tokenizer.codebook_usage", m_im["codebook_usage"], "fraction", target=0.5, target_op=">=",
               note=f"codes of {im.cfg.codebook_size} occurring in {len(frames)} held-out frames "
                    f"({len(frames) * im.cfg.tokens} tokens); plain model {m_plain['codebook_usage']:.3f}"),
        Figure("tokenizer.perplexity", m_im["perplexity"], "codes", baseline=float(im.cfg.codebook_size),
               baseline_name="codebook size",
               note=f"exp(entropy) of the held-out code histogram; plain model {m_plain['perplexity']:.0f}"),
        Figure("tokenizer.encode_fps", fps, "frames/s",
               note=f"batch 32, CPU, 1 torch thread; encoder {gflop:.3f} GFLOP/frame; this CPU's float32 "
                    f"matmul {mm:.1f} GFLOP/s on one thread -> {fps * gflop / mm:.0%} of it"),
        Figure("tokenizer.encode_gflop_per_frame", gflop, "GFLOP"),
        Figure("tokenizer.cpu_matmul_gflops", mm, "GFLOP/s", note="1024x1024 float32 matmul, one thread"),
    ]
    for kind, name in (("kitti", "kitti06"), ("cityscapes", "cityscapes")):
        real = _real_frames(kind)
        if real is None:
            log.warning("shared sample for %s is absent: figure skipped", name)
            continue
        rf, rmaps = real
        m = _metrics(im, rf, rmaps)
        b = _baseline_metrics(rf, rmaps, im.cfg.grid)
        masked = f", masked RMSE {m['masked_rmse']:.4f} (gtFine labels, no depth)" if "masked_rmse" in m else ""
        figs.append(Figure(f"tokenizer.{name}_psnr", m["psnr"], "dB",
                           baselines={"8x16 area downsample + bicubic": b["psnr"]}, better="higher",
                           note=f"{len(rf)} real frames, model trained on the synthetic world only; RMSE "
                                f"{m['rmse']:.4f}, a1/a2/a3 {m['a1']:.3f}/{m['a2']:.3f}/{m['a3']:.3f}{masked}, "
                                f"codes used {m['codebook_usage']:.3f}, perplexity {m['perplexity']:.0f}; "
                                f"downsample RMSE {b['rmse']:.4f}; reported as they are"))
    return figs
