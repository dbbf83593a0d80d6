"""The one interface every recording source implements.

A :class:`Recording` is one continuous drive. Conventions (DESIGN.md):

- timestamps are ``int64`` nanoseconds, strictly increasing;
- frames are RGB ``uint8`` arrays of shape ``(H, W, 3)``, read one at a time
  (streaming: no source loads a whole video into memory);
- the camera model (:mod:`pipelines.contracts.camera`) is in pixels of the source
  frames; poses are camera-to-world 3x4 matrices in metres;
- sensor streams are :mod:`pipelines.contracts.streams`;
- labels a source ships are optional and flagged in :attr:`Recording.capabilities`.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream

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

# The bdd layout's colour palette (Cityscapes colours for its three classes).
BDD_PALETTE: dict[tuple[int, int, int], str] = {
    (0, 0, 0): "background",
    (0, 0, 142): "vehicle",
    (220, 20, 60): "pedestrian",
}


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
    from pipelines.contracts.errors import TimestampError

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
