"""ORB-SLAM-style camera calibration YAML, shared by the ``video`` and ``bdd`` sources.

Accepted file (OpenCV ``FileStorage`` flavour of YAML, as ORB-SLAM2/3 ship them)::

    %YAML:1.0                # optional directive line; stripped before parsing
    Camera.fx: 517.306408    # pixels
    Camera.fy: 516.469215
    Camera.cx: 318.643040
    Camera.cy: 255.313989
    Camera.k1: 0.262383      # OpenCV radial/tangential distortion
    Camera.k2: -0.953104
    Camera.p1: -0.005358
    Camera.p2: 0.002628
    Camera.k3: 1.163314      # optional, default 0
    Camera.width: 640        # pixels; optional when ``fallback_size`` is given
    Camera.height: 480
    Camera.bf: 40.0          # optional: stereo baseline (m) * fx (px)
    Camera.mount_height: 1.4 # optional: optical centre above the road, metres
    Camera.mount_pitch: 0.05 # optional: pitch, radians, positive = looking down
    Camera.fps: 30           # optional, informative

Tolerated variants: ``!!opencv-matrix`` tagged values (parsed to numpy arrays, e.g.
ORB-SLAM3's ``Tbc``); ORB-SLAM3's ``Camera1.fx`` spelling for the intrinsics and its
``Stereo.b`` (baseline in metres, turned into ``bf = b * fx``); nested mappings
(``Camera: {fx: ...}``) as well as flat dotted keys; numbers written as strings
(PyYAML reads ``1e-3`` as a string). ``Camera.type`` must be ``PinHole`` when present:
fisheye models (``KannalaBrandt8``) are not supported by :class:`CameraModel`.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.errors import CalibrationError, MissingFileError

log = logging.getLogger(__name__)

REQUIRED_KEYS: tuple[str, ...] = (
    "Camera.fx",
    "Camera.fy",
    "Camera.cx",
    "Camera.cy",
    "Camera.k1",
    "Camera.k2",
    "Camera.p1",
    "Camera.p2",
)


class _OpenCvLoader(yaml.SafeLoader):
    """SafeLoader that also understands OpenCV's ``!!opencv-matrix`` tags."""


def _construct_opencv_matrix(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.ScalarNode):  # unusual but harmless: keep the plain value
        return loader.construct_scalar(node)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    m = loader.construct_mapping(node, deep=True)
    data = m.get("data")
    if data is None:
        return m
    arr = np.asarray([float(x) for x in data], dtype=np.float64)
    rows, cols = m.get("rows"), m.get("cols")
    if rows is not None and cols is not None and int(rows) * int(cols) == arr.size:
        arr = arr.reshape(int(rows), int(cols))
    return arr


# ``!!opencv-matrix`` expands to ``tag:yaml.org,2002:opencv-matrix``.
_OpenCvLoader.add_multi_constructor("tag:yaml.org,2002:opencv-", _construct_opencv_matrix)


def _strip_directive(text: str) -> str:
    """Drop OpenCV's ``%YAML:1.0`` line (PyYAML rejects the colon form of the directive)."""
    lines = text.splitlines()
    out = []
    for i, line in enumerate(lines):
        if line.lstrip().startswith("%YAML") and all(not x.strip() for x in lines[:i]):
            continue
        out.append(line)
    return "\n".join(out) + "\n"


def parse_calibration_text(text: str, path: Path | str) -> dict[str, Any]:
    """Parse the YAML text of a calibration file into a dict (``path`` names it in errors)."""
    text = text.lstrip("\ufeff")
    try:
        doc = yaml.load(_strip_directive(text), Loader=_OpenCvLoader)
    except (yaml.YAMLError, ValueError, TypeError) as e:  # the latter two: bad matrix data
        raise CalibrationError(path, f"not a valid calibration YAML: {e}") from e
    if not isinstance(doc, dict):
        raise CalibrationError(
            path,
            "expected a YAML mapping of keys such as 'Camera.fx: 517.3', found "
            f"{type(doc).__name__}",
        )
    return doc


def _lookup(doc: dict[str, Any], key: str) -> Any:
    """Value of a dotted key, flat (``Camera.fx``) or nested (``Camera: {fx: ..}``); None if absent."""
    if key in doc:
        return doc[key]
    node: Any = doc
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _get(doc: dict[str, Any], key: str) -> Any:
    """Like :func:`_lookup`, also trying ORB-SLAM3's ``Camera1.`` spelling of ``Camera.`` keys."""
    v = _lookup(doc, key)
    if v is None and key.startswith("Camera."):
        v = _lookup(doc, "Camera1." + key[len("Camera.") :])
    return v


