"""Weights-free monocular depth: plane-sweep stereo over neighbouring frames.

The default depth labeller for monocular video without weights. For one reference
frame and a few neighbouring frames with metric relative poses (the pose graph's, or
any other estimate), every pixel gets the depth of the best-matching 3-D plane:

1. **Rotation refinement** (``refine_poses``, on by default): KLT matches between the
   reference and each neighbour correct the relative rotation by minimising their
   Sampson epipolar distance (Cauchy loss, prior on the size of the correction); the
   translation (direction and metric length) is kept. Estimated relative rotations
   are off by 0.2-4 deg over a few frames, several pixels at 128x256; after the
   refinement ~0.1-0.3 deg. The direction of travel is not refined: under forward
   motion two-view matches barely separate it from a rotation.
2. **Plane hypotheses in families** (Gallup et al., CVPR 2007, "multiple sweeping
   directions"): fronto-parallel planes (uniform in inverse depth), planes parallel to
   the road at heights around the camera height (road, footpaths: a slanted road patch
   matches its own plane without the perspective distortion a fronto-parallel window
   suffers under forward motion), and optionally vertical planes parallel to the
   direction of travel (``side_planes``; off by default: they did not pay for their cost).
3. **Matching cost**: zero-mean normalised cross-correlation (ZNCC) of grey levels
   over a ``window`` square, between the reference and each neighbour warped by the
   plane's homography ``H = K_n (R + t n^T / d) K_r^-1``; per pixel the mean of the
   best half of the neighbours' costs (a surface occluded in one neighbour is seen in
   another). A hypothesis no neighbour sees (out of view, behind a camera) is neither
   evidence for nor against it: it takes the pixel's best observed cost, and a pixel
   that wins with such a hypothesis is invalid.
4. **Aggregation**: semi-global smoothing of the cost volume of each family along
   4 scan directions (Hirschmüller's recursion with penalties ``p1``/``p2``), then
   winner-take-all over all planes, sub-plane refinement by a parabola through the
   neighbouring costs, and depth ``Z = d / (n . K^-1 p)``.
5. **Confidence** in [0, 1]: the geometric mean of the matching score, the margin to
   the best hypothesis of clearly (15 %) different depth, the image texture, and the
   parallax (pixels the match moves per 10 % change of depth: near the focus of
   expansion it is nothing, so those depths are unknown). Invalid (0): confidence
   under ``min_confidence``, depth outside ``[min_depth_m, max_depth_m]``, and, with a
   known camera height, depth more than ``max_below_road`` times the road plane's
   along the pixel's ray (a point under a flat road: a failed match, not a surface).

Metric poses give metric depth directly. Moving objects violate the static-scene
assumption and get wrong depths (the confidence is usually low there, not always).
A reference with no neighbour at least ``min_baseline_m`` away (the ego vehicle
stopped) is flagged :data:`FLAG_NO_PARALLAX` and returned all invalid.

Cost at 128x256 with 4 neighbours and 42 planes: ~0.17 CPU seconds per frame on one
core (``depth.fps.multiview.128x256`` in ``bench_depth``); at 256x512 about 4x that.
Distortion of the input images is ignored (pinhole model).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from autolabel.depth.base import (
    FLAG_NO_PARALLAX,
    FLAG_NO_POSE,
    FLAG_OK,
    METRIC,
    DepthEstimator,
    Neighbour,
    Prediction,
    View,
    check_matcher_config,
    resize_image,
    scale_K,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlaneSweepConfig:
    # Depth range, metres: hypotheses span it; estimates outside are invalid.
    min_depth_m: float = 1.5
    max_depth_m: float = 80.0
    # Fronto-parallel planes, uniform in inverse depth over the range.
    fronto_planes: int = 32
    # Road-parallel planes at heights camera_height * [ground_lo, ground_hi] below the camera (0 = off).
    ground_planes: int = 10
    ground_lo: float = 0.75
    ground_hi: float = 1.1
    # Camera height used for ground planes when the view does not know it, metres.
    default_camera_height_m: float = 1.5
    # Vertical planes parallel to the direction of travel, per side, lateral distance range (0 = off).
    side_planes: int = 0
    side_min_m: float = 1.5
    side_max_m: float = 25.0
    # ZNCC window (odd, pixels of the processing grid).
    window: int = 9
    # Semi-global aggregation penalties (cost units, cost in [0, 1]) and on/off.
    sgm: bool = True
    p1: float = 0.05
    p2: float = 0.5
    # Neighbours closer than this to the reference give no usable parallax, metres.
    min_baseline_m: float = 0.3
    # Refine the relative rotations from KLT matches (translations are kept).
    refine_poses: bool = True
    # Grey-level standard deviation (0-1 scale) over the window below which a pixel is textureless.
    min_texture: float = 0.004
    # Pixels under this confidence are invalid.
    min_confidence: float = 0.35
    # With a known camera height, depths beyond this many times the road plane's along the
    # pixel's ray (under a flat road) are invalid; 0 = off.
    max_below_road: float = 1.3

    def __post_init__(self):
        check_matcher_config("plane-sweep", "window", self.window, self.min_depth_m, self.max_depth_m)


# --------------------------------------------------------------------------------------------
# relative pose refinement
# --------------------------------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _rodrigues(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, np.float64).reshape(3, 1))[0]


def klt_matches(gray_ref: np.ndarray, gray_nb: np.ndarray, max_corners: int = 400,
                fb_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Shi-Tomasi corners of ``gray_ref`` tracked into ``gray_nb`` (forward-backward checked).

    Both uint8 (H, W) (the neighbour may have another size). Returns (M, 2) float64
    pixel positions in each image.
    """
    pts = cv2.goodFeaturesToTrack(gray_ref, max_corners, 0.005, 4, blockSize=5)
    if pts is None or len(pts) < 8:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lk = dict(winSize=(15, 15), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    if gray_nb.shape != gray_ref.shape:
        # LK needs equal sizes: track in the neighbour resized to the reference grid
        sx = gray_nb.shape[1] / gray_ref.shape[1]
        sy = gray_nb.shape[0] / gray_ref.shape[0]
        nb = cv2.resize(gray_nb, (gray_ref.shape[1], gray_ref.shape[0]), interpolation=cv2.INTER_AREA)
    else:
        sx = sy = 1.0
        nb = gray_nb
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(gray_ref, nb, pts, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(nb, gray_ref, fwd, None, **lk)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - pts).reshape(-1, 2), axis=1) < fb_px)
    a = pts.reshape(-1, 2)[ok].astype(np.float64)
    b = fwd.reshape(-1, 2)[ok].astype(np.float64)
    b = np.stack([(b[:, 0] + 0.5) * sx - 0.5, (b[:, 1] + 0.5) * sy - 0.5], 1)
    return a, b


