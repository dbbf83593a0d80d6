"""Depth boosting: merge estimates made at several resolutions (after Miangoleh et al., CVPR 2021).

A depth estimator run at a low processing resolution sees much context per output
pixel and gives a globally consistent but blurred map; run at a high resolution it
gives detail (sharp occlusion boundaries) but loses consistency where a region has no
structure within its receptive field (flat road, sky, walls). Boosting, for any
:class:`~autolabel.depth.base.DepthEstimator`:

1. **Resolutions from edge density.** Canny edges of the image are dilated by the
   estimator's receptive field expressed in image pixels at each candidate processing
   height; ``context(h)`` is the fraction of pixels with an edge within reach. The
   low resolution is the largest candidate with ``context >= low_context`` (0.99: every
   pixel has structure in view, "R0"), the high one the largest with ``context >=
   high_context`` (0.8: 20 % lack it, "R20"), both within ``[min_height, max_height]``
   and the image's own size.
2. **Merge** (classical two-band blend, in log depth): the low-frequency band of the
   low-resolution estimate plus the high-frequency band of the high-resolution one,
   ``merged = G(L) + a * (H - G(H))`` with ``G`` a Gaussian of the low resolution's
   pixel footprint, where the detail weight ``a`` is the high estimate's confidence
   times the proximity of an image edge (depth discontinuities sit on intensity edges;
   detail elsewhere is noise). Relative estimates are aligned to each other first
   (least squares in log depth, or in inverse depth for inverse kinds).
3. **Patch refinement.** Square patches on a half-overlapping grid whose edge density
   exceeds ``patch_density_factor`` times the image's are estimated on their own at
   ``patch_upscale`` times their pixel size (at most ``max_patches``, densest first),
   aligned to the current map (median log ratio), and blended back with the same
   two-band rule under a feathered window.

:func:`boost` returns the merged prediction plus the low and high inputs (resampled to
the output grid) so a benchmark can compare the three with the same base backend.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from autolabel.depth.base import (
    FLAG_OK,
    RELATIVE_INVERSE,
    DepthEstimator,
    Prediction,
    View,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BoostConfig:
    # Candidate processing heights are multiples of `step` in [min_height, max_height] (pixels).
    min_height: int = 64
    max_height: int = 512
    step: int = 32
    # Context thresholds that pick the low ("R0") and high ("R20") resolutions.
    low_context: float = 0.99
    high_context: float = 0.8
    # Canny thresholds on the grey image (0-255).
    canny_lo: int = 40
    canny_hi: int = 100
    # Image-edge proximity (pixels of the high resolution) within which its detail is kept.
    edge_reach_px: float = 3.0
    # Split between the bands: Gaussian sigma in low-resolution pixels.
    band_sigma: float = 1.0
    # Patch refinement: patch side as a fraction of the image height, upscale, budget, selection.
    patches: bool = True
    patch_frac: float = 0.5
    patch_upscale: float = 1.5
    max_patches: int = 4
    patch_density_factor: float = 1.2


@dataclass
class BoostResult:
    """The boosted prediction and what it was made from (all on the output grid)."""

    merged: Prediction
    low: Prediction
    high: Prediction
    low_size: tuple[int, int]
    high_size: tuple[int, int]
    patches: list[tuple[int, int, int, int]] = field(default_factory=list)  # (x0, y0, w, h) output pixels


def edge_map(image: np.ndarray, cfg: BoostConfig) -> np.ndarray:
    """Canny edges (H, W) bool of an RGB uint8 image."""
    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return cv2.Canny(cv2.GaussianBlur(g, (3, 3), 0), cfg.canny_lo, cfg.canny_hi) > 0


def context_fraction(edges: np.ndarray, reach_px: float) -> float:
    """Fraction of pixels with an edge within ``reach_px`` (Chebyshev distance)."""
    if not edges.any():
        return 0.0
    dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_C, 3)
    return float(np.mean(dist <= reach_px))


def choose_resolutions(image: np.ndarray, receptive_field_px: float, cfg: BoostConfig,
                       edges: np.ndarray | None = None) -> tuple[tuple[int, int], tuple[int, int]]:
    """Low and high processing sizes ``(h, w)`` (same aspect as ``image``) from edge density."""
    H, W = image.shape[:2]
    edges = edge_map(image, cfg) if edges is None else edges
    top = min(cfg.max_height, H)
    cands = list(range(cfg.min_height, top + 1, cfg.step)) or [top]
    if cands[-1] != top:
        cands.append(top)
    ctx = {h: context_fraction(edges, 0.5 * receptive_field_px * H / h) for h in cands}
    low = max([h for h in cands if ctx[h] >= cfg.low_context], default=cands[0])
    high = max([h for h in cands if ctx[h] >= cfg.high_context], default=low)
    if high <= low:  # keep two distinct resolutions: the high one at least a step above
        higher = [h for h in cands if h > low]
        if higher:
            high = higher[0]
        else:
            lower = [h for h in cands if h < high]
            low = lower[-1] if lower else low
    size = lambda h: (int(h), max(8, int(round(h * W / H))))  # noqa: E731
    return size(low), size(high)


def _log_depth(p: Prediction) -> np.ndarray:
    d = p.depth()
    return np.where(p.valid, np.log(np.where(p.valid, d, 1.0)), 0.0).astype(np.float32)


def _blur_valid(x: np.ndarray, valid: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised Gaussian blur of ``x`` over its valid pixels; returns (blurred, support)."""
    if sigma <= 0.3:
        return x.copy(), valid.astype(np.float32)
    m = valid.astype(np.float32)
    num = cv2.GaussianBlur(x * m, (0, 0), sigma)
    den = cv2.GaussianBlur(m, (0, 0), sigma)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0).astype(np.float32), den


