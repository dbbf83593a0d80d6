"""Monocular visual odometry on KLT tracks, with a gtsam sliding-window bundle adjustment.

Pipeline per frame (``MonoVO.process``), on undistorted track points:

1. **Initialise** from the first frame pair with enough parallax: 5-point essential
   matrix with RANSAC (OpenCV, seeded by the caller through ``cv2.setRNGSeed``),
   ``recoverPose``, triangulation of the inlier tracks.
2. **Track**: PnP with RANSAC on the 2-D positions of tracked landmarks, starting from
   a constant-velocity guess, refined by Levenberg-Marquardt on the inliers.
3. **Keyframes** when the median track displacement since the last keyframe exceeds
   ``kf_parallax_px`` (or too few landmarks remain): new landmarks are triangulated
   between the oldest window keyframe that saw the track and the new one (minimum
   triangulation angle) and must reproject in every other window keyframe that saw the
   track (a point on a moving object rarely fits three views), then the last ``window``
   keyframes and their landmarks are optimised jointly in gtsam
   (``GenericProjectionFactorCal3_S2`` with a Huber robust model; the two oldest window
   poses are held by tight priors, which fixes the gauge and the scale), so poses are not
   chained frame to frame.
4. **Moving objects**: after each PnP, a landmark that projects far off its track
   (``strike_px``, ``strike_rel``) in ``strikes`` frames in a row is removed and its track
   is never triangulated again.
5. **Scale** (when the camera pitch is known): the camera's height over the road plane
   of the map is measured at each keyframe; the window is rescaled towards the height of
   the first keyframes, so the map's scale does not drift through turns and stops. The
   final bundle adjustment keeps the keyframe-to-keyframe distances so held as soft range
   factors.
6. **Stationary** frames (median flow below ``stationary_px``) keep the previous pose;
   frames with too few features or a failed PnP are flagged and the map is
   re-initialised, its scale carried over from the recent step length.

Outputs (``VOResult``): per frame the final (windowed) camera-to-world pose, the
**causal** pose (what was known at that frame, data up to it only), a quality flag, the
number of tracked and inlier points; the landmarks in world coordinates. Poses are up
to one global scale (the first initialisation baseline is 1).

Settings: :class:`autolabel.vo_config.VOConfig`; projection, triangulation and the
textbook frame-to-frame baseline: :mod:`autolabel.two_view`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from autolabel.geometry import inv
from autolabel.two_view import common_tracks, project, triangulate
from autolabel.vo_config import VOConfig

log = logging.getLogger(__name__)

# Per-frame quality flags.
OK = 0
INIT = 1  # before the first initialisation: pose provisional (held)
STATIONARY = 2  # no parallax: previous pose kept
REINIT = 3  # first frame of a re-initialised map
LOST = 4  # no pose could be estimated: previous pose held
NO_FEATURES = 5  # (almost) no trackable texture
DYNAMIC = 6  # pose estimated, but a large part of the tracks moves independently
FLAG_NAMES = {OK: "ok", INIT: "init", STATIONARY: "stationary", REINIT: "reinit", LOST: "lost",
              NO_FEATURES: "no_features", DYNAMIC: "dynamic"}
VALID_FLAGS = (OK, STATIONARY, REINIT, DYNAMIC)


@dataclass
class VOResult:
    poses: np.ndarray  # (N, 4, 4) final windowed camera-to-world, up to scale
    causal: np.ndarray  # (N, 4, 4) causal estimate
    flags: np.ndarray  # (N,) int8 quality flags
    n_tracked: np.ndarray  # (N,) int32 tracked landmarks
    n_inliers: np.ndarray  # (N,) int32 PnP / BA inliers
    keyframe: np.ndarray  # (N,) bool
    landmark_ids: np.ndarray  # (M,) int64 (= track ids)
    landmarks: np.ndarray  # (M, 3) float64 world coordinates
    counts: dict = field(default_factory=dict)
    # (N,) camera height over the road plane fitted to the map at that frame, map units,
    # causal (map as known then); NaN where unknown. Fixes the metric scale downstream.
    road_height_causal: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        return np.isin(self.flags, VALID_FLAGS)


class MonoVO:
    """Stateful monocular VO: call :meth:`process` for frames 0..N-1, then :meth:`finish`."""

    def __init__(self, K: np.ndarray, dist: np.ndarray | None = None, cfg: VOConfig = VOConfig(),
                 pitch_rad: float | None = None):
        self.K = np.asarray(K, np.float64)
        self.dist = None if dist is None or not np.any(np.asarray(dist)) else np.asarray(dist, np.float64)
        self.cfg = cfg
        self.f = float(self.K[0, 0])
        self.px_scale = self.f / 1000.0  # thresholds are given at 1000 px focal length
        self.frames: list[dict] = []  # per frame: flag, causal, n_tracked, n_inliers
        self.obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # frame -> (ids, pts)
        self.poses: dict[int, np.ndarray] = {}  # current best c2w of keyframes / init frames
        self.rel: dict[int, tuple[int, np.ndarray]] = {}  # non-keyframe -> (kf, T_kf^-1 T_f)
        self.kfs: list[int] = []  # all keyframes, in order
        self.kf_obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # keyframe -> (ids, pts)
        self.segments: list[list[int]] = []  # keyframes of each map (split at re-initialisations)
        self.landmarks: dict[int, np.ndarray] = {}
        self.all_landmarks: dict[int, np.ndarray] = {}  # every landmark ever made (for the final BA)
        self.initialised = False
        self.ref: int | None = None  # reference frame while initialising
        self.ref_pose = np.eye(4)
        self.reinit_pending = False
        self.last_pose = np.eye(4)
        self.velocity = np.eye(4)  # T_{k-1}^-1 T_k of the last step
        self.steps: list[float] = []  # recent step lengths (map units)
        self.counts = {"initialisations": 0, "lost": 0, "keyframes": 0, "ba_runs": 0}
        self.pitch = pitch_rad
        self.road_heights: list[float] = []
        self._rng = np.random.default_rng(0)
        self._height_ref: float | None = None  # road height the map's scale is held to (map units)
        self._height_hist: list[float] = []  # recent keyframe road heights, in the current map scale
        self._strikes: dict[int, int] = {}  # landmark -> frames in a row off its track
        self._banned: set[int] = set()  # tracks whose landmark proved inconsistent (moving objects)
        self._outs: dict[int, int] = {}  # track -> times its landmark was struck out
        # gtsam objects reused by every bundle adjustment: calibration, pixel noise, and the
        # projection factors of the window's keyframes (keyframe -> landmark -> factor; a
        # keyframe's observations never change, and most of them are in the next window too)
        self._gtsam: tuple | None = None
        self._factors: dict[int, dict[int, object]] = {}

    # ------------------------------------------------------------------ helpers
    def _undistort(self, pts: np.ndarray) -> np.ndarray:
        if self.dist is None or len(pts) == 0:
            return pts.astype(np.float64)
        return cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), self.K, self.dist,
                                   P=self.K).reshape(-1, 2)

    def _median_flow(self, k0: int, ids: np.ndarray, pts: np.ndarray) -> tuple[float, int]:
        if k0 not in self.obs:
            return 0.0, 0
        i0, p0 = self.obs[k0]
        _, a, b = common_tracks(i0, p0, ids, pts)
        if len(a) == 0:
            return 0.0, 0
        return float(np.median(np.linalg.norm(a - b, axis=1))) / self.px_scale, len(a)

    def _tracked(self, ids: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map's landmarks among tracks ``ids`` (M,): their ids (L,), world points (L, 3) and pixels (L, 2)."""
        lm = self.landmarks
        have = np.array([i in lm for i in np.asarray(ids).tolist()], bool)
        X = np.array([lm[i] for i in ids[have].tolist()], np.float64).reshape(-1, 3)
        return ids[have], X, np.asarray(pts, np.float64)[have]

    def _road_height(self, k: int, pose: np.ndarray) -> float:
        """Camera height over the road plane of the map's landmarks tracked in frame k (map units; NaN if unknown).

        Only landmarks that reproject within ``road_reproj_px`` of their track count: a
        stray landmark below the road would otherwise make a false plane.
        """
        from autolabel.scale import road_height

        _, X, uv_t = self._tracked(*self.obs[k])
        if len(X) < 15:
            return float("nan")
        uv, z = project(self.K, pose, X)
        ok = (z > 0) & (np.linalg.norm(uv - uv_t, axis=1) <= self.cfg.road_reproj_px)
        if ok.sum() < 15:
            return float("nan")
        Tcw = inv(pose)
        Xc = X[ok] @ Tcw[:3, :3].T + Tcw[:3, 3]
        return road_height(Xc, self.pitch, self._rng)[0]

    def _hold_scale(self, k: int) -> float:
        """Keyframe k was just bundle-adjusted: measure the road height (returned, map units after any
        rescale; NaN if unknown) and rescale the window towards the reference."""
        cfg = self.cfg
        h = self._road_height(k, self.poses[k])
        if not np.isfinite(h):
            return h
        self._height_hist = (self._height_hist + [h])[-max(cfg.road_scale_history, cfg.road_scale_init):]
        if self._height_ref is None:
            if len(self._height_hist) >= cfg.road_scale_init:
                self._height_ref = float(np.median(self._height_hist[-cfg.road_scale_init:]))
            return h
        ratio = self._height_ref / float(np.median(self._height_hist[-cfg.road_scale_history:]))
        if abs(np.log(ratio)) < np.log1p(cfg.road_scale_deadband):
            return h
        c = float(ratio ** cfg.road_scale_gain)
        win = self._window()
        pivot = self.poses[win[0]][:3, 3].copy()
        for kf in win[1:]:
            self.poses[kf][:3, 3] = pivot + c * (self.poses[kf][:3, 3] - pivot)
        seen = {int(i) for kf in win for i in self.kf_obs[kf][0]}
        for lid in seen & self.landmarks.keys():
            self.landmarks[lid] = pivot + c * (self.landmarks[lid] - pivot)
        self._height_hist = [x * c for x in self._height_hist]
        self.counts["scale_corrections"] = self.counts.get("scale_corrections", 0) + 1
        return h * c

    def _record(self, k: int, flag: int, pose: np.ndarray, n_tracked: int = 0, n_inliers: int = 0,
                road_height: float | None = None):
        """Store frame k's outputs; ``road_height``: the keyframe's, when already measured."""
        self.frames.append({"flag": flag, "causal": pose.copy(), "n_tracked": n_tracked, "n_inliers": n_inliers})
        h = float("nan")
        # the road height is measured at keyframes, right after the map was refined
        is_kf = bool(self.kfs) and self.kfs[-1] == k
        if self.pitch is not None and self.initialised and flag in VALID_FLAGS and k in self.obs and is_kf:
            h = self._road_height(k, pose) if road_height is None else road_height
        self.road_heights.append(h)
        if len(self.frames) >= 2 and flag in VALID_FLAGS:
            step = float(np.linalg.norm(pose[:3, 3] - self.last_pose[:3, 3]))
            if flag != STATIONARY:
                self.steps = (self.steps + [step])[-20:]
            self.velocity = inv(self.last_pose) @ pose
        self.last_pose = pose.copy()

    # ------------------------------------------------------------------ main entry
    def process(self, k: int, ids: np.ndarray, pts: np.ndarray) -> int:
        """Frame ``k`` (consecutive from 0) with track ``ids`` (M,) and pixel ``pts`` (M, 2); returns its flag."""
        if k != len(self.frames):
            raise ValueError(f"frames must be processed in order: got {k}, expected {len(self.frames)}")
        pts = self._undistort(np.asarray(pts))
        ids = np.asarray(ids, np.int64)
        self.obs[k] = (ids, pts)
        cfg = self.cfg
        if len(ids) < cfg.min_features:
            self._record(k, NO_FEATURES, self.last_pose, len(ids))
            if self.initialised:
                self._reset(k)
            else:
                self.ref = None
            self._prune(k)
            return NO_FEATURES
        if not self.initialised:
            flag = self._try_init(k, ids, pts)
        else:
            flag = self._track(k, ids, pts)
        self._prune(k)
        return flag

    def _reset(self, k: int) -> None:
        """Tracking lost: start a new map from the next good frame, keeping the pose and scale."""
        self.all_landmarks.update(self.landmarks)
        self.initialised = False
        self.reinit_pending = True
        self.ref = None
        self.ref_pose = self.last_pose.copy()
        self.landmarks = {}
        self.counts["lost"] += 1

    def _try_init(self, k: int, ids, pts) -> int:
        cfg = self.cfg
        held = self.ref_pose if self.reinit_pending else self.last_pose
        if self.ref is None:
            self.ref = k
            self.ref_pose = held.copy()
            self.poses[k] = self.ref_pose.copy()
            self._record(k, INIT if not self.reinit_pending else LOST, self.ref_pose, len(ids))
            return self.frames[-1]["flag"]
        flow, n_common = self._median_flow(self.ref, ids, pts)
        if n_common < cfg.min_init_inliers:
            # the reference is too old: start over from this frame
            self.ref = k
            self.ref_pose = held.copy()
            self.poses[k] = self.ref_pose.copy()
            self._record(k, INIT if not self.reinit_pending else LOST, self.ref_pose, len(ids))
            return self.frames[-1]["flag"]
        if flow < cfg.init_parallax_px:
            flag = STATIONARY if flow < cfg.stationary_px and self.reinit_pending is False and self.counts["initialisations"] else (
                INIT if not self.reinit_pending else LOST)
            self._record(k, flag, self.ref_pose, n_common)
            return flag
        i0, p0 = self.obs[self.ref]
        cid, a, b = common_tracks(i0, p0, ids, pts)
        hyp = self._relative_motion(a, b)
        if hyp is None:
            # enough parallax but no consistent motion: start again from this frame, whose
            # tracks are fresh, instead of waiting for the reference to run out of tracks
            self.ref = k
            self.poses[k] = self.ref_pose.copy()
            self._record(k, INIT if not self.reinit_pending else LOST, self.ref_pose, n_common)
            return self.frames[-1]["flag"]
        n_in, R, t, inl = hyp
        if n_in < cfg.min_init_inliers:
            self._record(k, INIT if not self.reinit_pending else LOST, self.ref_pose, n_common)
            return self.frames[-1]["flag"]
        scale = 1.0
        if self.reinit_pending and self.steps:
            scale = float(np.median(self.steps)) * (k - self.ref)
        T_k_ref = np.eye(4)
        T_k_ref[:3, :3] = R
        T_k_ref[:3, 3] = t.ravel() * scale
        T_ref = self.ref_pose
        T_k = T_ref @ inv(T_k_ref)
        X, ok = triangulate(self.K, T_ref, T_k, a[inl], b[inl], cfg.max_reproj_px, cfg.min_tri_angle_deg)
        if ok.sum() < cfg.min_init_inliers // 2:
            self._record(k, INIT if not self.reinit_pending else LOST, self.ref_pose, n_common)
            return self.frames[-1]["flag"]
        for lid, x in zip(cid[inl][ok], X[ok], strict=True):
            self.landmarks[int(lid)] = x
        ref = self.ref
        self.poses[ref] = T_ref
        self.poses[k] = T_k
        new_kfs = [ref, k] if (not self.kfs or self.kfs[-1] != ref) else [k]
        self.kfs += new_kfs
        self.segments.append([ref, k])
        for f in (ref, k):
            self.kf_obs[f] = self.obs[f]
        # frames between the reference and k: pose by PnP on the new map (final only;
        # their causal pose stays what was known then)
        for f in range(ref + 1, k):
            Tf = self._pnp(f, *self.obs[f], guess=T_ref)[0] if f in self.obs else None
            self.rel[f] = (ref, inv(T_ref) @ (Tf if Tf is not None else T_ref))
        self.initialised = True
        self.counts["initialisations"] += 1
        flag = REINIT if self.reinit_pending else OK
        self.reinit_pending = False
        self.ref = None
        self._record(k, flag, T_k, len(cid), int(ok.sum()))
        self.counts["keyframes"] = len(self.kfs)
        return flag

    def _relative_motion(self, a: np.ndarray, b: np.ndarray):
        """5-point RANSAC motion between pixel sets a → b: (n_inliers, R, t, inlier mask) or None.

        With ``forward_prior``, when the first consensus leaves a large second one (an
        independently moving object), the hypothesis whose translation is more along the
        optical axis (a vehicle drives forward) is kept, and the choice is logged.
        """
        cfg = self.cfg
        hyps = []
        remaining = np.ones(len(a), bool)
        for _ in range(2 if cfg.forward_prior else 1):
            idx = np.flatnonzero(remaining)
            if len(idx) < cfg.min_init_inliers:
                break
            E, mask = cv2.findEssentialMat(a[idx], b[idx], self.K, method=cv2.RANSAC,
                                           prob=cfg.ransac_confidence, threshold=cfg.ransac_px)
            if E is None or E.shape != (3, 3):
                break
            n_in, R, t, mask2 = cv2.recoverPose(E, a[idx], b[idx], self.K, mask=mask)
            inl = np.zeros(len(a), bool)
            inl[idx[mask2.ravel() > 0]] = True
            hyps.append((int(n_in), R, t, inl))
            remaining &= ~np.isin(np.arange(len(a)), idx[mask.ravel() > 0])
            if n_in >= 0.75 * len(a):
                break
        hyps = [h for h in hyps if h[0] >= cfg.min_init_inliers]
        if not hyps:
            return None
        if len(hyps) > 1:
            best = max(hyps, key=lambda h: abs(float(h[2].ravel()[2])))
            if best is not hyps[0]:
                log.info("initialisation: two motions in view (%d and %d tracks); kept the forward one",
                         hyps[0][0], hyps[1][0])
                self.counts["two_motion_inits"] = self.counts.get("two_motion_inits", 0) + 1
            return best
        return hyps[0]

    def _translation_parallax(self, kf: int, T: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> float:
        """Median track displacement since keyframe ``kf`` after removing the rotation (px at f=1000)."""
        if kf not in self.obs:
            return 0.0
        i0, p0 = self.obs[kf]
        _, a, b = common_tracks(i0, p0, ids, pts)
        if len(a) == 0:
            return 0.0
        R = (inv(T) @ self.poses[kf])[:3, :3]  # kf camera -> current camera
        H = self.K @ R @ np.linalg.inv(self.K)
        ah = np.c_[a, np.ones(len(a))] @ H.T
        pred = ah[:, :2] / np.where(np.abs(ah[:, 2:]) < 1e-12, 1e-12, ah[:, 2:])
        return float(np.median(np.linalg.norm(pred - b, axis=1))) / self.px_scale

    def _dynamic_fraction(self, kf: int, T: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> float:
        """Fraction of tracks common with keyframe ``kf`` whose Sampson error under pose ``T`` > 2 px."""
        i0, p0 = self.obs.get(kf, self.kf_obs.get(kf, (None, None)))
        if i0 is None:
            return 0.0
        _, a, b = common_tracks(i0, p0, ids, pts)
        if len(a) < 20:
            return 0.0
        rel = inv(T) @ self.poses[kf]  # kf camera -> k camera
        R, t = rel[:3, :3], rel[:3, 3]
        if np.linalg.norm(t) < 1e-9:
            return 0.0
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Kinv = np.linalg.inv(self.K)
        F = Kinv.T @ (tx @ R) @ Kinv
        x0 = np.c_[a, np.ones(len(a))]
        x1 = np.c_[b, np.ones(len(b))]
        Fx0 = x0 @ F.T
        Ftx1 = x1 @ F
        num = np.sum(x1 * Fx0, 1) ** 2
        den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
        sampson = np.sqrt(num / np.maximum(den, 1e-12))
        return float(np.mean(sampson > 2.0))

    def _pnp(self, k: int, ids, pts, guess: np.ndarray):
        """PnP of frame k on the map; returns (c2w pose or None, inlier ids, n tracked)."""
        cfg = self.cfg
        hid, obj, img = self._tracked(ids, pts)
        if len(hid) < cfg.min_pnp_inliers:
            return None, np.zeros(0, np.int64), len(hid)
        Tcw = inv(guess)
        rvec0, _ = cv2.Rodrigues(Tcw[:3, :3])
        tvec0 = Tcw[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, self.K, None, rvec0.copy(), tvec0, useExtrinsicGuess=True, iterationsCount=100,
            reprojectionError=cfg.pnp_px, confidence=cfg.ransac_confidence, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inliers is None or len(inliers) < cfg.min_pnp_inliers:
            return None, np.zeros(0, np.int64), len(hid)
        inl = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tvec.ravel()
        return inv(T), hid[inl], len(hid)

    def _track(self, k: int, ids, pts) -> int:
        cfg = self.cfg
        last_kf = self.kfs[-1]
        prev_flow, _ = self._median_flow(k - 1, ids, pts)
        kf_flow, _ = self._median_flow(last_kf, ids, pts)
        if prev_flow < cfg.stationary_px and kf_flow < cfg.kf_parallax_px:
            self.rel[k] = (last_kf, inv(self.poses[last_kf]) @ self.last_pose)
            self._record(k, STATIONARY, self.last_pose, len(ids))
            return STATIONARY
        guess = self.last_pose @ self.velocity
        T, inl_ids, n_tracked = self._pnp(k, ids, pts, guess)
        if T is None:
            log.debug("frame %d: PnP failed with %d tracked landmarks; re-initialising", k, n_tracked)
            self._record(k, LOST, self.last_pose, n_tracked)
            self._reset(k)
            return LOST
        if cfg.strikes > 0:
            self._cull(T, ids, pts)
        n_kf_tracked = len(self.landmarks.keys() & self.obs[last_kf][0].tolist())
        # keyframes need parallax from translation: flow explained by the rotation since the
        # last keyframe gives no baseline (sharp turns would otherwise spawn keyframes
        # with tiny baselines and poorly triangulated landmarks)
        trans_flow = self._translation_parallax(last_kf, T, ids, pts)
        kf_height = None
        make_kf = (trans_flow >= cfg.kf_parallax_px or n_tracked < cfg.kf_min_tracked * max(n_kf_tracked, 1)
                   or n_tracked < cfg.kf_min_landmarks)
        if make_kf:
            self.poses[k] = T
            self.kfs.append(k)
            self.segments[-1].append(k)
            self.kf_obs[k] = self.obs[k]
            self._add_landmarks(k)
            self._bundle_adjust()
            if cfg.road_scale and self.pitch is not None:
                kf_height = self._hold_scale(k)
            T = self.poses[k]
            self.counts["keyframes"] = len(self.kfs)
        else:
            self.rel[k] = (last_kf, inv(self.poses[last_kf]) @ T)
        ref_kf = self.kfs[-2] if make_kf and len(self.kfs) >= 2 else last_kf
        flag = DYNAMIC if self._dynamic_fraction(ref_kf, T, ids, pts) > cfg.dynamic_fraction else OK
        self._record(k, flag, T, n_tracked, len(inl_ids), road_height=kf_height)
        return flag

    def _cull(self, T: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> None:
        """Strike landmarks tracked in this frame that project more than ``strike_px`` off their track under pose T."""
        cfg = self.cfg
        hid, X, uv_t = self._tracked(ids, pts)
        if not len(hid):
            return
        uv, z = project(self.K, T, X)
        err = np.linalg.norm(uv - uv_t, axis=1)
        thr = max(cfg.strike_px, cfg.strike_rel * float(np.median(err[z > 0]))) if (z > 0).any() else cfg.strike_px
        off = (z <= 0) | (err > thr)
        # a pose that most landmarks disagree with says more about the pose than the landmarks
        if off.mean() > 0.5:
            return
        for lid, o in zip(hid.tolist(), off.tolist(), strict=True):
            if not o:
                self._strikes.pop(lid, None)
                continue
            n = self._strikes.get(lid, 0) + 1
            if n >= cfg.strikes:
                del self.landmarks[lid]
                self._strikes.pop(lid, None)
                self._outs[lid] = self._outs.get(lid, 0) + 1
                if self._outs[lid] >= cfg.ban_after:
                    self._banned.add(lid)
                self.counts["landmarks_struck"] = self.counts.get("landmarks_struck", 0) + 1
            else:
                self._strikes[lid] = n

    def _window(self) -> list[int]:
        return self.segments[-1][-self.cfg.window:] if self.segments else []

    def _add_landmarks(self, k: int) -> None:
        ids, pts = self.obs[k]
        lm, banned = self.landmarks, self._banned
        new = np.array([i not in lm and i not in banned for i in ids.tolist()], bool)
        if not new.any():
            return
        todo_ids, todo_pts = ids[new], pts[new]
        done = np.zeros(len(todo_ids), bool)
        win = self._window()[:-1]
        for kf in win:  # oldest first: the widest baseline
            if kf not in self.obs:
                continue
            i0, p0 = self.obs[kf]
            _, ia, ib = np.intersect1d(i0, todo_ids, assume_unique=True, return_indices=True)
            sel = ~done[ib]
            ia, ib = ia[sel], ib[sel]
            if len(ia) == 0:
                continue
            X, ok = triangulate(self.K, self.poses[kf], self.poses[k], p0[ia], todo_pts[ib], self.cfg.max_reproj_px,
                                self.cfg.min_tri_angle_deg)
            if self.cfg.multiview_check:
                for other in win:
                    if other == kf or other not in self.kf_obs:
                        continue
                    oi, op = self.kf_obs[other]
                    _, ja, jb = np.intersect1d(oi, todo_ids[ib], assume_unique=True, return_indices=True)
                    if len(ja) == 0:
                        continue
                    uv, z = project(self.K, self.poses[other], X[jb])
                    bad = (z <= 0) | (np.linalg.norm(uv - op[ja], axis=1) > self.cfg.max_reproj_px)
                    ok[jb[bad]] = False
            for lid, x in zip(todo_ids[ib][ok], X[ok], strict=True):
                self.landmarks[int(lid)] = x
            done[ib[ok]] = True

    def _bundle_adjust(self) -> None:
        win = self._window()
        for kf in [kf for kf in self._factors if kf not in win]:
            del self._factors[kf]
        if len(win) >= 3 and self._optimise(win, self.landmarks, self.cfg.max_ba_landmarks, self.cfg.ba_iterations,
                                            reuse=True):
            self.counts["ba_runs"] += 1

    def _optimise(self, kfs: list[int], landmarks: dict[int, np.ndarray], max_landmarks: int,
                  iterations: int, ranges: list[tuple[int, int, float, float]] = (), reuse: bool = False) -> bool:
        """Bundle-adjust keyframes ``kfs`` (the first two held) and their landmarks, in place.

        ``ranges``: optional ``(kf_a, kf_b, distance, sigma)`` soft constraints on the
        distance between two keyframe centres (map units). ``reuse``: keep the projection
        factors made for the next call (the sliding window).
        """
        import gtsam

        cfg = self.cfg
        have = np.fromiter(landmarks.keys(), np.int64, len(landmarks))
        # every observation of a landmark in these keyframes: (landmark, keyframe index, pixel)
        o_lid, o_j, o_p = [], [], []
        for j, kf in enumerate(kfs):
            ids, pts = self.kf_obs[kf]
            m = np.isin(ids, have)
            o_lid.append(ids[m].astype(np.int64))
            o_j.append(np.full(int(m.sum()), j, np.int64))
            o_p.append(np.asarray(pts, np.float64)[m])
        o_lid, o_j, o_p = np.concatenate(o_lid), np.concatenate(o_j), np.concatenate(o_p).reshape(-1, 2)
        lids, inv_idx, n_obs = np.unique(o_lid, return_inverse=True, return_counts=True)
        # landmarks seen at least twice, most observed first (ties by id), at most max_landmarks
        order = np.lexsort((lids, -n_obs))
        order = order[n_obs[order] >= 2][:max_landmarks]
        if len(order) < cfg.min_pnp_inliers:
            return False
        rank = np.full(len(lids), -1, np.int64)
        rank[order] = np.arange(len(order))
        r = rank[inv_idx]
        sel = np.flatnonzero(r >= 0)
        sel = sel[np.lexsort((o_j[sel], r[sel]))]  # by landmark rank, then keyframe order
        cand = lids[order].tolist()
        o_lid, o_j, o_p, o_rank = o_lid[sel], o_j[sel], o_p[sel], r[sel]
        if self._gtsam is None:
            self._gtsam = (gtsam.Cal3_S2(self.K[0, 0], self.K[1, 1], 0.0, self.K[0, 2], self.K[1, 2]),
                           gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k),
                                                          gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma)))
        K, noise = self._gtsam
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        xk = [gtsam.symbol("x", kf) for kf in kfs]
        tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        for j, kf in enumerate(kfs):
            v.insert(xk[j], gtsam.Pose3(self.poses[kf]))
            if j < 2:
                g.add(gtsam.PriorFactorPose3(xk[j], gtsam.Pose3(self.poses[kf]), tight))
        pos = {kf: j for j, kf in enumerate(kfs)}
        for a, b, dist, sigma in ranges:
            g.add(gtsam.RangeFactorPose3(xk[pos[a]], xk[pos[b]], float(dist),
                                         gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))))
        lkey = {lid: gtsam.symbol("l", lid) for lid in cand}
        for lid in cand:
            v.insert(lkey[lid], landmarks[lid])
        Factor = gtsam.GenericProjectionFactorCal3_S2
        made = [self._factors.setdefault(kf, {}) if reuse else {} for kf in kfs]
        for i, (lid, j) in enumerate(zip(o_lid.tolist(), o_j.tolist(), strict=True)):
            f = made[j].get(lid)
            if f is None:
                f = made[j][lid] = Factor(o_p[i], noise, xk[j], lkey[lid], K)
            g.add(f)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(iterations)
        try:
            res = gtsam.LevenbergMarquardtOptimizer(g, v, params).optimize()
        except RuntimeError as e:  # indeterminant system: keep the current estimate
            log.debug("bundle adjustment failed: %s", e)
            return False
        for j, kf in enumerate(kfs):
            self.poses[kf] = res.atPose3(xk[j]).matrix()
        # all points at once (gtsam returns them by key, so by landmark id), in ``cand``'s order
        by_id = np.asarray(gtsam.utilities.extractPoint3(res), np.float64).reshape(-1, 3)
        X_cand = by_id[np.argsort(np.argsort(lids[order]))]
        for lid, x in zip(cand, X_cand, strict=True):
            landmarks[lid] = x
        # drop landmarks that no longer fit (all observations checked at once)
        X_obs = X_cand[o_rank]
        bad = np.zeros(len(o_lid), bool)
        for j, kf in enumerate(kfs):
            s = o_j == j
            if s.any():
                uv, z = project(self.K, self.poses[kf], X_obs[s])
                bad[s] = (z <= 0) | (np.linalg.norm(uv - o_p[s], axis=1) > 2 * cfg.max_reproj_px)
        for lid in set(o_lid[bad].tolist()):
            del landmarks[lid]
        return True

    def _prune(self, k: int) -> None:
        keep = set(self._window()) | {k, k - 1}
        if self.ref is not None:
            keep |= set(range(self.ref, k + 1))
        for f in [f for f in self.obs if f not in keep]:
            del self.obs[f]

    # ------------------------------------------------------------------ results
    def finish(self) -> VOResult:
        self.all_landmarks.update(self.landmarks)
        if self.cfg.final_ba:
            for seg in self.segments:
                budget = max(self.cfg.final_max_landmarks, self.cfg.final_landmarks_per_kf * len(seg))
                ranges = []
                if self._height_ref is not None and self.cfg.final_range_sigma > 0:
                    for a, b in zip(seg[:-1], seg[1:], strict=True):
                        dist = float(np.linalg.norm(self.poses[b][:3, 3] - self.poses[a][:3, 3]))
                        if dist > 1e-6:
                            ranges.append((a, b, dist, self.cfg.final_range_sigma * dist))
                if len(seg) >= 3 and self._optimise(seg, self.all_landmarks, budget, self.cfg.final_ba_iterations,
                                                    ranges):
                    self.counts["final_ba_runs"] = self.counts.get("final_ba_runs", 0) + 1
        self.landmarks = self.all_landmarks
        n = len(self.frames)
        poses = np.zeros((n, 4, 4))
        for k in range(n):
            if k in self.poses and (k in self.kfs or k not in self.rel):
                poses[k] = self.poses[k]
            elif k in self.rel:
                kf, rel = self.rel[k]
                poses[k] = self.poses[kf] @ rel
            else:
                poses[k] = self.frames[k]["causal"]
        lids = np.array(sorted(self.landmarks), np.int64)
        lm = np.array([self.landmarks[i] for i in lids], np.float64).reshape(-1, 3)
        flags = np.array([f["flag"] for f in self.frames], np.int8)
        counts = dict(self.counts)
        for code, name in FLAG_NAMES.items():
            counts[f"frames_{name}"] = int((flags == code).sum())
        return VOResult(
            poses=poses,
            causal=np.stack([f["causal"] for f in self.frames]) if n else np.zeros((0, 4, 4)),
            flags=flags,
            n_tracked=np.array([f["n_tracked"] for f in self.frames], np.int32),
            n_inliers=np.array([f["n_inliers"] for f in self.frames], np.int32),
            keyframe=np.isin(np.arange(n), self.kfs),
            landmark_ids=lids, landmarks=lm, counts=counts,
            road_height_causal=np.array(self.road_heights, np.float64),
        )


def run_vo(frames_tracks, K: np.ndarray, dist: np.ndarray | None = None, cfg: VOConfig = VOConfig(),
           pitch_rad: float | None = None) -> VOResult:
    """Run VO over an iterable of ``(ids (M,), pts (M, 2))`` per frame; ``pitch_rad`` the camera
    pitch (rad, positive down) when known (road heights and the ground-plane scale hold)."""
    vo = MonoVO(K, dist, cfg, pitch_rad=pitch_rad)
    for k, (ids, pts) in enumerate(frames_tracks):
        vo.process(k, ids, pts)
    return vo.finish()
