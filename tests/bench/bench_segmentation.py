"""Segmentation benchmarks: the synthetic-only model (`make segmenter-synthetic`) on held-out
synthetic seeds (the real-frame model on CamVid: group ``real``).

Held-out data: :data:`autolabel.segmentation.train.DEFAULT_HELDOUT` (synthetic seeds
2001-2003, 20 frames at 1 Hz, 512x256; ``quick``: the first 6 frames of each), never
trained on. Figures:

- ``segmentation.pixel_iou.vehicle`` / ``.pedestrian``: per-class pixel IoU of the
  semantic map painted from the refined instances (baseline: the same detections with
  bilinear masks), targets 0.6 / 0.4;
- ``segmentation.pointrend_boundary_f_ratio``: ground-truth boxes and labels of every
  instance at least 64 px tall go through the same coarse 28x28 mask head; the mean
  boundary F-score (tolerance ``BOUNDARY_TOL_PX`` = 1 px at 512x256) of the PointRend
  masks divided by that of the bilinear upsampling of the same coarse masks; target 1.10;
- ``segmentation.fps`` / ``segmentation.fps.refined``: frames per second of
  ``Segmenter.predict`` on one 512x256 frame at a time with one torch thread (as the
  build runs it), bilinear / refined masks interleaved frame by frame (wall time; shared
  machines are noisy, the ratio less so).

Without the checkpoint (``work/models/segmenter-synthetic.pt``; ``make segmenter-synthetic``) the
group reports nothing and logs why. Quick mode trains a tiny model for 4 steps instead
(a smoke run of this code, not a result).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)


def _repo():
    from tests.conftest import REPO

    return REPO


QUICK_SYNTHETIC = ("synthetic:seed=5,frames=6,width=256,height=128,fps=2",)


def quick_train_config():
    """The tiny segmenter quick mode trains for 4 steps on :data:`QUICK_SYNTHETIC` (a smoke
    run of the figures' code, not a result); bench_real's quick pair uses its arch too."""
    from autolabel.segmentation.maskrcnn import ArchConfig, PointHeadConfig
    from autolabel.segmentation.train import TrainConfig

    arch = ArchConfig(fpn_channels=32, mask_head_channels=32, mask_head_layers=2, box_head_dim=64,
                      rpn_post_nms_train=200, box_batch_per_image=64,
                      point_head=PointHeadConfig(hidden=32, layers=2, train_points=49))
    return TrainConfig(train=QUICK_SYNTHETIC, heldout=(), arch=arch, min_size=128, max_size=256, steps=4,
                       warmup_steps=1)


def train_quick(cfg, out: Path, repo: Path) -> Path:
    """``cfg`` trained into ``out`` on one thread (a finished run is returned, not retrained)."""
    from autolabel.segmentation.train import RunConfig, train_segmenter
    from pipelines.sources.spec import open_recording

    train_segmenter(open_recording, cfg, RunConfig(out=str(out), cache_dir=str(repo / "work" / "sources"),
                                                   threads=1, progress=False))
    return out


def _quick_checkpoint(repo: Path) -> Path:
    return train_quick(quick_train_config(), repo / "work" / "bench" / "segmentation" / "quick-segmenter.pt", repo)


@register("segmentation", figures=[
    "segmentation.pixel_iou.vehicle", "segmentation.pixel_iou.pedestrian", "segmentation.pointrend_boundary_f_ratio",
    "segmentation.fps", "segmentation.fps.refined"],
    sources=["autolabel/segmentation", "pipelines/sources/synthetic"])
def bench_segmentation(quick: bool) -> list[Figure]:
    import torch

    from autolabel.segmentation.maskrcnn import InferenceConfig, boxes_from_masks, load_segmenter
    from autolabel.segmentation.metrics import (
        BOUNDARY_TOL_PX,
        boundary_f,
        evaluate_truths,
        instances_from_ids,
    )
    from autolabel.segmentation.train import DEFAULT_HELDOUT, DEFAULT_OUT, label_lookup
    from autolabel.segmentation.truth import read_truth
    from pipelines.sources.spec import open_recording

    repo = _repo()
    ckpt = _quick_checkpoint(repo) if quick else repo / DEFAULT_OUT
    if not ckpt.is_file():
        log.warning("%s absent (run `make segmenter-synthetic`): segmentation figures skipped", ckpt)
        return []
    torch.set_num_threads(1)  # as in the build (threads_per_worker=1)
    model, info = load_segmenter(ckpt)
    n_frames = 6 if quick else None
    truths = []
    for rec in (open_recording(s, cache_dir=repo / "work" / "sources") for s in DEFAULT_HELDOUT):
        n = len(rec) if n_frames is None else min(n_frames, len(rec))
        truths += read_truth(rec, range(n))

    refined = evaluate_truths(model, truths, InferenceConfig(refine=True), batch_size=1)
    plain = evaluate_truths(model, truths, InferenceConfig(refine=False), batch_size=1)
    # speed: one frame at a time, the two modes interleaved so load changes hit both alike
    modes = {False: InferenceConfig(refine=False), True: InferenceConfig(refine=True)}
    model.predict([truths[0].frame], modes[True])  # warm-up
    spent = {False: 0.0, True: 0.0}
    for k, t in enumerate(truths):
        for mode in ((False, True) if k % 2 == 0 else (True, False)):
            t0 = time.perf_counter()
            model.predict([t.frame], modes[mode])
            spent[mode] += time.perf_counter() - t0
    fps_p, fps_r = len(truths) / spent[False], len(truths) / spent[True]
    iou_r, iou_p = refined["metrics"]["pixel_iou"], plain["metrics"]["pixel_iou"]

    # PointRend vs bilinear with ground-truth boxes (detection held equal)
    lookup = label_lookup(model.arch)
    f_plain, f_ref, n_inst = [], [], 0
    t_boxes = time.perf_counter()
    for t in truths:
        gm, gc = instances_from_ids(t.ids, t.classes)
        if len(gm) == 0:
            continue
        boxes = boxes_from_masks(gm)
        tall = (boxes[:, 3] - boxes[:, 1]) >= 64
        if not tall.any():
            continue
        labels = np.array([lookup[int(c)] for c in gc[tall]])
        res = model.masks_for_boxes([t.frame], [boxes[tall]], [labels], InferenceConfig())[0]
        for j, g in enumerate(gm[tall]):
            f_plain.append(boundary_f(res[False][j], g, BOUNDARY_TOL_PX)[2])
            f_ref.append(boundary_f(res[True][j], g, BOUNDARY_TOL_PX)[2])
            n_inst += 1
    log.info("boundary F on %d instances in %.1f s", n_inst, time.perf_counter() - t_boxes)
    fp, fr = float(np.mean(f_plain)) if f_plain else float("nan"), float(np.mean(f_ref)) if f_ref else float("nan")

    curve = ""
    rep_path = ckpt.with_name(ckpt.name + ".json")
    if rep_path.is_file():
        rep = json.loads(rep_path.read_text())
        pts = [f"{h['step']}: {h['pixel_iou']['vehicle']:.2f}/{h['pixel_iou']['pedestrian']:.2f}"
               for h in rep.get("history", []) if "pixel_iou" in h]
        curve = ("; training curve (step: vehicle/pedestrian IoU on the held-out frames) "
                 + ", ".join(pts) + f"; trained {rep['wall_s'] / 60:.1f} min wall, {rep['cpu_s'] / 60:.1f} CPU-min")
    frames_note = f"{len(truths)} held-out frames (seeds 2001-2003), 512x256, checkpoint sha256 {info['sha256'][:12]}"
    return [
        Figure("segmentation.pixel_iou.vehicle", float(iou_r["vehicle"]), "IoU",
               baselines={"same detections, bilinear masks": float(iou_p["vehicle"])}, better="higher",
               target=0.6, target_op=">=",
               note=frames_note + curve),
        Figure("segmentation.pixel_iou.pedestrian", float(iou_r["pedestrian"]), "IoU",
               baselines={"same detections, bilinear masks": float(iou_p["pedestrian"])}, better="higher",
               target=0.4, target_op=">=",
               note=f"two_wheeler {iou_r['two_wheeler']:.3f}; instance mask IoU "
                    f"{refined['metrics']['instance_mask_iou_mean']:.3f} (bilinear "
                    f"{plain['metrics']['instance_mask_iou_mean']:.3f})"),
        Figure("segmentation.pointrend_boundary_f_ratio", fr / fp if fp > 0 else float("nan"), "x",
               target=1.10, target_op=">=",
               note=f"ground-truth boxes, {n_inst} instances >= 64 px tall, boundary F at "
                    f"{BOUNDARY_TOL_PX:g} px: PointRend {fr:.3f} vs bilinear {fp:.3f}"),
        Figure("segmentation.fps", fps_p, "frames/s", note="512x256, batch 1, bilinear masks, "
               f"{torch.get_num_threads()} threads"),
        Figure("segmentation.fps.refined", fps_r, "frames/s", baseline=fps_p, baseline_name="bilinear masks",
               note="512x256, batch 1, PointRend subdivision"),
    ]
