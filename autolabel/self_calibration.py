"""The focal length of an uncalibrated camera, estimated from its own tracks by bundle adjustment.

A dash-cam video rarely comes with a calibration. With square pixels, no skew and the
principal point at the image centre, the one unknown is the focal length ``f`` (pixels).
This module estimates it the way a structure-from-motion tool does: run the VO with a
guess, then bundle-adjust its keyframe poses and landmarks over all their observations
with ``f`` as one more shared unknown (gtsam's ``Cal3f`` under ``GeneralSFMFactor2``);
run the VO again with the new ``f`` (its keyframes, triangulations and outlier tests
depend on it) and repeat until ``f`` moves by less than ``tol_rel`` or its standard
deviation.

Why many views and not two: two-view costs (Mendonça–Cipolla, the epipolar error of the
essential matrix fitted at each focal length) are degenerate for a camera that moves over
the road plane, whose optical axes stay in one plane (Newsam, Huynh, Brooks and Pan,
1996); on KITTI 06 and on synthetic turns their minima scattered from 40 to 130 degrees
of field of view. A bundle adjustment over tens of keyframes sees the same points from
many poses with the small pitch and yaw changes of real driving, and on KITTI 06's
nearly straight 59 m (1.3 degrees of yaw in all) it lands within about 2 % of the
published focal length from guesses of 55, 70 and 90 degrees of field of view, with a
marginal standard deviation of about 3.5 % (measured for this module; the bench group
``real`` holds the figure).

The standard deviation is the adjustment's own (its marginal covariance for ``f``): it
knows the pixel noise, not the bias of the VO's map it starts from. On KITTI 06 the error
is within it (14 px against 21); on a synthetic drive (seed 1, 150 frames, 512x256) the
estimate was 1.6 % long, five of its standard deviations. Read it as a floor on the error.

The estimate is accepted only when it is determined: the marginal standard deviation of
``f`` (scaled by the measured reprojection error when that exceeds the assumed pixel
noise) under ``max_sigma_rel`` of ``f``, the rounds converged, and the field of view it
implies is one a pinhole model can stand for. Otherwise the caller keeps its prior and
says so; :class:`FocalEstimate` records which and why.

Which frames: the first window of ``max_frames`` frames in which the camera moves (at least
half its frames with a median track displacement over ``moving_px`` from the frame before),
looking through up to ``max_windows`` windows; failing that, the window that moved most,
when it moved in at least ``min_moving_frames`` frames. A dash-cam recording often starts
parked (at a light, leaving a car park): the frames of a parked car hold no parallax, and
an estimate over them alone would keep the prior for the whole drive. The tracks may come
lazily (an iterator), so a caller that tracks only for this pays only for the windows read.
A window of at least ``2 * coarse_frames`` frames is first estimated over its first
``coarse_frames`` (a few cheap rounds) and then, from there, over all of it: from the prior
a round over many keyframes moves ``f`` only part of the way, and five rounds did not
converge over 400 synthetic frames.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import sys
import tempfile
from dataclasses import asdict, dataclass, field

import numpy as np

from autolabel.two_view import common_tracks
from autolabel.vo import run_vo
from autolabel.vo_config import VOConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SelfCalibConfig:
    max_frames: int = 400  # frames one estimate uses (a window); the VO then runs on all
    max_windows: int = 5  # windows of max_frames looked through for one where the camera moves
    moving_px: float = 0.5  # a frame moves when its tracks' median displacement from the last exceeds this (px)
    min_moving_frames: int = 20  # fewer moving frames than this in every window: not tried (2 s at 10 Hz)
    coarse_frames: int = 100  # a window of at least twice this starts from an estimate over its first ones
    max_rounds: int = 5  # VO + bundle adjustment rounds
    tol_rel: float = 0.005  # converged when f moves by less than this fraction (or its sigma) in a round
    max_landmarks: int = 3000  # the landmarks seen in most keyframes
    min_views: int = 3  # keyframes a landmark must be seen in
    min_keyframes: int = 8
    pixel_sigma: float = 1.0  # pixels
    huber_k: float = 1.5  # in units of pixel_sigma
    iterations: int = 50  # Levenberg-Marquardt iterations per round
    max_sigma_rel: float = 0.08  # accepted when the standard deviation of f is under this fraction of f
    hfov_range_deg: tuple[float, float] = (20.0, 170.0)


@dataclass
class FocalEstimate:
    """The outcome: ``fx`` (pixels, the estimate when ``accepted``, else the prior) and how it was made."""

    fx: float
    prior_fx: float
    accepted: bool
    sigma_px: float  # marginal standard deviation of the last round's f, pixels (nan when unknown)
    reason: str  # why it was accepted or not, one line
    rounds: list[dict] = field(default_factory=list)  # per round: fx_in, fx_out, sigma_px, keyframes, ...
    estimate_fx: float = math.nan  # the last round's f even when not accepted
    window: list[int] = field(default_factory=list)  # [first, last] frame index of the tracks it used

    def to_dict(self) -> dict:
        """As plain JSON values: NaN (unknown) becomes None, which every JSON reader accepts."""
        def plain(x):
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: plain(v) for k, v in x.items()}
            if isinstance(x, list):
                return [plain(v) for v in x]
            return x

        return plain(asdict(self))


@contextlib.contextmanager
def _console_to_log(what: str):
    """Catch what C++ code writes to the process's standard output (file descriptor 1) while
    the block runs: gtsam's ``GeneralSFMFactor`` prints one line for every point that falls
    behind a camera during an adjustment (a thousand lines on one synthetic window), which would
    flood a terminal, a progress bar or a build log. Those lines become one debug record with
    their count; anything else written meanwhile goes back to standard output."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
    lines = text.splitlines()
    behind = sum("CheiralityException" in ln for ln in lines)
    if behind:
        log.debug("%s: %d observations fell behind their camera during the adjustment", what, behind)
    other = "\n".join(ln for ln in lines if "CheiralityException" not in ln)
    if other:
        sys.stdout.write(other + "\n")
        sys.stdout.flush()


