"""The pose graph on exact synthetic inputs: fusion, scale and every bad-input case."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autolabel.geodesy import enu_to_latlon
from autolabel.geometry import ate, path_length
from autolabel.pose_graph import (
    PG_DEAD_RECKONING,
    PoseGraphConfig,
    PoseGraphInputs,
    solve,
)
from autolabel.scale import body_from_camera
from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream
from tests.autolabel.test_trajectory import circle_path

LAT0, LON0 = 12.9716, 77.5946


def make_inputs(seed=0, n=200, vo_scale=0.3, gps_sigma=2.0):
    rng = np.random.default_rng(seed)
    body, t = circle_path(n=n, v=8.0, yaw_rate=0.12)
    T_bc = body_from_camera(1.5, 0.03)
    cam = body @ T_bc
    # VO: camera poses up to scale with small per-step noise
    vo = cam.copy()
    vo[:, :3, 3] = cam[:, :3, 3] * vo_scale + np.cumsum(rng.normal(0, 0.003, (n, 3)), 0)
    # GPS at 2 Hz with noise
    gi = np.arange(0, n, 5)
    en = body[gi, :2, 3] + rng.normal(0, gps_sigma, (len(gi), 2))
    lat, lon = enu_to_latlon(en, LAT0, LON0)
    gps = GpsStream(t[gi], lat, lon, np.full(len(gi), np.nan), np.full(len(gi), gps_sigma))
    # IMU at 100 Hz: constant yaw rate, gravity
    ti = np.arange(t[0], t[-1] + 1, 10_000_000, dtype=np.int64)
    gyro = np.tile([0.0, 0.0, 0.12], (len(ti), 1)) + rng.normal(0, 0.002, (len(ti), 3))
    accel = np.tile([0.0, 0.96, 9.80665], (len(ti), 1))
    imu = ImuStream(ti, gyro, accel)
    ts = t[::1]
    speed = SpeedStream(ts, 8.0 + rng.normal(0, 0.05, len(ts)))
    inp = PoseGraphInputs(t_ns=t, vo_poses=vo, vo_causal=vo, vo_valid=np.ones(n, bool),
                          road_height=np.full(n, 1.5 * vo_scale), road_height_causal=np.full(n, 1.5 * vo_scale),
                          camera_height_m=1.5, camera_pitch_rad=0.03, gps=gps, imu=imu, speed=speed)
    return inp, cam


def pct(res, cam):
    return 100 * ate(res.camera, cam, "se3") / path_length(cam)


def test_full_fusion_is_metric_and_accurate():
    inp, cam = make_inputs()
    res = solve(inp)
    assert pct(res, cam) < 1.0
    assert np.allclose(res.speed_mps[2:-2], 8.0, atol=0.3)
    assert np.allclose(res.yaw_rate[2:-2], 0.12, atol=0.02)
    assert res.valid.all() and res.counts["gps_factors"] == 40
    causal = 100 * ate(res.camera_causal, cam, "se3") / path_length(cam)
    assert causal < 3.0


def test_camera_height_alone_fixes_the_scale():
    inp, cam = make_inputs()
    res = solve(inp, PoseGraphConfig(use_gps=False, use_imu=False, use_speed=False))
    assert res.counts["scale_source"] == "camera_height"
    assert np.allclose(res.scale, 1 / 0.3, rtol=1e-6)
    assert pct(res, cam) < 1.0


def test_gps_jumps_are_rejected():
    inp, cam = make_inputs()
    g = inp.gps
    lat, lon = g.lat.copy(), g.lon.copy()
    for j in (7, 8, 21):  # hundreds of metres off
        lat[j] += 0.004
        lon[j] -= 0.003
    bad = dataclasses.replace(inp, gps=GpsStream(g.t_ns, lat, lon, g.alt, g.accuracy))
    res = solve(bad, PoseGraphConfig(use_speed=False))
    assert res.counts["gps_rejected_jumps"] == 3
    assert pct(res, cam) < 1.5


def test_gps_dropout_and_no_gps_at_all():
    inp, cam = make_inputs()
    g = inp.gps
    keep = (g.t_ns < 5e9) | (g.t_ns > 14e9)  # a 9 s dropout
    lat = np.where(keep, g.lat, np.nan)
    res = solve(dataclasses.replace(inp, gps=GpsStream(g.t_ns, lat, g.lon, g.alt, g.accuracy)))
    assert res.counts["gps_missing"] == int((~keep).sum()) and pct(res, cam) < 1.0
    res2 = solve(dataclasses.replace(inp, gps=None))
    assert pct(res2, cam) < 1.0 and res2.origin_latlon is None


def test_imu_nan_and_out_of_order_samples():
    inp, cam = make_inputs()
    imu = inp.imu
    gyro = imu.gyro.copy()
    gyro[100:150] = np.nan
    t = imu.t_ns.copy()
    t[300], t[301] = t[301], t[300]
    res = solve(dataclasses.replace(inp, imu=ImuStream(t, gyro, imu.accel)))
    assert res.counts["imu_nan_samples"] == 50 and res.counts["imu_out_of_order"] >= 1
    assert np.isfinite(res.camera).all() and pct(res, cam) < 1.0


def test_no_usable_vo_is_flagged_not_silent():
    inp, cam = make_inputs()
    dead = dataclasses.replace(inp, vo_valid=np.zeros(len(inp.t_ns), bool), gps=None, speed=None)
    res = solve(dead)
    assert (res.flags == PG_DEAD_RECKONING).sum() >= len(inp.t_ns) - 1
    assert res.counts["bridged_frames"] >= len(inp.t_ns) - 1
    assert np.isfinite(res.camera).all()
    # with GPS and speed the same recording is still recovered
    res2 = solve(dataclasses.replace(inp, vo_valid=np.zeros(len(inp.t_ns), bool)))
    assert pct(res2, cam) < 1.5 and res2.valid.all()


def test_every_factor_type_can_be_switched_off():
    inp, _ = make_inputs(n=60)
    off = PoseGraphConfig(use_vo=False, use_gps=False, use_imu=False, use_speed=False,
                          use_camera_height=False, use_upright_prior=False)
    res = solve(inp, off)
    assert np.isfinite(res.camera).all() and (res.flags == PG_DEAD_RECKONING).sum() == 59


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_recordings(n):
    inp, _ = make_inputs(n=max(n, 2))
    sub = PoseGraphInputs(t_ns=inp.t_ns[:n], vo_poses=inp.vo_poses[:n], vo_causal=inp.vo_causal[:n],
                          vo_valid=inp.vo_valid[:n], camera_height_m=1.5, camera_pitch_rad=0.03)
    res = solve(sub)
    assert res.camera.shape == (n, 4, 4)


def _over_rotate(vo: np.ndarray, frames: range, deg_per_step: float) -> np.ndarray:
    """VO poses whose steps in ``frames`` turn an extra ``deg_per_step`` about the camera's vertical axis."""
    from autolabel.geometry import inv

    rel = [inv(vo[k - 1]) @ vo[k] for k in range(1, len(vo))]
    a = np.radians(deg_per_step)
    extra = np.eye(4)
    extra[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    out = vo.copy()
    for k in range(1, len(vo)):
        step = rel[k - 1] @ extra if k in frames else rel[k - 1]
        out[k] = out[k - 1] @ step
    return out


def test_vo_rotation_outliers_give_way_to_the_gyro():
    # a moving object turns the VO: 25 steps over-rotate by 2 deg each (50 deg in all)
    inp, cam = make_inputs()
    bad_vo = _over_rotate(inp.vo_poses, range(80, 105), 2.0)
    bad = dataclasses.replace(inp, vo_poses=bad_vo, vo_causal=bad_vo)
    res = solve(bad)
    assert 25 <= res.counts["vo_gyro_outliers"] <= 30
    assert pct(res, cam) < 1.0
    trusting = solve(bad, PoseGraphConfig(vo_gyro_gate_deg=0.0))
    assert "vo_gyro_outliers" not in trusting.counts
    assert pct(trusting, cam) > 2 * pct(res, cam)
    # consistent VO is not gated
    assert solve(inp).counts.get("vo_gyro_outliers", 0) == 0


def test_vo_gap_is_bridged_at_the_vo_velocity():
    # mono: 12 frames without VO in the middle; the bridge keeps the neighbouring VO motion
    inp, cam = make_inputs()
    valid = np.ones(len(inp.t_ns), bool)
    valid[100:112] = False
    res = solve(dataclasses.replace(inp, vo_valid=valid), PoseGraphConfig(use_gps=False, use_imu=False, use_speed=False))
    assert res.counts["bridged_frames"] == 13
    for body in (res.body, res.body_causal):
        gap = np.linalg.norm(body[112, :3, 3] - body[99, :3, 3])
        true = np.linalg.norm(cam[112, :3, 3] - cam[99, :3, 3])
        assert abs(gap - true) < 0.1 * true
    assert pct(res, cam) < 1.5


def _tracks_seeing(points_world: np.ndarray, ids: np.ndarray, poses: np.ndarray, K: np.ndarray) -> dict:
    """A track table (``track_id``, ``frame``, ``u``, ``v``, sorted by frame) in which track
    ``ids[i]`` sees world point ``points_world[i]`` (map units) in every frame of ``poses``
    (camera-to-world), projected through ``K`` without distortion."""
    from autolabel.geometry import inv

    cols = {"track_id": [], "frame": [], "u": [], "v": []}
    for k, pose in enumerate(poses):
        Xc = points_world @ inv(pose)[:3, :3].T + inv(pose)[:3, 3]
        uv = Xc[:, :2] / Xc[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
        cols["track_id"].append(ids)
        cols["frame"].append(np.full(len(ids), k))
        cols["u"].append(uv[:, 0])
        cols["v"].append(uv[:, 1])
    return {c: np.concatenate(v) for c, v in cols.items()}


def test_final_road_heights_skip_landmarks_off_their_tracks():
    # a VO map (scale 0.4 map units per metre) whose road landmarks are right for 30 tracks;
    # 45 other tracks see the road too, but their landmarks lie on a false plane 0.9 m
    # lower (slid tracks / stale triangulations), so they project far from their pixels
    from pipelines.stages.pose_graph import final_road_heights

    rng = np.random.default_rng(3)
    s, h, pitch = 0.4, 1.5, 0.03
    K = np.array([[256.0, 0, 255.5], [0, 256.0, 127.5], [0, 0, 1]])
    T_bc = body_from_camera(h, pitch)
    poses = np.stack([T_bc.copy() for _ in range(3)])
    for k in range(3):
        poses[k, 0, 3] = 2.0 * k  # driving forward (body x), metres
    poses[:, :3, 3] *= s

    def road(m, z=0.0):
        return np.c_[rng.uniform(4, 20, m), rng.uniform(-3, 3, m), np.full(m, z)]

    good, bad = road(30), road(45, z=-0.9)
    lm_xyz = np.r_[good, bad] * s
    lm_xyz[:30] += rng.normal(0, 0.003, (30, 3))
    lm_ids = np.arange(75, dtype=np.int64)
    seen_road = np.r_[good, road(45)]  # what the 75 tracks really look at (metres, body of frame 0)
    tracks = _tracks_seeing(seen_road * s, lm_ids, poses, K)
    gated = final_road_heights(poses, lm_ids, lm_xyz, tracks, pitch, seed=0, K=K)
    assert np.all(np.abs(gated / s - h) < 0.05 * h)
    # without pixels or intrinsics every landmark counts and the false plane wins
    ungated = final_road_heights(poses, lm_ids, lm_xyz, {"track_id": tracks["track_id"], "frame": tracks["frame"]},
                                 pitch, seed=0)
    assert np.all(ungated / s > h + 0.6)
    # too few landmarks on their tracks: no height
    few = final_road_heights(poses, lm_ids[30:], lm_xyz[30:], tracks, pitch, seed=0, K=K)
    assert np.isnan(few).all()


def test_final_road_heights_take_the_lane_not_the_raised_strip_beside_it():
    # KITTI 06's case: few landmarks on the lane's plain asphalt, many on textured footpaths
    # 15 cm higher beside it (3.5-5.5 m left and right). Over the whole view the footpaths are
    # the dominant plane and the camera reads 9 % too low; the second pass within the lane
    # corridor (1.5 camera heights either side) finds the road under the car.
    from pipelines.stages.pose_graph import final_road_heights

    rng = np.random.default_rng(5)
    s, h, pitch, n = 0.3, 1.65, 0.02, 12
    K = np.array([[700.0, 0, 610.0], [0, 700.0, 185.0], [0, 0, 1]])
    poses = np.stack([body_from_camera(h, pitch) for _ in range(n)])
    for k in range(n):
        poses[k, 0, 3] = 1.2 * k
    poses[:, :3, 3] *= s
    lane = np.c_[rng.uniform(4, 20, 20), rng.uniform(-2.2, 2.2, 20), np.zeros(20)]
    strip = np.c_[rng.uniform(6, 25, 120), rng.choice([-1, 1], 120) * rng.uniform(3.5, 5.5, 120), np.full(120, 0.15)]
    world = np.r_[lane, strip] + rng.normal(0, 0.005, (140, 3))
    lm_ids = np.arange(len(world), dtype=np.int64)
    tracks = _tracks_seeing(world * s, lm_ids, poses, K)
    report = {}
    lane_h = final_road_heights(poses, lm_ids, world * s, tracks, pitch, seed=0, K=K, report=report)
    whole = final_road_heights(poses, lm_ids, world * s, tracks, pitch, seed=0, K=K, lane_half_width=None)
    assert np.all(np.abs(lane_h / s - h) < 0.01 * h), lane_h / s
    assert np.all(np.abs(whole / s - (h - 0.15)) < 0.02 * h), whole / s  # the strip: why the corridor
    assert report["plane"] == "lane corridor" and report["corridor_over_whole"] > 1.05, report
    # the same road with the footpaths level with it (no kerb): the corridor has nothing to
    # correct, and the whole view's planes, from 7x the landmarks, are kept as they are
    level = world.copy()
    level[len(lane):, 2] = rng.normal(0, 0.005, len(world) - len(lane))
    report, level_tracks = {}, _tracks_seeing(level * s, lm_ids, poses, K)
    got = final_road_heights(poses, lm_ids, level * s, level_tracks, pitch, seed=0, K=K, report=report)
    ref = final_road_heights(poses, lm_ids, level * s, level_tracks, pitch, seed=0, K=K, lane_half_width=None)
    assert report["plane"] == "whole view" and "no raised strip" in report["why"], report
    assert np.array_equal(got, ref) and np.all(np.abs(got / s - h) < 0.01 * h), got / s
    # no landmark in the lane at all: the whole view's planes, not no scale
    on_strip = tracks["track_id"] >= len(lane)
    only_strip = final_road_heights(poses, lm_ids, world * s, {c: v[on_strip] for c, v in tracks.items()}, pitch,
                                    seed=0, K=K)
    assert np.isfinite(only_strip).all() and np.all(np.abs(only_strip / s - (h - 0.15)) < 0.02 * h)


def test_causal_graph_survives_frames_it_cannot_determine_yet():
    """No VO for the first frames and no IMU: the causal updates of those frames are
    underdetermined until GPS fixes the heading; the graph must go on (it used to stop with
    'key x4 does not exist' once the heading became observable) and stay accurate."""
    inp, cam = make_inputs(n=120)
    valid = np.ones(120, bool)
    valid[:3] = False
    res = solve(dataclasses.replace(inp, vo_valid=valid, imu=None))
    assert np.isfinite(res.camera_causal).all() and pct(res, cam) < 1.0
    # the frame that could not be determined entered the graph softly anchored, and every later
    # update was fused (a failed update used to leave the ISAM2 half-updated: each later frame
    # then failed with 'key already exists' and the causal path was the prediction alone)
    assert res.counts["causal_soft_anchored"] >= 1 and "causal_failed_updates" not in res.counts
    assert 100 * ate(res.camera_causal, cam, "se3") / path_length(cam) < 3.0
    assert len(res.causal_window) == 120 and all(len(w) == k - s + 1 for k, (s, w) in
                                                 enumerate(zip(res.causal_window_start, res.causal_window,
                                                               strict=True)))
