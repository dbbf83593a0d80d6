"""Depth benchmarks (group ``depth``) on held-out synthetic seeds.

- ``depth.multiview_absrel`` / ``depth.multiview_delta1``: the default build's depth
  (``ingest → tracks → vo → pose_graph → depth``, multiview with the ESTIMATED pose-graph
  poses) against the rendered ground truth, static pixels (not classes 6, 7, 8) within
  40 m, 128x256; the same stage with the recording's exact poses is the baseline
  (``depth.multiview_gt_poses_*``), moving objects are reported apart;
- ``depth.boost_edge_f_ratio`` / ``depth.boost_absrel_ratio``: boosted multiview vs the
  better of its own low- and high-resolution inputs (same backend, same poses) on the
  512x256 source frames: depth-edge F-score, and AbsRel on the pixels all three cover;
- ``depth.default_boost_edge_f_ratio`` / ``depth.default_boost_absrel_ratio`` /
  ``depth.default_boost_cpu_ratio``: the depth stage as the default build runs it
  (128x256 output) with ``depth.boost=true`` over the same stage without it, same seeds and
  poses: edge F, static AbsRel and CPU time (whether boosting pays at the build's size);
- ``depth.fps.<backend>`` / ``depth.fps.<backend>.boosted``: frames per CPU second (one
  thread) at 512x256; ``depth.stage_cpu_s_per_frame``: the default stage's whole cost.

Seeds 21-23 were never looked at while tuning (development used 1-3, tests use 5).
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)

HELD_OUT = (21, 22, 23)
UPSTREAM = ("ingest", "tracks", "vo", "pose_graph")
MOVING = (6, 7, 8)
MAX_DEPTH = 40.0


SOURCES = ["autolabel/depth", "pipelines/stages/depth.py", "pipelines/stages/ingest.py", "pipelines/stages/tracks.py",
           "pipelines/stages/vo.py", "pipelines/stages/pose_graph.py", "pipelines/sources/synthetic",
           "tests/autolabel/test_depth.py"]


def _pipeline():
    from pipelines.engine import Pipeline
    from pipelines.stages import default_stages
    from pipelines.stages.depth import Depth

    stages = [s for s in default_stages() if s.name in UPSTREAM]
    return Pipeline(stages + [Depth()])


def _config(workdir: Path, seeds, frames: int, overrides=()):
    from pipelines.config import load_config

    recs = [f"synthetic:seed={s},frames={frames}" for s in seeds]
    ids = [f"synth-s{s:04d}" for s in seeds]
    base = [f"build.workdir={workdir}", "build.workers=1", f"recordings={json.dumps(recs)}",
            f"splits.train={json.dumps(ids)}", "splits.required=[]"]
    return load_config(None, base + list(overrides), _pipeline().config_classes())


def _open(report, rid: str, workdir: Path):
    import dataclasses

    from pipelines.sources.spec import open_recording, parse_spec

    entry = report.registry.get(rid)
    return open_recording(dataclasses.replace(parse_spec(entry.spec), id=rid), base_dir=workdir,
                          cache_dir=Path(report.config.build.workdir) / "sources")


def _pooled(evals: list[dict], part: str) -> dict:
    """Pixel-weighted mean of per-recording metrics."""
    parts = [e[part] for e in evals if part in e and e[part]["n"]]
    n = sum(p["n"] for p in parts)
    out = {k: float(sum(p[k] * p["n"] for p in parts) / max(n, 1)) for k in ("abs_rel", "delta1", "rmse", "coverage")}
    out["n"] = n
    return out


def _build_and_evaluate(workdir: Path, seeds, frames: int, overrides=()):
    from autolabel.depth.metrics import evaluate_recording
    from pipelines.runner import build

    cfg = _config(workdir, seeds, frames, overrides)
    build(_pipeline(), cfg, base_dir=workdir, only=UPSTREAM)  # cached after the first call
    c0 = time.process_time()
    report = build(_pipeline(), cfg, base_dir=workdir)  # the depth stage alone, in this process
    cpu = time.process_time() - c0
    if not report.ok:
        raise RuntimeError([o.error for o in report.outcomes if o.status == "failed"])
    evals = []
    for s in seeds:
        rid = f"synth-s{s:04d}"
        out = report.output_dir("depth", rid) / "depth"
        evals.append(evaluate_recording(out, report.output_dir("ingest", rid) / "frames", _open(report, rid, workdir),
                                        max_depth=MAX_DEPTH, moving_classes=MOVING))
    return report, evals, cpu


@register("depth", figures=[
    "depth.multiview_absrel", "depth.multiview_delta1", "depth.multiview_gt_poses_absrel",
    "depth.multiview_gt_poses_delta1", "depth.multiview_coverage", "depth.multiview_moving_absrel",
    "depth.multiview_edge_f", "depth.stage_cpu_s_per_frame", "depth.default_boost_edge_f_ratio",
    "depth.default_boost_absrel_ratio", "depth.default_boost_cpu_ratio"], sources=SOURCES)
def bench_multiview(quick: bool) -> list[Figure]:
    seeds = HELD_OUT[:1] if quick else HELD_OUT
    frames = 40 if quick else 80
    with tempfile.TemporaryDirectory() as tmp:
        wd = Path(tmp) / "w"
        _, est, cpu = _build_and_evaluate(wd, seeds, frames)
        _, gt, _ = _build_and_evaluate(wd, seeds, frames, ["depth.poses=source"])
        # quick: a smoke run of the boosted stage on one recording (boosting costs ~5x)
        b_seeds = seeds[:1] if quick else seeds
        _, boosted, cpu_b = _build_and_evaluate(wd, b_seeds, frames, ["depth.boost=true"] +
                                                (["depth.boosting.patches=false"] if quick else []))
    s_est, s_gt = _pooled(est, "static"), _pooled(gt, "static")
    mov = _pooled(est, "moving")
    flagged = sum(e["frames_flagged"] for e in est)
    n_frames = len(seeds) * frames
    edges = float(np.mean([e["edges"]["f"] for e in est]))
    plain = est[:len(boosted)]
    e_plain, e_b = float(np.mean([e["edges"]["f"] for e in plain])), float(np.mean([e["edges"]["f"] for e in boosted]))
    a_plain, a_b = _pooled(plain, "static")["abs_rel"], _pooled(boosted, "static")["abs_rel"]
    cpu_plain = cpu * len(boosted) / len(est)
    boost_note = (f"depth stage at the build's 128x256 with depth.boost=true (reads the 512x256 source frames) vs "
                  f"without, {len(boosted)} held-out seed(s) x {frames} frames, estimated poses: edge F "
                  f"{e_b:.3f} vs {e_plain:.3f}, static AbsRel {a_b:.3f} vs {a_plain:.3f}, coverage "
                  f"{_pooled(boosted, 'static')['coverage']:.2f} vs {_pooled(plain, 'static')['coverage']:.2f}, "
                  f"CPU {cpu_b / (len(boosted) * frames):.2f} vs {cpu_plain / (len(boosted) * frames):.2f} s/frame")
    common = (f"{len(seeds)} held-out seeds ({', '.join(map(str, seeds))}) x {frames} frames, 128x256, static "
              f"pixels within {MAX_DEPTH:.0f} m; {flagged} of {n_frames} frames flagged (ego stopped, ...) and "
              f"left out; coverage {s_est['coverage']:.2f} of the ground-truth pixels (exact poses "
              f"{s_gt['coverage']:.2f})")
    return [
        Figure("depth.multiview_absrel", s_est["abs_rel"], "", baseline=s_gt["abs_rel"],
               baseline_name="same stage, recording's exact poses", target=0.15, target_op="<=",
               note="estimated pose-graph poses; " + common),
        Figure("depth.multiview_delta1", s_est["delta1"], "", baseline=s_gt["delta1"],
               baseline_name="same stage, recording's exact poses", target=0.80, target_op=">=", note=common),
        Figure("depth.multiview_gt_poses_absrel", s_gt["abs_rel"], "", note="exact poses; " + common),
        Figure("depth.multiview_gt_poses_delta1", s_gt["delta1"], "", note="exact poses"),
        Figure("depth.multiview_coverage", s_est["coverage"], "",
               note="fraction of static ground-truth pixels within 40 m with a valid estimate (frames not flagged)"),
        Figure("depth.multiview_moving_absrel", mov["abs_rel"], "",
               note=f"moving-object pixels (classes 6, 7, 8): delta1 {mov['delta1']:.3f}, coverage "
                    f"{mov['coverage']:.2f} — the static-scene assumption fails there"),
        Figure("depth.multiview_edge_f", edges, "", note="depth-edge F-score at 128x256, tolerance 2 px"),
        Figure("depth.default_boost_edge_f_ratio", e_b / max(e_plain, 1e-9), "x", note=boost_note),
        Figure("depth.default_boost_absrel_ratio", a_b / max(a_plain, 1e-9), "x", note=boost_note),
        Figure("depth.default_boost_cpu_ratio", cpu_b / max(cpu_plain, 1e-9), "x", note=boost_note),
        Figure("depth.stage_cpu_s_per_frame", cpu / n_frames, "s", target=0.3, target_op="<=",
               note="whole depth stage (default config: multiview at 128x256, 4 neighbours, reading frames, "
                    "writing npy/png/parquet), CPU seconds per frame with one thread"),
    ]


def _boost_compare(views, gts, sems, estimator, cfg=None):
    """Mean edge F and AbsRel (pixels all three cover) of low, high and boosted maps."""
    import cv2

    from autolabel.depth.base import resize_depth
    from autolabel.depth.boosting import boost
    from autolabel.depth.metrics import depth_metrics, edge_metrics

    rows = []
    for view, gt, sem in zip(views, gts, sems, strict=True):
        res = boost(estimator, view, cfg=cfg)
        if res.merged.flag:
            continue
        size = res.merged.size
        g = resize_depth(gt, size)
        static = ~np.isin(cv2.resize(sem, (size[1], size[0]), interpolation=cv2.INTER_NEAREST), MOVING)
        common = res.low.valid & res.high.valid & res.merged.valid
        tol = 2.0 * size[0] / 256
        row = []
        for p in (res.low, res.high, res.merged):
            row += [edge_metrics(p.values, g, MAX_DEPTH, tol)["f"],
                    depth_metrics(p.values, g, static & common, max_depth=MAX_DEPTH)["abs_rel"]]
        rows.append(row + [res.low_size[0], res.high_size[0]])
    return np.nanmean(np.array(rows), 0), len(rows)


@register("depth", figures=["depth.boost_edge_f_ratio", "depth.boost_absrel_ratio", "depth.sgbm_boost_edge_f_ratio",
                            "depth.sgbm_boost_absrel_ratio"], sources=SOURCES)
def bench_boosting(quick: bool) -> list[Figure]:
    from autolabel.depth.base import Neighbour, View
    from autolabel.depth.multiview import PlaneSweep, relative_pose, select_neighbours
    from autolabel.depth.sgbm import SGBMStereo
    from pipelines.stages.depth import DepthConfig, _read_poses
    from tests.autolabel.test_depth import RenderedWorld

    seeds = HELD_OUT[:1] if quick else HELD_OUT[:2]
    frames = 40 if quick else 80
    per = 3 if quick else 5
    views, gts, sems = [], [], []
    dc = DepthConfig()
    with tempfile.TemporaryDirectory() as tmp:
        wd = Path(tmp) / "w"
        from pipelines.runner import build

        report = build(_pipeline(), _config(wd, seeds, frames), base_dir=wd, only=UPSTREAM)
        for s in seeds:
            rid = f"synth-s{s:04d}"
            rec = _open(report, rid, wd)
            poses, valid, _ = _read_poses(report.output_dir("pose_graph", rid) / "pose_graph", frames)
            pitch, height = rec.camera_pitch_rad or 0.0, rec.camera_height_m
            up = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])
            ks = [k for k in np.linspace(6, frames - 7, 3 * per).astype(int)]
            for k in ks:
                ids = select_neighbours(poses[:, :3, 3], valid, int(k), dc.neighbour_targets_m,
                                        dc.max_neighbour_offset, 0.3)
                if len(ids) < 2:
                    continue
                nbs = tuple(Neighbour(rec.frame(j), rec.camera.K, relative_pose(poses[k], poses[j]), j - k)
                            for j in ids)
                views.append(View(rec.frame(int(k)), rec.camera.K, nbs, up=up, camera_height_m=height))
                gts.append(rec.ground_truth.depth(int(k)))
                sems.append(rec.ground_truth.semantic(int(k)))
                if len(views) >= per * len(seeds):
                    break
    mv, n_mv = _boost_compare(views, gts, sems, PlaneSweep())
    f_lo, a_lo, f_hi, a_hi, f_b, a_b, lo_h, hi_h = mv
    # stereo on rendered pairs of a held-out world, for comparison (not the target backend)
    w = RenderedWorld({"seed": HELD_OUT[-1], "frames": 40}, baseline=0.5)
    ks = range(4, 40, 12 if quick else 6)
    st_views = [View(w.frame(k).rgb, w.K, right=w.right_rgb(k), baseline_m=0.5) for k in ks]
    st, n_st = _boost_compare(st_views, [w.frame(k).depth for k in ks], [w.frame(k).semantic for k in ks],
                              SGBMStereo())
    note = (f"multiview with estimated poses, {n_mv} frames of seeds {seeds} at 512x256; low/high processing "
            f"heights {lo_h:.0f}/{hi_h:.0f} px (chosen by edge density); edge F low {f_lo:.3f}, high {f_hi:.3f}, "
            f"boosted {f_b:.3f}; AbsRel low {a_lo:.3f}, high {a_hi:.3f}, boosted {a_b:.3f}")
    sf_lo, sa_lo, sf_hi, sa_hi, sf_b, sa_b = st[:6]
    return [
        Figure("depth.boost_edge_f_ratio", f_b / max(f_lo, f_hi), "x", target=1.10, target_op=">=", note=note),
        Figure("depth.boost_absrel_ratio", a_b / min(a_lo, a_hi), "x", target=1.02, target_op="<=", note=note),
        Figure("depth.sgbm_boost_edge_f_ratio", sf_b / max(sf_lo, sf_hi), "x",
               note=f"sgbm on {n_st} rendered stereo pairs (0.5 m): edge F low {sf_lo:.3f}, high {sf_hi:.3f}, "
                    f"boosted {sf_b:.3f}"),
        Figure("depth.sgbm_boost_absrel_ratio", sa_b / min(sa_lo, sa_hi), "x",
               note=f"sgbm: AbsRel low {sa_lo:.3f}, high {sa_hi:.3f}, boosted {sa_b:.3f}; stereo precision grows "
                    "with resolution, so the low-resolution band costs accuracy: boosting is for monocular and "
                    "multi-view backends"),
    ]


def _cpu_fps(fn, items) -> float:
    fn(items[0])  # warm-up
    c0 = time.process_time()
    for it in items:
        fn(it)
    return len(items) / max(time.process_time() - c0, 1e-9)


@register("depth", figures=[f"depth.fps.{b}{s}" for b in ("multiview", "sgbm", "source") for s in ("", ".boosted")]
          + ["depth.fps.multiview.128x256"],
          optional=["depth.fps.transformers", "depth.fps.transformers.boosted"],  # with the transformers extra
          sources=SOURCES)
def bench_fps(quick: bool) -> list[Figure]:
    import cv2
    from threadpoolctl import threadpool_limits

    from autolabel.depth import make_estimator
    from autolabel.depth.base import View
    from autolabel.depth.boosting import boost
    from tests.autolabel.test_depth import RenderedWorld

    w = RenderedWorld({"seed": HELD_OUT[0], "frames": 30}, baseline=0.5)
    ks = list(range(8, 22, 7 if quick else 3))
    size = (256, 512)
    figs = []
    cv2.setNumThreads(1)
    with threadpool_limits(1):
        backends = {
            "multiview": (make_estimator("multiview"), [w.multiview(k) for k in ks]),
            "sgbm": (make_estimator("sgbm"), [View(w.frame(k).rgb, w.K, right=w.right_rgb(k), baseline_m=0.5)
                                               for k in ks]),
            "source": (make_estimator("source"), [View(w.frame(k).rgb, w.K, depth=w.frame(k).depth) for k in ks]),
        }
        tf = _random_depth_anything_small()
        if tf is not None:
            backends["transformers"] = (tf, [View(w.frame(k).rgb, w.K) for k in ks])
        for name, (est, views) in backends.items():
            fps = _cpu_fps(lambda v, e=est: e.estimate(v, size), views)
            bfps = _cpu_fps(lambda v, e=est: boost(e, v), views[: 2 if quick else 3])
            extra = " (random weights, Depth-Anything-V2-Small architecture: 24.8 M parameters)" if name == "transformers" else ""
            figs.append(Figure(f"depth.fps.{name}", fps, "frames/s",
                               note=f"512x256 frames processed at 256x512, CPU time, 1 thread{extra}"))
            figs.append(Figure(f"depth.fps.{name}.boosted", bfps, "frames/s", baseline=fps,
                               baseline_name="same backend without boosting",
                               note=f"boost(): low + high resolution by edge density, up to 4 patches{extra}"))
        mv128 = _cpu_fps(lambda v: backends["multiview"][0].estimate(v, (128, 256)), backends["multiview"][1])
        figs.append(Figure("depth.fps.multiview.128x256", mv128, "frames/s",
                           note="the default processing size (the dataset's 128x256 grid), CPU time, 1 thread"))
    return figs


def _random_depth_anything_small():
    """The transformers backend on a randomly initialised Depth-Anything-Small (timing only), or None."""
    try:
        import torch
        import transformers as tf
    except ImportError:
        log.warning("transformers is not installed: depth.fps.transformers skipped")
        return None
    from autolabel.depth import make_estimator
    from autolabel.depth.transformers_backend import weights_sha256

    torch.manual_seed(0)
    torch.set_num_threads(1)
    bb = tf.Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                         patch_size=14, image_size=518, out_features=["stage3", "stage6", "stage9", "stage12"],
                         reshape_hidden_states=False)
    cfg = tf.DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
                                 head_hidden_size=32, reassemble_hidden_size=384, patch_size=14)
    model = tf.DepthAnythingForDepthEstimation(cfg).eval()
    tf.utils.logging.disable_progress_bar()
    with tempfile.TemporaryDirectory(prefix="da_small_") as tmp:  # ~100 MB; the model stays in memory
        model.save_pretrained(tmp)
        return make_estimator("transformers", path=Path(tmp), sha256=weights_sha256(Path(tmp)))
