"""From a recording's frames to the dataset's: the fixed-rate time grid
(:func:`resample_indices`) and the documented resize + crop from a camera image to the
tokenizer's 128x256 frame. The ``ingest`` stage and the driving agent share both, so the
agent sees frames as the dataset did.

Crop rule (DESIGN.md "Frames fed to the tokenizer": keep the horizon, crop, don't squash):

1. scale the image uniformly by ``s = max(256 / W, 128 / H)`` so it covers 256x128
   (``cv2.INTER_AREA`` when shrinking, ``INTER_LINEAR`` when enlarging); the resized
   size is ``(round(W s), round(H s))``;
2. crop 256 columns centred horizontally;
3. crop 128 rows so that the horizon row ``v_h = cy' - fy' tan(pitch)`` (pitch > 0 =
   looking down; ``pitch = 0`` when unknown) lands at ``horizon_frac * 128`` from the
   top, clamped to the image.

The intrinsics of the resulting frame follow from the same numbers
(:meth:`CameraModel.scaled` then :meth:`CameraModel.cropped`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CropPlan:
    """How a ``src_w x src_h`` image becomes ``out_w x out_h``: resize, then crop at (x0, y0)."""

    src_w: int
    src_h: int
    resized_w: int
    resized_h: int
    x0: int
    y0: int
    out_w: int = 256
    out_h: int = 128

    @property
    def sx(self) -> float:
        return self.resized_w / self.src_w

    @property
    def sy(self) -> float:
        return self.resized_h / self.src_h

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("src_w", "src_h", "resized_w", "resized_h", "x0", "y0", "out_w", "out_h")}


def crop_plan(src_w: int, src_h: int, fy: float, cy: float, pitch_rad: float | None,
              out_w: int = 256, out_h: int = 128, horizon_frac: float = 0.45) -> CropPlan:
    """Plan the resize + crop of the module docstring for one camera."""
    if src_w <= 0 or src_h <= 0:
        raise ValueError(f"image size must be positive, got {src_w}x{src_h}")
    s = max(out_w / src_w, out_h / src_h)
    rw = max(out_w, int(round(src_w * s)))
    rh = max(out_h, int(round(src_h * s)))
    x0 = (rw - out_w) // 2
    sy = rh / src_h
    v_h = (cy + 0.5) * sy - 0.5 - fy * sy * math.tan(pitch_rad or 0.0)
    y0 = int(round(v_h - horizon_frac * out_h))
    y0 = min(max(y0, 0), rh - out_h)
    return CropPlan(src_w, src_h, rw, rh, x0, y0, out_w, out_h)


def apply_crop(image: np.ndarray, plan: CropPlan) -> np.ndarray:
    """(H, W, C) or (H, W) image → (out_h, out_w[, C]) by ``plan``."""
    import cv2

    h, w = image.shape[:2]
    if (w, h) != (plan.src_w, plan.src_h):
        raise ValueError(f"image is {w}x{h}, plan expects {plan.src_w}x{plan.src_h}")
    if (plan.resized_w, plan.resized_h) != (w, h):
        shrink = plan.resized_w < w
        image = cv2.resize(image, (plan.resized_w, plan.resized_h),
                           interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return np.ascontiguousarray(image[plan.y0: plan.y0 + plan.out_h, plan.x0: plan.x0 + plan.out_w])


def apply_crop_nearest(labels: np.ndarray, plan: CropPlan) -> np.ndarray:
    """Same geometry for label maps (class ids, instance ids): nearest-neighbour resize."""
    import cv2

    if (plan.resized_w, plan.resized_h) != (labels.shape[1], labels.shape[0]):
        labels = cv2.resize(labels, (plan.resized_w, plan.resized_h), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(labels[plan.y0: plan.y0 + plan.out_h, plan.x0: plan.x0 + plan.out_w])


def resample_indices(t_ns: np.ndarray, fps: float, tolerance: float = 0.5):
    """Grid ``t0 + k/fps``; returns (grid times ns, source indices, gaps).

    ``t_ns`` must be strictly increasing int64 ns. Each grid time takes its nearest
    source frame when within ``tolerance / fps`` s; a source frame is used once.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    period = int(round(1e9 / fps))
    n_grid = int((t[-1] - t[0]) // period) + 1
    grid = t[0] + period * np.arange(n_grid, dtype=np.int64)
    pos = np.searchsorted(t, grid)
    lo = np.clip(pos - 1, 0, len(t) - 1)
    hi = np.clip(pos, 0, len(t) - 1)
    nearest = np.where(np.abs(t[hi] - grid) < np.abs(grid - t[lo]), hi, lo)
    ok = np.abs(t[nearest] - grid) <= tolerance * period
    # a source frame serves one grid time only: the first one within tolerance (a sparse
    # source, e.g. 1 Hz stills, is nearest to grid times it is too far from before its own)
    cand = np.flatnonzero(ok)
    _, first = np.unique(nearest[cand], return_index=True)
    keep = np.zeros_like(ok)
    keep[cand[first]] = True
    return grid[keep], nearest[keep], int((~keep).sum())
