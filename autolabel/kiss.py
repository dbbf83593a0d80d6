"""KISS-ICP relative poses from depth maps (point clouds back-projected with open3d).

Only for depth that does not come from the VO poses (stereo, a learned model, the
recording's own depth): with multi-view depth the factors would count the VO twice
(DESIGN.md). Each depth map (metres, 0 = invalid) is back-projected through the pinhole
intrinsics with ``open3d.geometry.PointCloud.create_from_depth_image`` (stride
``stride``, points beyond ``max_range_m`` dropped), registered by KISS-ICP
(point-to-point ICP against a local voxel map, adaptive threshold, constant-velocity
guess), and the relative camera motion between consecutive frames is returned.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KissConfig:
    voxel_size_m: float = 0.4
    max_range_m: float = 50.0
    min_range_m: float = 1.0
    stride: int = 2
    # factor noise: rotation (deg) and translation (m) per frame
    rot_sigma_deg: float = 0.3
    trans_sigma_m: float = 0.05


def backproject(depth_m: np.ndarray, K: np.ndarray, cfg: KissConfig) -> np.ndarray:
    """(H, W) metres → (M, 3) camera-frame points (OpenCV axes), via open3d."""
    import open3d as o3d

    d = np.ascontiguousarray(np.where(np.isfinite(depth_m), depth_m, 0).astype(np.float32))
    h, w = d.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    pc = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(d), intr, depth_scale=1.0,
                                                         depth_trunc=cfg.max_range_m, stride=cfg.stride)
    P = np.asarray(pc.points)
    r = np.linalg.norm(P, axis=1)
    return P[(r > cfg.min_range_m) & (r < cfg.max_range_m)]


def relative_poses(depths, K: np.ndarray, cfg: KissConfig = KissConfig()) -> list[tuple[int, int, np.ndarray]]:
    """Relative camera poses ``(k-1, k, T_{k-1,k})`` (4x4, metres) from consecutive depth maps."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    kc = KISSConfig()
    kc.data.max_range = cfg.max_range_m
    kc.data.min_range = cfg.min_range_m
    kc.data.deskew = False
    kc.mapping.voxel_size = cfg.voxel_size_m
    kc.registration.max_num_threads = 1
    kiss = KissICP(kc)
    out = []
    prev = None
    for k, depth in enumerate(depths):
        P = backproject(np.asarray(depth, np.float32), K, cfg)
        if len(P) < 100:
            log.warning("KISS-ICP: frame %d has %d points; skipped", k, len(P))
            prev = None
            kiss = KissICP(kc)
            continue
        kiss.register_frame(P, np.zeros(0))
        pose = kiss.last_pose.copy()
        if prev is not None:
            out.append((k - 1, k, np.linalg.inv(prev) @ pose))
        prev = pose
    return out
