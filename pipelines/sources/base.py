"""The one interface every recording source implements.

A :class:`Recording` is one continuous drive. Conventions (DESIGN.md):

- timestamps are ``int64`` nanoseconds, strictly increasing;
- frames are RGB ``uint8`` arrays of shape ``(H, W, 3)``, read one at a time
  (streaming: no source loads a whole video into memory);
- the camera model is pinhole + OpenCV radial/tangential distortion
  ``(k1, k2, p1, p2, k3)``, in pixels of the source frames;
- camera coordinates follow OpenCV (x right, y down, z forward); poses are
  camera-to-world 3x4 matrices in metres;
- the IMU stream is in the vehicle body frame (x forward, y left, z up): gyro in
  rad/s, accelerometer as specific force in m/s^2 (about +9.81 on z at rest);
- GPS is WGS84 latitude / longitude in degrees, altitude in metres, accuracy (1-sigma
  horizontal) in metres;
- labels a source ships are optional and flagged in :attr:`Recording.capabilities`.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Capability flags a recording may announce.
CAP_GPS = "gps"
CAP_IMU = "imu"
CAP_SPEED = "speed"
CAP_DEPTH = "depth"  # source-provided metric depth
CAP_DISPARITY = "disparity"  # source-provided disparity (relative unless bf is known)
CAP_SEMANTIC = "semantic"  # source-provided semantic map in d3nav class ids
CAP_INSTANCE = "instance"  # source-provided instance ids
CAP_POSES = "poses"  # source-provided camera-to-world poses
CAP_STEREO = "stereo"  # a right camera is available
CAP_GROUND_TRUTH = "ground_truth"  # full evaluation ground truth (synthetic world)

# d3nav semantic class ids (DESIGN.md). Defined here once.
CLASSES: tuple[str, ...] = (
    "background",
    "road",
    "footpath",
    "building",
    "vegetation",
    "pole",
    "vehicle",
    "two_wheeler",
    "pedestrian",
    "sky",
)
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}

# The bdd layout's colour palette (Cityscapes colours for its three classes).
BDD_PALETTE: dict[tuple[int, int, int], str] = {
    (0, 0, 0): "background",
    (0, 0, 142): "vehicle",
    (220, 20, 60): "pedestrian",
}


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics in pixels plus OpenCV distortion, for frames of ``width x height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    # Stereo baseline times fx (ORB-SLAM's ``Camera.bf``), pixels * metres; None if unknown.
    bf: float | None = None

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.dist)

    def scaled(self, sx: float, sy: float, width: int, height: int) -> CameraModel:
        """Intrinsics after resizing the image by ``(sx, sy)`` to ``width x height``.

        Pixel centres convention: u' = (u + 0.5) * sx - 0.5.
        """
        return CameraModel(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
            dist=self.dist,
            bf=None if self.bf is None else self.bf * sx,
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> CameraModel:
        """Intrinsics after cropping a ``width x height`` window whose top-left is ``(x0, y0)``."""
        return CameraModel(
            fx=self.fx,
            fy=self.fy,
            cx=self.cx - x0,
            cy=self.cy - y0,
            width=width,
            height=height,
            dist=self.dist,
            bf=self.bf,
        )

    def to_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "dist": list(self.dist),
            "bf": self.bf,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        return cls(
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            width=int(d["width"]),
            height=int(d["height"]),
            dist=tuple(float(x) for x in d.get("dist", (0, 0, 0, 0, 0))),
            bf=None if d.get("bf") is None else float(d["bf"]),
        )


@dataclass(frozen=True)
class GpsStream:
    """GPS fixes. ``t_ns`` (N,) int64; ``lat``/``lon`` (N,) float64 degrees;
    ``alt`` (N,) float64 metres (NaN if absent); ``accuracy`` (N,) float64 metres (NaN if absent)."""

    t_ns: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    accuracy: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class ImuStream:
    """IMU samples in the body frame. ``t_ns`` (N,) int64; ``gyro`` (N, 3) rad/s;
    ``accel`` (N, 3) m/s^2 specific force."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class SpeedStream:
    """Wheel speed. ``t_ns`` (N,) int64; ``speed`` (N,) float64 m/s."""

    t_ns: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class ReadReport:
    """Recoveries a reader made (logged as warnings and counted in the manifest)."""

    dropped_duplicate_timestamps: int = 0
    dropped_unreadable_rows: int = 0
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "dropped_duplicate_timestamps": self.dropped_duplicate_timestamps,
            "dropped_unreadable_rows": self.dropped_unreadable_rows,
            "notes": list(self.notes),
        }