def refine_focal(frames_tracks: list, res, K: np.ndarray, cfg: SelfCalibConfig = SelfCalibConfig()) -> dict:
    """Bundle-adjust the keyframes of VO result ``res`` (run with intrinsics ``K``, 3x3 pixels)
    with the focal length free; ``frames_tracks`` the ``(ids (M,), pts (M, 2))`` per frame the
    VO ran on. Returns ``{"fx", "sigma_px", "keyframes", "landmarks", "observations",
    "rms_px"}`` (``fx`` nan when there is too little to adjust)."""
    with _console_to_log("self-calibration"):
        return _refine_focal(frames_tracks, res, K, cfg)


def _refine_focal(frames_tracks: list, res, K: np.ndarray, cfg: SelfCalibConfig) -> dict:
    import gtsam

    f0, cx, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 2])
    out = {"fx": math.nan, "sigma_px": math.nan, "keyframes": 0, "landmarks": 0, "observations": 0,
           "rms_px": math.nan}
    poses = res.poses
    kfs = np.flatnonzero(res.keyframe & res.valid & np.isfinite(poses).all((1, 2)))
    out["keyframes"] = int(len(kfs))
    if len(kfs) < cfg.min_keyframes:
        return out
    lm = {int(i): np.asarray(X, np.float64) for i, X in zip(res.landmark_ids.tolist(), res.landmarks, strict=True)}
    views: dict[int, int] = {}
    for k in kfs:
        for i in frames_tracks[k][0].tolist():
            if i in lm:
                views[i] = views.get(i, 0) + 1
    keep = [i for i, c in views.items() if c >= cfg.min_views]
    keep = set(sorted(keep, key=lambda i: (-views[i], i))[:cfg.max_landmarks])
    out["landmarks"] = len(keep)
    if len(keep) < 20:
        return out

    def graph(obs, drop=frozenset()):
        g = gtsam.NonlinearFactorGraph()
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k),
                                               gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma))
        # gauge: the first keyframe fixed, the distance to the last one fixed (monocular scale)
        a, b = kfs[0], kfs[-1]
        g.add(gtsam.PriorFactorPose3(gtsam.symbol("x", a), gtsam.Pose3(poses[a]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        g.add(gtsam.RangeFactorPose3(gtsam.symbol("x", a), gtsam.symbol("x", b), d,
                                     gtsam.noiseModel.Isotropic.Sigma(1, 1e-3 * max(d, 1e-9))))
        for n, (k, i, p) in enumerate(obs):
            if n not in drop:
                g.add(gtsam.GeneralSFMFactor2Cal3f(p, noise, gtsam.symbol("x", k), gtsam.symbol("l", i), C))
        return g

    d = float(np.linalg.norm(poses[kfs[-1]][:3, 3] - poses[kfs[0]][:3, 3]))  # gauge: this distance held
    C = gtsam.symbol("k", 0)
    v = gtsam.Values()
    v.insert(C, gtsam.Cal3f(f0, cx, cy))
    for k in kfs:
        v.insert(gtsam.symbol("x", int(k)), gtsam.Pose3(poses[k]))
    for i in keep:
        v.insert(gtsam.symbol("l", i), gtsam.Point3(*lm[i]))
    obs = [(int(k), i, np.asarray(p, np.float64)) for k in kfs
           for i, p in zip(frames_tracks[k][0].tolist(), frames_tracks[k][1], strict=True) if i in keep]
    out["observations"] = len(obs)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.iterations)
    try:
        r = gtsam.LevenbergMarquardtOptimizer(graph(obs), v, params).optimize()
    except RuntimeError as e:  # indeterminant system or a point behind a camera at the start
        log.debug("focal bundle adjustment failed: %s", e)
        return out
    # the covariance needs every factor to linearise: drop observations whose point ended behind
    # its camera or that the Huber loss treats as outliers (> 4 sigma), and settle once more
    bad, sq = set(), []
    for n, (k, i, p) in enumerate(obs):
        X = r.atPoint3(gtsam.symbol("l", i))
        cam = gtsam.PinholeCameraCal3f(r.atPose3(gtsam.symbol("x", k)), r.atCal3f(C))
        try:
            e = float(np.linalg.norm(cam.project(X) - p))
        except RuntimeError:
            bad.add(n)
            continue
        if not np.isfinite(e) or e > 4 * cfg.huber_k * cfg.pixel_sigma:
            bad.add(n)
        else:
            sq.append(e * e)
    out["fx"] = float(r.atCal3f(C).fx())
    out["rms_px"] = float(math.sqrt(np.mean(sq))) if sq else math.nan
    left: dict[int, int] = {}
    for n, (_k, i, _p) in enumerate(obs):
        if n not in bad:
            left[i] = left.get(i, 0) + 1
    bad |= {n for n, (_k, i, _p) in enumerate(obs) if left.get(i, 0) < 2}  # a point one view cannot place
    try:
        g = graph(obs, frozenset(bad))
        params.setMaxIterations(10)
        r = gtsam.LevenbergMarquardtOptimizer(g, r, params).optimize()
        out["fx"] = float(r.atCal3f(C).fx())
        # a keyframe that sees few of the kept landmarks, or a far point seen over a short
        # baseline, leaves the information matrix singular (the optimiser's damping hides it,
        # the covariance does not): weak priors on every pose (1 rad, the path's length) and
        # point (10 path lengths) keep it invertible without informing f
        span = max(float(np.linalg.norm(np.diff(poses[kfs][:, :3, 3], axis=0), axis=1).sum()), 1e-9)
        weak = gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.0, 1.0, span, span, span]))
        for k in kfs:
            g.add(gtsam.PriorFactorPose3(gtsam.symbol("x", int(k)), r.atPose3(gtsam.symbol("x", int(k))), weak))
        far = gtsam.noiseModel.Isotropic.Sigma(3, 10 * span)  # and on points seen from nearly one place
        for i in keep:
            g.add(gtsam.PriorFactorPoint3(gtsam.symbol("l", i), r.atPoint3(gtsam.symbol("l", i)), far))
        cov = gtsam.Marginals(g, r).marginalCovariance(C)
        out["sigma_px"] = float(math.sqrt(cov[0, 0])) * max(1.0, out["rms_px"] / cfg.pixel_sigma)
    except RuntimeError as e:
        log.debug("focal covariance failed: %s", e)
    return out


