"""Opening a generated synthetic recording, and generating one on demand into a cache.

:class:`SyntheticRecording` reads the folder exactly like the ``bdd`` reader does
(frames, 3-class segmentation, disparity, sensor CSV, trajectory, calibration), then
replaces the per-frame CSV streams by the native-rate streams of ``gt/`` and adds
:attr:`SyntheticRecording.ground_truth` for evaluation.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import MissingFileError
from pipelines.contracts.licence import Licence
from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream
from pipelines.sources.base import (
    CAP_GPS,
    CAP_GROUND_TRUTH,
    CAP_IMU,
    CAP_SPEED,
    SourceKind,
    SpecView,
)
from pipelines.sources.bdd import BddRecording
from pipelines.sources.images import read_png
from pipelines.sources.synthetic.config import WorldConfig, check_rec_id, default_id, spec_identity

log = logging.getLogger(__name__)


def _parquet(path: Path):
    import pyarrow.parquet as pq

    if not path.is_file():
        raise MissingFileError(path, "ground-truth file missing from the synthetic recording")
    return pq.read_table(path)


class GroundTruth:
    """Full ground truth of a synthetic recording (``<root>/gt/``), read lazily.

    Frame ``i`` is the recording's frame ``i`` (same timestamps and file names).
    """

    def __init__(self, root: Path, frame_names: list[str]):
        self.root = Path(root) / "gt"
        self._names = frame_names
        self._world: dict | None = None

    def world(self) -> dict:
        """``world.json``: seed, parameters, generator version, camera, noise realisation."""
        if self._world is None:
            p = self.root / "world.json"
            if not p.is_file():
                raise MissingFileError(p, "world.json missing from the synthetic recording")
            self._world = json.loads(p.read_text())
        return self._world

    def poses(self) -> np.ndarray:
        """Camera-to-world poses (N, 3, 4) float64 from ``poses.txt`` (KITTI format)."""
        p = self.root / "poses.txt"
        if not p.is_file():
            raise MissingFileError(p, "poses.txt missing from the synthetic recording")
        return np.loadtxt(p, dtype=np.float64, ndmin=2).reshape(-1, 3, 4)

    def _png(self, sub: str, index: int) -> np.ndarray:
        import cv2

        return read_png(self.root / sub / self._names[index], cv2.IMREAD_UNCHANGED)

    def depth(self, index: int) -> np.ndarray:
        """Z-depth (H, W) float32 metres; 0 = sky or beyond 65.535 m."""
        return self._png("depth", index).astype(np.float32) / np.float32(1000.0)

    def semantic(self, index: int) -> np.ndarray:
        """Class ids (H, W) uint8 (:data:`pipelines.contracts.classes.CLASSES`)."""
        return self._png("semantic", index)

    def instances(self, index: int) -> np.ndarray:
        """Agent ids (H, W) uint16, 0 = no agent; an id is the same agent in every frame."""
        return self._png("instance", index)

    def agents(self):
        """pyarrow Table, one row per agent per frame (3-D boxes; see the writer)."""
        return _parquet(self.root / "agents.parquet")

    def ego(self):
        """pyarrow Table, one row per frame: the ego's speed, acceleration, yaw rate and
        the cause it is reacting to (see :mod:`pipelines.sources.synthetic.causes`)."""
        return _parquet(self.root / "ego.parquet")

    def road(self):
        """pyarrow Table of the road centreline (s, x, y, heading, curvature, width)."""
        return _parquet(self.root / "road.parquet")

    def imu_table(self):
        """pyarrow Table of the IMU stream with noisy and ``*_clean`` columns."""
        return _parquet(self.root / "imu.parquet")

    def speed_table(self):
        return _parquet(self.root / "speed.parquet")

    def gps_table(self):
        return _parquet(self.root / "gps.parquet")

    def files(self) -> list[Path]:
        out = [self.root / n for n in ("world.json", "poses.txt", "agents.parquet", "ego.parquet", "road.parquet",
                                        "imu.parquet", "speed.parquet", "gps.parquet")]
        for sub in ("depth", "semantic", "instance"):
            out += [self.root / sub / n for n in self._names]
        return out


class SyntheticRecording(BddRecording):
    """A generated synthetic recording folder (``bdd`` layout + ``gt/``).

    Streams (GPS, IMU, speed) come from ``gt/*.parquet`` at their native rates (noisy
    columns); :attr:`ground_truth` gives poses, metric depth, semantic and instance
    masks, agent boxes and ``world.json``.
    """

    source = "synthetic"

    def __init__(self, root: Path | str, rec_id: str | None = None):
        root = Path(root)
        if not (root / "gt" / "world.json").is_file():
            raise MissingFileError(root / "gt" / "world.json",
                                   "not a synthetic recording (no gt/world.json); generate one with "
                                   "pipelines.sources.synthetic.generate or `d3nav synth`")
        super().__init__(root, rec_id=rec_id)
        self.ground_truth = GroundTruth(root, [p.name for p in self._frame_paths])
        gt = root / "gt"
        g = _parquet(gt / "gps.parquet")
        self._gps = GpsStream(
            t_ns=g["t_ns"].to_numpy().astype(np.int64), lat=g["lat"].to_numpy(),
            lon=g["lon"].to_numpy(), alt=g["alt"].to_numpy(), accuracy=g["accuracy"].to_numpy(),
        ) if g.num_rows else None
        m = _parquet(gt / "imu.parquet")
        self._imu = ImuStream(
            t_ns=m["t_ns"].to_numpy().astype(np.int64),
            gyro=np.stack([m[f"gyro_{a}"].to_numpy() for a in "xyz"], 1),
            accel=np.stack([m[f"accel_{a}"].to_numpy() for a in "xyz"], 1),
        )
        s = _parquet(gt / "speed.parquet")
        self._speed = SpeedStream(t_ns=s["t_ns"].to_numpy().astype(np.int64), speed=s["speed"].to_numpy())
        self._files += self.ground_truth.files()

    @property
    def capabilities(self) -> frozenset[str]:
        caps = set(super().capabilities) | {CAP_IMU, CAP_SPEED, CAP_GROUND_TRUTH}
        if self._gps is not None:
            caps.add(CAP_GPS)
        return frozenset(caps)

    def world(self) -> dict:
        return self.ground_truth.world()

    def ego_causes(self) -> list[str] | None:
        t = self.ground_truth.ego()
        causes = t.column("cause").to_pylist()
        if len(causes) != len(self):
            raise MissingFileError(self.root / "gt" / "ego.parquet",
                                   f"{len(causes)} rows, expected one per frame ({len(self)})")
        return causes


def cache_key(cfg: WorldConfig) -> str:
    """Short hash (16 hex digits) of :func:`spec_identity`, the cache folder name."""
    text = json.dumps(spec_identity(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def open_synthetic(params: dict, cache_dir: Path | str, rec_id: str | None = None) -> SyntheticRecording:
    """Open the synthetic recording of ``params``, generating it first if needed.

    It lives in ``<cache_dir>/synthetic/<cache_key>/<id>``; generation is atomic and two
    processes racing for it both end up with the one that was renamed into place first.
    Raises :class:`SpecError` for bad parameters.
    """
    from pipelines.sources.synthetic.writer import generate

    cfg = WorldConfig.from_params(params)
    rid = check_rec_id(rec_id or default_id(cfg))
    folder = Path(cache_dir) / "synthetic" / cache_key(cfg)
    final = folder / rid
    if not (final / "gt" / "world.json").is_file():
        log.info("generating synthetic recording %s into %s", rid, folder)
        final = generate(cfg, folder, rid, replace=False)
    return SyntheticRecording(final, rec_id=rid)


# --- the declaration -----------------------------------------------------------------------


def _open(spec: SpecView, path: None, cache_dir: Path) -> SyntheticRecording:
    # Values stay strings: WorldConfig.from_params coerces and validates them (the
    # registry builds its identity from the same dict).
    return open_synthetic(dict(spec.params), cache_dir, rec_id=spec.id)


KIND = SourceKind(
    name="synthetic",
    help="the built-in procedural unstructured-traffic world (synthetic:seed=3,frames=300)",
    form="synthetic:seed=3,frames=300  (or synthetic:?seed=3&frames=300)",
    words="d3nav's procedural synthetic world of unstructured traffic: ray-cast 3-D scenes, "
    "no real camera data",
    params=None,  # WorldConfig.from_params checks them
    path=False,
    open=_open,
    licence=Licence(
        "cc-by-4.0",
        text="rendered by d3nav's procedural world of unstructured traffic; the generated data "
        "are released under Creative Commons Attribution 4.0",
    ),
    order=50,
)
