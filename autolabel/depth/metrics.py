"""Depth metrics: the standard error measures and a depth-edge (occlusion-boundary) F-score.

:func:`depth_metrics` (Eigen et al. 2014; every number on the pixels where both the
prediction and the ground truth are valid and inside ``mask``):

- ``abs_rel`` = mean(|d - g| / g), ``sq_rel`` = mean((d - g)^2 / g), ``rmse`` (m) =
  sqrt(mean((d - g)^2)), ``rmse_log`` = sqrt(mean((log d - log g)^2));
- ``delta1/2/3`` = fraction with max(d/g, g/d) < 1.25, 1.25^2, 1.25^3;
- ``coverage`` = fraction of the valid ground-truth pixels inside ``mask`` that the
  prediction covers (a method cannot look good by leaving hard pixels out unnoticed);
- with ``median_scaling`` the prediction is first multiplied by median(g) / median(d)
  (``scale`` reports the factor), for relative depth.

:func:`depth_edges` marks occlusion boundaries: a 4-neighbour pair whose log-depth
jump is at least ``log(ratio)`` and at least ``spike`` times the jumps just before and
after it along the same direction (a step, not the steady gradient of a slanted road
that reaches any threshold near the horizon); the nearer pixel of the pair is the
edge. :func:`edge_fscore` matches predicted and true edges within ``tol_px`` pixels
(precision: predicted edges near a true one; recall: true edges near a predicted
one), like the boundary F-score of segmentation.

:func:`evaluate_recording` compares a ``depth`` stage output with a recording's ground
truth (``d3nav eval-depth``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                  median_scaling: bool = False, min_depth: float = 1e-3,
                  max_depth: float | None = None) -> dict[str, float]:
    """Standard depth errors of ``pred`` against ``gt`` (same shape, metres, 0 = invalid).

    ``mask`` (bool, same shape) restricts the pixels; ``max_depth`` ignores ground truth
    beyond it. Returns the :data:`METRIC_NAMES` plus ``n`` (pixels used), ``coverage``
    and ``scale``; the errors are NaN when no pixel is usable.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction is {pred.shape}, ground truth {gt.shape}")
    region = np.isfinite(gt) & (gt > min_depth)
    if max_depth is not None:
        region &= gt <= max_depth
    if mask is not None:
        region &= np.asarray(mask, bool)
    ok = region & np.isfinite(pred) & (pred > min_depth)
    out = {"n": int(ok.sum()), "coverage": float(ok.sum() / max(region.sum(), 1)), "scale": 1.0}
    if not ok.any():
        out.update({k: float("nan") for k in METRIC_NAMES})
        return out
    d, g = pred[ok], gt[ok]
    if median_scaling:
        s = float(np.median(g) / np.median(d))
        d = d * s
        out["scale"] = s
    r = np.maximum(d / g, g / d)
    out.update(
        abs_rel=float(np.mean(np.abs(d - g) / g)),
        sq_rel=float(np.mean((d - g) ** 2 / g)),
        rmse=float(np.sqrt(np.mean((d - g) ** 2))),
        rmse_log=float(np.sqrt(np.mean((np.log(d) - np.log(g)) ** 2))),
        delta1=float(np.mean(r < 1.25)),
        delta2=float(np.mean(r < 1.25 ** 2)),
        delta3=float(np.mean(r < 1.25 ** 3)),
    )
    return out


def depth_edges(depth: np.ndarray, ratio: float = 1.25, spike: float = 2.0,
                invalid_depth: float | None = None) -> np.ndarray:
    """Occlusion-boundary pixels of a depth map (H, W) metres (see the module docstring).

    Invalid pixels (<= 0) take ``invalid_depth`` when given (ground truth: sky is far)
    and are otherwise left out (pairs touching them are never edges). Returns (H, W) bool.
    """
    d = np.asarray(depth, np.float64)
    valid = np.isfinite(d) & (d > 0)
    if invalid_depth is not None:
        d = np.where(valid, d, invalid_depth)
        valid = np.ones_like(valid)
    L = np.where(valid, np.log(np.where(valid, d, 1.0)), np.nan)
    edges = np.zeros(d.shape, bool)
    thr = np.log(ratio)
    for axis in (0, 1):
        Lm = np.moveaxis(L, axis, 0)
        J = np.abs(np.diff(Lm, axis=0))  # jump between i and i+1, (n-1, m)
        before = np.full_like(J, 0.0)
        after = np.full_like(J, 0.0)
        before[1:] = J[:-1]
        after[:-1] = J[1:]
        with np.errstate(invalid="ignore"):
            step = (J >= thr) & (J >= spike * np.nan_to_num(before)) & (J >= spike * np.nan_to_num(after))
        step &= np.isfinite(J)
        near_first = Lm[:-1] <= Lm[1:]
        e = np.zeros(Lm.shape, bool)
        e[:-1] |= step & near_first
        e[1:] |= step & ~near_first
        edges |= np.moveaxis(e, 0, axis)
    return edges


