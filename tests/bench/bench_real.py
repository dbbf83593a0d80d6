"""Real-drive benchmarks: a video without a calibration file, metric scale from the camera
height alone, and what labelling a real-resolution recording costs (KITTI 06, 1226x370).

- ``real.kitti06_metric_ate_pct``: ``d3nav odometry kitti:...`` (tracks + VO + pose graph,
  default configs), ``metric_poses.txt`` against the ground truth after an SE(3)
  alignment (no scale fitted), percent of the path length. The only scale is KITTI's
  published 1.65 m camera height; the pitch comes from the road plane.
- ``real.selfcalib_fx_err_pct`` / ``real.selfcalib_ate_ratio``: KITTI 06 written as an
  MJPG video and opened with no calibration, so ``d3nav odometry`` starts from the assumed
  camera of :mod:`pipelines.sources.camera_prior` and estimates the focal length from the
  video (:mod:`autolabel.self_calibration`). The error of the focal length in its
  ``camera.json``, and its VO Sim(3) ATE over the same video opened with the true
  calibration.
- ``real.s_per_frame.<stage>``: one build of the per-recording stages (ingest to importance,
  default configs, one worker, the segmenter a build in this checkout would use) on KITTI 06,
  seconds per frame from the manifest's stage times; ``real.projected_71k_frames_h`` sums them over the 71k frames of a one-hour-plus drive
  (one worker; the global stages, tokenizer training and shards, are not per frame and not in it).
- ``real.tokenizer_camvid_psnr_gain_db``: the build's tokenizer recipe (default ``TrainConfig``,
  600 steps, ``cpu`` preset, importance maps from the recordings' labels) trained on real
  frames only (CamVid's three train drives and KITTI 06, through the build's ``ingest`` and
  ``importance`` stages) and measured on CamVid's val drive (101 frames it never saw), PSNR
  over the 8x16 area-downsample + bicubic code (24 bits per cell against 10 per token).
- ``real.camvid_iou.<class>``: the real-frame segmenter (``make segmenter``:
  ``work/models/segmenter.pt``) on CamVid val (101 frames of drive 0016E5, never trained on;
  SegNet's split, so the train set holds other frames of that drive), pixel IoU of the semantic
  map painted from its PointRend instances at 512x384, unlabelled pixels ignored; competitor:
  the synthetic-only model (``make segmenter-synthetic``) on the same frames, also reported
  alone as ``real.camvid_iou_synthetic_only.vehicle`` (the domain gap). Targets: vehicle 0.60,
  pedestrian 0.30. ``real.segmentation_fps_512x256``: that model on 512x256 frames, one at a
  time, one torch thread. Without either checkpoint these figures are skipped (logged).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import tempfile
from pathlib import Path

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)

SOURCES = ["models/tokenizer_train.py", "models/vqvae.py", "models/vqvae_config.py", "pipelines/sources/camvid.py",
           "pipelines/odometry.py", "pipelines/sources/video.py", "pipelines/sources/camera_prior.py",
           "pipelines/sources/kitti.py", "pipelines/sources/calib.py", "pipelines/stages", "pipelines/runner.py",
           "pipelines/engine.py", "autolabel/tracking.py", "autolabel/vo.py", "autolabel/pose_graph.py",
           "autolabel/scale.py", "autolabel/self_calibration.py"]
PER_RECORDING = ("ingest", "tracks", "vo", "pose_graph", "depth", "segmentation", "trajectories", "importance")
DRIVE_FRAMES = 71_000


def _kitti(quick: bool):
    from pipelines.sources.kitti import KittiRecording
    from tests.conftest import SHARED_DATA

    root = SHARED_DATA / "kitti06"
    rec = KittiRecording(root)
    return root, rec, (20 if quick else len(rec))


def _write_video(rec, n: int, path: Path) -> Path:
    import cv2

    first = rec.frame(0)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (first.shape[1], first.shape[0]))
    for _, img in rec.frames(range(n)):
        vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    vw.release()
    return path


def _calib_yaml(cam, path: Path) -> Path:
    path.write_text("\n".join(f"Camera.{k}: {v}" for k, v in (
        ("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy), ("k1", 0.0), ("k2", 0.0), ("p1", 0.0),
        ("p2", 0.0), ("width", cam.width), ("height", cam.height))) + "\n")
    return path


@register("real", figures=["real.kitti06_metric_ate_pct", "real.selfcalib_fx_err_pct", "real.selfcalib_ate_ratio"],
          sources=SOURCES, needs=["kitti06"])
def bench_camera(quick: bool) -> list[Figure]:
    import cv2

    from autolabel.geometry import evaluate, read_kitti_poses, to44
    from pipelines.odometry import run_odometry
    from pipelines.sources.camera_prior import PRIOR_HFOV_DEG
    from pipelines.sources.video import VideoRecording

    root, rec, n = _kitti(quick)
    gt = to44(rec.poses())[:n]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cv2.setRNGSeed(0)
        if n == len(rec):
            s = run_odometry(rec, tmp / "kitti")
        else:  # quick: the first frames as a video with the true calibration
            s = None
        video = _write_video(rec, n, tmp / "kitti06.avi")
        runs = {}
        for name, calib in (("calibrated", _calib_yaml(rec.camera, tmp / "cam.yaml")), ("assumed", None)):
            v = VideoRecording(video, calib, rec_id="kitti06")
            cv2.setRNGSeed(0)
            run_odometry(v, tmp / name)
            cam = json.loads((tmp / name / "camera.json").read_text())
            runs[name] = ((cam["fx"], cam["source"], cam["calibration"]["intrinsics"]), evaluate(read_kitti_poses(tmp / name / "poses.txt"), gt).ate_sim3_m,
                          read_kitti_poses(tmp / name / "metric_poses.txt"))
        if s is not None:
            m = s["metrics"]["metric"]
            metric_pct, path_m, scale = m["ate_se3_pct"], m["path_length_m"], m["scale_source"]
        else:
            mm = evaluate(runs["calibrated"][2], gt)
            metric_pct, path_m, scale = 100 * mm.ate_se3_m / mm.path_length_m, mm.path_length_m, "camera_height"
    fx_true = rec.camera.fx
    (fx_assumed, fx_source, intr), ate_assumed, _ = runs["assumed"]
    sc = intr.get("self_calibration") or {}
    how = (f"estimated from the video: {fx_assumed:.1f} +- {intr['fx_sigma_px']:.1f} px in {len(sc['rounds'])} rounds "
           f"of VO + bundle adjustment with the focal length free, starting from the {PRIOR_HFOV_DEG:g} deg prior "
           f"({sc['prior_fx']:.1f} px)" if fx_source == "self-calibrated" else
           f"not estimated ({sc.get('reason', 'self-calibration did not run')}): the {PRIOR_HFOV_DEG:g} deg prior, "
           f"fx {fx_assumed:.1f} px")
    _, ate_cal, _ = runs["calibrated"]
    return [
        Figure("real.kitti06_metric_ate_pct", metric_pct, "%", target=1.5, target_op="<=",
               note=f"d3nav odometry on kitti:kitti06 ({n} frames, {path_m:.1f} m): metric_poses.txt SE(3)-aligned "
                    f"(no scale fitted), {scale} scale from the published 1.65 m camera height, pitch from the road "
                    "plane"),
        Figure("real.selfcalib_fx_err_pct", 100 * abs(fx_assumed - fx_true) / fx_true, "%", target=3.0,
               target_op="<=",
               note=f"KITTI 06 as an MJPG video ({n} frames) opened without a calibration: fx {how}; KITTI's is "
                    f"{fx_true:.1f} px"),
        Figure("real.selfcalib_ate_ratio", ate_assumed / ate_cal, "x", target=1.2, target_op="<=",
               note=f"VO Sim(3) ATE on KITTI 06 as an MJPG video ({n} frames) opened without a calibration "
                    f"({ate_assumed:.4f} m) over the same video with the true one ({ate_cal:.4f} m)"),
    ]


@register("real", figures=[*(f"real.s_per_frame.{s}" for s in PER_RECORDING), "real.projected_71k_frames_h"],
          sources=SOURCES, needs=["kitti06"])
def bench_cost(quick: bool) -> list[Figure]:
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages import default_stages
    from pipelines.stages.segmentation import SegmentationConfig, default_checkpoint
    from tests.conftest import REPO

    root, rec, n = _kitti(quick)
    stages = [s for s in default_stages() if s.name in PER_RECORDING]
    # the segmenter `make dataset` in this checkout would use (the build below runs in a temporary
    # folder, where the relative default path would find none and cost nothing)
    # (quick mode: none, so a smoke run does not depend on what this checkout has trained)
    seg_ckpt = REPO / "work" / "bench" / "real" / "no-segmenter.pt" if quick else \
        default_checkpoint(SegmentationConfig(), REPO)
    pipe = Pipeline(stages)
    spec = f"kitti:{root}?id=kitti06" + (f"&clip=0-{(n - 1) / 10:g}" if n < len(rec) else "")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config(None, [f"build.workdir={tmp}", "build.workers=1", f"recordings={json.dumps([spec])}",
                                 'splits.train=["kitti06"]', "splits.required=[]",
                                 f"segmentation.default_checkpoint={seg_ckpt}"], pipe.config_classes())
        report = build(pipe, cfg, base_dir=Path(tmp))
        failed = [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
        if failed:
            raise RuntimeError(f"build of {spec} failed: {failed}")
        secs = {o.task.stage: o.duration_s for o in report.outcomes if o.task.stage in PER_RECORDING}
        frames = next(o.result.counts["frames"] for o in report.outcomes if o.task.stage == "ingest")
        seg = next(o.result.provenance for o in report.outcomes if o.task.stage == "segmentation")
    per = {s: secs[s] / frames for s in PER_RECORDING}
    total = sum(per.values())
    figs = [Figure(f"real.s_per_frame.{s}", v, "s/frame",
                   note=f"stage {s} on KITTI 06 (1226x370 source, {frames} frames at 10 Hz), default config, one "
                        "worker" + (f"; labeller: {json.dumps(seg)}" if s == "segmentation" else ""))
            for s, v in per.items()]
    figs.append(Figure("real.projected_71k_frames_h", total * DRIVE_FRAMES / 3600, "h",
                       note=f"{total:.3f} s/frame over the per-recording stages x {DRIVE_FRAMES} frames, one worker "
                            f"on this machine; slowest {max(per, key=per.get)} ({max(per.values()):.3f} s/frame); "
                            "the segmentation figure is the labeller the default build found (see its note)"))
    log.info("real: %s", {k: round(v, 4) for k, v in per.items()})
    return figs


@register("real", figures=["real.tokenizer_camvid_psnr_gain_db"], sources=SOURCES, needs=["camvid", "kitti06"])
def bench_tokenizer_camvid(quick: bool) -> list[Figure]:
    import numpy as np

    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages.importance import Importance
    from pipelines.stages.ingest import Ingest
    from tests.bench.bench_tokenizer import _baseline_metrics, _metrics, _train
    from tests.conftest import REPO, SHARED_DATA

    cv, k6 = SHARED_DATA / "camvid", SHARED_DATA / "kitti06"
    train = {f"camvid_train_{s}": f"camvid:{cv}?split=train&seq={s}" for s in ("0001TP", "0006R0", "0016E5")}
    train["kitti06"] = f"kitti:{k6}?id=kitti06"
    held = {"camvid_val_0016E5": f"camvid:{cv}?split=val&seq=0016E5"}
    work = REPO / "work" / "bench" / "real"
    pipe = Pipeline([Ingest(), Importance()])
    cfg = load_config(None, [f"build.workdir={work}", "build.workers=1",
                             f"recordings={json.dumps([*train.values(), *held.values()])}",
                             f"splits.train={json.dumps(list(train))}", "splits.required=[train]"],
                      pipe.config_classes())
    report = build(pipe, cfg, base_dir=work)
    if not report.ok:
        raise RuntimeError(f"real tokenizer data failed: {report.failed_recordings}")
    data = {rid: {"frames": report.output_dir("ingest", rid) / "frames",
                  "importance": report.output_dir("importance", rid) / "importance"} for rid in [*train, *held]}
    model = _train("real-camvid-kitti", data, list(train), importance=True, steps=20 if quick else 600)
    rid = next(iter(held))
    frames = np.load(data[rid]["frames"] / "frames.npy")
    maps = np.load(data[rid]["importance"] / "importance.npy").astype(np.float32)
    m, b = _metrics(model, frames, maps), _baseline_metrics(frames, maps, model.cfg.grid)
    n_train = sum(len(np.load(data[r]["frames"] / "frames.npy", mmap_mode="r")) for r in train)
    return [Figure("real.tokenizer_camvid_psnr_gain_db", m["psnr"] - b["psnr"], "dB",
                   baselines={"8x16 area downsample + bicubic (0 dB by definition)": 0.0}, better="higher",
                   target=1.0, target_op=">=",
                   note=f"trained on {n_train} real frames (CamVid train drives + KITTI 06, 128x256 after the "
                        f"build's crop), {20 if quick else 600} steps, importance-weighted; CamVid val "
                        f"({len(frames)} frames, never seen): PSNR {m['psnr']:.2f} dB vs bicubic {b['psnr']:.2f} dB, "
                        f"RMSE {m['rmse']:.4f} vs {b['rmse']:.4f}, masked RMSE {m.get('masked_rmse', float('nan')):.4f} "
                        f"vs {b.get('masked_rmse', float('nan')):.4f} (importance from CamVid's labels), codes used "
                        f"{m['codebook_usage']:.3f}")]


CAMVID_IOU = ("vehicle", "pedestrian", "two_wheeler")


def _quick_segmenters(cv) -> tuple:
    """Two tiny segmenters trained for a few steps, real + synthetic and synthetic only (quick
    mode: a smoke run of the figures' code, not a result): bench_segmentation's quick model,
    and the same model and schedule on the real recipe."""
    from autolabel.segmentation.train import real_recipe
    from tests.bench.bench_segmentation import QUICK_SYNTHETIC, quick_train_config, train_quick
    from tests.conftest import REPO

    small = quick_train_config()
    real = dataclasses.replace(real_recipe((f"camvid:{cv}?split=train&seq=0001TP",), (), synthetic=QUICK_SYNTHETIC),
                               arch=small.arch, min_size=small.min_size, max_size=small.max_size, steps=small.steps,
                               warmup_steps=small.warmup_steps)
    out = REPO / "work" / "bench" / "real"
    return (train_quick(real, out / "quick-segmenter.pt", REPO),
            train_quick(small, out / "quick-segmenter-synthetic.pt", REPO))


@register("real", figures=[*(f"real.camvid_iou.{c}" for c in CAMVID_IOU), "real.camvid_iou_synthetic_only.vehicle",
                           "real.segmentation_fps_512x256"],
          sources=["autolabel/segmentation", "pipelines/sources/camvid.py", "pipelines/sources/synthetic"],
          needs=["camvid"])
def bench_segmentation_camvid(quick: bool) -> list[Figure]:
    import time

    import torch

    from autolabel.segmentation.maskrcnn import InferenceConfig, load_segmenter
    from autolabel.segmentation.metrics import evaluate_truths
    from autolabel.segmentation.train import DEFAULT_HELDOUT, DEFAULT_OUT, REAL_MIN_SIZE, REAL_OUT
    from autolabel.segmentation.truth import read_truth
    from pipelines.sources.camvid import camvid_specs
    from pipelines.sources.spec import open_recording
    from tests.conftest import REPO, SHARED_DATA

    cv = SHARED_DATA / "camvid"
    real_ckpt, synth_ckpt = _quick_segmenters(cv) if quick else (REPO / REAL_OUT, REPO / DEFAULT_OUT)
    for ckpt, how in ((real_ckpt, "make segmenter"), (synth_ckpt, "make segmenter-synthetic")):
        if not ckpt.is_file():
            log.warning("%s absent (run `%s`): the CamVid segmentation figures are skipped", ckpt, how)
            return []
    torch.set_num_threads(1)  # as the build runs it (one thread per worker)
    truths = []
    for spec in camvid_specs(cv, "val"):
        rec = open_recording(spec, cache_dir=REPO / "work" / "sources")
        truths += read_truth(rec, range(4 if quick else len(rec)))
    inf = InferenceConfig(min_size=REAL_MIN_SIZE, max_size=512, refine=True)  # 480x360 -> 512x384
    real_model, real_info = load_segmenter(real_ckpt)
    synth_model, synth_info = load_segmenter(synth_ckpt)
    t0 = time.perf_counter()
    real = evaluate_truths(real_model, truths, inf, batch_size=1)["metrics"]
    real_s = time.perf_counter() - t0
    synth = evaluate_truths(synth_model, truths, inf, batch_size=1)["metrics"]
    iou, iou_s = real["pixel_iou"], synth["pixel_iou"]

    # throughput at 512x256 (the synthetic world's frames, processed as they are), one thread
    frames = []
    for rec in (open_recording(s, cache_dir=REPO / "work" / "sources") for s in DEFAULT_HELDOUT[:1]):
        frames += [rec.frame(i) for i in range(min(len(rec), 4 if quick else 20))]
    real_model.predict([frames[0]], inf)  # warm-up
    t0 = time.perf_counter()
    for f in frames:
        real_model.predict([f], inf)
    fps = len(frames) / (time.perf_counter() - t0)

    rep_path = real_ckpt.with_name(real_ckpt.name + ".json")
    trained = ""
    if rep_path.is_file():
        rep = json.loads(rep_path.read_text())
        curve = ", ".join(f"{h['step']}: {h['pixel_iou']['vehicle']:.2f}/{h['pixel_iou']['pedestrian']:.2f}"
                          for h in rep.get("history", []) if "pixel_iou" in h)
        trained = (f"; trained on {rep['train_frames']} frames ({rep['config']['steps']} steps, "
                   f"{100 * (rep['config'].get('real_share') or 0):.0f} % of each batch real) in "
                   f"{rep['wall_s'] / 60:.1f} min wall ({rep['threads']} torch threads); curve on these val frames "
                   f"(step: vehicle/pedestrian) {curve}")
    where = (f"CamVid val ({len(truths)} frames of drive 0016E5; SegNet's split, whose train set holds other "
             f"frames of the same drive), 512x384 processing, unlabelled pixels ignored, PointRend masks; "
             f"checkpoint sha256 {real_info['sha256'][:12]}")
    synth_words = f"synthetic-only model (make segmenter-synthetic, sha256 {synth_info['sha256'][:12]})"
    figs = [Figure(f"real.camvid_iou.{c}", float(iou[c]), "IoU", baselines={synth_words: float(iou_s[c])},
                   better="higher", target={"vehicle": 0.6, "pedestrian": 0.3}.get(c),
                   target_op=">=", note=(where + trained) if c == "vehicle" else
                   f"same frames; matched instance mask IoU {real['instance_mask_iou'][c]:.3f}")
            for c in CAMVID_IOU]
    figs.append(Figure("real.camvid_iou_synthetic_only.vehicle", float(iou_s["vehicle"]), "IoU",
                       note=f"the domain gap: {synth_words} on the same frames and processing; pedestrian "
                            f"{iou_s['pedestrian']:.3f}, two_wheeler {iou_s['two_wheeler']:.3f}"))
    figs.append(Figure("real.segmentation_fps_512x256", fps, "frames/s",
                       note=f"the real-frame segmenter, {len(frames)} synthetic 512x256 frames one at a time, "
                            f"PointRend masks, 1 torch thread; on CamVid at 512x384 "
                            f"{len(truths) / real_s:.2f} frames/s (evaluation included)"))
    return figs