def align_to(src: Prediction, ref: Prediction) -> Prediction:
    """``src`` brought to ``ref``'s scale (and shift for inverse kinds) on their common valid pixels.

    Metric inputs are returned unchanged. Relative depth: one scale (median log ratio);
    relative inverse depth: scale and shift of the inverse depths, fitted robustly
    (RANSAC, then least squares on the inliers; deterministic) on at most 5000 pixels.
    """
    from autolabel.depth.metric import _ransac_affine

    if src.kind != ref.kind:
        raise ValueError(f"cannot align a {src.kind} estimate to a {ref.kind} one")
    if src.kind == "metric":
        return src
    both = src.valid & ref.valid
    if both.sum() < 16:
        return src
    if src.kind == RELATIVE_INVERSE:
        x = src.values[both].astype(np.float64)
        y = ref.values[both].astype(np.float64)
        if len(x) > 5000:
            pick = np.linspace(0, len(x) - 1, 5000).astype(np.int64)
            x, y = x[pick], y[pick]
        a, b, _ = _ransac_affine(x, y, 0.1, np.random.default_rng(0), 100, through_origin=False)
        if not np.isfinite(a) or a <= 0:
            return src
        vals = np.where(src.valid, a * src.values + b, 0)
        valid = src.valid & (vals > 0)
    else:
        s = float(np.exp(np.median(np.log(ref.values[both]) - np.log(src.values[both]))))
        vals, valid = src.values * s, src.valid
    return Prediction(vals, src.kind, valid, src.confidence, src.K, src.flag, dict(src.info))


