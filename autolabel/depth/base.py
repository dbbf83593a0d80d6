"""The interface every depth estimator implements, and the view it estimates from.

An estimator turns a :class:`View` (one RGB image of any size with its intrinsics,
plus whatever else its method needs: neighbouring frames with relative poses, a
right stereo image, depth the recording provides) into a :class:`Prediction` at a
requested processing resolution ``(h, w)``::

    est = make_estimator("multiview")            # autolabel.depth.make_estimator
    pred = est.estimate(view, (128, 256))        # values (128, 256) float32
    pred.kind                                    # "metric" | "relative_depth" | "relative_inverse"

Conventions: images are RGB uint8 ``(H, W, 3)``; intrinsics ``K`` are 3x3 float64 in
pixels of the image they belong to, pixel centres at integer coordinates (OpenCV), so
resizing by ``s`` maps ``u -> (u + 0.5) s - 0.5``. Camera coordinates are OpenCV's
(x right, y down, z forward). Depth is z-depth along the optical axis in metres;
``0`` marks an invalid pixel wherever a map is written.

``Prediction.valid`` is False wherever the estimator has no answer; ``values`` is then
0. ``Prediction.flag`` is a per-frame code (:data:`FLAG_NAMES`): a frame the method
cannot handle (no parallax, a missing right image, ...) comes back flagged with every
pixel invalid, never as a plausible-looking map.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field, replace

import numpy as np

# Kinds of values a prediction carries.
METRIC = "metric"  # z-depth, metres
RELATIVE_DEPTH = "relative_depth"  # z-depth up to an unknown scale
RELATIVE_INVERSE = "relative_inverse"  # inverse depth up to an unknown scale and shift (DPT, Depth-Anything)
KINDS = (METRIC, RELATIVE_DEPTH, RELATIVE_INVERSE)

# Per-frame flags (int8 in depth/frames.parquet).
FLAG_OK = 0
FLAG_NO_PARALLAX = 1  # multiview: no neighbour far enough (ego stopped)
FLAG_NO_POSE = 2  # multiview: the reference or every neighbour pose is invalid
FLAG_NO_RIGHT = 3  # sgbm: the right image of this frame is missing
FLAG_NO_SOURCE = 4  # source: the recording has no depth for this frame
FLAG_NO_SCALE = 5  # a relative estimate could not be made metric
FLAG_FEW_VALID = 6  # the estimate is valid on too few pixels to be trusted
FLAG_NAMES = {
    FLAG_OK: "ok",
    FLAG_NO_PARALLAX: "no_parallax",
    FLAG_NO_POSE: "no_pose",
    FLAG_NO_RIGHT: "no_right_image",
    FLAG_NO_SOURCE: "no_source_depth",
    FLAG_NO_SCALE: "no_scale",
    FLAG_FEW_VALID: "few_valid_pixels",
}


def check_matcher_config(what: str, size_name: str, size: int, min_depth_m: float, max_depth_m: float) -> None:
    """Range checks of a matching estimator's config (``ValueError``, a ``ConfigError`` once loaded):
    an odd matching window ``size`` >= 3 pixels and 0 < ``min_depth_m`` < ``max_depth_m`` metres."""
    if size % 2 == 0 or size < 3:
        raise ValueError(f"{what} {size_name} must be odd and >= 3, got {size}")
    if not 0 < min_depth_m < max_depth_m:
        raise ValueError(f"{what} depth range must satisfy 0 < min_depth_m < max_depth_m, got "
                         f"{min_depth_m}, {max_depth_m}")


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by ``(sx, sy)`` (pixel-centre convention)."""
    K2 = np.array(K, np.float64).copy()
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    K2[0, 1] *= sx
    return K2


