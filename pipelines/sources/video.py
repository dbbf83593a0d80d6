"""Any video OpenCV can decode, with an optional ORB-SLAM calibration YAML and sensor CSV
(``video:FILE?calib=cam.yaml&csv=sensors.csv&fps=10``; ``video:FILE`` alone works too).

Opening scans the file once: every frame is *grabbed* (demuxed and decoded by
FFmpeg, no colour conversion, nothing kept) to count the decodable frames and read
each frame's container timestamp (``CAP_PROP_POS_MSEC``). That costs one decoding
pass (for 1080p H.264, a fraction of the video's duration), holds
only one int64 per frame in memory, and makes two things exact that the container
header only estimates: the frame count and the timestamps of variable-frame-rate
phone videos.

- **Truncated or corrupt files**: when fewer frames decode than the container
  announces (``CAP_PROP_FRAME_COUNT``), a :class:`CorruptFileError` names the file and
  the frame where decoding stopped. Containers' counts can be estimates, so a
  shortfall of one frame is only a warning and a report note; ``strict=False`` turns
  larger shortfalls into a warning too and keeps the decodable frames. A frame that
  was decodable at open but fails later raises :class:`CorruptFileError` naming it.
- **Timestamps** (int64 ns): the container's presentation times, rounded to the
  microsecond (the first frame keeps its own time, usually 0). When the
  container gives none (all zero, or going backwards) they are ``i / fps`` with the
  container's frame rate (warning); ``source_fps=`` forces ``i / source_fps``.
  Duplicate container timestamps drop the later frame (counted in the report).
- **Frame rate** ``fps``: the recording keeps, for each target time
  ``t0 + k / fps``, the first frame at or after it (1 ms tolerance for container
  time-base rounding), each frame at most once, with its own timestamp. Asking for
  more than the video's rate keeps every frame (warning), frames are never repeated.
- **Frame size vs calibration**: frames must be the calibration's
  ``Camera.width x Camera.height``. A calibration for the same aspect ratio (within
  0.5 %) at another resolution is scaled to the frames (:meth:`CameraModel.scaled`,
  warning and report note); another aspect ratio raises :class:`CalibrationError`. A
  frame whose size differs from the first one raises :class:`FrameSizeError`.
- **Decoding streams**: :meth:`frames` decodes sequentially (frames skipped by the
  sampling are grabbed, not converted). :meth:`frame` keeps a cursor: a frame up to
  :data:`MAX_GRAB_AHEAD` frames ahead of the last one read is reached by grabbing
  forward; anything else is a seek (``CAP_PROP_POS_FRAMES``: FFmpeg jumps to the
  previous key frame and decodes up to the target, so one random access costs up to
  a group of pictures of decoding). Each seek is verified against the scanned
  timestamp; where the codec seeks inaccurately the reader falls back (once warned)
  to reopening and grabbing from the start, which is exact but O(index).
- **Sensors**: the CSV is read by :func:`read_sensor_csv` (column mapping
  ``columns``). Its clock is aligned to the video's by ``sensor_offset_ms``, the time
  of the video's first frame on the CSV clock; without it the first CSV row is taken
  to be the first frame (the logger started with the camera; report note).
- **Mounting**: ``Camera.mount_height`` (m) and ``Camera.mount_pitch`` (rad, positive
  = looking down) of the calibration, when present.
- **No calibration** (``calib`` absent or ``calib=auto``): the camera is assumed
  (:mod:`pipelines.sources.camera_prior`): square pixels, centred principal point, no
  distortion, a 70 degree horizontal field of view (``hfov=DEG`` to state yours) and a
  1.3 m camera height (``height_m=M``); pitch from the road plane downstream. The
  recording's :attr:`calibration` records what was assumed, a warning says so and the
  report keeps a note (the manifest and the card show both). The build's ``ingest`` stage
  and ``d3nav odometry`` then estimate the focal length from the video when no ``hfov``
  was stated (:func:`pipelines.sources.camera_prior.self_calibrated`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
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
from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream
from pipelines.sources.base import (
    CAP_GPS,
    CAP_IMU,
    CAP_SPEED,
    TRUE_WORDS,
    Recording,
    SourceKind,
    SpecView,
    check_timestamps,
)
from pipelines.sources.calib import load_calibration
from pipelines.sources.camera_prior import (
    HFOV_RANGE_DEG,
    PRIOR_HEIGHT_M,
    PRIOR_HFOV_DEG,
    announce,
    prior_camera,
    prior_record,
    prior_words,
)
from pipelines.sources.paths import param_path
from pipelines.sources.sensors_csv import SensorTable, read_sensor_csv, spec_columns

log = logging.getLogger(__name__)

MAX_GRAB_AHEAD = 120  # frames; farther forward jumps (and any backward one) seek instead
SAMPLING_TOLERANCE_NS = 1_000_000  # a frame up to 1 ms before a target time counts as "at" it
ASPECT_TOLERANCE = 0.005  # relative; calibration at another resolution of the same aspect is scaled
SEEK_TOLERANCE_NS = 500_000  # a seek landing within 0.5 ms of the scanned timestamp is exact


def _open_capture(path: Path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise CorruptFileError(
            path,
            "OpenCV cannot open the video (unknown container or codec, "
            "or the file is truncated or corrupt)",
        )
    return cap


class _Cursor:
    """One ``cv2.VideoCapture`` with a position, reading BGR frames by source frame number."""

    def __init__(self, rec: VideoRecording):
        self.rec = rec
        self.cap = _open_capture(rec.path)
        self.pos = 0  # source frame number the next grab returns
        self.last: tuple[int, np.ndarray] | None = None  # (source frame, BGR) read last

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None

    def _stopped(self, src: int) -> CorruptFileError:
        return CorruptFileError(
            self.rec.path,
            f"decoding stopped at frame {src} (of {self.rec.source_frames} "
            "decodable when the file was opened); the file changed or is corrupt",
        )

    def _grab_to(self, src: int) -> None:
        while self.pos < src:
            if not self.cap.grab():
                raise self._stopped(self.pos)
            self.pos += 1

    def _seek(self, src: int) -> np.ndarray | None:
        """Seek with the container; the decoded frame if it is provably frame ``src``."""
        import cv2

        self.cap.set(cv2.CAP_PROP_POS_FRAMES, float(src))
        ok, img = self.cap.read()
        if not ok:
            return None
        if self.rec._pts_based:
            got = int(round(self.cap.get(cv2.CAP_PROP_POS_MSEC) * 1000.0)) * 1000
            exact = abs(got - int(self.rec._src_pts_ns[src])) <= SEEK_TOLERANCE_NS
        else:
            exact = int(round(self.cap.get(cv2.CAP_PROP_POS_FRAMES))) == src + 1
        return img if exact else None

    def read(self, src: int) -> np.ndarray:
        """BGR frame of source frame number ``src`` (the last one read is kept for repeats)."""
        if self.last is not None and self.last[0] == src:
            return self.last[1]
        img = self._read(src)
        self.last = (src, img)
        return img

    def _read(self, src: int) -> np.ndarray:
        delta = src - self.pos
        if not (0 <= delta <= MAX_GRAB_AHEAD):
            img = None if self.rec._seek_unreliable else self._seek(src)
            if img is not None:
                self.pos = src + 1
                return img
            if not self.rec._seek_unreliable:
                self.rec._seek_unreliable = True
                log.warning(
                    "%s: seeking is inaccurate for this file; random access falls back to "
                    "decoding from the start (slow)",
                    self.rec.path,
                )
            if src < self.pos:
                self.cap.release()
                self.cap = _open_capture(self.rec.path)
                self.pos = 0
        self._grab_to(src)
        ok, img = self.cap.read()
        if not ok:
            raise self._stopped(src)
        self.pos = src + 1
        return img


class VideoRecording(Recording):
    """A video file as a recording (see the module docstring for every rule).

    Args:
        path: the video file.
        calib: ORB-SLAM-style calibration YAML (:func:`load_calibration`); None: assume the
            camera of :mod:`pipelines.sources.camera_prior` (warning).
        sensors_csv: optional phone sensor CSV (:func:`read_sensor_csv`).
        fps: frame rate to sample to, Hz; None keeps every frame.
        columns: sensor CSV column mapping, logical name -> CSV header.
        rec_id: recording id (default: the video's file stem).
        source_fps: force timestamps ``i / source_fps`` instead of the container's.
        sensor_offset_ms: time of the first video frame on the CSV clock, ms.
        strict: raise on a truncated file (default) instead of keeping the decodable frames.
        hfov_deg: horizontal field of view (degrees) of the camera assumed without ``calib``.
        height_m: camera height above the road (m) without ``calib`` (or a file without
            ``Camera.mount_height``); None: the prior's without a file, unknown with one.
    """

    source = "video"

    def __init__(
        self,
        path: Path | str,
        calib: Path | str | None = None,
        sensors_csv: Path | str | None = None,
        fps: float | None = None,
        columns: dict[str, str] | None = None,
        rec_id: str | None = None,
        *,
        source_fps: float | None = None,
        sensor_offset_ms: float | None = None,
        strict: bool = True,
        hfov_deg: float | None = None,
        height_m: float | None = None,
    ):
        super().__init__()
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(path, "video file not found")
        for name, v in (("fps", fps), ("source_fps", source_fps)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise SourceError(path, f"{name}={v}: expected a positive frame rate in Hz")
        lo, hi = HFOV_RANGE_DEG
        if hfov_deg is not None and not (math.isfinite(hfov_deg) and lo <= hfov_deg <= hi):
            raise SourceError(path, f"hfov={hfov_deg}: expected a horizontal field of view in [{lo:g}, {hi:g}] "
                                    "degrees")
        if height_m is not None and not (math.isfinite(height_m) and 0 < height_m < 10):
            raise SourceError(path, f"height_m={height_m}: expected the camera height above the road in metres "
                                    "(0 to 10)")
        if calib is not None and hfov_deg is not None:
            raise SourceError(path, "both calib= and hfov= given: the calibration file has the intrinsics; "
                                    "drop one")
        self.path = path
        self.id = rec_id or path.stem
        self.fps = fps
        self._calib_path = None if calib is None else Path(calib)
        self._csv_path = None if sensors_csv is None else Path(sensors_csv)
        self._cursor: _Cursor | None = None
        self._seek_unreliable = False

        self._scan(strict)
        if self._calib_path is not None:
            cam, extras = load_calibration(self._calib_path, fallback_size=self._size)
            self._camera = self._fit_calibration(cam)
            self._height_m: float | None = extras["mount_height"] if height_m is None else height_m
            self._pitch_rad: float | None = extras["mount_pitch"]
            self._calibration = {"intrinsics": {"source": "file", "file": self._calib_path.name}}
            if height_m is not None:
                self._calibration["height"] = {"source": "spec", "value": float(height_m),
                                               "how": f"height_m={height_m:g} from the spec"}
        else:
            self._assume_camera(hfov_deg, height_m)
        self._timestamps(source_fps)
        self._sample(fps)

        self._sensors: SensorTable | None = None
        if self._csv_path is not None:
            self._sensors = self._load_sensors(columns, sensor_offset_ms)
        log.info(
            "video %s: %d frames (of %d decodable) %dx%d, %.2f s",
            self.id,
            len(self),
            self.source_frames,
            *self._size,
            (self._t_ns[-1] - self._t_ns[0]) / 1e9,
        )

    # --- opening ------------------------------------------------------------------------
    def _scan(self, strict: bool) -> None:
        """Count decodable frames and collect their container timestamps (one grab pass)."""
        import cv2

        cap = _open_capture(self.path)
        try:
            announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.container_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            ok, first = cap.read()
            if not ok or first is None:
                raise CorruptFileError(self.path, "no decodable frame: decoding stopped at frame 0")
            self._size = (int(first.shape[1]), int(first.shape[0]))
            pts = [cap.get(cv2.CAP_PROP_POS_MSEC)]
            while cap.grab():
                pts.append(cap.get(cv2.CAP_PROP_POS_MSEC))
        finally:
            cap.release()
        n = len(pts)
        self.source_frames = n
        self._src_pts_ns = (
            np.round(np.asarray(pts, dtype=np.float64) * 1000.0).astype(np.int64) * 1000
        )
        if announced > 0 and n < announced:
            msg = (
                f"decoding stopped at frame {n}: the container announces {announced} frames "
                "(truncated or corrupt file)"
            )
            if strict and announced - n > 1:
                raise CorruptFileError(
                    self.path, msg + f"; pass strict=False to read the {n} decodable frames"
                )
            log.warning("%s: %s; keeping the %d decodable frames", self.path, msg, n)
            self.report.notes.append(f"{self.path.name}: {msg}; kept {n} frames")
        elif announced > 0 and n > announced:
            log.info("%s: %d frames decode, the container announced %d", self.path, n, announced)

    def _assume_camera(self, hfov_deg: float | None, height_m: float | None) -> None:
        """No calibration file: the prior camera (or the spec's field of view and height)."""
        w, h = self._size
        if h > w:
            log.warning("%s: portrait frames (%dx%d); the field of view is taken across the width. A video "
                        "filmed upright and stored rotated decodes sideways: rotate it first", self.path, w, h)
        self._camera = prior_camera(w, h, PRIOR_HFOV_DEG if hfov_deg is None else hfov_deg)
        self._height_m = PRIOR_HEIGHT_M if height_m is None else float(height_m)
        self._pitch_rad = None
        self._calibration = prior_record(w, PRIOR_HFOV_DEG if hfov_deg is None else hfov_deg,
                                         hfov_deg is not None, self._height_m, height_m is not None)
        msg = f"no calibration file (calib=): {prior_words(self._calibration)}"
        if hfov_deg is None:
            msg += ("; give calib=cam.yaml or hfov=DEG (the lens's horizontal field of view) for better "
                    "trajectories")
        announce(self.path, msg, self.report)

    def _fit_calibration(self, cam: CameraModel) -> CameraModel:
        w, h = self._size
        if (cam.width, cam.height) == (w, h):
            return cam
        sx, sy = w / cam.width, h / cam.height
        if abs(sx - sy) <= ASPECT_TOLERANCE * max(sx, sy):
            msg = (
                f"calibration {self._calib_path.name} is for {cam.width}x{cam.height}, frames are "
                f"{w}x{h}: intrinsics scaled by {sx:.4f}"
            )
            log.warning("%s: %s", self.path, msg)
            self.report.notes.append(msg)
            return cam.scaled(sx, sy, w, h)
        raise CalibrationError(
            self._calib_path,
            f"calibration is for {cam.width}x{cam.height} frames but {self.path} decodes "
            f"to {w}x{h} (another aspect ratio); expected Camera.width/Camera.height of this video "
            "(or the same aspect ratio at another resolution)",
        )

    def _timestamps(self, source_fps: float | None) -> None:
        """Per source frame timestamps (ns) and the mask of frames kept (duplicates dropped)."""
        n = self.source_frames
        pts = self._src_pts_ns
        usable = n == 1 or (bool(np.all(np.diff(pts) >= 0)) and pts[-1] > pts[0])
        self._pts_based = source_fps is None and usable
        if self._pts_based:
            t = pts
        else:
            rate = source_fps or self.container_fps
            if not rate or not math.isfinite(rate) or rate <= 0:
                raise TimestampError(
                    self.path,
                    "the container has neither usable timestamps nor a frame "
                    "rate; pass source_fps= (video:FILE?...&source_fps=30)",
                )
            if source_fps is None:
                msg = f"container timestamps unusable; using frame number / {rate:g} fps"
                log.warning("%s: %s", self.path, msg)
                self.report.notes.append(msg)
            t = np.round(np.arange(n, dtype=np.float64) * (1e9 / rate)).astype(np.int64)
        self._src_t_ns = t
        self._src_keep = check_timestamps(t, self.path, self.report, what="frame timestamps")

    def _sample(self, fps: float | None) -> None:
        src = np.nonzero(self._src_keep)[0]
        t = self._src_t_ns[src]
        if fps is not None and t.size > 1:
            period = 1e9 / fps
            native = 1e9 / float(np.median(np.diff(t)))
            if fps > native * 1.01:
                log.warning(
                    "%s: fps=%g asked for, the video has about %.3g fps; keeping every frame",
                    self.path,
                    fps,
                    native,
                )
            k = np.arange(int(math.floor((t[-1] - t[0]) / period + 1e-9)) + 1)
            targets = t[0] + np.round(k * period).astype(np.int64) - SAMPLING_TOLERANCE_NS
            j = np.unique(np.searchsorted(t, targets, side="left"))
            j = j[j < t.size]
            src, t = src[j], t[j]
        self._src = src.astype(np.int64)
        self._t_ns = t.astype(np.int64)

    def _load_sensors(self, columns: dict[str, str] | None, offset_ms: float | None) -> SensorTable:
        csv_path = self._csv_path
        table = read_sensor_csv(csv_path, columns)
        self.report.dropped_duplicate_timestamps += table.report.dropped_duplicate_timestamps
        self.report.dropped_unreadable_rows += table.report.dropped_unreadable_rows
        self.report.notes.extend(table.report.notes)
        video_t0 = int(self._src_t_ns[0])
        if offset_ms is None:
            csv_t0 = table.t0_ns
            self.report.notes.append(
                f"{csv_path.name}: no sensor_offset_ms; its first row is taken as the first frame"
            )
        else:
            csv_t0 = int(round(offset_ms * 1e6))
        shifted = table.shifted(video_t0 - csv_t0)
        shifted.require_overlap(self._src_t_ns)
        return shifted

    # --- Recording interface ------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._src.size)

    @property
    def timestamps_ns(self) -> np.ndarray:
        return self._t_ns

    @property
    def source_indices(self) -> np.ndarray:
        """(N,) int64: the video frame number behind each recording frame."""
        return self._src

    def _to_rgb(self, img: np.ndarray, src: int) -> np.ndarray:
        import cv2

        if img.shape[1::-1] != self._size:
            raise FrameSizeError(
                self.path,
                f"frame {src} is {img.shape[1]}x{img.shape[0]}; expected "
                f"{self._size[0]}x{self._size[1]} like frame 0",
            )
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _check_index(self, index: int) -> int:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames of {self.path}")
        return int(self._src[index])

    def frame(self, index: int) -> np.ndarray:
        """Frame ``index`` as RGB uint8 (H, W, 3); forward access is cheap, backward access seeks."""
        src = self._check_index(index)
        if self._cursor is None:
            self._cursor = _Cursor(self)
        return self._to_rgb(self._cursor.read(src), src)

    def frames(self, indices: Sequence[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(index, RGB frame)`` decoding sequentially with a capture of its own."""
        cursor = _Cursor(self)
        try:
            for i in range(len(self)) if indices is None else indices:
                src = self._check_index(int(i))
                yield int(i), self._to_rgb(cursor.read(src), src)
        finally:
            cursor.close()

    def close(self) -> None:
        """Release the decoder held for :meth:`frame` (reopened on demand)."""
        cursor = getattr(self, "_cursor", None)  # absent when __init__ failed early
        if cursor is not None:
            cursor.close()
            self._cursor = None

    def __enter__(self) -> VideoRecording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_cursor"] = None  # a VideoCapture cannot cross processes
        return state

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    @property
    def camera(self) -> CameraModel:
        return self._camera

    @property
    def camera_height_m(self) -> float | None:
        return self._height_m

    @property
    def camera_pitch_rad(self) -> float | None:
        return self._pitch_rad

    def gps(self) -> GpsStream | None:
        return None if self._sensors is None else self._sensors.gps

    def imu(self) -> ImuStream | None:
        return None if self._sensors is None else self._sensors.imu

    def speed(self) -> SpeedStream | None:
        return None if self._sensors is None else self._sensors.speed

    @property
    def capabilities(self) -> frozenset[str]:
        caps = set()
        if self.gps() is not None:
            caps.add(CAP_GPS)
        if self.imu() is not None:
            caps.add(CAP_IMU)
        if self.speed() is not None:
            caps.add(CAP_SPEED)
        return frozenset(caps)

    def files(self) -> list[Path]:
        extra = [p for p in (self._calib_path, self._csv_path) if p is not None]
        return sorted([self.path] + extra)

    def describe(self) -> dict:
        d = super().describe()
        d.update(source_frames=self.source_frames, container_fps=self.container_fps, fps=self.fps)
        return d


# --- the declaration -----------------------------------------------------------------------


def _open(spec: SpecView, path: Path, cache_dir: Path) -> VideoRecording:
    strict = spec.get("strict")
    offset = spec.get("offset_ms")
    calib = None if (spec.get("calib") or "").lower() == "auto" else param_path(spec, "calib", path.parent)
    hfov, height = spec.get("hfov"), spec.get("height_m")
    return VideoRecording(
        path,
        calib=calib,
        sensors_csv=param_path(spec, "csv", path.parent),
        fps=None if spec.get("fps") is None else float(spec.get("fps")),
        columns=spec_columns(spec),
        rec_id=spec.id,
        source_fps=None if spec.get("source_fps") is None else float(spec.get("source_fps")),
        sensor_offset_ms=None if offset is None else float(offset),
        strict=True if strict is None else strict.lower() in TRUE_WORDS,
        hfov_deg=None if hfov is None else float(hfov),
        height_m=None if height is None else float(height),
    )


KIND = SourceKind(
    name="video",
    help="any video OpenCV decodes + optional ORB-SLAM calibration YAML and sensor CSV "
    "(video:FILE?calib=cam.yaml&csv=sensors.csv&fps=10; without calib: a 70 deg field of view is "
    "assumed, hfov=DEG states yours)",
    form="video:FILE[?calib=YAML|hfov=DEG][&height_m=M][&csv=CSV][&fps=10]",
    words="video files with optional calibration and sensor logs",
    params={
        "calib": "path",
        "csv": "path",
        "fps": "positive",
        "source_fps": "positive",
        "offset_ms": "float",
        "strict": "bool",
        "hfov": "positive",
        "height_m": "positive",
    },
    columns=True,
    open=_open,
    licence=None,  # the user's own recordings: the licence is declared per build
    order=20,
)