def frame_motion_px(frames_tracks, previous=None) -> np.ndarray:
    """The median displacement (pixels) of each frame's tracks from the frame before, (N,),
    for ``frames_tracks`` (``(ids (M,), pts (M, 2))`` per frame); ``previous`` is the frame before
    the first one (None: the first frame reads 0). A frame sharing fewer than 8 tracks with
    the one before (black, a cut) reads 0."""
    out = np.zeros(len(frames_tracks))
    for k, (ids, pts) in enumerate(frames_tracks):
        if previous is not None:
            common, p0, p1 = common_tracks(previous[0], previous[1], ids, pts)
            if len(common) >= 8:
                d = np.asarray(p1, np.float64) - np.asarray(p0, np.float64)
                out[k] = float(np.median(np.sqrt((d * d).sum(1))))
        previous = (ids, pts)
    return out


def moving_window(frames_tracks, cfg: SelfCalibConfig = SelfCalibConfig()) -> tuple[int, list, int, int]:
    """The window of tracks the focal length is estimated from (see the module's docstring):
    ``(first frame index, its tracks (list), frames in it that move, frames looked at)``. The
    tracks ``frames_tracks`` are read in windows of ``max_frames`` and no further than needed."""
    it = iter(frames_tracks)
    best_start, best_win, best_moving = 0, [], 0
    previous, seen = None, 0
    for _ in range(cfg.max_windows):
        win = list(itertools.islice(it, cfg.max_frames))
        if not win:
            break
        moving = int((frame_motion_px(win, previous) > cfg.moving_px).sum())
        if moving > best_moving or not best_win:
            best_start, best_win, best_moving = seen, win, moving
        seen += len(win)
        if moving >= len(win) / 2:
            break
        previous = win[-1]
    return best_start, best_win, best_moving, seen


