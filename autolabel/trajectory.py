"""Ego trajectories per frame (DESIGN.md "Ego frame and trajectories").

The ego frame at time t: origin on the road below the camera (the body origin),
x forward, y left, z up, gravity-aligned (the body pose with roll and pitch removed).

- ``traj_future``: N waypoints at t + H/N, …, t + H from the smoothed poses;
- ``traj_past``: N waypoints at t − H, …, t − H/N (oldest first) from the causal poses
  (each frame's pose as estimated with data up to that frame), in the causal ego frame
  at t;

positions linearly interpolated in time between frames; a path is valid only when its
whole time span lies inside the recording, every frame it touches is valid and no gap
between those frames exceeds ``max_gap_s``. Waypoints are (x, y) metres, flattened as
(x1, y1, x2, y2, …).
"""

from __future__ import annotations

import numpy as np

from autolabel.geometry import yaw_of


def _interp_positions(t: np.ndarray, P: np.ndarray, tq: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(tq, t, P[:, i]) for i in range(3)], -1)


def span_ok(t: np.ndarray, valid: np.ndarray, t_lo: float, t_hi: float, max_gap: float) -> bool:
    if t_lo < t[0] - 1e-6 or t_hi > t[-1] + 1e-6:
        return False
    i0 = max(0, int(np.searchsorted(t, t_lo, side="right")) - 1)
    i1 = min(len(t) - 1, int(np.searchsorted(t, t_hi, side="left")))
    if not valid[i0:i1 + 1].all():
        return False
    return bool(i1 == i0 or np.max(np.diff(t[i0:i1 + 1])) <= max_gap)


def ego_path(positions: np.ndarray, t: np.ndarray, pose_now: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Positions at times ``t_query`` in the ego frame of ``pose_now`` (DESIGN.md).

    ``positions``: (N, 3) body positions, metres, at times ``t`` (N,) s, increasing;
    ``pose_now``: 4x4 body-to-world of the frame the path is seen from (its yaw sets x
    forward, y left); ``t_query``: (W,) s. Returns (W, 2) float32 [x, y], metres.
    """
    q = _interp_positions(t, positions, t_query)
    yaw = yaw_of(pose_now[:3, :3])
    c, s = np.cos(yaw), np.sin(yaw)
    d = q[:, :2] - pose_now[:2, 3]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1).astype(np.float32)


def trajectories(body: np.ndarray, body_causal: np.ndarray, t_ns: np.ndarray, valid: np.ndarray,
                 valid_causal: np.ndarray | None = None, n_waypoints: int = 8, horizon_s: float = 4.0,
                 max_gap_s: float = 0.35, causal_windows: tuple[np.ndarray, list] | None = None):
    """Future and past paths of every frame.

    ``body``/``body_causal``: (N, 4, 4) body-to-world, metres; ``t_ns`` (N,);
    ``valid`` (N,) bool. Returns ``(future (N, 2W) float32, future_valid (N,),
    past (N, 2W) float32, past_valid (N,))`` with W = ``n_waypoints``.

    ``causal_windows`` = ``(start (N,) int, positions: N arrays (k - start[k] + 1, 3))``:
    the causal estimate of frames start[k]..k as seen at frame k
    (:attr:`autolabel.pose_graph.PoseGraphResult.causal_window`). When given, the past
    path of frame k is read from that window, i.e. from the estimate available at t
    (DESIGN.md), rather than from each past frame's own filtered pose; a window too short
    for the horizon leaves the path invalid.
    """
    n = len(t_ns)
    t = t_ns.astype(np.float64) / 1e9
    valid_causal = valid if valid_causal is None else valid_causal
    step = horizon_s / n_waypoints
    fut = np.zeros((n, 2 * n_waypoints), np.float32)
    past = np.zeros((n, 2 * n_waypoints), np.float32)
    fv = np.zeros(n, bool)
    pv = np.zeros(n, bool)
    offs_f = step * np.arange(1, n_waypoints + 1)
    offs_p = -horizon_s + step * np.arange(n_waypoints)
    for k in range(n):
        for poses, offs, out, flags, vmask in ((body, offs_f, fut, fv, valid), (body_causal, offs_p, past, pv, valid_causal)):
            lo, hi = t[k] + min(offs.min(), 0.0), t[k] + max(offs.max(), 0.0)
            if not span_ok(t, vmask, lo, hi, max_gap_s):
                continue
            if out is past and causal_windows is not None:
                a = int(causal_windows[0][k])
                win = np.asarray(causal_windows[1][k], np.float64)
                if len(win) != k - a + 1 or t[a] > lo + 1e-6:
                    continue
                out[k] = ego_path(win, t[a:k + 1], poses[k], t[k] + offs).reshape(-1)
            else:
                out[k] = ego_path(poses[:, :3, 3], t, poses[k], t[k] + offs).reshape(-1)
            flags[k] = True
    return fut, fv, past, pv


def mirror_past(past: np.ndarray) -> np.ndarray:
    """A past path made to look like a path ahead (DESIGN.md): reverse time, negate x and y.

    (…, 2W) → (…, 2W). The waypoint at t − H/N becomes the first one ahead.
    """
    p = np.asarray(past).reshape(*past.shape[:-1], -1, 2)
    return (-p[..., ::-1, :]).reshape(past.shape)
