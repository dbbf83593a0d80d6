"""Trajectory baselines the world model is measured against: the most frequent template,
the count table "future template given the past template", constant-velocity and
constant-turn-rate extrapolation of the past path. numpy only.
"""

from __future__ import annotations

import numpy as np

from models.gpt import WorldModelError


def most_frequent_paths(train_ids: np.ndarray, templates: np.ndarray, n: int) -> np.ndarray:
    """Baseline: the train split's most frequent template for every one of ``n`` samples."""
    k = int(np.bincount(np.asarray(train_ids).ravel(), minlength=len(templates)).argmax())
    return np.repeat(np.asarray(templates)[k][None], n, axis=0)


def constant_velocity_paths(past: np.ndarray) -> np.ndarray:
    """Baseline: extrapolate the last past step. ``past`` (B, N, 2), oldest first, at
    t − H … t − H/N in the ego frame at t (origin = now); returns future (B, N, 2) at
    t + H/N … t + H: waypoint k = k · (0 − past[-1])."""
    past = np.asarray(past, dtype=np.float64)
    step = -past[:, -1, :]  # displacement over one waypoint interval
    k = np.arange(1, past.shape[1] + 1, dtype=np.float64)[None, :, None]
    return k * step[:, None, :]


def constant_turn_rate_paths(past: np.ndarray) -> np.ndarray:
    """Baseline: constant speed and constant turn rate from the last two past steps.

    ``past`` (B, N, 2), oldest first, at t − H … t − H/N in the ego frame at t (origin =
    now). The last step (past[-1] → origin) gives the speed and heading θ; the turn per
    step Δθ is the heading change from the step before it (past[-2] → past[-1]), wrapped
    to (−π, π]. Future waypoint k = Σ_{j=1..k} |step| (cos, sin)(θ + j Δθ), metres, (B, N, 2).
    With Δθ = 0 it equals :func:`constant_velocity_paths`.
    """
    p = np.asarray(past, dtype=np.float64)
    if p.ndim != 3 or p.shape[1] < 2 or p.shape[2] != 2:
        raise WorldModelError(f"past paths must be (B, N >= 2, 2), got {p.shape}")
    last = -p[:, -1]  # origin - past[-1]
    prev = p[:, -1] - p[:, -2]
    theta = np.arctan2(last[:, 1], last[:, 0])
    dtheta = np.angle(np.exp(1j * (theta - np.arctan2(prev[:, 1], prev[:, 0]))))
    # a near-zero step has no heading: no turn then
    dtheta = np.where((np.linalg.norm(prev, axis=1) > 1e-3) & (np.linalg.norm(last, axis=1) > 1e-3), dtheta, 0.0)
    speed = np.linalg.norm(last, axis=1)  # metres per waypoint interval
    j = np.arange(1, p.shape[1] + 1, dtype=np.float64)[None]
    ang = theta[:, None] + j * dtheta[:, None]
    steps = speed[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.cumsum(steps, axis=1)


def past_token_table(past: np.ndarray, future: np.ndarray, k: int) -> np.ndarray:
    """Baseline: the most frequent future template after each past template (K,) in the
    training pairs ``past`` (M,) → ``future`` (M,); past templates never seen get the overall
    most frequent future template (the count-table baseline of the trajectory token)."""
    counts = np.zeros((k, k), np.int64)
    np.add.at(counts, (np.asarray(past, np.int64), np.asarray(future, np.int64)), 1)
    overall = int(np.bincount(np.asarray(future, np.int64), minlength=k).argmax())
    return np.where(counts.sum(1) > 0, counts.argmax(1), overall)