def two_band_merge(base: Prediction, detail: Prediction, edges: np.ndarray, sigma: float,
                   edge_reach_px: float) -> Prediction:
    """Low frequencies of ``base``, high frequencies of ``detail`` (same grid, aligned kinds).

    ``merged = G(B) + a (D - G(D))`` in log depth, ``a`` = detail confidence x image-edge
    proximity (``edges`` on the same grid).
    Where only one input is valid it is taken as it is.
    """
    Lb, Ld = _log_depth(base), _log_depth(detail)
    Gb, _ = _blur_valid(Lb, base.valid, sigma)
    Gd, _ = _blur_valid(Ld, detail.valid, sigma)
    dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 3)
    near_edge = np.clip(1.0 - dist / max(edge_reach_px, 1e-3), 0, 1).astype(np.float32)
    a = detail.confidence * near_edge
    both = base.valid & detail.valid
    merged = np.where(both, Gb + a * (Ld - Gd), np.where(base.valid, Lb, Ld))
    valid = base.valid | detail.valid
    conf = np.where(both, np.maximum(base.confidence, a * detail.confidence + (1 - a) * base.confidence),
                    np.where(base.valid, base.confidence, detail.confidence))
    depth = np.where(valid, np.exp(merged), 0).astype(np.float32)
    values = depth if base.kind != RELATIVE_INVERSE else np.where(valid, 1.0 / np.maximum(depth, 1e-12), 0)
    return Prediction(values, base.kind, valid, conf, base.K, FLAG_OK, dict(base.info))


