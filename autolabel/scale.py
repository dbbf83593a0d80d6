"""Metric scale for monocular odometry from the camera height over the road.

Frames: OpenCV camera (x right, y down, z forward) and the vehicle body / ego frame
(x forward, y left, z up, origin on the road below the camera). A camera mounted at
height ``h`` (m) and pitched down by ``pitch`` (rad) has ``T_body_cam`` =
:func:`body_from_camera`.

:func:`road_height` fits the road plane to 3-D points seen below the horizon (RANSAC
on 3-point samples, normal within ``max_tilt_deg`` of the expected up direction) and
returns the camera's height above it in the points' units; the metric scale of a
monocular map is then ``h_true / h_est``.
"""

from __future__ import annotations

import numpy as np

# The road under the car: a road plane fitted again to the points within this many camera
# heights left or right of the camera (2.5 m at 1.65 m; a lane is 3-3.7 m wide), at least
# this many on the plane. Why: beside the lane the best-textured surface is often a
# kerb-raised footpath or parking strip; on KITTI 06 the frames' planes over the whole view
# sat 7 % too close to the camera (a kerb's 12 cm of 1.65 m), within the corridor 0.1 %.
LANE_HALF_WIDTH = 1.5
LANE_MIN_INLIERS = 8


def body_from_camera(height_m: float, pitch_rad: float) -> np.ndarray:
    """4x4 ``T_body_cam``: camera coordinates → body coordinates (metres)."""
    c, s = np.cos(pitch_rad), np.sin(pitch_rad)
    R = np.array([
        [0.0, -s, c],
        [-1.0, 0.0, 0.0],
        [0.0, -c, -s],
    ])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.0, 0.0, height_m]
    return T


def up_in_camera(pitch_rad: float) -> np.ndarray:
    """Unit 'up' (body +z) expressed in camera coordinates."""
    return np.array([0.0, -np.cos(pitch_rad), -np.sin(pitch_rad)])


def road_height(points_cam: np.ndarray, pitch_rad: float, rng: np.random.Generator,
                iterations: int = 100, max_tilt_deg: float = 10.0, rel_threshold: float = 0.03,
                min_inliers: int = 15, max_side_deg: float = 35.0) -> tuple[float, int]:
    """Camera height above the dominant road plane of ``points_cam`` (M, 3), camera coordinates.

    Only points below the camera (up·X < 0) and within ``max_side_deg`` of straight
    ahead (the lane in front, not the footpaths beside it) are considered. Returns ``(height, inliers)``
    in the points' units, or ``(nan, 0)`` when no plane with ``min_inliers`` is found.
    """
    h, k, _ = road_plane(points_cam, pitch_rad, rng, iterations, max_tilt_deg, rel_threshold, min_inliers,
                         max_side_deg)
    return h, k


def road_plane(points_cam: np.ndarray, pitch_rad: float, rng: np.random.Generator,
               iterations: int = 100, max_tilt_deg: float = 10.0, rel_threshold: float = 0.03,
               min_inliers: int = 15, max_side_deg: float = 35.0,
               max_lateral: float | None = None) -> tuple[float, int, np.ndarray | None]:
    """:func:`road_height` with the plane's unit normal (camera coordinates, pointing up; None
    without a plane): ``(height, inliers, normal)``. ``pitch_rad`` is the prior the normal must
    stay within ``max_tilt_deg`` of; :func:`pitch_of_up` reads the camera's pitch off the normal.
    ``max_lateral``: also drop points more than this far left or right of the camera (the
    points' units; camera x), keeping a corridor of fixed width instead of only the cone."""
    up = up_in_camera(pitch_rad)
    P = np.asarray(points_cam, np.float64)
    P = P[np.isfinite(P).all(1)]
    below = P @ up < 0
    ahead = np.abs(P[:, 0]) < np.tan(np.radians(max_side_deg)) * np.maximum(P[:, 2], 0)
    if max_lateral is not None:
        ahead &= np.abs(P[:, 0]) < max_lateral
    P = P[below & (P[:, 2] > 0) & ahead]
    if len(P) < min_inliers:
        return float("nan"), 0, None
    h0 = float(np.median(-(P @ up)))
    thr = rel_threshold * max(h0, 1e-9)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    best_n, best_h, best_in = None, np.nan, 0
    # all hypotheses at once: the same draws in the same order as one at a time, so the same
    # planes win (a loop of 100 small numpy calls cost a tenth of the VO's time)
    idx = np.array([rng.choice(len(P), 3, replace=False) for _ in range(iterations)]).reshape(-1, 3)
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    u, w = b - a, c - a
    n = np.stack([u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1], u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2],
                  u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]], axis=1)
    norm = np.sqrt((n * n).sum(1))
    ok = norm >= 1e-12
    n[ok] /= norm[ok, None]
    n[n @ up < 0] *= -1
    d = -(n * a).sum(1)  # plane n·X + d = 0; camera height = d for points below
    ok &= (n @ up >= cos_tilt) & (d > 0)
    if ok.any():
        cand = np.flatnonzero(ok)
        counts = (np.abs(P @ n[cand].T + d[cand]) < thr).sum(0)
        j = int(np.argmax(counts))  # the first of the best, as the loop kept it
        best_in, best_n, best_h = int(counts[j]), n[cand[j]], float(d[cand[j]])
    if best_n is None or best_in < min_inliers:
        return float("nan"), 0, None
    # refine by least squares on the inliers
    inl = np.abs(P @ best_n + best_h) < thr
    Q = P[inl]
    centre = Q.mean(0)
    _, _, Vt = np.linalg.svd(Q - centre)
    n = Vt[2] if Vt[2] @ up > 0 else -Vt[2]
    h = float(-(n @ centre))
    return (h if h > 0 else float("nan")), int(inl.sum()), (n if h > 0 else None)


