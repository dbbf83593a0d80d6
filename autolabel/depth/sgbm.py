"""Stereo depth by OpenCV's semi-global block matching, metric from the baseline.

For recordings with a rectified right camera (KITTI ``image_1``, stereo rigs): the
left/right pair is resized to the processing resolution, matched by
``cv2.StereoSGBM`` (disparity range from ``min_depth_m``), checked left-right (the
disparity of the mirrored pair must agree within ``lr_max_px``), and converted to
z-depth ``Z = fx * baseline / disparity`` (``fx`` of the processing grid, metres).

Confidence in [0, 1] falls with the left-right disagreement and is zero where the
check fails, where SGBM has no match, or beyond ``max_depth_m``. A frame whose right
image is missing (or has another size than the left one) is flagged
:data:`~autolabel.depth.base.FLAG_NO_RIGHT` and returned all invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from autolabel.depth.base import (
    FLAG_NO_RIGHT,
    FLAG_OK,
    METRIC,
    DepthEstimator,
    Prediction,
    View,
    check_matcher_config,
)


@dataclass(frozen=True)
class SGBMConfig:
    # Nearest depth to search, metres (sets the disparity range).
    min_depth_m: float = 2.0
    max_depth_m: float = 80.0
    # Matching block (odd, pixels of the processing grid).
    block_size: int = 5
    # Ratio test of OpenCV (percent) and its speckle filter.
    uniqueness: int = 10
    speckle_window: int = 50
    speckle_range: int = 2
    # Left-right check tolerance, pixels of disparity.
    lr_max_px: float = 1.0

    def __post_init__(self):
        check_matcher_config("sgbm", "block_size", self.block_size, self.min_depth_m, self.max_depth_m)


class SGBMStereo(DepthEstimator):
    """Rectified stereo pair → metric depth (``View.right`` and ``View.baseline_m`` required)."""

    name = "sgbm"
    kind = METRIC

    def __init__(self, config: SGBMConfig | None = None):
        super().__init__()
        self.cfg = config or SGBMConfig()  # its own checks ran when it was made
        self.receptive_field_px = 4 * self.cfg.block_size

    def _matcher(self, num_disp: int):
        bs = self.cfg.block_size
        return cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num_disp, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
            disp12MaxDiff=-1, uniquenessRatio=self.cfg.uniqueness, speckleWindowSize=self.cfg.speckle_window,
            speckleRange=self.cfg.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM)

    def estimate(self, view: View, size: tuple[int, int]) -> Prediction:
        c = self.cfg
        v = view.resized(size)
        h, w = size
        if view.flag != FLAG_OK:
            return Prediction.invalid(size, v.K, view.flag)
        if v.right is None or view.baseline_m is None or view.baseline_m <= 0:
            return Prediction.invalid(size, v.K, FLAG_NO_RIGHT, reason="no right image or baseline")
        if view.right.shape[:2] != view.image.shape[:2]:
            return Prediction.invalid(size, v.K, FLAG_NO_RIGHT,
                                      reason=f"right image {view.right.shape[:2]} != left {view.image.shape[:2]}")
        fx = float(v.K[0, 0])
        bf = fx * float(view.baseline_m)
        max_disp = bf / c.min_depth_m
        num_disp = int(min(max(16, 16 * int(np.ceil(max_disp / 16))), 16 * max(1, (w - 1) // 16)))
        gl = cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY)
        gr = cv2.cvtColor(v.right, cv2.COLOR_RGB2GRAY)
        m = self._matcher(num_disp)
        dl = m.compute(gl, gr).astype(np.float32) / 16.0
        # right disparity from the mirrored pair, for the left-right check
        dr = m.compute(gr[:, ::-1].copy(), gl[:, ::-1].copy()).astype(np.float32)[:, ::-1] / 16.0
        ok = dl > 0
        xs = np.arange(w, dtype=np.float32)[None, :] - dl
        xi = np.clip(np.rint(xs).astype(np.int64), 0, w - 1)
        dr_at = np.take_along_axis(dr, xi, axis=1)
        lr = np.abs(dl - dr_at)
        ok &= (xs >= 0) & (dr_at > 0) & (lr <= c.lr_max_px)
        with np.errstate(divide="ignore"):
            z = np.where(ok, bf / np.where(ok, dl, 1.0), 0.0)
        ok &= (z > 0) & (z <= c.max_depth_m)
        conf = np.where(ok, np.exp(-lr / max(c.lr_max_px, 1e-3)), 0.0)
        return Prediction(z, METRIC, ok, conf, v.K, FLAG_OK,
                          {"num_disparities": num_disp, "bf_px_m": bf})
