"""The one interface every recording source implements, and the declaration it makes.

A :class:`Recording` is one continuous drive. Conventions (DESIGN.md):

- timestamps are ``int64`` nanoseconds, strictly increasing;
- frames are RGB ``uint8`` arrays of shape ``(H, W, 3)``, read one at a time
  (streaming: no source loads a whole video into memory);
- the camera model (:mod:`pipelines.contracts.camera`) is in pixels of the source
  frames; poses are camera-to-world 3x4 matrices in metres;
- sensor streams are :mod:`pipelines.contracts.streams`;
- labels a source ships are optional and flagged in :attr:`Recording.capabilities`.

Each reader module also declares its kind (:class:`SourceKind`, named ``KIND``): the
spec parser, ``d3nav sources`` and the dataset card read everything about a source
from that declaration (:mod:`pipelines.sources.kinds` lists the reader modules).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.licence import Licence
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
        # readers replace it when the camera was assumed (see :attr:`calibration`)
        self._calibration: dict = {"intrinsics": {"source": "file"}}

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

    @property
    def calibration(self) -> dict:
        """Where the camera model and mounting came from: ``{"intrinsics": {"source": ...}}``
        (``source``: ``file`` for the recording's own calibration; ``prior`` / ``spec`` for an
        assumed camera, see :mod:`pipelines.sources.camera_prior`), plus ``height`` when
        that was assumed or given in the spec."""
        return self._calibration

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

    def ego_causes(self) -> list[str] | None:
        """Why the ego drives as it does at each frame (N,), from the source's ground
        truth (names of :data:`pipelines.sources.synthetic.causes.CAUSES`); or None."""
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
            "calibration": self.calibration,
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


# --- the declaration every reader module makes --------------------------------------------

# Types a spec parameter can be declared with; the parser checks values against them.
# "path": relative to the recording folder and kept inside it (pipelines.sources.paths);
# "positive" / "float": a number (> 0 for positive); "bool": one of the words below.
PARAM_TYPES = ("path", "str", "float", "positive", "bool")
TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("0", "false", "no", "off")


class SpecView(Protocol):
    """What an opener reads of a :class:`pipelines.sources.spec.RecordingSpec` (readers do
    not import the spec parser: it imports them, through their declarations)."""

    kind: str
    path: str | None
    params: tuple[tuple[str, str], ...]
    id: str | None

    def get(self, key: str, default: str | None = None) -> str | None: ...

    def to_text(self) -> str: ...


@dataclass(frozen=True, eq=False)
class SourceKind:
    """Everything the project knows about one kind of recording source.

    ``open(spec, path, cache_dir)`` opens a recording: ``path`` is the spec's path
    resolved against the caller's base folder (None for a kind without a path),
    ``cache_dir`` where generated recordings go.
    """

    name: str  # the spec's ``kind:`` (lower case)
    help: str  # one line for ``d3nav sources``
    form: str  # the accepted spec form, listed in every spec error
    words: str  # the dataset card's words for its recordings
    params: Mapping[str, str] | None  # parameter -> one of PARAM_TYPES; None: free-form (the reader checks)
    open: Callable[..., Recording]  # open(spec: SpecView, path, cache_dir), see above
    required: tuple[str, ...] = ()  # parameters the spec must give
    columns: bool = False  # takes sensor CSV column mappings ``col.NAME=HEADER``
    path: bool = True  # the spec names a file or folder (else ``kind:key=value,key=value``)
    licence: Licence | None = None  # None: the user's own recordings, declared per build
    citation: str | None = None  # the dataset card's reference for its recordings
    order: int = 100  # position in ``d3nav sources`` and in the forms a spec error lists (then name)

    def __post_init__(self) -> None:
        bad = [f"{k}: {t}" for k, t in (self.params or {}).items() if t not in PARAM_TYPES]
        if bad or not set(self.required) <= set(self.params or {}):
            raise ValueError(f"source kind '{self.name}': parameter types must be among "
                             f"{PARAM_TYPES}, required parameters declared; got {bad or self.required}")