class Recording(abc.ABC):
    """One continuous drive, read lazily.

    Subclasses set :attr:`id`, :attr:`source` and implement the abstract members.
    Optional streams and labels return ``None`` when absent.
    """

    id: str
    source: str

    def __init__(self) -> None:
        self.report = ReadReport()

    # --- frames -------------------------------------------------------------
    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of frames."""

    @property
    @abc.abstractmethod
    def timestamps_ns(self) -> np.ndarray:
        """(N,) int64 nanoseconds, strictly increasing."""

    @abc.abstractmethod
    def frame(self, index: int) -> np.ndarray:
        """Frame ``index`` as RGB uint8 (H, W, 3). Raises CorruptFileError if undecodable."""

    def frames(self, indices: Sequence[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(index, frame)`` in order; override for sequential decoders (video)."""
        for i in range(len(self)) if indices is None else indices:
            yield int(i), self.frame(int(i))

    @property
    @abc.abstractmethod
    def camera(self) -> CameraModel:
        """Intrinsics and distortion of the source frames."""

    # --- camera mounting ------------------------------------------------------
    @property
    def camera_height_m(self) -> float | None:
        """Height of the camera's optical centre above the road, metres, if known."""
        return None

    @property
    def camera_pitch_rad(self) -> float | None:
        """Camera pitch, radians, positive = looking down, if known."""
        return None

    # --- streams --------------------------------------------------------------
    def gps(self) -> GpsStream | None:
        return None

    def imu(self) -> ImuStream | None:
        return None

    def speed(self) -> SpeedStream | None:
        return None

    # --- source-provided labels ----------------------------------------------
    def depth(self, index: int) -> np.ndarray | None:
        """Source-provided metric depth, float32 (H, W) metres, 0 = invalid; or None."""
        return None

    def disparity(self, index: int) -> np.ndarray | None:
        """Source-provided disparity in pixels, float32 (H, W), 0 = invalid; or None."""
        return None

    def semantic(self, index: int) -> np.ndarray | None:
        """Source-provided semantic map in d3nav class ids, uint8 (H, W); or None."""
        return None

    def instances(self, index: int) -> np.ndarray | None:
        """Source-provided instance ids, uint16 (H, W), 0 = no instance; or None."""
        return None

    def poses(self) -> np.ndarray | None:
        """Source-provided camera-to-world poses, float64 (N, 3, 4) metres; or None."""
        return None

    # --- bookkeeping ----------------------------------------------------------
    @property
    def capabilities(self) -> frozenset[str]:
        """Which optional streams and labels this recording has (CAP_* flags)."""
        return frozenset()

    @abc.abstractmethod
    def files(self) -> list[Path]:
        """Every raw file this source reads, for fingerprinting (sorted)."""

    def describe(self) -> dict:
        """A small JSON-able summary for manifests and logs."""
        ts = self.timestamps_ns
        return {
            "id": self.id,
            "source": self.source,
            "frames": len(self),
            "duration_s": float((ts[-1] - ts[0]) / 1e9) if len(ts) > 1 else 0.0,
            "camera": self.camera.to_dict(),
            "camera_height_m": self.camera_height_m,
            "camera_pitch_rad": self.camera_pitch_rad,
            "capabilities": sorted(self.capabilities),
            "read_report": self.report.to_dict(),
        }


def check_timestamps(t_ns: np.ndarray, path: Path | str, report: ReadReport | None = None,
                     what: str = "frame timestamps") -> np.ndarray:
    """Validate timestamps; drop exact duplicates (recorded in ``report``), reject the rest.

    Returns the boolean mask of entries kept. Raises :class:`TimestampError` on empty
    input or on a timestamp that goes backwards.
    """
    from pipelines.errors import TimestampError

    t = np.asarray(t_ns, dtype=np.int64)
    if t.size == 0:
        raise TimestampError(path, f"no {what}: expected at least one")
    d = np.diff(t)
    if np.any(d < 0):
        i = int(np.argmax(d < 0))
        raise TimestampError(
            path,
            f"{what} go backwards at entry {i + 1} ({t[i]} ns then {t[i + 1]} ns); "
            "expected monotonically increasing timestamps",
        )
    keep = np.ones(t.size, dtype=bool)
    keep[1:] = d > 0
    dup = int((~keep).sum())
    if dup:
        import logging

        logging.getLogger(__name__).warning("%s: dropped %d duplicate %s", path, dup, what)
        if report is not None:
            report.dropped_duplicate_timestamps += dup
    return keep
