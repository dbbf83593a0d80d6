"""The camera a recording without a calibration file is assumed to have, and how that is recorded.

A dash-cam or phone video rarely comes with a calibration. Rather than refusing it, the
``video`` source assumes a pinhole camera with square pixels, the principal point at the
image centre, no lens distortion and a stated horizontal field of view, and (unless
told) a camera height above the road. Every stage downstream works with it; the
trajectory comes out in metres through the camera-height scale, the camera pitch is
estimated from the road plane by the pose graph.

Why a prior and not a focal length estimated from the video: with the principal point
known, the focal length is observable from image motion only through the camera's
*rotation* (a purely translating camera produces the same tracks for every focal
length). Driving is mostly forward translation with a small yaw; on the first five
seconds of KITTI 06 (nearly straight) the two-view self-calibration cost of
Mendonça and Cipolla changes by about 2 % over focal lengths from 0.6x to 1.7x the
true one, with its minimum at 0.7x, so no estimate from such a clip can be trusted. A turn does not
rescue two-view estimates either: a camera that yaws while it moves over the road keeps its optical
axes in one plane, a critical motion for the focal length (Newsam, Huynh, Brooks and Pan, 1996). In a
simulation with 10 degrees of yaw between two views and 0.3 px of noise, neither that cost nor the
epipolar error of the essential matrix fitted at each focal length had its minimum near the true one.
The prior is stated, loud and overridable (``hfov=``, ``height_m=``, or a calibration file), and the card says
which recordings use it.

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
    if intr.get("source") in ("prior", "spec"):
        parts.append(f"intrinsics from a {intr['hfov_deg']:g} deg horizontal field of view "
                     f"({'given in the spec' if intr['source'] == 'spec' else 'assumed, no calibration file'}; "
                     f"fx = {intr['fx']:.1f} px)")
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
