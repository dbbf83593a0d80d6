"""KITTI odometry sequences (``kitti:DIR``).

Layout of ``DIR`` (one sequence)::

    image_0/000000.png ...   left grey camera (``image_l/`` is accepted as well), or
    image_2/000000.png ...   the left colour camera (``camera="image_2"``)
    image_1/ | image_r/ | image_3/   optional right camera of the same pair -> CAP_STEREO
    calib.txt                projection matrices P0..P3 (3x4, row-major), one per row,
                             with or without the ``P0:`` labels (then in the order
                             P0, P1, P2, P3, Tr); a missing final newline is fine
    times.txt                optional: one timestamp per frame, seconds
    poses.txt                optional: one 3x4 camera-to-world matrix per frame, row-major

Conventions: frames are RGB uint8 (H, W, 3); grey images are replicated to three
channels. Intrinsics come from the left camera's projection matrix (images are
rectified, so no distortion); ``bf = P_left[0, 3] - P_right[0, 3]`` (for P0/P1 that
is ``-P1[0, 3]``, 379.8 px*m on sequence 06, baseline 0.537 m). ``times.txt`` seconds
become int64 ns (rounded); without it frames are assumed 10 Hz (logged warning and a
note in the report). ``poses.txt`` holds camera-0 poses; for ``image_2`` they are moved
to the colour camera with the offset in P2. The camera height is KITTI's published
1.65 m above the road; the pitch is not published (``None``).

A mismatch between the number of images, times and poses raises
:class:`TimestampError` (times) or :class:`CorruptFileError` (poses, right camera)
naming the files and the counts. Exact duplicate timestamps drop the later frame (and
its pose) with a warning; timestamps going backwards raise :class:`TimestampError`.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.errors import (
    CalibrationError,
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
    SourceError,
    TimestampError,
)
from pipelines.contracts.licence import Licence
from pipelines.sources.base import (
    CAP_POSES,
    CAP_STEREO,
    Recording,
    SourceKind,
    SpecView,
    check_timestamps,
)
from pipelines.sources.camera_prior import (
    PRIOR_HFOV_DEG,
    announce,
    prior_camera,
    prior_record,
    prior_words,
)
from pipelines.sources.images import png_size, read_image, to_rgb
from pipelines.sources.paths import list_inside, resolve_inside

log = logging.getLogger(__name__)

# left camera folder -> (right camera folder, left P row, right P row)
CAMERAS: dict[str, tuple[str, str, str]] = {
    "image_0": ("image_1", "P0", "P1"),
    "image_l": ("image_r", "P0", "P1"),
    "image_2": ("image_3", "P2", "P3"),
}
_UNLABELLED_ROWS = ("P0", "P1", "P2", "P3", "Tr")
KITTI_FPS = 10.0  # assumed when times.txt is absent
KITTI_CAMERA_HEIGHT_M = 1.65  # KITTI's sensor setup: cameras 1.65 m above the road


def _frame_key(p: Path) -> tuple[int, str]:
    return (int(p.stem), p.name) if p.stem.isdigit() else (1 << 62, p.name)


# --- text files ------------------------------------------------------------------------------


def parse_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """Projection rows of a KITTI ``calib.txt`` as 3x4 float64 arrays keyed ``P0``..``P3``, ``Tr``.

    Rows may carry labels (``P0: ...``) or not (then they are P0, P1, P2, P3, Tr in order).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(path, f"cannot read: {e}") from e
    labelled: dict[str, np.ndarray] = {}
    unlabelled: list[np.ndarray] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*)$", line)
        label, body = (m.group(1), m.group(2)) if m else (None, line)
        try:
            nums = [float(x) for x in body.split()]
        except ValueError:
            raise CalibrationError(
                path, f"line {lineno}: expected 12 numbers (a 3x4 matrix), found {body[:60]!r}"
            ) from None
        if len(nums) != 12:
            raise CalibrationError(
                path, f"line {lineno}: expected 12 numbers (a 3x4 matrix), found {len(nums)}"
            )
        mat = np.asarray(nums, dtype=np.float64).reshape(3, 4)
        if label is None:
            unlabelled.append(mat)
        else:
            labelled[label] = mat
    if labelled and unlabelled:
        raise CalibrationError(
            path, "mixes labelled ('P0: ...') and unlabelled rows; expected one style"
        )
    if unlabelled:
        if len(unlabelled) > len(_UNLABELLED_ROWS):
            raise CalibrationError(
                path,
                f"{len(unlabelled)} unlabelled rows; expected at most "
                f"{len(_UNLABELLED_ROWS)} ({', '.join(_UNLABELLED_ROWS)})",
            )
        return dict(zip(_UNLABELLED_ROWS, unlabelled, strict=False))
    if not labelled:
        raise CalibrationError(
            path, "no projection rows; expected 'P0: fx 0 cx 0 0 fy cy 0 0 0 1 0' rows"
        )
    return labelled


