"""Odometry benchmarks (issue: tracking + VO; the pose-graph figures join them later)."""

from __future__ import annotations

import logging
import time

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)

# The VO headline figures are one default run (what the stage produces). Beside it, RUNS - 1
# runs with DROP of the track ids removed (seeded) show the spread: on KITTI06 a run's ATE
# moves between 0.03 and 0.08 m when 2 % of its tracks are missing.
RUNS = 5  # synthetic: per seed
KITTI_RUNS = 10  # 51 frames: cheap, and 5 runs still gave medians 0.040-0.056 m
DROP = 0.02
SPEED_REPS = 3  # timed passes of tracking and VO for the throughput ratio


def _track_all(rec, indices=None):
    from autolabel.tracking import KLTTracker

    tr = KLTTracker()
    return [tr.step(img) for _, img in rec.frames(indices)]


SOURCES = ["autolabel/tracking.py", "autolabel/vo.py", "autolabel/vo_config.py", "autolabel/two_view.py",
           "autolabel/geometry.py", "autolabel/pose_graph.py",
           "autolabel/kiss.py", "autolabel/scale.py", "autolabel/trajectory.py", "pipelines/sources/kitti.py",
           "pipelines/sources/images.py",
           "pipelines/sources/synthetic", "pipelines/stages/tracks.py", "pipelines/stages/vo.py",
           "pipelines/stages/pose_graph.py", "pipelines/odometry.py"]


@register("odometry", figures=["odometry.kitti06_ate_sim3_m", "odometry.textbook_kitti06_ate_sim3_m",
                               "odometry.speed_ratio_vs_tracking"], sources=SOURCES, needs=["kitti06"])
def bench_kitti(quick: bool) -> list[Figure]:
    import cv2

    from autolabel.geometry import evaluate, to44
    from autolabel.tracking import KLTTracker, TrackerConfig, drop_tracks
    from autolabel.two_view import textbook_vo
    from autolabel.vo import run_vo
    from autolabel.vo_config import VOConfig, vo_settings
    from pipelines.sources.kitti import KittiRecording
    from pipelines.stages.tracks import per_frame, track_recording
    from pipelines.stages.vo import vo_from_tracks
    from tests.conftest import SHARED_DATA

    root = SHARED_DATA / "kitti06"
    if not root.exists():
        log.warning("%s absent: KITTI figures skipped", root)
        return []
    rec = KittiRecording(root)
    n = len(rec)
    gt = to44(rec.poses())
    # the headline: one run of the stages' code with their default configs, as `d3nav odometry`
    # and a build run it (tracks stage -> vo stage), RANSAC seeded as a fresh process is
    cv2.setRNGSeed(0)
    table = track_recording(rec, np.arange(n), TrackerConfig())
    default = evaluate(vo_from_tracks(table, n, rec.camera, VOConfig(), pitch_rad=rec.camera_pitch_rad).poses,
                       gt, fps=10)
    seq = list(per_frame(table, n))
    tb = evaluate(textbook_vo(seq, rec.camera.K), gt, fps=10)
    # spread: the same tracks with DROP of the track ids removed (seeded), KITTI_RUNS - 1 times
    cfg, pitch = vo_settings(VOConfig(), rec.camera_pitch_rad)
    runs, tb_runs = [default.ate_sim3_m], [tb.ate_sim3_m]
    for r in range(1, 3 if quick else KITTI_RUNS):
        s = drop_tracks(seq, DROP, r)
        runs.append(evaluate(run_vo(s, rec.camera.K, cfg=cfg, pitch_rad=pitch).poses, gt).ate_sim3_m)
        tb_runs.append(evaluate(textbook_vo(s, rec.camera.K), gt).ate_sim3_m)

    # throughput: tracking alone and VO on its tracks, timed in turn after one untimed pass
    # of each (imports, first-call set-up); the medians make the ratio
    frames = [img for _, img in rec.frames()]
    t_track, t_vo = [], []
    for rep in range((1 if quick else SPEED_REPS) + 1):
        cv2.setRNGSeed(0)
        t0 = time.perf_counter()
        tr = KLTTracker()
        timed_seq = [tr.step(f) for f in frames]
        t1 = time.perf_counter()
        run_vo(timed_seq, rec.camera.K, cfg=cfg, pitch_rad=pitch)
        t2 = time.perf_counter()
        if rep:
            t_track.append(t1 - t0)
            t_vo.append(t2 - t1)
    timed = len(t_vo)
    t_track, t_vo = float(np.median(t_track)), float(np.median(t_vo))
    fps_track = n / t_track
    fps_both = n / (t_track + t_vo)
    spread = (f"the same tracks with {DROP:.0%} of the track ids dropped (seeded), {len(runs)} runs including the "
              f"default: median {np.median(runs):.3f} m, range {min(runs):.3f}-{max(runs):.3f} m "
              f"({np.round(runs, 3).tolist()}), textbook median {np.median(tb_runs):.3f} m "
              f"({np.round(tb_runs, 3).tolist()})")
    return [
        Figure("odometry.kitti06_ate_sim3_m", default.ate_sim3_m, "m",
               baselines={"textbook frame-to-frame, same tracks": tb.ate_sim3_m}, better="lower",
               target=0.05, target_op="<=",
               note=f"one run of the tracks + vo stages with their default configs (as `d3nav odometry`), "
                    f"Sim(3)-aligned, {n} frames, {default.path_length_m:.1f} m path, RPE "
                    f"{default.rpe_trans_pct:.2f} %/frame; {spread}"),
        Figure("odometry.textbook_kitti06_ate_sim3_m", tb.ate_sim3_m, "m",
               note="Shi-Tomasi 2000 + KLT + 5-point RANSAC, unit steps, no BA (README reference: 0.067 m), on the "
                    "default run's tracks"),
        Figure("odometry.speed_ratio_vs_tracking", fps_both / fps_track, "x", baseline=None,
               target=0.5, target_op=">=",
               note=f"frames/s at 1226x370: tracking alone {fps_track:.1f}, tracks+vo {fps_both:.1f} "
                    f"(median of {timed} timed passes after a warm-up pass)"),
    ]


