"""Importance maps: how much each pixel of a 128x256 frame matters to a driving model.

The tokenizer's reconstruction loss is weighted by this map (D³Nav, Figure 2), and the
masked RMSE of DESIGN.md uses it to compare reconstructions. From a semantic mask
``s`` (d3nav class ids, :data:`pipelines.contracts.classes.CLASSES`) and metric depth ``d``
(metres, 0 or non-finite = invalid):

.. code-block:: text

    f(d)   = exp(-d / d0)            falloff = "exp"       (default, d0 = 20 m)
           = 1 / (1 + d / d0)        falloff = "inverse"
           = 1                       falloff = "none"
           = invalid_depth_falloff   where d is invalid: treated as far (default 0)
           = no_depth_falloff        for a frame without any depth map (default 1: classes alone)
    r(p)   = c[s(p)] * f(d(p))                               per-class weight c in [0, 1]
    r_o(p) = r(p) where s(p) is an object class, else 0      objects: vehicle, two_wheeler, pedestrian
    r(p)  <- max(r(p), dilate(r_o, disk of radius dilate_px)(p))   a margin around objects
    w(p)   = floor + (1 - floor) * clip(r(p), 0, 1)          in [floor, 1]; no pixel weighs zero

Defaults (``dilate_px`` = 2, ``floor`` = 0.05): class weights vehicle, two_wheeler,
pedestrian 1.0; road 0.5; pole 0.4; footpath 0.3; background 0.15; building, vegetation
0.1; sky 0.0 (sky weighs the floor). The contrast is deliberate: agents and the road
ahead carry the weight, scenery little, so a masked metric (and the weighted loss) is
not dominated by the many scenery pixels. A recording whose labels have only the
``bdd`` palette's classes (background, vehicle, pedestrian) gets background's weight for
road and scenery. :func:`formula` returns this text and the parameters for the card.

Sizes: one 128x256 map takes about 1 ms; the stage stores (N, 128, 256) float16.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipelines.contracts.classes import CLASS_ID, CLASSES

DEFAULT_CLASS_WEIGHTS: dict[str, float] = {
    "background": 0.15,
    "road": 0.5,
    "footpath": 0.3,
    "building": 0.1,
    "vegetation": 0.1,
    "pole": 0.4,
    "vehicle": 1.0,
    "two_wheeler": 1.0,
    "pedestrian": 1.0,
    "sky": 0.0,
}

FORMULA = (
    "w = floor + (1 - floor) * clip(r, 0, 1), r = max(c[class] * f(depth), "
    "dilate_{dilate_px px}(r on object classes)); f(d) = exp(-d/d0) (falloff 'exp'), "
    "1/(1 + d/d0) ('inverse') or 1 ('none'); f = invalid_depth_falloff where depth is invalid, "
    "no_depth_falloff for frames without depth"
)


@dataclass(frozen=True)
class ImportanceParams:
    """Parameters of the importance map (see the module docstring for the formula)."""

    # Weights per d3nav class name in [0, 1], overriding DEFAULT_CLASS_WEIGHTS for the
    # classes named (importance.class_weights.road=0.8 changes road only).
    class_weights: dict[str, float] = field(default_factory=dict)
    default_weight: float = 0.3  # class ids outside CLASSES (unknown labels)
    falloff: Literal["exp", "inverse", "none"] = "exp"
    d0_m: float = 20.0  # metres: exp(-1) = 0.37 of the weight at 20 m, 0.08 at 50 m
    floor: float = 0.05  # weight of the least important pixel (sky, far background)
    dilate_px: int = 2  # margin around objects, pixels of the map (0 = none)
    object_classes: tuple[str, ...] = ("vehicle", "two_wheeler", "pedestrian")
    # f where a depth map is 0 / non-finite: treated as far (sky, beyond range, no stereo match)
    invalid_depth_falloff: float = 0.0
    no_depth_falloff: float = 1.0  # f for frames without a depth map: the class weights alone

    def __post_init__(self):
        unknown = sorted(set(self.class_weights) - set(CLASSES)) + sorted(set(self.object_classes) - set(CLASSES))
        if unknown:
            raise ValueError(f"importance: unknown class names {unknown}; known: {list(CLASSES)}")
        bad = {k: v for k, v in self.class_weights.items() if not 0.0 <= float(v) <= 1.0}
        if bad or not 0.0 <= self.default_weight <= 1.0:
            raise ValueError(f"importance.class_weights / default_weight must lie in [0, 1], got {bad or self.default_weight}")
        if not 0.0 < self.floor <= 1.0:
            raise ValueError(f"importance.floor={self.floor}: expected a value in (0, 1] (no pixel may weigh zero)")
        if self.d0_m <= 0 or not math.isfinite(self.d0_m):
            raise ValueError(f"importance.d0_m={self.d0_m}: expected a positive distance in metres")
        if self.dilate_px < 0:
            raise ValueError(f"importance.dilate_px={self.dilate_px}: expected >= 0")
        for name in ("invalid_depth_falloff", "no_depth_falloff"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"importance.{name}={getattr(self, name)}: expected a value in [0, 1]")

    def weight_table(self) -> np.ndarray:
        """(256,) float32: class id -> weight (ids beyond the classes weigh default_weight)."""
        t = np.full(256, self.default_weight, np.float32)
        for name, w in {**DEFAULT_CLASS_WEIGHTS, **self.class_weights}.items():
            t[CLASS_ID[name]] = w
        return t


def falloff(depth: np.ndarray, params: ImportanceParams) -> np.ndarray:
    """f(d) of the module docstring: (H, W) metres -> (H, W) float32 in [0, 1]."""
    d = np.asarray(depth, np.float32)
    valid = np.isfinite(d) & (d > 0)
    dv = np.where(valid, d, 0.0).astype(np.float32)
    if params.falloff == "exp":
        f = np.exp(-dv / np.float32(params.d0_m))
    elif params.falloff == "inverse":
        f = 1.0 / (1.0 + dv / np.float32(params.d0_m))
    else:
        f = np.ones_like(dv)
    return np.where(valid, f, np.float32(params.invalid_depth_falloff)).astype(np.float32)


def importance_map(semantic: np.ndarray, depth: np.ndarray | None, params: ImportanceParams | None = None) -> np.ndarray:
    """The importance map of one frame.

    ``semantic``: (H, W) uint8 d3nav class ids; ``depth``: (H, W) float metres (0 or
    non-finite = invalid) or None (no depth: ``no_depth_falloff``). Returns (H, W) float32 in
    [floor, 1]. Deterministic; about 1 ms at 128x256.
    """
    import cv2

    p = params or ImportanceParams()
    s = np.asarray(semantic)
    if s.ndim != 2:
        raise ValueError(f"semantic mask of shape {s.shape}: expected (H, W) class ids")
    if not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"semantic mask of dtype {s.dtype}: expected integer class ids")
    if depth is None:
        f = np.full(s.shape, p.no_depth_falloff, np.float32)
    else:
        d = np.asarray(depth)
        if d.shape != s.shape:
            raise ValueError(f"depth {d.shape} and semantic {s.shape} differ in shape")
        f = falloff(d, p)
    r = p.weight_table()[np.clip(s, 0, 255).astype(np.intp)] * f
    if p.dilate_px > 0 and p.object_classes:
        obj = np.isin(s, [CLASS_ID[c] for c in p.object_classes])
        if obj.any():
            k = 2 * p.dilate_px + 1
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
            r = np.maximum(r, cv2.dilate(np.where(obj, r, 0).astype(np.float32), kernel))
    return (p.floor + (1.0 - p.floor) * np.clip(r, 0.0, 1.0)).astype(np.float32)


def ground_mask(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float, camera_height_m: float,
                pitch_rad: float = 0.0, tol_m: float = 0.2, rel_tol: float = 0.02) -> np.ndarray:
    """Pixels whose 3-D point lies on the road plane: (H, W) bool.

    A weights-free stand-in for the road class when a recording's labels lack it (the
    ``bdd`` palette): back-project pixel (u, v) with z-depth ``d`` (metres, OpenCV axes)
    to ``Y = (v - cy) / fy * d``; its drop below the camera in the gravity frame is
    ``h = Y cos(pitch) + d sin(pitch)`` (pitch > 0 looks down); the pixel is ground when
    ``|h - camera_height_m| < tol_m + rel_tol * d`` (depth noise grows with distance).
    Invalid depth (0, non-finite) is never ground. Kerbs lower than ``tol_m`` count as ground.
    """
    d = np.asarray(depth, np.float32)
    valid = np.isfinite(d) & (d > 0)
    dv = np.where(valid, d, 0.0)
    v = np.arange(d.shape[0], dtype=np.float32)[:, None]
    y = (v - np.float32(cy)) / np.float32(fy) * dv
    h = y * np.float32(math.cos(pitch_rad)) + dv * np.float32(math.sin(pitch_rad))
    return valid & (np.abs(h - np.float32(camera_height_m)) < tol_m + rel_tol * dv)


def with_ground(semantic: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """``semantic`` with its background pixels inside ``ground`` relabelled ``road``."""
    s = np.array(semantic, np.uint8, copy=True)
    s[ground & (s == CLASS_ID["background"])] = CLASS_ID["road"]
    return s


def formula(params: ImportanceParams | None = None) -> dict:
    """The formula text and its parameters, for the dataset card and the manifest."""
    p = params or ImportanceParams()
    return {
        "formula": FORMULA,
        "parameters": {
            "class_weights": {name: float({**DEFAULT_CLASS_WEIGHTS, **p.class_weights}.get(name, p.default_weight))
                              for name in CLASSES},
            "falloff": p.falloff,
            "d0_m": p.d0_m,
            "floor": p.floor,
            "dilate_px": p.dilate_px,
            "object_classes": list(p.object_classes),
            "invalid_depth_falloff": p.invalid_depth_falloff,
            "no_depth_falloff": p.no_depth_falloff,
        },
        "range": [p.floor, 1.0],
        "resolution": [128, 256],
    }


def figure(frames: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """The paper's Figure 2: each frame beside its importance map (rows stacked).

    ``frames``: (K, H, W, 3) uint8 RGB; ``maps``: (K, H, W) in [0, 1]. Returns an RGB
    uint8 image (K*H + gaps, 2*W + gap, 3), maps in the 'inferno' colour map.
    """
    import cv2

    frames = np.asarray(frames)
    maps = np.asarray(maps, np.float32)
    if frames.ndim != 4 or maps.shape != frames.shape[:3]:
        raise ValueError(f"frames {frames.shape} and maps {maps.shape}: expected (K, H, W, 3) and (K, H, W)")
    k, h, w = maps.shape
    gap = 4
    out = np.full((k * h + (k - 1) * gap, 2 * w + gap, 3), 255, np.uint8)
    for i in range(k):
        heat = cv2.applyColorMap(np.round(np.clip(maps[i], 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
        y = i * (h + gap)
        out[y:y + h, :w] = frames[i]
        out[y:y + h, w + gap:] = heat[:, :, ::-1]
    return out