def _read_numbers(path: Path, per_line: int, what: str) -> np.ndarray:
    """Rows of ``per_line`` floats, one per non-empty line, as (N, per_line) float64."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CorruptFileError(path, f"cannot read: {e}") from e
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            nums = [float(x) for x in line.split()]
        except ValueError:
            raise CorruptFileError(
                path, f"line {lineno}: expected {what}, found {line.strip()[:60]!r}"
            ) from None
        if len(nums) != per_line:
            raise CorruptFileError(
                path, f"line {lineno}: expected {what} ({per_line} numbers), found {len(nums)}"
            )
        rows.append(nums)
    return np.asarray(rows, dtype=np.float64).reshape(-1, per_line)


class KittiRecording(Recording):
    """One KITTI odometry sequence, read lazily frame by frame.

    Args:
        root: the sequence folder.
        rec_id: recording id (default: the folder name).
        camera: ``auto`` (the first of ``image_0``, ``image_l``, ``image_2`` that holds
            PNGs) or one of those folder names.
        calib: ``file`` (calib.txt's intrinsics) or ``auto``: withhold them and assume the
            camera of :mod:`pipelines.sources.camera_prior` (no stereo), e.g. to measure what
            a missing calibration costs against the ground truth.
    """

    source = "kitti"

    def __init__(self, root: Path | str, rec_id: str | None = None, camera: str = "auto", calib: str = "file"):
        super().__init__()
        if calib not in ("file", "auto"):
            raise SourceError(root, f"calib={calib!r}: expected 'file' (calib.txt) or 'auto' (an assumed camera)")
        root = Path(root)
        if not root.is_dir():
            raise MissingFileError(
                root,
                "KITTI sequence folder not found (expected image_0/ or "
                "image_l/, calib.txt and optionally times.txt, poses.txt)",
            )
        self.root = root
        self.id = rec_id or root.resolve().name
        left_name = self._pick_camera(camera)
        right_name, p_left, p_right = CAMERAS[left_name]
        self.camera_folder = left_name

        left_dir = root / left_name
        self._left = sorted(list_inside(left_dir, root, (".png",), what="image"), key=_frame_key)
        if not self._left:
            raise MissingFileError(
                left_dir, "folder is empty: expected 000000.png, 000001.png, ..."
            )
        self._width, self._height = png_size(self._left[0])
        for p in self._left:
            self._check_size(p, png_size(p))

        # calibration
        calib_path = root / "calib.txt"
        if not calib_path.is_file():
            raise MissingFileError(
                calib_path, "KITTI calib.txt not found (expected rows P0, P1, ...)"
            )
        resolve_inside(calib_path, root, what="calib.txt")
        self._calib_path = calib_path
        rows = parse_kitti_calib(calib_path)
        if p_left not in rows:
            raise CalibrationError(
                calib_path, f"no {p_left} row for camera {left_name}; rows found: {sorted(rows)}"
            )
        P = rows[p_left]
        if not (P[0, 0] > 0 and P[1, 1] > 0):
            raise CalibrationError(
                calib_path,
                f"{p_left} has fx={P[0, 0]}, fy={P[1, 1]}; expected positive focal lengths",
            )
        bf = None
        if p_right in rows:
            bf = float(P[0, 3] - rows[p_right][0, 3])
            if bf <= 0:
                log.warning(
                    "%s: %s/%s give a non-positive baseline (bf=%g); stereo baseline unknown",
                    calib_path,
                    p_left,
                    p_right,
                    bf,
                )
                bf = None
        self._camera = CameraModel(
            fx=float(P[0, 0]),
            fy=float(P[1, 1]),
            cx=float(P[0, 2]),
            cy=float(P[1, 2]),
            width=self._width,
            height=self._height,
            bf=bf,
        )
        # Offset of this camera from camera 0 in metres (camera-0 coordinates), from P.
        self._cam_offset = np.linalg.solve(self._camera.K, P[:, 3])
        self._calibration = {"intrinsics": {"source": "file", "file": calib_path.name}}
        if calib == "auto":
            self._camera = prior_camera(self._width, self._height)
            self._calibration = prior_record(
                self._width, PRIOR_HFOV_DEG, False, None, False,
                how=f"calib=auto: calib.txt's intrinsics withheld; assumed {PRIOR_HFOV_DEG:g} deg horizontal field "
                    "of view, square pixels, centred principal point, no distortion, no stereo")
            announce(root, f"calib=auto: {prior_words(self._calibration)}", self.report)

        # right camera
        self._right: list[Path] | None = None
        right_dir = root / right_name
        if right_dir.is_dir():
            right = sorted(list_inside(right_dir, root, (".png",), what="image"), key=_frame_key)
            if right:
                if [p.name for p in right] != [p.name for p in self._left]:
                    raise CorruptFileError(
                        right_dir,
                        f"{len(right)} images whose names do not match the {len(self._left)} "
                        f"images of {left_dir}; expected one right image per left image",
                    )
                if calib == "auto":
                    log.info("%s: calib=auto, right camera %s not used (no stereo calibration)", root, right_dir)
                elif p_right not in rows:
                    log.warning(
                        "%s: no %s row; right camera %s ignored", calib_path, p_right, right_dir
                    )
                else:
                    for p in right:
                        self._check_size(p, png_size(p))
                    self._right = right

        n = len(self._left)
        # timestamps
        times_path = root / "times.txt"
        self._times_path: Path | None = None
        if times_path.is_file():
            resolve_inside(times_path, root, what="times.txt")
            self._times_path = times_path
            t_s = _read_numbers(times_path, 1, "one timestamp in seconds")[:, 0]
            if t_s.size != n:
                raise TimestampError(
                    times_path,
                    f"{t_s.size} timestamps but {n} images in {left_dir}; "
                    "expected one timestamp per image",
                )
            t_ns = np.round(t_s * 1e9).astype(np.int64)
        else:
            msg = f"no times.txt in {root}; assuming {KITTI_FPS:g} Hz"
            log.warning(msg)
            self.report.notes.append(msg)
            t_ns = (np.arange(n, dtype=np.int64) * int(round(1e9 / KITTI_FPS))).astype(np.int64)

        # poses
        poses_path = root / "poses.txt"
        self._poses_path: Path | None = None
        self._poses: np.ndarray | None = None
        if poses_path.is_file():
            resolve_inside(poses_path, root, what="poses.txt")
            self._poses_path = poses_path
            poses = _read_numbers(poses_path, 12, "a 3x4 pose").reshape(-1, 3, 4)
            if poses.shape[0] != n:
                raise CorruptFileError(
                    poses_path,
                    f"{poses.shape[0]} poses but {n} images in {left_dir}; "
                    "expected one pose per image",
                )
            if np.any(self._cam_offset != 0):
                # T_w_cam = T_w_cam0 @ [I | -offset]  (rectified cameras share rotation)
                poses = poses.copy()
                poses[:, :, 3] -= poses[:, :, :3] @ self._cam_offset
            self._poses = poses

        keep = check_timestamps(t_ns, self._times_path or left_dir, self.report)
        if not keep.all():
            self._left = [p for p, k in zip(self._left, keep, strict=True) if k]
            if self._right is not None:
                self._right = [p for p, k in zip(self._right, keep, strict=True) if k]
            if self._poses is not None:
                self._poses = self._poses[keep]
        self._t_ns = t_ns[keep]
        log.info(
            "kitti %s: %d frames %dx%d from %s%s%s",
            self.id,
            len(self._left),
            self._width,
            self._height,
            left_name,
            ", stereo" if self._right else "",
            ", poses" if self._poses is not None else "",
        )

    def _pick_camera(self, camera: str) -> str:
        if camera != "auto":
            if camera not in CAMERAS:
                raise SourceError(
                    self.root,
                    f"camera '{camera}' unknown; expected auto or one of {', '.join(CAMERAS)}",
                )
            if not (self.root / camera).is_dir():
                raise MissingFileError(self.root / camera, "camera folder not found")
            return camera
        for name in CAMERAS:
            d = self.root / name
            if d.is_dir() and any(p.suffix == ".png" for p in d.iterdir()):
                return name
        raise MissingFileError(
            self.root,
            f"no camera folder with PNG images; expected one of "
            f"{', '.join(n + '/' for n in CAMERAS)}",
        )

    def _check_size(self, path: Path, size: tuple[int, int]) -> None:
        if size != (self._width, self._height):
            raise FrameSizeError(
                path,
                f"frame is {size[0]}x{size[1]}; expected {self._width}x{self._height} "
                f"like {self._left[0].name}",
            )

    # --- Recording interface ------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._left)

    @property
    def timestamps_ns(self) -> np.ndarray:
        return self._t_ns

    def _read(self, path: Path) -> np.ndarray:
        img = to_rgb(read_image(path), path)
        if img.shape[:2] != (self._height, self._width):
            self._check_size(path, (img.shape[1], img.shape[0]))
        return img

    def frame(self, index: int) -> np.ndarray:
        """Left frame ``index``: RGB uint8 (H, W, 3)."""
        return self._read(self._left[index])

    def right_frame(self, index: int) -> np.ndarray | None:
        """Right frame ``index`` (RGB uint8 (H, W, 3)) when the sequence is stereo, else None."""
        return None if self._right is None else self._read(self._right[index])

    @property
    def camera(self) -> CameraModel:
        return self._camera

    @property
    def camera_height_m(self) -> float | None:
        return KITTI_CAMERA_HEIGHT_M

    def poses(self) -> np.ndarray | None:
        """Camera-to-world poses of the chosen camera, float64 (N, 3, 4), metres; None without poses.txt."""
        return None if self._poses is None else self._poses.copy()

    @property
    def capabilities(self) -> frozenset[str]:
        caps = set()
        if self._poses is not None:
            caps.add(CAP_POSES)
        if self._right is not None:
            caps.add(CAP_STEREO)
        return frozenset(caps)

    def files(self) -> list[Path]:
        out = list(self._left) + list(self._right or []) + [self._calib_path]
        out += [p for p in (self._times_path, self._poses_path) if p is not None]
        return sorted(out)


# --- the declaration -----------------------------------------------------------------------


def _open(spec: SpecView, path: Path, cache_dir: Path) -> KittiRecording:
    return KittiRecording(path, rec_id=spec.id, camera=spec.get("camera", "auto"), calib=spec.get("calib", "file"))


KIND = SourceKind(
    name="kitti",
    help="KITTI odometry sequence: image_0/ or image_l/, calib.txt, times.txt, "
    "optional poses.txt (kitti:DIR)",
    form="kitti:DIR[?camera=image_0][&calib=auto]",
    words="KITTI odometry sequences",
    params={"camera": "str", "calib": "str"},
    open=_open,
    licence=Licence(
        "cc-by-nc-sa-3.0",
        link="https://www.cvlibs.net/datasets/kitti/",
        text="derived from the KITTI odometry benchmark, whose data are licensed Creative "
        "Commons Attribution-NonCommercial-ShareAlike 3.0: non-commercial use only, "
        "derivatives share alike, attribution to Geiger et al.",
    ),
    citation='Geiger, A., Lenz, P., Urtasun, R. "Are we ready for Autonomous Driving? The '
    'KITTI Vision Benchmark Suite". CVPR 2012.',
    order=30,
)
