"""Two-view geometry on KLT tracks: the tracks two frames share, projection and
triangulation with a pinhole camera, and the textbook frame-to-frame VO baseline.

Poses are camera-to-world (4, 4); pixels are undistorted; ``K`` the (3, 3) intrinsics.
"""

from __future__ import annotations

import cv2
import numpy as np

from autolabel.geometry import inv


def common_tracks(a_ids, a_pts, b_ids, b_pts):
    """The tracks of ``a_ids`` also in ``b_ids`` (ids unique): (ids, their points in a, in b)."""
    _, ia, ib = np.intersect1d(a_ids, b_ids, assume_unique=True, return_indices=True)
    return a_ids[ia], a_pts[ia], b_pts[ib]


def project(K: np.ndarray, T_c2w: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points X (M, 3) seen from camera-to-world pose T_c2w: (pixels (M, 2), depths (M,))."""
    Tcw = inv(T_c2w)
    Xc = X @ Tcw[:3, :3].T + Tcw[:3, 3]
    z = Xc[:, 2]
    uv = (Xc[:, :2] / np.maximum(z, 1e-9)[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def triangulate(K: np.ndarray, T1: np.ndarray, T2: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                max_reproj_px: float, min_tri_angle_deg: float):
    """Triangulate pixel correspondences seen from c2w poses T1, T2; returns (X (M,3), ok (M,)):
    ok = in front of both cameras, reprojecting within ``max_reproj_px`` in both and seen under
    more than ``min_tri_angle_deg``."""
    P1 = K @ inv(T1)[:3]
    P2 = K @ inv(T2)[:3]
    Xh = cv2.triangulatePoints(P1, P2, p1.T.astype(np.float64), p2.T.astype(np.float64))
    X = (Xh[:3] / np.where(np.abs(Xh[3]) < 1e-12, 1e-12, Xh[3])).T
    uv1, z1 = project(K, T1, X)
    uv2, z2 = project(K, T2, X)
    e = np.maximum(np.linalg.norm(uv1 - p1, axis=1), np.linalg.norm(uv2 - p2, axis=1))
    r1 = X - T1[:3, 3]
    r2 = X - T2[:3, 3]
    cosang = np.sum(r1 * r2, 1) / np.maximum(np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1), 1e-12)
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    ok = (z1 > 0) & (z2 > 0) & (e < max_reproj_px) & (ang > min_tri_angle_deg)
    ok &= np.isfinite(X).all(1)
    return X, ok


def textbook_vo(frames_tracks, K: np.ndarray, ransac_px: float = 1.0) -> np.ndarray:
    """The baseline of ../shared/data/README.md: frame-to-frame essential matrix, unit steps.

    Returns (N, 4, 4) camera-to-world poses (each step length 1, no bundle adjustment).
    """
    poses = [np.eye(4)]
    prev = None
    for ids, pts in frames_tracks:
        if prev is not None:
            _, a, b = common_tracks(prev[0], prev[1], np.asarray(ids), np.asarray(pts, np.float64))
            T = np.eye(4)
            if len(a) >= 8:
                E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999, threshold=ransac_px)
                if E is not None and E.shape == (3, 3):
                    _, R, t, _ = cv2.recoverPose(E, a, b, K, mask=mask)
                    T[:3, :3], T[:3, 3] = R, t.ravel()
            poses.append(poses[-1] @ inv(T))
        prev = (np.asarray(ids), np.asarray(pts, np.float64))
    return np.stack(poses)