def _synthetic_runs(quick: bool):
    """Tracks + VO + pose-graph inputs for the benchmark's synthetic recordings (cached renders)."""
    from pathlib import Path

    import cv2

    from autolabel.geometry import evaluate, to44
    from autolabel.tracking import KLTTracker, drop_tracks
    from autolabel.two_view import textbook_vo
    from autolabel.vo import run_vo
    from pipelines.sources.synthetic import open_synthetic
    from pipelines.stages.pose_graph import final_road_heights
    from tests.conftest import REPO

    seeds, frames = ((1,), 80) if quick else ((1, 2, 3), 300)
    cache = REPO / "work" / "bench" / "sources"
    runs = []
    for seed in seeds:
        rec = open_synthetic({"seed": seed, "frames": frames}, Path(cache))
        cv2.setRNGSeed(seed)
        tr = KLTTracker()
        seq = [tr.step(img) for _, img in rec.frames()]
        res = run_vo(seq, rec.camera.K, pitch_rad=rec.camera_pitch_rad)
        # all tracks, then RUNS - 1 copies of them with DROP missing (figure: the median)
        gt = to44(rec.ground_truth.poses())
        pert = [evaluate(res.poses, gt).ate_sim3_pct]
        pert_tb = [evaluate(textbook_vo(seq, rec.camera.K), gt).ate_sim3_pct]
        for r in range(1, 3 if quick else RUNS):
            s = drop_tracks(seq, DROP, r)
            pert.append(evaluate(run_vo(s, rec.camera.K, pitch_rad=rec.camera_pitch_rad).poses, gt).ate_sim3_pct)
            pert_tb.append(evaluate(textbook_vo(s, rec.camera.K), gt).ate_sim3_pct)
        tid = np.concatenate([i for i, _ in seq])
        fr = np.concatenate([np.full(len(i), k) for k, (i, _) in enumerate(seq)])
        uv = np.concatenate([p for _, p in seq])
        heights = final_road_heights(res.poses, res.landmark_ids, res.landmarks,
                                     {"track_id": tid, "frame": fr, "u": uv[:, 0], "v": uv[:, 1]},
                                     rec.camera_pitch_rad, seed, K=rec.camera.K)
        runs.append({"rec": rec, "seq": seq, "vo": res, "heights": heights, "gt": gt,
                     "vo_runs_pct": pert, "textbook_runs_pct": pert_tb})
    return runs