def crop_K(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """Intrinsics after cropping at top-left ``(x0, y0)``."""
    K2 = np.array(K, np.float64).copy()
    K2[0, 2] -= x0
    K2[1, 2] -= y0
    return K2


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize ``(H, W[, C])`` to ``size = (h, w)``: area when shrinking, linear when enlarging."""
    import cv2

    h, w = size
    if img.shape[:2] == (h, w):
        return img
    shrink = w < img.shape[1] or h < img.shape[0]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


@dataclass(frozen=True)
class Neighbour:
    """Another frame of the same camera seen from a known relative pose.

    ``image`` RGB uint8 (H', W', 3) with intrinsics ``K``; ``T_nr`` 4x4 float64 maps
    reference-camera coordinates to this frame's camera coordinates, metres
    (``X_n = R X_r + t``); ``offset``: frame index difference to the reference.
    """

    image: np.ndarray
    K: np.ndarray
    T_nr: np.ndarray
    offset: int = 0

    @property
    def baseline_m(self) -> float:
        """Distance between the two camera centres, metres."""
        R, t = self.T_nr[:3, :3], self.T_nr[:3, 3]
        return float(np.linalg.norm(R.T @ t))


@dataclass(frozen=True)
class View:
    """Everything an estimator may use for one reference frame.

    ``image`` RGB uint8 (H, W, 3) with intrinsics ``K`` (3x3, pixels of ``image``).
    Optional, per method: ``neighbours`` (multiview), ``right`` + ``baseline_m``
    (rectified stereo pair, sgbm), ``depth`` (H, W) float32 metres, 0 = invalid
    (the recording's own depth). ``up``: unit 'up' direction in camera coordinates
    and ``camera_height_m`` above the road, when known (ground-plane hypotheses).
    ``flag``: a reason known before estimating (:data:`FLAG_NAMES`), e.g. no pose.
    """

    image: np.ndarray
    K: np.ndarray
    neighbours: tuple[Neighbour, ...] = ()
    right: np.ndarray | None = None
    baseline_m: float | None = None
    depth: np.ndarray | None = None
    up: np.ndarray | None = None
    camera_height_m: float | None = None
    frame_index: int = 0
    flag: int = FLAG_OK

    @property
    def size(self) -> tuple[int, int]:
        return int(self.image.shape[0]), int(self.image.shape[1])

    def resized(self, size: tuple[int, int]) -> View:
        """The reference image (and right image, source depth) resized to ``size = (h, w)``.

        Neighbours are kept as they are: their own ``K`` says how to sample them.
        """
        h, w = size
        H, W = self.size
        if (h, w) == (H, W):
            return self
        sx, sy = w / W, h / H
        depth = None
        if self.depth is not None:
            depth = resize_depth(self.depth, size)
        right = None if self.right is None else resize_image(self.right, size)
        return replace(self, image=resize_image(self.image, size), K=scale_K(self.K, sx, sy),
                       right=right, depth=depth)

    def cropped(self, x0: int, y0: int, w: int, h: int) -> View:
        """The reference window ``[y0, y0 + h) x [x0, x0 + w)`` (right image and depth alike)."""
        sl = (slice(y0, y0 + h), slice(x0, x0 + w))
        return replace(self, image=np.ascontiguousarray(self.image[sl]), K=crop_K(self.K, x0, y0),
                       right=None if self.right is None else np.ascontiguousarray(self.right[sl]),
                       depth=None if self.depth is None else np.ascontiguousarray(self.depth[sl]))


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a depth map (0 = invalid) to ``size = (h, w)`` without inventing depths.

    Shrinking averages the valid depths of each footprint (a footprint with fewer than
    half its pixels valid becomes invalid); enlarging interpolates linearly where all
    four neighbours are valid and takes the nearest pixel elsewhere, so no value is
    mixed with an invalid 0.
    """
    import cv2

    h, w = size
    d = np.asarray(depth, np.float32)
    if d.shape == (h, w):
        return d
    valid = (d > 0).astype(np.float32)
    if w < d.shape[1] or h < d.shape[0]:
        s = cv2.resize(d * valid, (w, h), interpolation=cv2.INTER_AREA)
        c = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
        return np.where(c >= 0.5, s / np.maximum(c, 1e-6), 0.0).astype(np.float32)
    lin = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    full = cv2.resize(valid, (w, h), interpolation=cv2.INTER_LINEAR) > 0.999
    near = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
    return np.where(full, lin, near).astype(np.float32)


@dataclass
class Prediction:
    """A depth estimate at the processing resolution.

    ``values`` (h, w) float32 (unit by ``kind``; 0 where invalid); ``valid`` (h, w)
    bool; ``confidence`` (h, w) float32 in [0, 1] (0 where invalid); ``K`` the
    intrinsics of the (h, w) grid; ``flag`` per-frame code; ``info`` small numbers
    about the run (neighbours used, baselines, ...).
    """

    values: np.ndarray
    kind: str
    valid: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    flag: int = FLAG_OK
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"prediction kind {self.kind!r} is not one of {KINDS}")
        v = np.asarray(self.values, np.float32)
        ok = np.asarray(self.valid, bool) & np.isfinite(v) & (v > 0)
        self.values = np.where(ok, v, 0).astype(np.float32)
        self.valid = ok
        self.confidence = np.where(ok, np.clip(np.nan_to_num(self.confidence), 0, 1), 0).astype(np.float32)

    @property
    def size(self) -> tuple[int, int]:
        return int(self.values.shape[0]), int(self.values.shape[1])

    @classmethod
    def invalid(cls, size: tuple[int, int], K: np.ndarray, flag: int, kind: str = METRIC,
                **info) -> Prediction:
        """An all-invalid prediction for a frame the method cannot handle."""
        z = np.zeros(size, np.float32)
        return cls(z, kind, np.zeros(size, bool), z.copy(), np.asarray(K, np.float64), flag, dict(info))

    def depth(self) -> np.ndarray:
        """Z-depth (h, w) float32 in the prediction's own scale (inverse kinds inverted)."""
        if self.kind == RELATIVE_INVERSE:
            return np.where(self.valid, 1.0 / np.where(self.valid, self.values, 1.0), 0).astype(np.float32)
        return self.values

    def resized(self, size: tuple[int, int]) -> Prediction:
        """The prediction resampled to ``size = (h, w)`` (depths by :func:`resize_depth`)."""
        import cv2

        if size == self.size:
            return self
        h, w = size
        vals = resize_depth(self.values, size)
        conf = cv2.resize(self.confidence, (w, h), interpolation=cv2.INTER_LINEAR if w > self.size[1]
                          else cv2.INTER_AREA)
        return Prediction(vals, self.kind, vals > 0, conf,
                          scale_K(self.K, w / self.size[1], h / self.size[0]), self.flag, dict(self.info))

    def to_grid(self, K_out: np.ndarray, size: tuple[int, int]) -> Prediction:
        """The prediction on another pixel grid of the same camera (intrinsics ``K_out``, ``size``).

        The grids differ by a scale and an offset (resize + crop, no rotation): the map is
        first resized to the output's pixel density (:meth:`resized`), then shifted by
        nearest-neighbour sampling, so depths are never mixed across an edge.
        """
        import cv2

        if size == self.size and np.allclose(K_out, self.K, atol=1e-6):
            return self
        h, w = size
        s = float(K_out[0, 0] / self.K[0, 0])
        mid = self.resized((max(1, int(round(self.size[0] * s))), max(1, int(round(self.size[1] * s)))))
        Km = mid.K
        u = (np.arange(w, dtype=np.float64) - K_out[0, 2]) * (Km[0, 0] / K_out[0, 0]) + Km[0, 2]
        v = (np.arange(h, dtype=np.float64) - K_out[1, 2]) * (Km[1, 1] / K_out[1, 1]) + Km[1, 2]
        mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
        inside = (mx > -0.5) & (my > -0.5) & (mx < mid.size[1] - 0.5) & (my < mid.size[0] - 0.5)
        vals = cv2.remap(mid.values, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        conf = cv2.remap(mid.confidence, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ok = inside & (vals > 0)
        return Prediction(vals, self.kind, ok, conf, np.asarray(K_out, np.float64), self.flag, dict(self.info))


class DepthEstimator(abc.ABC):
    """A base depth estimator: :class:`View` → :class:`Prediction` at a processing size.

    Class attributes: ``name`` (the backend's config name), ``kind`` (what it returns),
    ``receptive_field_px`` (pixels of the processing grid one output pixel draws on;
    boosting uses it to pick resolutions from edge density), ``models`` (``{name:
    sha256}`` of the weights it loaded, for the manifest).
    """

    name: str = ""
    kind: str = METRIC
    receptive_field_px: int = 16

    def __init__(self) -> None:
        self.models: dict[str, str] = {}

    @abc.abstractmethod
    def estimate(self, view: View, size: tuple[int, int]) -> Prediction:
        """Estimate depth of ``view`` processed at ``size = (h, w)``."""

    def provenance(self) -> str:
        """One line for the manifest's label provenance."""
        return self.name