def refine_relative_pose(T_nr: np.ndarray, K_r: np.ndarray, K_n: np.ndarray, pts_r: np.ndarray,
                         pts_n: np.ndarray, sigma_px: float = 0.15, sigma_rot_deg: float = 3.0,
                         max_rot_deg: float = 8.0) -> tuple[np.ndarray, dict]:
    """Refine the rotation of ``T_nr`` from point matches; keep its translation.

    MAP estimate of a rotation correction: Sampson distances (pixels) of the matches
    ``pts_r`` (M, 2) ↔ ``pts_n`` (M, 2) under ``E = [t]x R``, in units of
    ``sigma_px``, with a Cauchy loss (moving objects and bad tracks are outliers),
    plus a prior on the size of the correction (``sigma_rot_deg``). The translation
    (direction and metric length) stays as given: under forward motion the matches
    barely separate a change of direction of travel from a rotation (on exact poses a
    free direction drifts by ~1 deg), while the rotation is pinned by every point.
    Returns the refined 4x4 and a report; the prior is kept with fewer than 20
    matches, when the optimiser fails, or when the correction exceeds ``max_rot_deg``.
    """
    from scipy.optimize import least_squares

    rep = {"matches": int(len(pts_r)), "refined": False}
    t = T_nr[:3, 3].astype(np.float64)
    if len(pts_r) < 20 or np.linalg.norm(t) < 1e-6:
        return T_nr, rep
    R0 = T_nr[:3, :3].astype(np.float64)
    tx = _skew(t / np.linalg.norm(t))
    xr = np.c_[pts_r, np.ones(len(pts_r))] @ np.linalg.inv(K_r).T
    xn = np.c_[pts_n, np.ones(len(pts_n))] @ np.linalg.inv(K_n).T
    f = 0.5 * (K_r[0, 0] + K_r[1, 1])
    s_rot = np.radians(sigma_rot_deg)

    def sampson_px(w):
        E = tx @ _rodrigues(w) @ R0
        Ex = xr @ E.T  # E x_r
        Etx = xn @ E  # E^T x_n
        num = np.einsum("ij,ij->i", xn, Ex)
        den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
        return f * num / np.sqrt(den + 1e-18)

    def residual(w):
        return np.r_[sampson_px(w) / sigma_px, w / s_rot]

    r0 = sampson_px(np.zeros(3))
    try:
        sol = least_squares(residual, np.zeros(3), loss="cauchy", f_scale=1.0, max_nfev=100,
                            x_scale=np.full(3, s_rot))
    except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - degenerate input
        return T_nr, rep
    rot = float(np.degrees(np.linalg.norm(sol.x)))
    rep.update(rot_change_deg=rot, median_px_before=float(np.median(np.abs(r0))),
               median_px_after=float(np.median(np.abs(sampson_px(sol.x)))))
    if not sol.success or rot > max_rot_deg:
        return T_nr, rep
    T = np.array(T_nr, np.float64).copy()
    T[:3, :3] = _rodrigues(sol.x) @ R0
    rep["refined"] = True
    return T, rep


