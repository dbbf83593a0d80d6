"""The camera a recording without a calibration file is assumed to have, and how that is recorded.

A dash-cam or phone video rarely comes with a calibration. Rather than refusing it, the
``video`` source assumes a pinhole camera with square pixels, the principal point at the
image centre, no lens distortion and a stated horizontal field of view, and (unless
told) a camera height above the road. Every stage downstream works with it; the
trajectory comes out in metres through the camera-height scale, the camera pitch is
estimated from the road plane by the pose graph.

The prior is where an uncalibrated recording starts, not where it stays:
:func:`self_calibrated` estimates the focal length from the recording's own tracks
(:mod:`autolabel.self_calibration`: rounds of VO and a bundle adjustment with the focal
length free) and keeps the prior only when the video cannot determine it (a parked car, a
few frames, too little parallax), saying why. Two-view estimates were tried first and do not
work on driving: on the first five seconds of KITTI 06 (nearly straight) the self-calibration
cost of Mendonça and Cipolla changes by about 2 % over focal lengths from 0.6x to 1.7x the
true one, and a camera that yaws while it moves over the road keeps its optical axes in one
plane, a critical motion for two views (Newsam, Huynh, Brooks and Pan, 1996). The bundle
adjustment over tens of keyframes is what determines it. The prior and the estimate are
stated, loud and overridable (``hfov=``, ``height_m=``, or a calibration file), and the card
says which recordings use which.

The defaults: a 70 degree horizontal field of view is a phone's main camera filming
16:9 landscape (about 26 mm equivalent focal length; many phone dash-cam apps use it),
inside the range of dash-cams once their fish-eye edges are cropped; 1.3 m is a camera
behind the windscreen of a passenger car.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

from pipelines.contracts.camera import CameraModel

log = logging.getLogger(__name__)

PRIOR_HFOV_DEG = 70.0  # horizontal field of view assumed without a calibration, degrees
PRIOR_HEIGHT_M = 1.3  # camera height above the road assumed without one, metres
HFOV_RANGE_DEG = (20.0, 170.0)  # what a pinhole model can stand for


def focal_from_hfov(width: int, hfov_deg: float) -> float:
    """Focal length in pixels of a pinhole camera ``width`` pixels wide seeing ``hfov_deg`` across."""
    return width / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)


def prior_camera(width: int, height: int, hfov_deg: float = PRIOR_HFOV_DEG) -> CameraModel:
    """The assumed camera of ``width x height`` pixel frames: square pixels, centred principal
    point (pixel-centre convention: ``(width - 1) / 2``), no distortion, ``hfov_deg`` across."""
    f = focal_from_hfov(width, hfov_deg)
    return CameraModel(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width),
                       height=int(height))


def prior_record(width: int, hfov_deg: float, hfov_given: bool, height_m: float | None,
                 height_given: bool, how: str | None = None) -> dict:
    """What the recording's ``calibration`` entry says about an assumed camera: the source
    of the intrinsics and of the height (``prior`` or ``spec``), the values and how they were
    made (``how``: the source's own words for the intrinsics, e.g. why it has no calibration)."""
    f = focal_from_hfov(width, hfov_deg)
    out = {"intrinsics": {
        "source": "spec" if hfov_given else "prior", "hfov_deg": float(hfov_deg), "fx": f,
        "how": how or ((f"hfov={hfov_deg:g} from the spec" if hfov_given else
                        f"no calibration file: assumed {hfov_deg:g} deg horizontal field of view") +
                       ", square pixels, principal point at the image centre, no distortion")}}
    if height_m is not None:
        out["height"] = {"source": "spec" if height_given else "prior", "value": float(height_m),
                         "how": f"height_m={height_m:g} from the spec" if height_given else
                         f"no calibration file: assumed {height_m:g} m above the road"}
    return out


def prior_words(calibration: dict) -> str:
    """One sentence for logs and cards: what was assumed, or '' when the file gave everything."""
    parts = []
    intr = calibration.get("intrinsics") or {}
    if intr.get("source") == "self-calibrated":
        # the +- is the adjustment's own: it knows the pixel noise, not the VO map's bias, which
        # measured far larger on synthetic (seed 1: 2.5 % off at sigma 0.3 %) and on KITTI 06's
        # windows (README): the card must not read it as a confidence interval
        parts.append(f"focal length estimated from the video, fx = {intr['fx']:.1f} +- {intr['fx_sigma_px']:.1f} px "
                     f"({intr['hfov_deg']:.1f} deg horizontal field of view; no calibration file; the +- counts "
                     f"pixel noise only, not the bias of the odometry's map, which reached 2.5-3.8 % on 5-30 s "
                     f"test clips and 18 % on a 4 s one)")
    elif intr.get("source") in ("prior", "spec"):
        parts.append(f"intrinsics from a {intr['hfov_deg']:g} deg horizontal field of view "
                     f"({'given in the spec' if intr['source'] == 'spec' else 'assumed, no calibration file'}; "
                     f"fx = {intr['fx']:.1f} px)")
        if intr.get("self_calibration"):
            parts[-1] += f"; not estimated from the video: {intr['self_calibration']['reason']}"
    ht = calibration.get("height") or {}
    if ht.get("source") in ("prior", "spec"):
        parts.append(f"camera height {ht['value']:g} m ({'given in the spec' if ht['source'] == 'spec' else 'assumed'})")
    return "; ".join(parts)


_TOLD: set[str] = set()  # sources whose assumed camera this process has warned about


def announce(where: Path, msg: str, report, loud: bool = True) -> None:
    """Say that ``where`` (a video, a recording folder) has an assumed camera: a warning the
    first time in this process (the registry and each stage open a recording again), debug
    after, and always a note in the recording's ``report`` (manifest, card)."""
    key = str(Path(where).resolve())
    log.log(logging.WARNING if loud and key not in _TOLD else logging.DEBUG, "%s: %s", where, msg)
    _TOLD.add(key)
    report.notes.append(msg)


MAX_SELF_CALIB_INTERVAL_S = 0.2  # frames further apart than this (under 5 Hz) are not self-calibrated


def too_sparse_to_self_calibrate(timestamps_ns) -> str | None:
    """Why frames at ``timestamps_ns`` (ns) are not self-calibrated (more than
    ``MAX_SELF_CALIB_INTERVAL_S`` apart), or None when they are at video rate."""
    import numpy as np

    if timestamps_ns is None or len(timestamps_ns) < 2:
        return None
    dt = float(np.median(np.diff(np.asarray(timestamps_ns, np.int64)))) / 1e9
    if dt <= MAX_SELF_CALIB_INTERVAL_S:
        return None
    return (f"frames {dt:.2f} s apart: the focal length is estimated from video-rate frames "
            f"(at most {MAX_SELF_CALIB_INTERVAL_S:g} s apart) only")


def self_calibrated(rec_id: str, frames_tracks: list, camera: CameraModel, calibration: dict, vo=None,
                    pitch_rad: float | None = None, timestamps_ns=None) -> tuple[CameraModel, dict]:
    """The camera of a recording whose intrinsics are the prior (``calibration["intrinsics"]
    ["source"] == "prior"``), its focal length estimated from the recording's tracks ``frames_tracks``
    (``(ids (M,), pts (M, 2))`` per frame, pixels; a list or an iterator, read only as far as the
    first window in which the camera moves) (:mod:`autolabel.self_calibration`), and the
    calibration record saying how. When the
    estimate is not determined (too short, too straight, a parked car) the prior stays, a
    warning says why and the record keeps it (``intrinsics.self_calibration``). Other cameras
    (a file, a stated field of view) are returned unchanged. ``timestamps_ns`` (the tracked
    frames' times): frames more than ``MAX_SELF_CALIB_INTERVAL_S`` apart (a 1 Hz image
    sequence such as CamVid's) are not tried: tracks across a second of driving are not
    reliable enough, and on CamVid's drives such estimates disagreed by 50 %."""
    from dataclasses import replace

    from autolabel.self_calibration import field_of_view_deg, self_calibrate
    from autolabel.vo_config import VOConfig, vo_settings

    intr = dict(calibration.get("intrinsics") or {})
    if intr.get("source") != "prior":
        return camera, calibration
    why = too_sparse_to_self_calibrate(timestamps_ns)
    if why is not None:
        log.warning("%s: %s; keeping the assumed %g deg field of view", rec_id, why,
                    intr.get("hfov_deg", PRIOR_HFOV_DEG))
        return camera, {**calibration, "intrinsics": {**intr, "self_calibration": {
            "accepted": False, "reason": why, "prior_fx": camera.fx, "rounds": []}}}
    cfg, pitch = vo_settings(vo or VOConfig(), pitch_rad)
    est = self_calibrate(frames_tracks, camera.K, camera.width, cfg, pitch)
    record = {k: v for k, v in est.to_dict().items() if k != "fx"}
    out = dict(calibration)
    if not est.accepted:
        log.warning("%s: the focal length could not be estimated from the video (%s); keeping the assumed "
                    "%g deg field of view (fx = %.1f px). State yours with hfov= or a calibration file.",
                    rec_id, est.reason, intr.get("hfov_deg", PRIOR_HFOV_DEG), camera.fx)
        out["intrinsics"] = {**intr, "self_calibration": record}
        return camera, out
    hfov = field_of_view_deg(camera.width, est.fx)
    log.warning("%s: no calibration file: focal length estimated from the video, fx = %.1f +- %.1f px "
                "(%.1f deg field of view; the prior was %g deg)", rec_id, est.fx, est.sigma_px, hfov,
                intr.get("hfov_deg", PRIOR_HFOV_DEG))
    out["intrinsics"] = {"source": "self-calibrated", "fx": est.fx, "fx_sigma_px": est.sigma_px,
                         "hfov_deg": hfov, "prior_hfov_deg": intr.get("hfov_deg"),
                         "how": est.reason + "; square pixels, principal point at the image centre, no distortion",
                         "self_calibration": record}
    return replace(camera, fx=est.fx, fy=est.fx), out
