"""``d3nav odometry`` and ``d3nav eval-odometry``: visual odometry on any recording.

``run_odometry`` tracks every source frame of a recording (no resampling: one output
line per input frame), runs the VO and writes into ``out``:

- ``poses.txt`` (KITTI format, final windowed poses, VO units), ``causal_poses.txt``,
- ``metric_poses.txt`` (KITTI format, metres, one pose per input frame as ``poses.txt``):
  the pose graph's fusion of the VO with the recording's GPS / IMU / wheel speed and the
  camera-height scale (the build's ``pose_graph`` stage on the same frames); pitch from the
  road plane when the source gives none, ``metric.json`` says how the scale was fixed,
- ``camera.json``: the camera the run used, keys ``fx``, ``fy``, ``cx``, ``cy``, ``width``,
  ``height`` (pixels of the input frames), ``dist``, ``source`` (``file``: the recording's
  calibration; ``self-calibrated``: no calibration, the focal length estimated from the
  video's tracks, ``calibration.intrinsics`` has its standard deviation and rounds;
  ``prior`` / ``spec``: assumed or stated field of view, see
  :mod:`pipelines.sources.camera_prior`; a prior that could not be replaced by an estimate
  says why in ``calibration.intrinsics.self_calibration``), ``calibration`` (the details), and the camera
  height / pitch with their sources,
- ``vo.parquet`` (per-frame outputs, see pipelines/stages/vo.py), ``landmarks.parquet``,
- ``tracks.png`` (tracks drawn on a frame),
- when the recording has ground-truth poses: ``birdseye.png`` (estimate Sim(3)-aligned
  to the ground truth) and ``metrics.json`` (ATE SE(3) and Sim(3), RPE, scale drift; and
  ``metric``: the metric poses' SE(3) ATE, metres and percent of the path length).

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

from autolabel.geometry import align, evaluate, read_kitti_poses, to44, write_kitti_poses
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
                 progress: bool = False, self_calibrate: bool = True) -> dict:
    """Track and run the VO on every frame of ``rec``; write the outputs listed in the module
    docstring into ``out``; returns a summary (frames, seconds, counts, metrics). A recording
    whose camera is the no-calibration prior has its focal length estimated from its tracks
    first (``self_calibrate``; :func:`pipelines.sources.camera_prior.self_calibrated`)."""
    from pipelines.contracts.errors import D3navError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise D3navError(f"--out {out} exists and is not a folder; expected a folder for the odometry outputs")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".tmp-{out.name}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        summary = _run_odometry(rec, tmp, tracker, vo, progress, self_calibrate)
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


OUTPUTS = ("poses.txt", "causal_poses.txt", "metric_poses.txt", "metric.json", "camera.json", VO_FILE,
           LANDMARKS_FILE, "tracks.png", "birdseye.png", "metrics.json")


def _run_odometry(rec, out: Path, tracker: TrackerConfig, vo: VOConfig, progress: bool, self_calibrate: bool) -> dict:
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
    camera, calibration = rec.camera, rec.calibration
    if self_calibrate:
        from pipelines.sources.camera_prior import self_calibrated
        from pipelines.stages.tracks import per_frame

        camera, calibration = self_calibrated(rec.id, per_frame(table, n), camera, calibration, vo, rec.camera_pitch_rad,
                                              timestamps_ns=rec.timestamps_ns)
    t_cal = time.perf_counter()
    res = vo_from_tracks(table, n, camera, vo, bar=bar, pitch_rad=rec.camera_pitch_rad)
    t2 = time.perf_counter()
    write_vo(out, res, rec.timestamps_ns)
    fused = metric_poses(rec, res, table, camera, calibration)
    metric = fused["result"].camera
    write_kitti_poses(out / "metric_poses.txt", metric)
    geometry = fused["camera_geometry"]
    (out / "metric.json").write_text(json.dumps({
        "scale_source": fused["result"].counts.get("scale_source"), "camera_height_m": fused["camera_height_m"],
        "camera_pitch_rad": fused["camera_pitch_rad"], "camera_geometry": geometry,
        "road_heights": fused["road_heights"], "warnings": fused["warnings"]}, indent=1, sort_keys=True, default=float))
    camera = camera_record(camera, calibration, fused)
    (out / "camera.json").write_text(json.dumps(camera, indent=1, sort_keys=True, default=float))
    for w in fused["warnings"]:
        log.warning("%s: %s", rec.id, w)
    t3 = time.perf_counter()
    summary = {"frames": n, "tracking_s": t1 - t0, "self_calibration_s": t_cal - t1, "vo_s": t2 - t_cal,
               "pose_graph_s": t3 - t2, "counts": res.counts,
               "scale_source": fused["result"].counts.get("scale_source"),
               "camera_source": camera["source"]}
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
        fm = np.isfinite(metric).all((1, 2)) & np.isfinite(gt).all((1, 2))
        if fm.sum() >= 3:
            mm = evaluate(metric[fm], gt[fm])
            summary["metrics"]["metric"] = {
                "ate_se3_m": mm.ate_se3_m, "path_length_m": mm.path_length_m,
                "ate_se3_pct": 100.0 * mm.ate_se3_m / max(mm.path_length_m, 1e-9),
                "scale_source": fused["result"].counts.get("scale_source"),
                "note": "metric_poses.txt after SE(3) alignment (no scale fitted)"}
        from autolabel.plots import birdseye

        f = np.isfinite(gt).all((1, 2)) & np.isfinite(res.poses).all((1, 2))  # frames with both poses
        est_al, _ = align(res.poses[f], gt[f], "sim3")
        birdseye(out / "birdseye.png", {"ground truth": gt[f], "estimate (Sim(3)-aligned)": est_al},
                 title=f"{rec.id}: ATE Sim(3) {m.ate_sim3_m:.3f} m over {m.path_length_m:.1f} m",
                 flags=res.flags[f])
        (out / "metrics.json").write_text(json.dumps(summary["metrics"], indent=1))
    return summary


def metric_poses(rec, res, table: dict, camera=None, calibration: dict | None = None) -> dict:
    """The pose graph (:func:`pipelines.stages.pose_graph.fuse`) on this run's VO ``res`` and
    track ``table``, with the recording's streams and camera height / pitch (``camera`` and
    ``calibration``: the run's when not the recording's, e.g. self-calibrated): its dict
    (``result`` with ``camera`` (N, 4, 4) metres, ``camera_geometry``, ``warnings``, ...)."""
    from autolabel.pose_graph import PoseGraphConfig
    from pipelines.stages.pose_graph import fuse

    camera = rec.camera if camera is None else camera
    cam = {"camera_height_m": rec.camera_height_m, "camera_pitch_rad": rec.camera_pitch_rad,
           "calibration": rec.calibration if calibration is None else calibration}
    n = len(res.flags)
    rh = res.road_height_causal if res.road_height_causal is not None else np.full(n, np.nan)
    return fuse(np.asarray(rec.timestamps_ns, np.int64), res.poses, res.causal, res.valid, rh,
                res.landmark_ids, res.landmarks if len(res.landmarks) else np.zeros((0, 3)), table, camera,
                cam, rec.gps(), rec.imu(), rec.speed(), PoseGraphConfig(), 0)


def camera_record(c, calibration: dict, fused: dict) -> dict:
    """``camera.json`` of a run (module docstring) with camera ``c`` and its ``calibration`` record."""
    intr = (calibration.get("intrinsics") or {})
    source = intr.get("source", "file")
    return {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "width": c.width, "height": c.height,
            "dist": list(c.dist), "source": "file" if source in ("file", "source") else source,
            "calibration": calibration, "camera_height_m": fused["camera_height_m"],
            "camera_pitch_rad": fused["camera_pitch_rad"], "camera_geometry": fused["camera_geometry"]}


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