@register("odometry", figures=["odometry.synthetic_vo_ate_sim3_pct", "odometry.synthetic_gps_ate_pct",
                               "odometry.synthetic_mono_ate_pct", "odometry.speed_rms_mps",
                               "odometry.causal_past_ade_m", "odometry.kiss_icp_ate_ratio"], sources=SOURCES)
def bench_synthetic(quick: bool) -> list[Figure]:
    import dataclasses

    from autolabel.geometry import ate, path_length
    from autolabel.kiss import KissConfig, relative_poses
    from autolabel.pose_graph import PoseGraphConfig, PoseGraphInputs, solve
    from autolabel.scale import body_from_camera
    from autolabel.trajectory import trajectories

    runs = _synthetic_runs(quick)
    vo_pct, tb_pct, gps_pct, gpsimu_pct, mono_pct, speed_rms, gap = [], [], [], [], [], [], []
    kiss_with, kiss_without = [], []
    past_err: dict[str, list[float]] = {"window": [], "per_frame": []}
    for r in runs:
        rec, res, gt = r["rec"], r["vo"], r["gt"]
        L = path_length(gt)
        vo_pct.append(float(r["vo_runs_pct"][0]))  # the default run (all tracks)
        tb_pct.append(float(r["textbook_runs_pct"][0]))
        inp = PoseGraphInputs(t_ns=rec.timestamps_ns, vo_poses=res.poses, vo_causal=res.causal,
                              vo_valid=res.valid, road_height=r["heights"], road_height_causal=res.road_height_causal,
                              camera_height_m=rec.camera_height_m, camera_pitch_rad=rec.camera_pitch_rad,
                              gps=rec.gps(), imu=rec.imu(), speed=rec.speed())
        full = solve(inp, PoseGraphConfig())
        gps_pct.append(100 * ate(full.camera, gt, "se3") / L)
        gap.append(float(np.median(np.linalg.norm(full.camera[:, :3, 3] - full.camera_causal[:, :3, 3], axis=1))))
        # the past paths (DESIGN.md traj_past) of the causal estimate against the exact motion
        T_cb = np.linalg.inv(body_from_camera(rec.camera_height_m, rec.camera_pitch_rad))
        gt_body = gt @ T_cb
        ok = np.ones(len(gt), bool)
        _, _, p_gt, v_gt_p = trajectories(gt_body, gt_body, rec.timestamps_ns, ok)
        for key, win in (("window", (full.causal_window_start, full.causal_window)), ("per_frame", None)):
            _, _, p_est, v_est = trajectories(full.body, full.body_causal, rec.timestamps_ns, full.valid,
                                              causal_windows=win)
            m = v_est & v_gt_p
            e = np.linalg.norm((p_est[m] - p_gt[m]).reshape(-1, 8, 2), axis=-1).mean(1)
            past_err[key].append(float(e.mean()))
        v_gt = np.linalg.norm(np.gradient(gt[:, :3, 3], axis=0), axis=1) * 10.0
        speed_rms.append(float(np.sqrt(np.mean((full.speed_mps - v_gt) ** 2))))
        gpsimu_pct.append(100 * ate(solve(inp, PoseGraphConfig(use_speed=False)).camera, gt, "se3") / L)
        mono = solve(inp, PoseGraphConfig(use_gps=False, use_imu=False, use_speed=False))
        mono_pct.append(100 * ate(mono.camera, gt, "se3") / L)
        # KISS-ICP factors on ground-truth depth (quick mode too: 80 frames at stride 3 are cheap)
        kcfg = KissConfig(stride=3)
        depths = [rec.ground_truth.depth(i) for i in range(len(rec))]
        T_bc = body_from_camera(rec.camera_height_m, rec.camera_pitch_rad)
        T_cb = np.linalg.inv(T_bc)
        sig = np.r_[np.full(3, np.radians(kcfg.rot_sigma_deg)), np.full(3, kcfg.trans_sigma_m)]
        extra = [(a, b, T_bc @ T @ T_cb, sig) for a, b, T in relative_poses(depths, rec.camera.K, kcfg)]
        mono_cfg = PoseGraphConfig(use_gps=False, use_imu=False, use_speed=False)
        with_k = solve(dataclasses.replace(inp, extra=extra), mono_cfg)
        kiss_with.append(100 * ate(with_k.camera, gt, "se3") / L)
        kiss_without.append(mono_pct[-1])
    n = len(runs)
    frames = len(runs[0]["rec"])
    figs = [
        Figure("odometry.synthetic_vo_ate_sim3_pct", float(np.mean(vo_pct)), "% of path",
               baselines={"textbook frame-to-frame, same tracks": float(np.mean(tb_pct))}, better="lower",
               target=1.0, target_op="<=",
               note=f"mean over {n} synthetic seeds x {frames} frames of each seed's default run (all tracks); per "
                    f"seed {np.round(vo_pct, 2).tolist()} vs textbook {np.round(tb_pct, 2).tolist()}; spread, with "
                    f"{DROP:.0%} of the track ids dropped (seeded; the first run is the default): mean of the "
                    f"per-seed medians {np.mean([np.median(r['vo_runs_pct']) for r in runs]):.2f} (textbook "
                    f"{np.mean([np.median(r['textbook_runs_pct']) for r in runs]):.2f}); every run "
                    f"{[np.round(r['vo_runs_pct'], 2).tolist() for r in runs]}"),
        Figure("odometry.synthetic_gps_ate_pct", float(np.mean(gps_pct)), "% of path", target=1.0, target_op="<=",
               baseline=float(np.mean(gpsimu_pct)), baseline_name="GPS + IMU without wheel speed",
               note=f"SE(3)-aligned metric ATE, VO + GPS + IMU + wheel speed; per seed {np.round(gps_pct, 2).tolist()}; GPS+IMU only {np.round(gpsimu_pct, 2).tolist()}"),
        Figure("odometry.synthetic_mono_ate_pct", float(np.mean(mono_pct)), "% of path", target=3.0, target_op="<=",
               note=f"SE(3)-aligned, VO + camera-height scale only (no GPS, IMU, speed); per seed {np.round(mono_pct, 2).tolist()}"),
        Figure("odometry.speed_rms_mps", float(np.mean(speed_rms)), "m/s",
               note=f"fused speed vs ground truth; median causal-vs-smoothed position gap {np.mean(gap):.2f} m"),
        Figure("odometry.causal_past_ade_m", float(np.mean(past_err["window"])), "m",
               baseline=float(np.mean(past_err["per_frame"])),
               baseline_name="past path from each frame's own filtered pose (the previous rule)",
               note=f"traj_past (8 waypoints over 4 s) of the full graph's causal estimate vs the exact motion, mean "
                    f"waypoint error; per seed {np.round(past_err['window'], 3).tolist()} m vs "
                    f"{np.round(past_err['per_frame'], 3).tolist()} m"),
    ]
    figs.append(Figure("odometry.kiss_icp_ate_ratio", float(np.mean(kiss_with) / np.mean(kiss_without)), "x",
                       note=f"mono graph with / without KISS-ICP factors on ground-truth depth: "
                            f"{np.round(kiss_with, 2).tolist()} % vs {np.round(kiss_without, 2).tolist()} %"))
    return figs