def field_of_view_deg(width: int, f: float) -> float:
    """Horizontal field of view (degrees) of a pinhole camera ``width`` pixels wide with focal
    length ``f`` (pixels); nan for a focal length that is not a positive number."""
    return math.degrees(2 * math.atan(width / 2 / f)) if np.isfinite(f) and f > 0 else math.nan


def _tolerance(last: dict, f: float, cfg: SelfCalibConfig) -> float:
    # converged when the step is small or within the estimate's own noise: a VO run again with
    # a slightly different f picks other keyframes and landmarks, so rounds scatter by up to
    # about sigma (KITTI 06's 51 frames with a rolling shutter, OpenCV 5.1: still 1.5 % apart
    # after five rounds with sigma 3 %, so the sigma / 2 this once asked for kept the prior)
    return max(cfg.tol_rel, last["sigma_px"] / f) if np.isfinite(last["sigma_px"]) else cfg.tol_rel


def _rounds(seq: list, K_prior: np.ndarray, f: float, vo: VOConfig, pitch_rad, cfg: SelfCalibConfig,
            stage: str) -> tuple[float, list[dict], dict, float]:
    """Rounds of VO with focal length ``f`` (px) and the adjustment over tracks ``seq``, until
    converged or ``max_rounds``: ``(f, the rounds, the last adjustment, the last relative step)``;
    ``f`` nan when there was too little to adjust."""
    rounds, last, step = [], None, math.inf
    for _ in range(cfg.max_rounds):
        K = np.array(K_prior, np.float64)
        K[0, 0] = K[1, 1] = f
        res = run_vo(seq, K, cfg=vo, pitch_rad=pitch_rad)
        last = refine_focal(seq, res, K, cfg)
        log.info("self-calibration %s round %d (%d frames): fx %.1f -> %.1f +- %.1f px (%d keyframes, %d landmarks)",
                 stage, len(rounds) + 1, len(seq), f, last["fx"], last["sigma_px"], last["keyframes"],
                 last["landmarks"])
        rounds.append({"stage": stage, "frames": len(seq), "fx_in": f,
                       **{k: last[k] for k in ("fx", "sigma_px", "keyframes", "landmarks", "observations",
                                               "rms_px")}})
        if not np.isfinite(last["fx"]) or last["fx"] <= 0:
            return math.nan, rounds, last, step
        step = abs(last["fx"] - f) / f
        f = last["fx"]
        if step < _tolerance(last, f, cfg):
            break
    return f, rounds, last, step


