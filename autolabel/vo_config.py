"""Settings of the monocular VO (:class:`VOConfig`) and the rule for a camera whose pitch
may be unknown (:func:`vo_settings`). Apart from :mod:`autolabel.vo` so the build's
config and the CLI read them without importing OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class VOConfig:
    # RANSAC threshold (pixels) and confidence of the essential matrix and PnP.
    ransac_px: float = 1.0
    ransac_confidence: float = 0.999
    pnp_px: float = 2.0
    # Median track displacement (pixels, at 1000 px focal length) that makes a keyframe.
    kf_parallax_px: float = 12.0
    # Median displacement needed to initialise a map (a longer first baseline).
    init_parallax_px: float = 40.0
    # Also a keyframe when fewer than this fraction of the landmarks remain tracked.
    kf_min_tracked: float = 0.5
    # Median flow below this (pixels at 1000 px focal length) = the camera did not move.
    stationary_px: float = 0.25
    # Minimum features to do anything, inliers to accept an initialisation / a PnP pose.
    min_features: int = 30
    min_init_inliers: int = 60
    min_pnp_inliers: int = 25
    # Minimum triangulation angle (degrees) and max reprojection error (pixels) of landmarks.
    min_tri_angle_deg: float = 0.6
    max_reproj_px: float = 2.0
    # Sliding window: keyframes optimised jointly; landmarks per optimisation. More landmarks
    # hold each window's poses more firmly. On KITTI06 (10 runs, 2 % of the track ids dropped)
    # 200 / 300 / 400 / 600 gave a mean Sim(3) ATE of 0.046 / 0.035 / 0.037 / 0.031 m (worst run
    # 0.077 / 0.044 / 0.043 / 0.034 m), but a metric ATE from the camera height of 0.27 / 0.70 /
    # 0.61 / 1.66 % of the path: the road heights move with the map. 400 keeps both within the
    # issue's targets (chosen on that clip: no other real one has ground truth) for about a
    # tenth more VO time; on three synthetic seeds the worst of 15 runs went 0.87 -> 0.63 %.
    window: int = 6
    max_ba_landmarks: int = 400
    ba_iterations: int = 4
    pixel_sigma: float = 1.0
    huber_k: float = 1.345
    # Final smoothing: one batch bundle adjustment over all keyframes of each map
    # (the causal estimate never sees it).
    final_ba: bool = True
    final_ba_iterations: int = 4
    final_max_landmarks: int = 2000
    # ... and at least this many per keyframe (long recordings need more to hold the scale).
    final_landmarks_per_kf: int = 20
    # Initialisation when one motion does not explain most tracks (a big moving object):
    # fit a second essential matrix to the outliers and keep the more forward motion.
    forward_prior: bool = True
    # A frame whose tracks disagree with its pose (Sampson error > 2 px) beyond this
    # fraction is flagged DYNAMIC.
    dynamic_fraction: float = 0.3
    # Ground-plane scale: with the camera pitch known, the camera's height over the road is
    # constant, so the map's scale drift shows as a changing road height. At each keyframe
    # the window (poses and landmarks) is rescaled towards the height measured at the start
    # (median of the first ``road_scale_init`` keyframe heights) by ``road_scale_gain`` of the
    # log-ratio of it to the median of the last ``road_scale_history`` heights, when that
    # ratio is off by more than ``road_scale_deadband``.
    road_scale: bool = True
    road_scale_init: int = 3
    road_scale_history: int = 5
    road_scale_gain: float = 0.5
    road_scale_deadband: float = 0.01
    # With the scale held by the road, the final bundle adjustment keeps each keyframe-to-
    # keyframe distance of the windowed estimate within this relative sigma (soft range
    # factors): reprojections alone leave the scale free to drift back.
    final_range_sigma: float = 0.02
    # road-height landmarks must reproject within this many pixels of their track
    road_reproj_px: float = 4.0
    # Moving objects: a new landmark must also reproject within ``max_reproj_px`` in every
    # other window keyframe that saw its track (a point on an independently moving object
    # is triangulated consistently from two views, rarely from three); a landmark that is
    # off its track by more than ``strike_px`` and ``strike_rel`` times the frame's median
    # reprojection error in ``strikes`` tracked frames in a row is removed; a track whose
    # landmark was removed ``ban_after`` times is never triangulated again. (A fixed 3 px,
    # banning at once, struck ~2900 landmarks on the 51 KITTI06 frames: median ATE over
    # perturbed runs 0.12 m against 0.040 m with these settings.)
    multiview_check: bool = True
    strike_px: float = 3.0
    strike_rel: float = 3.0
    ban_after: int = 2
    strikes: int = 2
    # Also a keyframe when fewer than this many landmarks remain tracked (open terrain in a
    # sharp turn: the median parallax stays small while the map runs out of view).
    kf_min_landmarks: int = 150

    def __post_init__(self):
        if self.window < 3:
            raise ValueError(f"window={self.window}: the sliding window needs at least 3 keyframes")
        for name in ("ransac_px", "pnp_px", "kf_parallax_px", "init_parallax_px", "max_reproj_px", "pixel_sigma",
                     "huber_k", "strike_px", "road_reproj_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)}: must be positive")
        for name in ("max_ba_landmarks", "ba_iterations", "min_features", "min_init_inliers", "min_pnp_inliers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be at least 1")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError(f"ransac_confidence={self.ransac_confidence}: a probability in (0, 1)")


def vo_settings(cfg: VOConfig, pitch_rad: float | None) -> tuple[VOConfig, float]:
    """The VO configuration and pitch (rad) to run with for a camera whose pitch may be unknown (None).

    The road heights are always measured (at pitch 0 when unknown: the pose graph's scale
    needs them), but the ground-plane scale hold (``VOConfig.road_scale``) needs the real
    pitch: on KITTI06 (pitch not published) holding the scale at an assumed pitch of 0 gave a
    Sim(3) ATE of 0.40 m against 0.040 m without the hold.
    """
    if pitch_rad is None:
        return (replace(cfg, road_scale=False) if cfg.road_scale else cfg), 0.0
    return cfg, float(pitch_rad)
