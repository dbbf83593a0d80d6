"""Metric scale for relative depth: sparse VO landmarks, the road plane, or reference depth.

(Named ``metric`` to keep it apart from :mod:`autolabel.scale`, the camera-height scale
of the odometry.) A relative estimate (:data:`~autolabel.depth.base.RELATIVE_DEPTH`:
``Z = s * pred``; :data:`~autolabel.depth.base.RELATIVE_INVERSE`: ``1 / Z = a * pred +
b``, the DPT / Depth-Anything output) is made metric from one of:

- **landmarks** — :func:`landmark_observations`: the VO map's triangulated points seen
  in the frame (``vo/landmarks.parquet`` + ``tracks.parquet`` + the VO poses), their
  camera-frame depth times the pose graph's metric ``vo_scale``;
- **road** — :func:`road_targets`: pixels below the horizon in the central band,
  whose inverse depth on a flat road is ``(n . K^-1 p) / h`` for the camera height
  ``h`` and the road normal ``n`` from the camera pitch; cars and kerbs are outliers;
- **reference** — depth the recording provides (stereo, LiDAR) wherever it is valid.

:func:`fit_metric` fits the model robustly (RANSAC over minimal samples, then least
squares on the inliers, relative tolerance ``inlier_tol``) and returns a metric
:class:`~autolabel.depth.base.Prediction` whose confidence is the input confidence
times the inlier fraction; pixels whose metric depth comes out non-positive or
non-finite are invalid. With too few usable points the frame is flagged
:data:`~autolabel.depth.base.FLAG_NO_SCALE` (all invalid) rather than guessed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autolabel.depth.base import (
    FLAG_NO_SCALE,
    FLAG_OK,
    METRIC,
    RELATIVE_DEPTH,
    RELATIVE_INVERSE,
    Prediction,
)


@dataclass
class ScaleFit:
    """Result of :func:`fit_metric`: model ``scale``/``shift``, points used, inliers, source."""

    scale: float
    shift: float
    n_points: int
    n_inliers: int
    source: str
    ok: bool

    @property
    def inlier_fraction(self) -> float:
        return self.n_inliers / max(self.n_points, 1)

    def to_dict(self) -> dict:
        return {"scale": self.scale, "shift": self.shift, "n_points": self.n_points,
                "n_inliers": self.n_inliers, "source": self.source, "ok": self.ok}


def landmark_observations(frame: int, track_ids: np.ndarray, track_frames: np.ndarray, track_uv: np.ndarray,
                          lm_ids: np.ndarray, lm_xyz: np.ndarray, T_wc_vo: np.ndarray,
                          vo_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (source image) and metric depths of the VO landmarks observed in ``frame``.

    ``track_*``: the tracks table (id, dataset frame, (M, 2) source pixels);
    ``lm_ids``/``lm_xyz``: landmark ids and world positions in VO units; ``T_wc_vo``:
    that frame's VO camera-to-world pose (3x4 or 4x4, VO units); ``vo_scale``: metres
    per VO unit. Returns (K, 2) pixels and (K,) depths in metres (points in front only).
    """
    sel = np.flatnonzero(np.asarray(track_frames) == frame)
    if not len(sel) or not len(lm_ids) or not np.isfinite(vo_scale) or vo_scale <= 0:
        return np.zeros((0, 2)), np.zeros(0)
    order = np.argsort(lm_ids)
    sid = np.asarray(lm_ids)[order]
    ids = np.asarray(track_ids)[sel]
    pos = np.clip(np.searchsorted(sid, ids), 0, len(sid) - 1)
    hit = sid[pos] == ids
    X = np.asarray(lm_xyz, np.float64)[order][pos[hit]]
    T = np.eye(4)
    T[:3, :] = np.asarray(T_wc_vo)[:3, :]
    Tcw = np.linalg.inv(T)
    z = (X @ Tcw[:3, :3].T + Tcw[:3, 3])[:, 2] * vo_scale
    uv = np.asarray(track_uv, np.float64)[sel][hit]
    front = np.isfinite(z) & (z > 0)
    return uv[front], z[front]