def lane_height(points_cam: np.ndarray, pitch_rad: float, rng: np.random.Generator, ref_height: float,
                half_width: float = LANE_HALF_WIDTH, iterations: int = 100, max_tilt_deg: float = 10.0) -> float:
    """Camera height over the road plane of the points (M, 3), camera coordinates, that lie within
    ``half_width * ref_height`` left or right of the camera (the lane corridor); points' units,
    NaN without a plane of :data:`LANE_MIN_INLIERS`. ``ref_height``: the camera height in the
    points' units from a wider fit (:func:`road_plane`), which makes the corridor's width
    metric without knowing the scale."""
    if not (np.isfinite(ref_height) and ref_height > 0):
        return float("nan")
    return road_plane(points_cam, pitch_rad, rng, iterations=iterations, max_tilt_deg=max_tilt_deg,
                      min_inliers=LANE_MIN_INLIERS, max_side_deg=89.0, max_lateral=half_width * ref_height)[0]


def pitch_of_up(up: np.ndarray) -> float:
    """The camera pitch (rad, positive looking down) whose :func:`up_in_camera` is closest to the
    unit vector ``up`` (camera coordinates); roll is ignored."""
    return float(np.arctan2(-up[2], -up[1]))


def pitch_from_road(normals: np.ndarray) -> tuple[float, float, int]:
    """The camera pitch from per-frame road-plane normals (M, 3) (camera coordinates, pointing
    up; NaN rows skipped): the median of the frames' pitches, their spread (1.4826 x MAD, rad)
    and how many frames had a plane. NaN pitch when none had."""
    N = np.asarray(normals, np.float64).reshape(-1, 3)
    N = N[np.isfinite(N).all(1)]
    if not len(N):
        return float("nan"), float("nan"), 0
    p = np.arctan2(-N[:, 2], -N[:, 1])
    med = float(np.median(p))
    return med, float(1.4826 * np.median(np.abs(p - med))), len(N)


def robust_smooth(values: np.ndarray, half_window: int, causal: bool = False) -> np.ndarray:
    """Median of the finite values in a window around each index.

    Non-causal: the values within ``half_window`` indices either side. Causal: the last
    ``2 * half_window`` finite values up to and including the index. NaN where no finite
    value is available. (N,) → (N,).
    """
    v = np.asarray(values, np.float64)
    out = np.full(len(v), np.nan)
    if causal:
        fin = np.flatnonzero(np.isfinite(v))
        for i in range(len(v)):
            j = np.searchsorted(fin, i, side="right")
            if j:
                out[i] = np.median(v[fin[max(0, j - 2 * half_window):j]])
        return out
    for i in range(len(v)):
        lo = max(0, i - (2 * half_window if causal else half_window))
        hi = i + 1 if causal else min(len(v), i + half_window + 1)
        w = v[lo:hi]
        w = w[np.isfinite(w)]
        if len(w):
            out[i] = np.median(w)
    return out