def self_calibrate(frames_tracks, K_prior: np.ndarray, width: int, vo: VOConfig = VOConfig(),
                   pitch_rad: float | None = None, cfg: SelfCalibConfig = SelfCalibConfig()) -> FocalEstimate:
    """Estimate the focal length (pixels) of a camera ``width`` pixels wide from its tracks
    ``frames_tracks`` (``(ids, pts)`` per frame, a list or an iterator read no further than needed),
    starting from the prior intrinsics ``K_prior`` (3x3, principal point kept); the VO runs with
    ``vo`` and ``pitch_rad`` (rad, positive down; None unknown). Returns the estimate, or the
    prior with the reason it was kept."""
    prior = float(K_prior[0, 0])
    start, seq, moving, seen = moving_window(frames_tracks, cfg)
    if moving < cfg.min_moving_frames:
        return FocalEstimate(prior, prior, False, math.nan,
                             f"too little motion: {moving} of the first {seen} frames move more than "
                             f"{cfg.moving_px:g} px (a parked car?), {cfg.min_moving_frames} needed")
    window = [start, start + len(seq) - 1]
    frames = f"frames {window[0]}-{window[1]}"
    f, rounds = prior, []
    # a long window first from its first coarse_frames: each round moves f only part of the way
    # (the VO's map, built with the wrong f, absorbs much of the error), and more so the more
    # keyframes hold the map (synthetic seed 2, 400 frames: 366 -> 350 -> 311 -> 282 -> 261 ->
    # 255 px in five rounds, so not converged); the short window gets near in a few cheap rounds
    # and the whole window then starts there
    if len(seq) >= 2 * cfg.coarse_frames:
        fc, coarse, _, _ = _rounds(seq[:cfg.coarse_frames], K_prior, f, vo, pitch_rad, cfg, "coarse")
        rounds += coarse
        if cfg.hfov_range_deg[0] <= field_of_view_deg(width, fc) <= cfg.hfov_range_deg[1]:
            f = fc
    n_coarse = len(rounds)
    f, fine, last, step = _rounds(seq, K_prior, f, vo, pitch_rad, cfg, "window")
    rounds += fine
    if not np.isfinite(f):
        return FocalEstimate(prior, prior, False, math.nan,
                             f"too little to adjust over {frames} (round {len(rounds)}: {last['keyframes']} "
                             f"keyframes, {last['landmarks']} landmarks seen {cfg.min_views}+ times)", rounds,
                             window=window)
    tol = _tolerance(last, f, cfg)
    sigma = last["sigma_px"]
    hfov = field_of_view_deg(width, f)
    if not (cfg.hfov_range_deg[0] <= hfov <= cfg.hfov_range_deg[1]):
        why, ok = f"the estimate ({hfov:.1f} deg field of view) is outside {cfg.hfov_range_deg}", False
    elif not np.isfinite(sigma):
        why, ok = "its uncertainty could not be computed", False
    elif sigma > cfg.max_sigma_rel * f:
        why, ok = (f"undetermined: standard deviation {sigma:.1f} px is over {cfg.max_sigma_rel:.0%} of "
                   f"{f:.1f} px (too little rotation or parallax)"), False
    elif step >= tol:
        why, ok = f"not converged in {cfg.max_rounds} rounds over {frames} (last step {step:.1%})", False
    else:
        first = f" after {n_coarse} over its first {cfg.coarse_frames}" if n_coarse else ""
        why, ok = (f"bundle adjustment with the focal length free, {len(fine)} rounds over {frames}{first} "
                   f"({moving} moving): {f:.1f} +- {sigma:.1f} px ({hfov:.1f} deg field of view)"), True
    return FocalEstimate(f if ok else prior, prior, ok, sigma, why, rounds, estimate_fx=f, window=window)