def edge_fscore(pred_edges: np.ndarray, gt_edges: np.ndarray, tol_px: float = 2.0,
                mask: np.ndarray | None = None) -> dict[str, float]:
    """Precision, recall and F-score of predicted edges within ``tol_px`` of true ones.

    Both (H, W) bool; ``mask`` limits the pixels counted. F is 0 when either set is empty.
    """
    import cv2

    p = np.asarray(pred_edges, bool)
    g = np.asarray(gt_edges, bool)
    if mask is not None:
        p = p & mask
        g = g & mask
    if not p.any() or not g.any():
        return {"precision": 0.0, "recall": 0.0, "f": 0.0, "n_pred": int(p.sum()), "n_gt": int(g.sum())}
    dist_g = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 3)
    dist_p = cv2.distanceTransform((~p).astype(np.uint8), cv2.DIST_L2, 3)
    prec = float(np.mean(dist_g[p] <= tol_px))
    rec = float(np.mean(dist_p[g] <= tol_px))
    f = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
    return {"precision": prec, "recall": rec, "f": f, "n_pred": int(p.sum()), "n_gt": int(g.sum())}


def edge_metrics(pred: np.ndarray, gt: np.ndarray, max_depth: float | None = None,
                 tol_px: float = 2.0, ratio: float = 1.25, far_m: float = 200.0) -> dict[str, float]:
    """Depth-edge F-score of ``pred`` against ``gt`` (metres, 0 = invalid; ground-truth 0 = far).

    With ``max_depth``, only edges whose nearer side is within it count.
    """
    gt = np.asarray(gt, np.float64)
    ge = depth_edges(gt, ratio, invalid_depth=far_m)
    pe = depth_edges(pred, ratio)
    mask = None
    if max_depth is not None:
        g = np.where(gt > 0, gt, far_m)
        mask = g <= max_depth
        # a predicted edge counts where the true surface is near as well
        import cv2

        mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return edge_fscore(pe, ge, tol_px, mask)


def evaluate_recording(depth_dir: Path, frames_dir: Path, recording, max_depth: float = 40.0,
                       median_scaling: bool = False, moving_classes: tuple[int, ...] = (6, 7, 8),
                       tol_px: float = 2.0) -> dict:
    """Compare a ``depth`` stage output with the recording's ground-truth depth at 128x256.

    ``depth_dir``: the stage's ``depth/`` folder; ``frames_dir``: ingest's ``frames/``
    (index and crop plan); ``recording``: the opened recording (synthetic ground
    truth, or the source's own depth). Reports the metrics over all pixels and, when
    ground-truth semantics exist, on static pixels and on moving-object pixels
    (``moving_classes``) separately, plus the depth-edge F-score. Frames the stage
    flagged are left out (and counted).
    """
    import pyarrow.parquet as pq

    from autolabel.frames import CropPlan, apply_crop_nearest

    depth_dir, frames_dir = Path(depth_dir), Path(frames_dir)
    pred = np.load(depth_dir / "depth_128x256.npy").astype(np.float32)
    index = pq.read_table(frames_dir / "index.parquet")
    src = index.column("source_index").to_numpy()
    plan = CropPlan(**json.loads((frames_dir / "camera.json").read_text())["crop_plan"])
    flags = np.zeros(len(src), np.int8)
    if (depth_dir / "frames.parquet").exists():
        flags = pq.read_table(depth_dir / "frames.parquet").column("flag").to_numpy()
    gt_obj = getattr(recording, "ground_truth", None)
    acc: dict[str, list] = {"all": [], "static": [], "moving": []}
    edges = []
    used = 0
    for k, i in enumerate(src):
        if flags[k] != 0:
            continue
        g = gt_obj.depth(int(i)) if gt_obj is not None else recording.depth(int(i))
        if g is None:
            continue
        g = apply_crop_nearest(g.astype(np.float32), plan)
        sem = None
        if gt_obj is not None:
            sem = apply_crop_nearest(gt_obj.semantic(int(i)), plan)
        elif recording.semantic(int(i)) is not None:
            sem = apply_crop_nearest(recording.semantic(int(i)), plan)
        used += 1
        acc["all"].append(_pixels(pred[k], g, None, max_depth))
        if sem is not None:
            moving = np.isin(sem, moving_classes)
            acc["static"].append(_pixels(pred[k], g, ~moving, max_depth))
            acc["moving"].append(_pixels(pred[k], g, moving, max_depth))
        edges.append(edge_metrics(pred[k], g, max_depth, tol_px))
    out: dict = {"frames_evaluated": used, "frames_flagged": int((flags != 0).sum()),
                 "max_depth_m": max_depth, "median_scaling": median_scaling}
    info_path = depth_dir / "info.json"
    if info_path.is_file():  # where the labels came from: a 'source' backend copies the ground truth
        info = json.loads(info_path.read_text())
        out["labels"] = {"backend": info.get("backend"), "provenance": info.get("provenance")}
        if info.get("backend") == "source":
            log.warning("%s: the depth labels are the recording's own depth (backend 'source'): these metrics "
                        "compare the ground truth with itself, not an estimator", depth_dir)
    for name, parts in acc.items():
        if parts:
            d = np.concatenate([p[0] for p in parts])
            g = np.concatenate([p[1] for p in parts])
            region = sum(p[2] for p in parts)
            m = depth_metrics(d, g, median_scaling=median_scaling)
            m["coverage"] = float(m["n"] / max(region, 1))
            out[name] = m
    if edges:
        out["edges"] = {k: float(np.mean([e[k] for e in edges])) for k in ("precision", "recall", "f")}
    return out


def _pixels(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None, max_depth: float | None):
    region = gt > 0
    if max_depth is not None:
        region &= gt <= max_depth
    if mask is not None:
        region &= mask
    ok = region & (pred > 0)
    return pred[ok].astype(np.float64), gt[ok].astype(np.float64), int(region.sum())
