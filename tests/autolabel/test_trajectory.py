"""Trajectory extraction and the pose-graph building blocks on exact inputs."""

from __future__ import annotations

import numpy as np
import pytest

from autolabel.geodesy import latlon_to_enu
from autolabel.geometry import rot_z
from autolabel.pose_graph import gps_jumps, integrate_gyro, kinematics
from autolabel.scale import body_from_camera, road_height
from autolabel.trajectory import mirror_past, trajectories


def circle_path(n=120, fps=10.0, v=10.0, yaw_rate=0.1):
    t = np.arange(n) / fps
    yaw = yaw_rate * t
    body = np.tile(np.eye(4), (n, 1, 1))
    if yaw_rate:
        r = v / yaw_rate
        body[:, 0, 3] = r * np.sin(yaw)
        body[:, 1, 3] = r * (1 - np.cos(yaw))
    else:
        body[:, 0, 3] = v * t
    for k in range(n):
        body[k, :3, :3] = rot_z(yaw[k])
    return body, (t * 1e9).astype(np.int64)


def test_straight_path_waypoints_are_exact():
    body, t = circle_path(yaw_rate=0.0)
    fut, fv, past, pv = trajectories(body, body, t, np.ones(len(t), bool))
    k = 60
    assert fv[k] and pv[k]
    assert np.allclose(fut[k].reshape(8, 2), np.stack([np.arange(1, 9) * 5.0, np.zeros(8)], 1), atol=1e-4)
    assert np.allclose(past[k].reshape(8, 2)[:, 0], -40 + 5.0 * np.arange(8), atol=1e-4)
    # validity at the ends of the recording
    assert not fv[-1] and not pv[0] and fv[len(t) - 41] and not fv[len(t) - 40]
    assert np.allclose(mirror_past(past[k]).reshape(8, 2), fut[k].reshape(8, 2), atol=1e-4)


def test_turning_path_is_in_the_ego_frame():
    body, t = circle_path(yaw_rate=0.2)
    fut, fv, _, _ = trajectories(body, body, t, np.ones(len(t), bool))
    r = 10.0 / 0.2
    a = 0.2 * 4.0
    last = fut[30].reshape(8, 2)[-1]
    assert last == pytest.approx([r * np.sin(a), r * (1 - np.cos(a))], abs=1e-3)  # left turn: y > 0


def test_invalid_frames_invalidate_paths_through_them():
    body, t = circle_path()
    valid = np.ones(len(t), bool)
    valid[50] = False
    fut, fv, past, pv = trajectories(body, body, t, valid)
    assert not fv[20] and fv[9] and not pv[60] and pv[91]


def test_kinematics_and_gyro_integration():
    body, t = circle_path(v=8.0, yaw_rate=0.15)
    speed, yr = kinematics(body, t)
    assert np.allclose(speed[1:-1], 8.0, rtol=1e-3) and np.allclose(yr[1:-1], 0.15, rtol=1e-6)
    from pipelines.contracts.streams import ImuStream

    ti = np.arange(0, 2_000_000_000, 10_000_000, dtype=np.int64)
    imu = ImuStream(ti, np.tile([0.0, 0.0, 0.15], (len(ti), 1)), np.tile([0, 0, 9.81], (len(ti), 1)))
    R, n = integrate_gyro(imu, 100_000_000, 1_100_000_000)
    assert n == 100 and np.allclose(R, rot_z(0.15), atol=1e-9)


def test_road_height_from_points():
    rng = np.random.default_rng(0)
    T_bc = body_from_camera(1.6, 0.05)
    # road points in the body frame (z = 0), plus clutter above the road
    road = np.c_[rng.uniform(3, 30, 300), rng.uniform(-5, 5, 300), np.zeros(300)]
    clutter = np.c_[rng.uniform(3, 30, 100), rng.uniform(-8, 8, 100), rng.uniform(0.5, 4, 100)]
    pts_b = np.r_[road, clutter]
    T_cb = np.linalg.inv(T_bc)
    pts_c = pts_b @ T_cb[:3, :3].T + T_cb[:3, 3]
    h, n = road_height(pts_c * 0.37, 0.05, rng)  # arbitrary map scale
    assert h == pytest.approx(1.6 * 0.37, rel=1e-3) and n >= 100


def test_gps_jump_detection_and_enu():
    t = (np.arange(40) * 1e9).astype(np.int64)
    en = np.c_[np.arange(40) * 10.0, np.zeros(40)]
    en[17] += [300.0, -250.0]
    en[30:32] += [0.0, 500.0]
    jumps = gps_jumps(t, en, np.ones(40, bool), gate_m=25.0)
    assert set(np.flatnonzero(jumps)) == {17, 30, 31}
    e = latlon_to_enu(np.array([12.9716 + 0.001]), np.array([77.5946 + 0.001]), 12.9716, 77.5946)
    assert e[0, 1] == pytest.approx(111.3, rel=1e-2) and e[0, 0] == pytest.approx(108.5, rel=1e-2)
