"""Depth the recording provides (synthetic ground truth, BDD disparity with ``Camera.bf``,
LiDAR projected by the source): resampled to the processing resolution without
inventing values (:func:`~autolabel.depth.base.resize_depth`).

Confidence is 1 on valid pixels. A frame without source depth is flagged
:data:`~autolabel.depth.base.FLAG_NO_SOURCE`; non-finite or negative values are
treated as invalid, never passed on.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from autolabel.depth.base import (
    FLAG_NO_SOURCE,
    FLAG_OK,
    METRIC,
    DepthEstimator,
    Prediction,
    View,
)


class SourceDepth(DepthEstimator):
    """``View.depth`` (metres, 0 = invalid) → prediction at the processing size."""

    name = "source"
    kind = METRIC
    receptive_field_px = 1

    def __init__(self, max_depth_m: float | None = None):
        super().__init__()
        self.max_depth_m = max_depth_m

    def estimate(self, view: View, size: tuple[int, int]) -> Prediction:
        if view.flag != FLAG_OK:
            return Prediction.invalid(size, view.resized(size).K, view.flag)
        if view.depth is None:
            return Prediction.invalid(size, view.resized(size).K, FLAG_NO_SOURCE, reason="no source depth")
        d = np.asarray(view.depth, np.float32)
        if d.shape != view.image.shape[:2]:
            raise ValueError(f"source depth is {d.shape}, image {view.image.shape[:2]}")
        d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
        if self.max_depth_m is not None:
            d = np.where(d <= self.max_depth_m, d, 0).astype(np.float32)
        v = replace(view, depth=d).resized(size)
        dd = v.depth
        ok = dd > 0
        return Prediction(dd, METRIC, ok, ok.astype(np.float32), v.K, FLAG_OK)