def _number(path: Path | str, key: str, value: Any) -> float:
    if isinstance(value, bool) or isinstance(value, (dict, list, np.ndarray)):
        raise CalibrationError(path, f"key '{key}' must be a number, found {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(path, f"key '{key}' must be a number, found {value!r}") from None
    if not math.isfinite(x):
        raise CalibrationError(path, f"key '{key}' must be finite, found {value!r}")
    return x


def _size(path: Path | str, key: str, value: Any) -> int:
    x = _number(path, key, value)
    if x <= 0 or x != int(x):
        raise CalibrationError(
            path, f"key '{key}' must be a positive whole number of pixels, found {value!r}"
        )
    return int(x)


def load_calibration(
    path: Path | str, fallback_size: tuple[int, int] | None = None
) -> tuple[CameraModel, dict[str, Any]]:
    """Read an ORB-SLAM-style calibration YAML.

    Args:
        path: the YAML file.
        fallback_size: ``(width, height)`` in pixels used when the file has no
            ``Camera.width`` / ``Camera.height`` (e.g. the video's frame size).

    Returns:
        ``(camera, extras)``: the :class:`CameraModel` (pixels; ``dist`` =
        ``(k1, k2, p1, p2, k3)``; ``bf`` in px*m or None) and a dict with
        ``mount_height`` (m or None), ``mount_pitch`` (rad, positive = down, or None),
        ``fps`` (Hz or None) and ``rgb`` (ORB-SLAM's ``Camera.RGB`` flag or None).

    Raises:
        MissingFileError: the file does not exist.
        CalibrationError: invalid YAML, a required key missing (named), a value that
            is not a number, ``fx``/``fy`` not positive, size unknown, or an
            unsupported camera model.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(
            path,
            "calibration YAML not found (expected an ORB-SLAM-style file "
            "with Camera.fx, Camera.fy, Camera.cx, Camera.cy, ...)",
        )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(path, f"cannot read the calibration as UTF-8 text: {e}") from e
    doc = parse_calibration_text(text, path)

    cam_type = _lookup(doc, "Camera.type")
    if cam_type is not None and str(cam_type).strip().lower() not in ("pinhole", "pin_hole"):
        raise CalibrationError(
            path,
            f"Camera.type '{cam_type}' is not supported; expected 'PinHole' "
            "(pinhole + radial/tangential distortion)",
        )

    vals: dict[str, float] = {}
    for key in REQUIRED_KEYS:
        v = _get(doc, key)
        if v is None:
            raise CalibrationError(
                path, f"missing required key '{key}' (required: {', '.join(REQUIRED_KEYS)})"
            )
        vals[key] = _number(path, key, v)
    for key in ("Camera.fx", "Camera.fy"):
        if vals[key] <= 0:
            raise CalibrationError(
                path, f"key '{key}' must be a positive focal length in pixels, found {vals[key]}"
            )
    k3_raw = _get(doc, "Camera.k3")
    k3 = 0.0 if k3_raw is None else _number(path, "Camera.k3", k3_raw)

    size = []
    for key, i in (("Camera.width", 0), ("Camera.height", 1)):
        v = _get(doc, key)
        if v is None:
            if fallback_size is None:
                raise CalibrationError(
                    path, f"missing key '{key}' and no frame size to fall back on"
                )
            size.append(int(fallback_size[i]))
        else:
            size.append(_size(path, key, v))
    width, height = size

    bf_raw = _get(doc, "Camera.bf")
    bf: float | None = None
    if bf_raw is not None:
        bf = _number(path, "Camera.bf", bf_raw)
    elif _lookup(doc, "Stereo.b") is not None:
        bf = _number(path, "Stereo.b", _lookup(doc, "Stereo.b")) * vals["Camera.fx"]
    if bf is not None and bf <= 0:
        raise CalibrationError(path, f"Camera.bf (baseline * fx) must be positive, found {bf}")

    extras: dict[str, Any] = {"mount_height": None, "mount_pitch": None, "fps": None, "rgb": None}
    h = _get(doc, "Camera.mount_height")
    if h is not None:
        extras["mount_height"] = _number(path, "Camera.mount_height", h)
        if extras["mount_height"] <= 0:
            raise CalibrationError(
                path, f"Camera.mount_height must be positive metres, found {h!r}"
            )
    p = _get(doc, "Camera.mount_pitch")
    if p is not None:
        extras["mount_pitch"] = _number(path, "Camera.mount_pitch", p)
        if abs(extras["mount_pitch"]) >= math.pi / 2:
            raise CalibrationError(
                path, f"Camera.mount_pitch must be radians in (-pi/2, pi/2), found {p!r}"
            )
    fps = _get(doc, "Camera.fps")
    if fps is not None:
        extras["fps"] = _number(path, "Camera.fps", fps)
    rgb = _get(doc, "Camera.RGB")
    if rgb is not None:
        extras["rgb"] = bool(_number(path, "Camera.RGB", rgb))

    cam = CameraModel(
        fx=vals["Camera.fx"],
        fy=vals["Camera.fy"],
        cx=vals["Camera.cx"],
        cy=vals["Camera.cy"],
        width=width,
        height=height,
        dist=(vals["Camera.k1"], vals["Camera.k2"], vals["Camera.p1"], vals["Camera.p2"], k3),
        bf=bf,
    )
    log.debug("%s: camera %s, extras %s", path, cam, extras)
    return cam, extras