def select_patches(edges: np.ndarray, side: int, factor: float, max_patches: int) -> list[tuple[int, int, int, int]]:
    """Square windows ``(x0, y0, side, side)`` on a half-overlapping grid, densest edges first.

    A window qualifies when its edge density exceeds ``factor`` times the image's;
    overlapping winners are skipped when they overlap a chosen one by more than half.
    """
    H, W = edges.shape
    side = int(min(side, H, W))
    if side < 16:
        return []
    mean = float(edges.mean())
    stride = max(1, side // 2)
    cands = []
    ii = cv2.integral(edges.astype(np.uint8))
    for y0 in sorted(set(list(range(0, H - side + 1, stride)) + [H - side])):
        for x0 in sorted(set(list(range(0, W - side + 1, stride)) + [W - side])):
            n = ii[y0 + side, x0 + side] - ii[y0, x0 + side] - ii[y0 + side, x0] + ii[y0, x0]
            dens = n / float(side * side)
            if dens > factor * mean:
                cands.append((dens, x0, y0))
    cands.sort(key=lambda c: (-c[0], c[2], c[1]))
    out: list[tuple[int, int, int, int]] = []
    for _, x0, y0 in cands:
        if len(out) >= max_patches:
            break
        if all(max(0, min(x0 + side, a + side) - max(x0, a)) * max(0, min(y0 + side, b + side) - max(y0, b))
               <= 0.5 * side * side for a, b, _, _ in out):
            out.append((x0, y0, side, side))
    return out


def _feather(h: int, w: int) -> np.ndarray:
    """Weight window (h, w): 1 inside, ramping to 0 over the outer quarter."""
    ry = np.clip(np.minimum(np.arange(h) + 0.5, h - 0.5 - np.arange(h)) / (0.25 * h), 0, 1)
    rx = np.clip(np.minimum(np.arange(w) + 0.5, w - 0.5 - np.arange(w)) / (0.25 * w), 0, 1)
    return (ry[:, None] * rx[None, :]).astype(np.float32)


def boost(estimator: DepthEstimator, view: View, out_size: tuple[int, int] | None = None,
          cfg: BoostConfig | None = None) -> BoostResult:
    """Boosted depth of ``view`` on ``out_size`` (default: the high resolution)."""
    cfg = cfg or BoostConfig()
    edges_full = edge_map(view.image, cfg)
    low_size, high_size = choose_resolutions(view.image, estimator.receptive_field_px, cfg, edges_full)
    out_size = out_size or high_size
    low = estimator.estimate(view, low_size)
    high = estimator.estimate(view, high_size)
    if low.flag != FLAG_OK or high.flag != FLAG_OK:
        bad = low if low.flag != FLAG_OK else high
        inv = Prediction.invalid(out_size, bad.K, bad.flag, bad.kind, **bad.info)
        return BoostResult(inv, low.resized(out_size), high.resized(out_size), low_size, high_size)
    low_o, high_o = low.resized(out_size), high.resized(out_size)
    high_a = align_to(high_o, low_o)
    edges = cv2.resize(edges_full.astype(np.uint8), (out_size[1], out_size[0]), interpolation=cv2.INTER_NEAREST) > 0
    # the low resolution's pixel footprint on the output grid
    sigma = cfg.band_sigma * out_size[0] / low_size[0]
    reach = cfg.edge_reach_px * out_size[0] / high_size[0]
    merged = two_band_merge(low_o, high_a, edges, sigma, reach)
    used: list[tuple[int, int, int, int]] = []
    if cfg.patches and cfg.max_patches > 0:
        H, W = view.size
        side = int(round(cfg.patch_frac * H))
        for x0, y0, pw, ph in select_patches(edges_full, side, cfg.patch_density_factor, cfg.max_patches):
            psize = (int(round(ph * cfg.patch_upscale)), int(round(pw * cfg.patch_upscale)))
            pv = view.cropped(x0, y0, pw, ph)
            pp = estimator.estimate(pv, psize)
            if pp.flag != FLAG_OK or not pp.valid.any():
                continue
            # the patch's footprint on the output grid
            sx, sy = out_size[1] / W, out_size[0] / H
            ox0, oy0 = int(round(x0 * sx)), int(round(y0 * sy))
            ow, oh = min(out_size[1] - ox0, int(round(pw * sx))), min(out_size[0] - oy0, int(round(ph * sy)))
            if ow < 8 or oh < 8:
                continue
            pp = pp.resized((oh, ow))
            sub = _crop_pred(merged, ox0, oy0, ow, oh)
            pp = align_to(pp, sub) if pp.kind != "metric" else pp
            patched = two_band_merge(sub, pp, edges[oy0:oy0 + oh, ox0:ox0 + ow], sigma * 0.5, reach)
            merged = _paste_pred(merged, _blend(sub, patched, _feather(oh, ow)), ox0, oy0)
            used.append((ox0, oy0, ow, oh))
    merged.info.update(low_size=list(low_size), high_size=list(high_size), patches=len(used))
    return BoostResult(merged, low_o, high_o, low_size, high_size, used)


def _blend(a: Prediction, b: Prediction, wgt: np.ndarray) -> Prediction:
    """``wgt * b + (1 - wgt) * a`` in log depth where both are valid (same grid and kind)."""
    La, Lb = _log_depth(a), _log_depth(b)
    both = a.valid & b.valid
    L = np.where(both, wgt * Lb + (1 - wgt) * La, np.where(a.valid, La, Lb))
    valid = a.valid | b.valid
    d = np.where(valid, np.exp(L), 0)
    vals = d if a.kind != RELATIVE_INVERSE else np.where(valid, 1.0 / np.maximum(d, 1e-12), 0)
    conf = np.where(both, wgt * b.confidence + (1 - wgt) * a.confidence, np.where(a.valid, a.confidence, b.confidence))
    return Prediction(vals, a.kind, valid, conf, a.K, a.flag, dict(a.info))


def _crop_pred(p: Prediction, x0: int, y0: int, w: int, h: int) -> Prediction:
    sl = (slice(y0, y0 + h), slice(x0, x0 + w))
    K = p.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Prediction(p.values[sl].copy(), p.kind, p.valid[sl].copy(), p.confidence[sl].copy(), K, p.flag, {})


def _paste_pred(p: Prediction, sub: Prediction, x0: int, y0: int) -> Prediction:
    vals, valid, conf = p.values.copy(), p.valid.copy(), p.confidence.copy()
    h, w = sub.size
    vals[y0:y0 + h, x0:x0 + w] = sub.values
    valid[y0:y0 + h, x0:x0 + w] = sub.valid
    conf[y0:y0 + h, x0:x0 + w] = sub.confidence
    return Prediction(vals, p.kind, valid, conf, p.K, p.flag, dict(p.info))
