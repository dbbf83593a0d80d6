"""Metrics of predicted trajectories: macro precision / recall / F1 of the template tokens
(:func:`traj_prf`), DTW / ADE / FDE of the decoded paths in metres (:func:`dtw`,
:func:`path_metrics`), and the *turning* / *stopping* subsets of the ground truth
(:func:`motion_subsets`). numpy only.
"""

from __future__ import annotations

import numpy as np

from models.gpt import WorldModelError


def traj_prf(pred: np.ndarray, true: np.ndarray, n_templates: int | None = None) -> dict:
    """Macro precision / recall / F1 over templates (DESIGN.md: micro F1 = accuracy says little).

    Templates that occur in ``true`` or ``pred`` are averaged; a template never
    predicted has precision 0, one never true has recall 0 (sklearn's convention with
    ``zero_division=0``). ``accuracy`` is reported alongside.
    """
    pred, true = np.asarray(pred).ravel(), np.asarray(true).ravel()
    if pred.shape != true.shape:
        raise WorldModelError(f"{pred.size} predictions for {true.size} ground-truth tokens")
    labels = np.union1d(pred, true)
    if n_templates is not None and (labels.min(initial=0) < 0 or labels.max(initial=0) >= n_templates):
        raise WorldModelError(f"template ids outside [0, {n_templates})")
    p, r, f = [], [], []
    for k in labels:
        tp = np.sum((pred == k) & (true == k))
        npred, ntrue = np.sum(pred == k), np.sum(true == k)
        pk = tp / npred if npred else 0.0
        rk = tp / ntrue if ntrue else 0.0
        p.append(pk)
        r.append(rk)
        f.append(2 * pk * rk / (pk + rk) if pk + rk else 0.0)
    return {"precision": float(np.mean(p)), "recall": float(np.mean(r)), "f1": float(np.mean(f)),
            "accuracy": float(np.mean(pred == true)) if pred.size else 0.0, "templates": int(labels.size)}


def dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Dynamic time warping distance between paths a (N, 2) and b (M, 2): the least sum of
    Euclidean distances (metres) along a monotone alignment of their waypoints."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    n, m = cost.shape
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[n, m])


def template_paths(templates: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Decode template ids (B,) with ``templates`` (K, N, 2) → paths (B, N, 2) in metres."""
    templates = np.asarray(templates)
    if templates.ndim != 3 or templates.shape[2] != 2:
        raise WorldModelError(f"templates must be (K, N, 2), got {templates.shape}")
    ids = np.asarray(ids)
    if ids.min(initial=0) < 0 or ids.max(initial=0) >= len(templates):
        raise WorldModelError(f"template ids outside [0, {len(templates)})")
    return templates[ids]


def mean_dtw(pred_paths: np.ndarray, true_paths: np.ndarray) -> float:
    """Mean DTW (metres) over paired paths (B, N, 2)."""
    return float(np.mean([dtw(p, t) for p, t in zip(pred_paths, true_paths, strict=True)]))


def motion_subsets(future: np.ndarray, waypoint_dt: float, turn_deg: float = 15.0,
                   stop_mps: float = 1.0) -> dict[str, np.ndarray]:
    """Boolean masks (B,) of the *turning* and *stopping* ground-truth futures.

    ``future`` (B, N, 2) metres at t + dt … t + N dt (``waypoint_dt`` = dt seconds).
    turning: the last segment (waypoint N−1 → N; from the origin when N = 1) heads more
    than ``turn_deg`` away from the current heading (+x), counted only while that segment
    moves at ``stop_mps`` or more (a standing vehicle has no heading); stopping: that
    segment's speed is below ``stop_mps`` m/s (vehicles already standing included).
    """
    f = np.asarray(future, dtype=np.float64)
    prev = f[:, -2] if f.shape[1] >= 2 else np.zeros_like(f[:, -1])
    seg = f[:, -1] - prev
    speed = np.linalg.norm(seg, axis=1) / waypoint_dt
    heading = np.degrees(np.abs(np.arctan2(seg[:, 1], seg[:, 0])))
    stopping = speed < stop_mps
    turning = ~stopping & (heading > turn_deg)
    return {"turning": turning, "stopping": stopping, "turning_or_stopping": turning | stopping}


STOP_CAUSES = ("stop_pedestrian", "stop_vehicle")
TURN_CAUSES = ("bend", "swerve")


def cause_subsets(future_cause: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks (B,) from the causes over each window's future horizon (``"+"``-joined
    names per window, ``None`` where unknown; :class:`models.eval_windows.EvalWindows`).

    ``cause_stop``: a stop for a visible cause lies ahead (a pedestrian crossing or a
    vehicle standing in the way); ``cause_turn``: a bend or a swerve around a parked
    vehicle and no such stop; ``cause_free``: nothing but free driving ahead.
    """
    sets = [set(c.split("+")) if c else set() for c in future_cause]
    stop = np.array([bool(c & set(STOP_CAUSES)) for c in sets], bool)
    turn = np.array([bool(c & set(TURN_CAUSES)) for c in sets], bool) & ~stop
    free = np.array([c == {"free"} for c in sets], bool)
    return {"cause_stop": stop, "cause_turn": turn, "cause_free": free}


def path_metrics(pred: np.ndarray, true: np.ndarray) -> dict:
    """Mean DTW, ADE and FDE (metres) of paths (B, N, 2) against the true paths."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if len(pred) == 0:
        return {"dtw_m": None, "ade_m": None, "fde_m": None}
    d = np.linalg.norm(pred - true, axis=-1)
    return {"dtw_m": float(np.mean([dtw(a, b) for a, b in zip(pred, true, strict=True)])),
            "ade_m": float(d.mean()), "fde_m": float(d[:, -1].mean())}