def road_targets(K: np.ndarray, size: tuple[int, int], pitch_rad: float, camera_height_m: float,
                 below_horizon_px: float = 4.0, band: float = 0.6, max_depth_m: float = 30.0,
                 stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (processing grid) and depths a flat road would have there.

    Rows at least ``below_horizon_px`` below the horizon, columns in the central
    ``band`` of the width, road depth up to ``max_depth_m``, every ``stride``-th pixel.
    """
    h, w = size
    down = np.array([0.0, np.cos(pitch_rad), np.sin(pitch_rad)])  # -up in camera coordinates
    v, u = np.mgrid[0:h:stride, 0:w:stride].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    nr = down @ rays
    v_h = K[1, 2] - K[1, 1] * np.tan(pitch_rad)
    z = np.where(nr > 1e-6, camera_height_m / np.maximum(nr, 1e-6), np.inf)
    keep = ((v.ravel() >= v_h + below_horizon_px) & (np.abs(u.ravel() - (w - 1) / 2) <= band * w / 2)
            & (z <= max_depth_m))
    return np.stack([u.ravel()[keep], v.ravel()[keep]], 1), z[keep]


def sample(values: np.ndarray, valid: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel samples of ``values`` at ``uv`` (M, 2); returns (samples, usable mask)."""
    h, w = values.shape
    ui = np.rint(uv[:, 0]).astype(np.int64)
    vi = np.rint(uv[:, 1]).astype(np.int64)
    inside = (ui >= 0) & (vi >= 0) & (ui < w) & (vi < h)
    out = np.zeros(len(uv), np.float64)
    ok = np.zeros(len(uv), bool)
    out[inside] = values[vi[inside], ui[inside]]
    ok[inside] = valid[vi[inside], ui[inside]]
    return out, ok


def _ransac_affine(x: np.ndarray, y: np.ndarray, tol: float, rng: np.random.Generator, iters: int,
                   through_origin: bool) -> tuple[float, float, np.ndarray]:
    """Robust ``y ~ a x (+ b)`` with relative residual |y - f(x)| / |y| < tol."""
    n = len(x)
    best = (np.nan, 0.0, np.zeros(n, bool))
    for _ in range(iters):
        if through_origin:
            i = rng.integers(n)
            if x[i] == 0:
                continue
            a, b = y[i] / x[i], 0.0
        else:
            i, j = rng.choice(n, 2, replace=False)
            if abs(x[i] - x[j]) < 1e-12:
                continue
            a = (y[i] - y[j]) / (x[i] - x[j])
            b = y[i] - a * x[i]
        inl = np.abs(y - (a * x + b)) < tol * np.abs(y)
        if inl.sum() > best[2].sum():
            best = (a, b, inl)
    a, b, inl = best
    if inl.sum() >= (1 if through_origin else 2):  # least squares on the inliers
        if through_origin:
            a = float(np.sum(x[inl] * y[inl]) / max(np.sum(x[inl] ** 2), 1e-300))
        else:
            a, b = np.polyfit(x[inl], y[inl], 1)
        inl = np.abs(y - (a * x + b)) < tol * np.abs(y)
    return float(a), float(b), inl


def fit_metric(pred: Prediction, uv: np.ndarray, z_ref: np.ndarray, source: str,
               rng: np.random.Generator | None = None, min_points: int = 20, min_inliers: float = 0.5,
               inlier_tol: float = 0.15, iters: int = 200) -> tuple[Prediction, ScaleFit]:
    """Make ``pred`` metric from reference depths ``z_ref`` (M,) at pixels ``uv`` (M, 2) of its grid.

    Metric predictions are returned as they are (fit reported, not applied). Returns the
    metric prediction (flagged :data:`FLAG_NO_SCALE` when fewer than ``min_points``
    usable points or an inlier fraction under ``min_inliers``) and the fit.
    """
    rng = rng or np.random.default_rng(0)
    vals, ok = sample(pred.values, pred.valid, np.asarray(uv, np.float64).reshape(-1, 2))
    z = np.asarray(z_ref, np.float64)
    ok &= np.isfinite(z) & (z > 0) & (vals > 0)
    x, zr = vals[ok], z[ok]
    if len(x) < min_points:
        return (pred if pred.kind == METRIC else Prediction.invalid(pred.size, pred.K, FLAG_NO_SCALE)), \
            ScaleFit(np.nan, 0.0, int(len(x)), 0, source, False)
    if pred.kind == RELATIVE_INVERSE:
        a, b, inl = _ransac_affine(x, 1.0 / zr, inlier_tol, rng, iters, through_origin=False)
    else:  # metric or relative depth: one scale
        a, b, inl = _ransac_affine(x, zr, inlier_tol, rng, iters, through_origin=True)
    fit = ScaleFit(a, b, int(len(x)), int(inl.sum()), source,
                   bool(np.isfinite(a) and a > 0 and inl.mean() >= min_inliers))
    if pred.kind == METRIC:
        return pred, fit
    if not fit.ok:
        return Prediction.invalid(pred.size, pred.K, FLAG_NO_SCALE, source=source), fit
    if pred.kind == RELATIVE_DEPTH:
        depth = a * pred.values
    else:
        inv = a * pred.values + b
        with np.errstate(divide="ignore"):
            depth = np.where(inv > 0, 1.0 / np.where(inv > 0, inv, 1.0), 0.0)
    valid = pred.valid & np.isfinite(depth) & (depth > 0)
    out = Prediction(np.where(valid, depth, 0), METRIC, valid, pred.confidence * fit.inlier_fraction,
                     pred.K, FLAG_OK, {**pred.info, "scale_source": source})
    return out, fit