# --------------------------------------------------------------------------------------------
# neighbour selection
# --------------------------------------------------------------------------------------------
def select_neighbours(positions: np.ndarray, valid: np.ndarray, k: int, targets_m: tuple[float, ...],
                      max_offset: int, min_baseline_m: float) -> list[int]:
    """Frame indices to use as neighbours of frame ``k``.

    ``positions`` (N, 3) camera centres, metres; ``valid`` (N,) bool. For each signed
    target baseline in ``targets_m`` (negative = earlier frames), the valid frame
    within ``max_offset`` frames on that side whose distance from frame ``k`` is
    nearest to ``|target|``; frames nearer than ``min_baseline_m`` are never chosen.
    Returns sorted unique indices (may be empty: no parallax).
    """
    n = len(positions)
    out: set[int] = set()
    if not valid[k]:
        return []
    for tgt in targets_m:
        side = np.arange(k - 1, max(-1, k - max_offset - 1), -1) if tgt < 0 else np.arange(k + 1, min(n, k + max_offset + 1))
        side = side[valid[side]] if len(side) else side
        if not len(side):
            continue
        dist = np.linalg.norm(positions[side] - positions[k], axis=1)
        ok = dist >= min_baseline_m
        if not ok.any():
            continue
        cand, dc = side[ok], dist[ok]
        out.add(int(cand[np.argmin(np.abs(dc - abs(tgt)))]))
    return sorted(out)


# --------------------------------------------------------------------------------------------
# the plane sweep
# --------------------------------------------------------------------------------------------
@dataclass
class _Family:
    name: str
    normals: np.ndarray  # (P, 3) unit normals, reference camera coords
    dists: np.ndarray  # (P,) plane offsets d (n . X = d), metres


def _box(img: np.ndarray, k: int) -> np.ndarray:
    return cv2.boxFilter(img, -1, (k, k), borderType=cv2.BORDER_REFLECT)


_VAR_FLOOR = np.float32(0.002 ** 2)  # about half a grey level of std: windows of noise only


