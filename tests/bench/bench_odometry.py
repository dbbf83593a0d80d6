"""Odometry benchmarks (issue: tracking + VO; the pose-graph figures join them later)."""

from __future__ import annotations

import logging
import time

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)


def _track_all(rec, indices=None):
    from autolabel.tracking import KLTTracker

    tr = KLTTracker()
    return [tr.step(img) for _, img in rec.frames(indices)]


@register("odometry")
def bench_kitti(quick: bool) -> list[Figure]:
    import cv2

    from autolabel.geometry import evaluate, to44
    from autolabel.vo import run_vo, textbook_vo
    from pipelines.sources.kitti import KittiRecording
    from tests.conftest import SHARED_DATA

    root = SHARED_DATA / "kitti06"
    if not root.exists():
        log.warning("%s absent: KITTI figures skipped", root)
        return []
    rec = KittiRecording(root)
    frames = [img for _, img in rec.frames()]
    gt = to44(rec.poses())
    cv2.setRNGSeed(0)
    from autolabel.tracking import KLTTracker

    t0 = time.perf_counter()
    tr = KLTTracker()
    seq = [tr.step(f) for f in frames]
    t_track = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = run_vo(seq, rec.camera.K)
    t_vo = time.perf_counter() - t0
    ours = evaluate(res.poses, gt, fps=10)
    tb = evaluate(textbook_vo(seq, rec.camera.K), gt, fps=10)
    n = len(frames)
    fps_track = n / t_track
    fps_both = n / (t_track + t_vo)
    return [
        Figure("odometry.kitti06_ate_sim3_m", ours.ate_sim3_m, "m", baseline=tb.ate_sim3_m,
               baseline_name="textbook frame-to-frame, same tracks", target=0.05, target_op="<=",
               note=f"Sim(3)-aligned, 51 frames, {ours.path_length_m:.1f} m path; RPE {ours.rpe_trans_pct:.2f} %/frame"),
        Figure("odometry.textbook_kitti06_ate_sim3_m", tb.ate_sim3_m, "m",
               note="Shi-Tomasi 2000 + KLT + 5-point RANSAC, unit steps, no BA (README reference: 0.067 m)"),
        Figure("odometry.speed_ratio_vs_tracking", fps_both / fps_track, "x", baseline=None,
               target=0.5, target_op=">=",
               note=f"frames/s at 1226x370: tracking alone {fps_track:.1f}, tracks+vo {fps_both:.1f}"),
    ]
