"""``d3nav odometry`` and ``d3nav eval-odometry``: visual odometry on any recording.

``run_odometry`` tracks every source frame of a recording (no resampling: one output
line per input frame), runs the VO and writes into ``out``:

- ``poses.txt`` (KITTI format, final windowed poses), ``causal_poses.txt``,
- ``vo.parquet`` (per-frame outputs, see pipelines/stages/vo.py), ``landmarks.parquet``,
- ``tracks.png`` (tracks drawn on a frame),
- when the recording has ground-truth poses: ``birdseye.png`` (estimate Sim(3)-aligned
  to the ground truth) and ``metrics.json`` (ATE SE(3) and Sim(3), RPE, scale drift).

Everything is written to a temporary sibling folder first and moved into ``out`` only when
the run succeeded, so a failed run leaves a previous run's files as they were, and a run
replaces all of them (a stale ``metrics.json`` is removed when the new run has no ground
truth).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np

from autolabel.geometry import align, evaluate, read_kitti_poses, to44
from autolabel.tracking import TrackerConfig, draw_tracks
from autolabel.vo_config import VOConfig
from pipelines.stages.vo import LANDMARKS_FILE, VO_FILE

log = logging.getLogger(__name__)


def ground_truth_poses(rec) -> np.ndarray | None:
    """Camera-to-world ground truth of a recording: the synthetic world's, else the source's."""
    gt = getattr(rec, "ground_truth", None)
    if gt is not None:
        return to44(gt.poses())
    p = rec.poses()
    return None if p is None else to44(p)


def run_odometry(rec, out: Path, tracker: TrackerConfig = TrackerConfig(), vo: VOConfig = VOConfig(),
                 progress: bool = False) -> dict:
    """Track and run the VO on every frame of ``rec``; write the outputs listed in the module
    docstring into ``out``; returns a summary (frames, seconds, counts, metrics)."""
    from pipelines.contracts.errors import D3navError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise D3navError(f"--out {out} exists and is not a folder; expected a folder for the odometry outputs")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".tmp-{out.name}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        summary = _run_odometry(rec, tmp, tracker, vo, progress)
        out.mkdir(exist_ok=True)
        made = sorted(p.name for p in tmp.iterdir())
        for name in made:
            os.replace(tmp / name, out / name)
        for name in set(OUTPUTS) - set(made):
            if (out / name).is_file():
                (out / name).unlink()  # a previous run's file this run does not make
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


OUTPUTS = ("poses.txt", "causal_poses.txt", VO_FILE, LANDMARKS_FILE, "tracks.png", "birdseye.png",
           "metrics.json")


def _run_odometry(rec, out: Path, tracker: TrackerConfig, vo: VOConfig, progress: bool) -> dict:
    from pipelines.stages.tracks import track_recording
    from pipelines.stages.vo import vo_from_tracks, write_vo

    n = len(rec)
    def bar(it, **kw):
        if not progress:
            return it
        from pipelines.progress import track

        return track(it, unit="frames", **kw)

    t0 = time.perf_counter()
    table = track_recording(rec, np.arange(n), tracker, bar=bar)
    t1 = time.perf_counter()
    res = vo_from_tracks(table, n, rec.camera, vo, bar=bar, pitch_rad=rec.camera_pitch_rad)
    t2 = time.perf_counter()
    write_vo(out, res, rec.timestamps_ns)
    summary = {"frames": n, "tracking_s": t1 - t0, "vo_s": t2 - t1, "counts": res.counts}
    import cv2

    mid = n // 2
    img = draw_tracks(rec.frame(mid), table, mid)
    cv2.imwrite(str(out / "tracks.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    gt = ground_truth_poses(rec)
    if gt is not None and len(gt) != n:
        log.warning("%s: %d ground-truth poses for %d frames; no metrics", rec.id, len(gt), n)
    elif gt is not None:
        from pipelines.contracts.errors import PoseError

        try:
            m = evaluate(res.poses, gt, fps=_fps(rec.timestamps_ns))
        except PoseError as e:  # e.g. a ground truth that is NaN almost everywhere
            log.warning("%s: no metrics: %s", rec.id, e)
            return summary
        summary["metrics"] = {**m.to_dict(), "alignment_note": "ate_se3_m: SE(3) alignment; ate_sim3_m: Sim(3)"}
        from autolabel.plots import birdseye

        f = np.isfinite(gt).all((1, 2)) & np.isfinite(res.poses).all((1, 2))  # frames with both poses
        est_al, _ = align(res.poses[f], gt[f], "sim3")
        birdseye(out / "birdseye.png", {"ground truth": gt[f], "estimate (Sim(3)-aligned)": est_al},
                 title=f"{rec.id}: ATE Sim(3) {m.ate_sim3_m:.3f} m over {m.path_length_m:.1f} m",
                 flags=res.flags[f])
        (out / "metrics.json").write_text(json.dumps(summary["metrics"], indent=1))
    return summary


def _fps(t_ns: np.ndarray) -> float | None:
    if len(t_ns) < 2:
        return None
    return float(1e9 / np.median(np.diff(t_ns)))


def eval_odometry(est_path: Path, gt_path: Path, fps: float | None = None) -> dict:
    """Metrics of the KITTI pose file ``est_path`` against ``gt_path`` (same frames); ``fps`` in Hz."""
    from pipelines.contracts.errors import PoseError

    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise PoseError(f"--fps {fps}: expected a positive frame rate (Hz)")
    est = read_kitti_poses(est_path)
    gt = read_kitti_poses(gt_path)
    if len(est) != len(gt):
        raise PoseError(f"{est_path} has {len(est)} poses but {gt_path} has {len(gt)}; expected one per frame")
    return evaluate(est, gt, fps=fps).to_dict()