def _sgm(cost: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """Semi-global aggregation of a cost volume (P, H, W) along 4 directions (mean of paths).

    ``L(p, d) = C(p, d) + min(L(p-r, d), L(p-r, d±1) + p1, min L(p-r) + p2) - min L(p-r)``
    (Hirschmüller 2008) along rows (both ways) and columns (both ways).
    """
    P, H, W = cost.shape
    p1, p2 = np.float32(p1), np.float32(p2)
    total = np.zeros_like(cost)
    for axis in (2, 1):
        c = np.ascontiguousarray(np.moveaxis(cost, axis, 0))  # (L, P, M)
        acc = np.zeros_like(c)
        n = c.shape[0]
        for order in (range(n), range(n - 1, -1, -1)):
            prev = None
            tmp = np.empty_like(c[0])
            for i in order:
                if prev is None:
                    prev = c[i].copy()
                else:
                    m = prev.min(0)
                    np.minimum(prev, m + p2, out=tmp)
                    if P > 1:
                        np.minimum(tmp[1:], prev[:-1] + p1, out=tmp[1:])
                        np.minimum(tmp[:-1], prev[1:] + p1, out=tmp[:-1])
                    tmp -= m
                    tmp += c[i]
                    prev, tmp = tmp, prev
                acc[i] += prev
        total += np.moveaxis(acc, 0, axis)
    total *= np.float32(0.25)
    return total


class PlaneSweep(DepthEstimator):
    """Multi-view plane-sweep stereo with metric relative poses (see the module docstring)."""

    name = "multiview"
    kind = METRIC

    def __init__(self, config: PlaneSweepConfig | None = None):
        super().__init__()
        self.cfg = config or PlaneSweepConfig()  # its own checks ran when it was made
        self.receptive_field_px = 4 * self.cfg.window  # the window plus the context SGM adds
        self.last_refinement: list[dict] = []  # reports of the current frame's refinements
        self._memo: dict = {}
        self._memo_frame: int | None = None

    # --- hypotheses ----------------------------------------------------------------------------
    def families(self, view: View, motion_dir: np.ndarray | None) -> list[_Family]:
        """Plane families in reference-camera coordinates (see the module docstring)."""
        c = self.cfg
        inv = np.linspace(1.0 / c.min_depth_m, 1.0 / c.max_depth_m, c.fronto_planes)
        fams = [_Family("fronto", np.tile([0.0, 0.0, 1.0], (c.fronto_planes, 1)), 1.0 / inv)]
        up = np.array([0.0, -1.0, 0.0]) if view.up is None else np.asarray(view.up, np.float64)
        up = up / np.linalg.norm(up)
        if c.ground_planes > 0:
            h = view.camera_height_m or c.default_camera_height_m
            hs = h * np.linspace(c.ground_hi, c.ground_lo, c.ground_planes)
            fams.append(_Family("ground", np.tile(-up, (c.ground_planes, 1)), hs))
        if c.side_planes > 0:
            fwd = np.array([0.0, 0.0, 1.0]) if motion_dir is None else np.asarray(motion_dir, np.float64)
            fwd = fwd - up * (fwd @ up)
            if np.linalg.norm(fwd) < 1e-6:
                fwd = np.array([0.0, 0.0, 1.0]) - up * up[2]
            fwd /= np.linalg.norm(fwd)
            left = np.cross(up, fwd)
            lat = 1.0 / np.linspace(1.0 / c.side_min_m, 1.0 / c.side_max_m, c.side_planes)
            fams.append(_Family("left", np.tile(left, (c.side_planes, 1)), lat))
            fams.append(_Family("right", np.tile(-left, (c.side_planes, 1)), lat))
        return fams

    # --- main ----------------------------------------------------------------------------------
    def _refined(self, view: View, nb: Neighbour, gray_r8, K, g8, Kn) -> np.ndarray:
        """``nb.T_nr`` with its rotation refined (:func:`refine_relative_pose`), memoised per frame.

        Views of the same frame and neighbour (the low and high resolutions and the patches
        of boosting) share one refinement; a view that is a crop of the frame (a patch) can
        only reuse it, as matching a crop against a whole frame is not done.
        """
        key = (view.frame_index, nb.offset, nb.T_nr.tobytes())
        if self._memo_frame != view.frame_index:
            self._memo, self._memo_frame, self.last_refinement = {}, view.frame_index, []
        if key not in self._memo:
            same_view = abs(view.image.shape[1] / view.image.shape[0] - nb.image.shape[1] / nb.image.shape[0]) < 1e-3 \
                and abs(view.K[0, 2] / view.image.shape[1] - nb.K[0, 2] / nb.image.shape[1]) < 1e-3
            if not same_view:
                return nb.T_nr
            a, b = klt_matches(gray_r8, g8)
            T, rep = refine_relative_pose(nb.T_nr, K, Kn, a, b)
            rep["offset"] = nb.offset
            self.last_refinement.append(rep)
            self._memo[key] = T
        return self._memo[key]

    def estimate(self, view: View, size: tuple[int, int]) -> Prediction:
        c = self.cfg
        v = view.resized(size)
        h, w = size
        K = v.K
        if view.flag != FLAG_OK:
            return Prediction.invalid(size, K, view.flag)
        nbs = [nb for nb in view.neighbours if nb.baseline_m >= c.min_baseline_m]
        if not nbs:
            return Prediction.invalid(size, K, FLAG_NO_PARALLAX,
                                      reason=f"no neighbour at least {c.min_baseline_m} m away")
        gray_r8 = cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY)
        gray_r = gray_r8.astype(np.float32) / 255.0
        scale = w / view.size[1]
        prepared = []
        for nb in nbs:
            img, Kn = nb.image, nb.K
            if scale < 0.999:  # sample a neighbour no finer than the reference grid
                nh = max(8, int(round(img.shape[0] * scale)))
                nw = max(8, int(round(img.shape[1] * scale)))
                img = resize_image(img, (nh, nw))
                Kn = scale_K(Kn, nw / nb.image.shape[1], nh / nb.image.shape[0])
            g8 = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            T = self._refined(view, nb, gray_r8, K, g8, Kn) if c.refine_poses else nb.T_nr
            prepared.append((g8.astype(np.float32) / 255.0, Kn, T))
        # motion direction in the reference frame: centre of the farthest neighbour
        far = max(prepared, key=lambda p: np.linalg.norm(p[2][:3, 3]))
        centre = -far[2][:3, :3].T @ far[2][:3, 3]
        fams = self.families(v, centre if np.linalg.norm(centre) > 1e-6 else None)

        volumes, raw, unseen, depths, texture = self._cost_volumes(gray_r, K, prepared, fams)
        if c.sgm:
            volumes = [_sgm(vol, c.p1, c.p2) for vol in volumes]
        return self._select(v, fams, volumes, raw, unseen, depths, texture, prepared)

    def _cost_volumes(self, gray_r: np.ndarray, K: np.ndarray, prepared, fams):
        """Per family: matching cost (P, h, w) in [0, 1], unseen mask, depth (P, h, w)."""
        c = self.cfg
        h, w = gray_r.shape
        u, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        Kinv = np.linalg.inv(K)
        rays = (Kinv @ np.stack([u.ravel(), vv.ravel(), np.ones(h * w)])).astype(np.float32)  # (3, HW), z = 1
        k = c.window
        mu_r = _box(gray_r, k)
        var_r = np.maximum(_box(gray_r * gray_r, k) - mu_r * mu_r, 0)
        texture = np.sqrt(var_r)
        inv_sd_r = (1.0 / np.sqrt(var_r + _VAR_FLOOR)).astype(np.float32)
        geo = []
        for g, Kn, T in prepared:
            R, t = T[:3, :3], T[:3, 3]
            zrow = ((Kn @ R) @ rays)[2].reshape(h, w).astype(np.float32)  # neighbour z of the unit-depth ray
            geo.append((g, Kn, R, t, zrow, np.float32((Kn @ t)[2])))
        keep = max(1, (len(geo) + 1) // 2)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        half, one, inf = np.float32(0.5), np.float32(1.0), np.float32(np.inf)
        volumes, unseen_all, depths = [], [], []
        for fam in fams:
            n_vec = fam.normals[0]
            nr = (n_vec @ rays).reshape(h, w).astype(np.float32)  # n . ray
            visible = nr > 1e-4
            with np.errstate(divide="ignore"):
                inv_nr = np.where(visible, 1.0 / np.where(visible, nr, 1), np.inf).astype(np.float32)
            P = len(fam.dists)
            vol = np.empty((P, h, w), np.float32)
            zs = np.empty((P, h, w), np.float32)
            unseen = np.zeros((P, h, w), bool)
            for j, d in enumerate(fam.dists):
                zs[j] = inv_nr * np.float32(d)
                best = [np.full((h, w), inf, np.float32) for _ in range(keep)]
                s = nr * np.float32(1.0 / d)
                for g, Kn, R, t, zrow, bz in geo:
                    H = Kn @ (R + np.outer(t, n_vec) / d) @ Kinv
                    gw = cv2.warpPerspective(g, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                                             borderValue=-1.0)
                    mu_w = _box(gw, k)
                    var_w = _box(gw * gw, k) - mu_w * mu_w
                    np.maximum(var_w, 0, out=var_w)
                    var_w += _VAR_FLOOR
                    ncc = (_box(gray_r * gw, k) - mu_r * mu_w) * inv_sd_r / np.sqrt(var_w)
                    cst = half * (one - np.clip(ncc, -1, 1))
                    cst[(gw < 0) | ((zrow + bz * s) <= 1e-3)] = inf  # outside the neighbour / behind it
                    for q in range(keep):  # keep the `keep` smallest costs (elementwise insertion)
                        lo = np.minimum(best[q], cst)
                        np.maximum(best[q], cst, out=cst)
                        best[q] = lo
                seen = np.isfinite(best[0])
                total = np.where(seen, best[0], 0)
                count = seen.astype(np.float32)
                for q in range(1, keep):
                    fin = np.isfinite(best[q])
                    total += np.where(fin, best[q], 0)
                    count += fin
                vol[j] = np.where(visible, total / np.maximum(count, 1), one)  # ray misses the plane: 1
                unseen[j] = visible & ~seen
            volumes.append(vol)
            unseen_all.append(unseen)
            depths.append(zs)
        # a hypothesis no neighbour sees is neither evidence for nor against a depth: it
        # takes the pixel's best observed cost, and a pixel that wins with it is invalid
        best_seen = np.min([np.where(un, inf, vol).min(0) for vol, un in zip(volumes, unseen_all, strict=True)], axis=0)
        best_seen = np.where(np.isfinite(best_seen), best_seen, one).astype(np.float32)
        for vol, un in zip(volumes, unseen_all, strict=True):
            np.copyto(vol, np.broadcast_to(best_seen, vol.shape), where=un)
        raw = [vol.copy() for vol in volumes]
        return volumes, raw, unseen_all, depths, texture

    def _select(self, v: View, fams, volumes, raw, unseen, depths, texture, prepared) -> Prediction:
        c = self.cfg
        h, w = v.size
        allc = np.concatenate(volumes, 0)  # (Ptot, h, w)
        allz = np.concatenate(depths, 0)
        allraw = np.concatenate(raw, 0)
        best = np.argmin(allc, 0)
        bc = np.take_along_axis(allc, best[None], 0)[0]
        z = np.take_along_axis(allz, best[None], 0)[0]
        # sub-plane refinement inside the winning family (parabola in plane index)
        offs = np.cumsum([0] + [len(f.dists) for f in fams])
        fam_of = np.searchsorted(offs, best, side="right") - 1
        lo_ok = best > offs[fam_of]
        hi_ok = best < offs[fam_of + 1] - 1
        bm = np.clip(best - 1, 0, allc.shape[0] - 1)
        bp = np.clip(best + 1, 0, allc.shape[0] - 1)
        cm = np.take_along_axis(allc, bm[None], 0)[0]
        cp = np.take_along_axis(allc, bp[None], 0)[0]
        zm = np.take_along_axis(allz, bm[None], 0)[0]
        zp = np.take_along_axis(allz, bp[None], 0)[0]
        inner = lo_ok & hi_ok
        den = cm - 2 * bc + cp
        delta = np.where(inner & (den > 1e-6), 0.5 * (cm - cp) / np.maximum(den, 1e-6), 0.0)
        delta = np.clip(delta, -0.5, 0.5)
        with np.errstate(divide="ignore", invalid="ignore"):
            iz, izm, izp = 1.0 / z, 1.0 / zm, 1.0 / zp
            izs = np.where(delta >= 0, iz + delta * (izp - iz), iz - delta * (izm - iz))
            z_sub = np.where(inner & np.isfinite(izs) & (izs > 0), 1.0 / izs, z)
        # margin: best cost among hypotheses whose depth differs by more than 15 %
        with np.errstate(invalid="ignore"):
            ratio = allz / np.maximum(z_sub, 1e-6)[None]
        far_h = (ratio > 1.15) | (ratio < 1 / 1.15)
        second = np.where(far_h, allc, np.inf).min(0)
        margin = np.clip((second - bc) / 0.1, 0, 1)
        raw_best = np.take_along_axis(allraw, best[None], 0)[0]
        observed = ~np.take_along_axis(np.concatenate(unseen, 0), best[None], 0)[0]
        score = np.clip(1.0 - raw_best / 0.35, 0, 1)  # raw ZNCC cost 0 → 1, >= 0.35 → 0
        tex = np.clip(texture / (2 * c.min_texture), 0, 1)
        parallax = self._parallax(z_sub, prepared, v.K, (h, w))
        par = np.clip(parallax / 1.0, 0, 1)  # pixels per 10 % depth change; >= 1 px → 1
        conf = (score * margin * tex * par) ** 0.5
        ok = (np.isfinite(z_sub) & (z_sub >= c.min_depth_m) & (z_sub <= c.max_depth_m)
              & (conf >= c.min_confidence) & (texture >= c.min_texture) & observed)
        if c.max_below_road > 0 and v.camera_height_m:
            ok &= ~self._under_road(z_sub, v, c.max_below_road)
        info = {"neighbours": len(prepared), "planes": int(allc.shape[0]),
                "family_share": {f.name: float(np.mean((fam_of == i) & ok)) for i, f in enumerate(fams)},
                "refined": sum(r.get("refined", False) for r in self.last_refinement)}
        return Prediction(np.where(ok, z_sub, 0), METRIC, ok, conf, v.K, FLAG_OK, info)

    @staticmethod
    def _under_road(z: np.ndarray, v: View, ratio: float) -> np.ndarray:
        """Pixels whose depth puts them ``ratio`` times beyond the road plane along their ray."""
        h, w = z.shape
        up = np.array([0.0, -1.0, 0.0]) if v.up is None else np.asarray(v.up, np.float64)
        u, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.linalg.inv(v.K) @ np.stack([u.ravel(), vv.ravel(), np.ones(h * w)])
        nr = (-up / np.linalg.norm(up)) @ rays  # > 0: the ray meets the road ahead
        z_road = np.where(nr > 1e-6, v.camera_height_m / np.maximum(nr, 1e-6), np.inf).reshape(h, w)
        return z > ratio * z_road

    @staticmethod
    def _parallax(z: np.ndarray, prepared, K: np.ndarray, size) -> np.ndarray:
        """Largest image motion (pixels) over the neighbours when depth changes by 10 %."""
        h, w = size
        u, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.linalg.inv(K) @ np.stack([u.ravel(), vv.ravel(), np.ones(h * w)])
        zz = np.where(np.isfinite(z) & (z > 0), z, 1e3).ravel().astype(np.float32)
        best = np.zeros(h * w, np.float32)
        for _g, Kn, T in prepared:
            R, t = T[:3, :3], T[:3, 3]
            out = []
            for f in (1.0, 1.1):
                X = (R @ (rays * (zz * f))) + t[:, None]
                x = Kn @ X
                out.append(x[:2] / np.maximum(x[2], 1e-3))
            best = np.maximum(best, np.linalg.norm(out[1] - out[0], axis=0))
        return best.reshape(h, w)


def relative_pose(T_w_ref: np.ndarray, T_w_nb: np.ndarray) -> np.ndarray:
    """4x4 mapping reference-camera coordinates to neighbour-camera coordinates.

    Both inputs are camera-to-world (3x4 or 4x4), metres.
    """
    A = np.eye(4)
    B = np.eye(4)
    A[:3, :] = np.asarray(T_w_ref)[:3, :]
    B[:3, :] = np.asarray(T_w_nb)[:3, :]
    return np.linalg.inv(B) @ A


def make_view(image: np.ndarray, K: np.ndarray, poses: np.ndarray, valid: np.ndarray, k: int,
              neighbour_ids: list[int], images, up: np.ndarray | None = None,
              camera_height_m: float | None = None) -> View:
    """A :class:`View` of frame ``k`` with the given neighbours.

    ``poses`` (N, 3|4, 4) camera-to-world metres; ``images`` maps a frame index to its
    RGB image (same intrinsics ``K``). Flags the view when frame ``k``'s pose is invalid.
    """
    if not valid[k]:
        return View(image, K, frame_index=k, flag=FLAG_NO_POSE, up=up, camera_height_m=camera_height_m)
    nbs = tuple(Neighbour(images(j), K, relative_pose(poses[k], poses[j]), j - k) for j in neighbour_ids)
    return View(image, K, nbs, frame_index=k, up=up, camera_height_m=camera_height_m)
