"""Reader of the Bengaluru Driving Dataset (``bdd``) folder layout.

A recording folder ``<root>/`` (its name is the default id) holds::

    rgb_img/<ms>.png     frames, named by their integer timestamp in milliseconds
    depth_img/<ms>.png   optional disparity: uint16 = 256 * disparity_px (0 = invalid);
                         8-bit files are read as whole-pixel disparities
    seg_img/<ms>.png     optional segmentation, Cityscapes palette: vehicle (0, 0, 142),
                         pedestrian (220, 20, 60), background (0, 0, 0)
    <id>.csv             optional phone sensors, one row per frame (see
                         :mod:`pipelines.sources.sensors_csv` for the column mapping)
    <id>_traj.csv        optional trajectory: Timestamp (ms), x, y, z and rot (3x3
                         camera-to-world rotation as 9 numbers, row-major, separated by
                         spaces, commas or semicolons; brackets ignored)
    calib.yaml           ORB-SLAM-style calibration (:mod:`pipelines.sources.calib`)

Rules (each bad input raises a typed error from :mod:`pipelines.contracts.errors`):

- frames are ``rgb_img/*.png`` whose stem is an integer; other files there (e.g.
  ``thumbs.db``, ``frame_a.png``) are skipped with a warning and a note in the report;
  frames are sorted by timestamp (ms -> int64 ns); duplicate timestamps (``0100.png``
  and ``100.png``) are dropped with a warning and counted;
- every frame's size is checked at open from its PNG header (IHDR chunk, no
  decoding): a different size -> :class:`FrameSizeError`; a file that is not a PNG
  -> :class:`CorruptFileError` at open; a truncated or undecodable PNG ->
  :class:`CorruptFileError` naming the file when the frame is read;
- calibration: ``calib`` if given, else ``<root>/calib.yaml``, else the only
  ``<root>/*.yaml`` (one named ``calib*`` wins when there are several); width and
  height default to the frames' size and must match it;
- the sensor CSV is ``<root>/<id>.csv`` (else the only ``*.csv`` that is not a
  ``_traj.csv``); its timestamp column is required, other columns optional; GPS rows
  that repeat the previous fix exactly (a logger holding the last fix) are collapsed
  to the first;
- poses: the trajectory rows are matched to frames by timestamp; frames between two
  rows are interpolated (linear position, slerp rotation); frames outside the
  trajectory's time range get NaN poses (noted in the report);
- every file the reader opens must resolve inside ``root`` (a symlink pointing
  outside it raises :class:`SourceError`), except an explicitly given ``calib``;
- segmentation colours within 40 (sum of absolute channel differences) of a palette
  colour map to it (tolerates lossy re-encoding); others map to background and are
  counted in :attr:`BddRecording.unknown_palette_pixels` and the report's notes.
"""

from __future__ import annotations

import logging
import re
import struct
from pathlib import Path

import numpy as np

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import (
    CalibrationError,
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
)
from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream
from pipelines.sources.base import (
    BDD_PALETTE,
    CAP_DEPTH,
    CAP_DISPARITY,
    CAP_GPS,
    CAP_IMU,
    CAP_POSES,
    CAP_SEMANTIC,
    CAP_SPEED,
    Recording,
    SourceKind,
    SpecView,
    check_timestamps,
)
from pipelines.sources.images import PNG_SIGNATURE, read_png
from pipelines.sources.paths import list_inside, param_path, resolve_inside
from pipelines.sources.sensors_csv import read_sensor_csv, spec_columns

log = logging.getLogger(__name__)

PALETTE_TOLERANCE = 40  # max L1 distance (sum over channels) to snap to a palette colour
TRAJ_COLUMNS = {"timestamp": "Timestamp", "x": "x", "y": "y", "z": "z", "rot": "rot"}
_INT_STEM = re.compile(r"^[0-9]+$")


def png_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from a PNG's IHDR chunk (reads 24 bytes)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise CorruptFileError(path, f"cannot read the file: {e}") from e
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise CorruptFileError(path, "not a PNG file (bad signature or missing IHDR chunk)")
    w, h = struct.unpack(">II", head[16:24])
    if w == 0 or h == 0:
        raise CorruptFileError(path, f"PNG header declares an empty image ({w}x{h})")
    return int(w), int(h)


class BddRecording(Recording):
    """A ``bdd``-layout recording folder (see the module docstring).

    Args:
        root: the recording folder.
        calib: calibration YAML (default: found in ``root``), or ``"auto"``: no file, the
            camera of :mod:`pipelines.sources.camera_prior` is assumed (recorded, warned).
        columns: sensor CSV column mapping, logical name -> header, overriding
            :data:`pipelines.sources.sensors_csv.DEFAULT_COLUMNS`; the trajectory CSV's
            headers can be mapped with the keys ``traj_timestamp``, ``traj_x``,
            ``traj_y``, ``traj_z``, ``traj_rot``.
        rec_id: recording id (default: the folder name).
    """

    source = "bdd"

    def __init__(self, root: Path | str, calib: Path | str | None = None,
                 columns: dict[str, str] | None = None, rec_id: str | None = None):
        super().__init__()
        self.root = Path(root)
        if not self.root.is_dir():
            raise MissingFileError(self.root, "recording folder not found (expected a bdd folder "
                                   "with rgb_img/<ms>.png frames)")
        self.id = rec_id or self.root.resolve().name
        sensor_cols, traj_cols = self._split_columns(columns)
        self._files: list[Path] = []
        self._read_frames()
        self._camera, extras = self._read_calibration(calib)
        self._mount_height = extras.get("mount_height")
        self._mount_pitch = extras.get("mount_pitch")
        self._disp_paths = self._companions("depth_img")
        self._seg_paths = self._companions("seg_img")
        self.unknown_palette_pixels = 0
        self._gps, self._imu, self._speed = self._read_sensors(sensor_cols)
        self._poses = self._read_trajectory(traj_cols)
        log.info("%s: %d frames %dx%d, capabilities %s", self.root, len(self), self._camera.width,
                 self._camera.height, sorted(self.capabilities))

    # --- opening ------------------------------------------------------------------------
    @staticmethod
    def _split_columns(columns: dict[str, str] | None) -> tuple[dict[str, str], dict[str, str]]:
        sensor, traj = {}, dict(TRAJ_COLUMNS)
        for k, v in (columns or {}).items():
            if k.startswith("traj_"):
                key = k[len("traj_"):]
                if key not in TRAJ_COLUMNS:
                    from pipelines.contracts.errors import SpecError

                    raise SpecError(f"unknown trajectory column key '{k}'; known: "
                                    + ", ".join("traj_" + c for c in TRAJ_COLUMNS))
                traj[key] = str(v)
            else:
                sensor[k] = str(v)
        return sensor, traj

    def _list(self, folder: Path, suffixes: tuple[str, ...], what: str) -> list[Path]:
        return list_inside(folder, self.root, suffixes, what=what)

    def _read_frames(self) -> None:
        folder = self.root / "rgb_img"
        if not folder.is_dir():
            raise MissingFileError(folder, "no rgb_img/ folder (expected frames rgb_img/<ms>.png)")
        entries = self._list(folder, ("",), "frame")
        frames: list[tuple[int, Path]] = []
        skipped: list[str] = []
        for p in entries:
            if p.suffix.lower() == ".png" and _INT_STEM.match(p.stem):
                frames.append((int(p.stem), p))
            else:
                skipped.append(p.name)
        if skipped:
            msg = (f"rgb_img: skipped {len(skipped)} file(s) that are not <integer ms>.png "
                   f"(e.g. {skipped[0]!r})")
            log.warning("%s: %s", self.root, msg)
            self.report.notes.append(msg)
        if not frames:
            raise MissingFileError(folder, "no frames: expected PNG files named by their timestamp "
                                   "in milliseconds, e.g. rgb_img/1650000000000.png")
        frames.sort(key=lambda fp: (fp[0], fp[1].name))
        t = np.array([ms for ms, _ in frames], np.int64) * 1_000_000
        keep = check_timestamps(t, folder, self.report, what="frame timestamps")
        self._frame_paths = [p for (_, p), k in zip(frames, keep, strict=True) if k]
        self._t_ns = t[keep]
        sizes = [png_size(p) for p in self._frame_paths]
        first = sizes[0]
        for p, sz in zip(self._frame_paths, sizes, strict=True):
            if sz != first:
                raise FrameSizeError(p, f"frame is {sz[0]}x{sz[1]} but {self._frame_paths[0].name} "
                                     f"is {first[0]}x{first[1]}; all frames must have one size")
        self._size = first
        self._files += self._frame_paths

    def _find_calibration(self, calib: Path | str | None) -> Path:
        if calib is not None:
            return Path(calib)
        default = self.root / "calib.yaml"
        if default.exists():
            return default
        yamls = self._list(self.root, (".yaml", ".yml"), "calibration YAML")
        if len(yamls) == 1:
            return yamls[0]
        named = [p for p in yamls if p.name.lower().startswith("calib")]
        if len(named) == 1:
            return named[0]
        if not yamls:
            raise MissingFileError(default, "no calibration YAML in the recording folder (expected "
                                   "calib.yaml with Camera.fx, Camera.fy, Camera.cx, Camera.cy, ...)")
        raise CalibrationError(self.root, "several calibration YAML files ("
                               + ", ".join(p.name for p in yamls) + "); pass calib= to choose one")

    def _read_calibration(self, calib: Path | str | None) -> tuple[CameraModel, dict]:
        from pipelines.sources.calib import load_calibration

        if isinstance(calib, str) and calib == "auto":
            from pipelines.sources.camera_prior import (
                PRIOR_HEIGHT_M,
                PRIOR_HFOV_DEG,
                announce,
                prior_camera,
                prior_record,
                prior_words,
            )

            w, h = self._size
            self._calibration = prior_record(w, PRIOR_HFOV_DEG, False, PRIOR_HEIGHT_M, False)
            announce(self.root, f"calib=auto: {prior_words(self._calibration)}", self.report)
            return prior_camera(w, h), {"mount_height": PRIOR_HEIGHT_M, "mount_pitch": None}
        path = self._find_calibration(calib)
        if calib is None:
            path = resolve_inside(path, self.root, what="calibration YAML")
        cam, extras = load_calibration(path, fallback_size=self._size)
        if (cam.width, cam.height) != self._size:
            raise CalibrationError(path, f"calibration is for {cam.width}x{cam.height} frames but the "
                                   f"frames are {self._size[0]}x{self._size[1]}")
        self._files.append(Path(path))
        self._calibration = {"intrinsics": {"source": "file", "file": Path(path).name}}
        return cam, extras

    def _companions(self, sub: str) -> list[Path | None] | None:
        """Per-frame files ``<sub>/<same name>.png``; None when the folder is absent."""
        folder = self.root / sub
        if not folder.is_dir():
            return None
        have = {p.name: p for p in self._list(folder, (".png",), f"{sub} image")}
        out = [have.get(p.name) for p in self._frame_paths]
        missing = sum(x is None for x in out)
        if missing:
            msg = f"{sub}: {missing} of {len(out)} frames have no file"
            log.warning("%s: %s", self.root, msg)
            self.report.notes.append(msg)
        self._files += [p for p in out if p is not None]
        return out

    def _sensor_csv_path(self) -> Path | None:
        p = self.root / f"{self.id}.csv"
        if p.exists():
            return p
        p = self.root / f"{self.root.name}.csv"
        if p.exists():
            return p
        csvs = [c for c in self._list(self.root, (".csv",), "sensor CSV")
                if not c.name.endswith("_traj.csv")]
        if len(csvs) == 1:
            return csvs[0]
        if len(csvs) > 1:
            msg = "several sensor CSVs (" + ", ".join(c.name for c in csvs) + f"); none named {self.id}.csv"
            log.warning("%s: %s; streams absent", self.root, msg)
            self.report.notes.append(msg)
        return None

    def _read_sensors(self, columns: dict[str, str]):
        path = self._sensor_csv_path()
        if path is None:
            return None, None, None
        table = read_sensor_csv(path, columns, root=self.root)
        table.require_overlap(self.timestamps_ns)
        self.report.dropped_duplicate_timestamps += table.report.dropped_duplicate_timestamps
        self.report.dropped_unreadable_rows += table.report.dropped_unreadable_rows
        self.report.notes += table.report.notes
        self._files.append(path)
        gps = table.gps
        if gps is not None and len(gps) > 1:
            same = np.ones(len(gps), bool)
            same[0] = False
            for a in (gps.lat, gps.lon, gps.alt, gps.accuracy):
                eq = (a[1:] == a[:-1]) | (np.isnan(a[1:]) & np.isnan(a[:-1]))
                same[1:] &= eq
            if same.any():
                keep = ~same
                gps = GpsStream(gps.t_ns[keep], gps.lat[keep], gps.lon[keep], gps.alt[keep],
                                gps.accuracy[keep])
        return gps, table.imu, table.speed

    def _read_trajectory(self, cols: dict[str, str]) -> np.ndarray | None:
        import csv

        path = self.root / f"{self.id}_traj.csv"
        if not path.exists():
            cands = self._list(self.root, ("_traj.csv",), "trajectory CSV")
            if len(cands) != 1:
                return None
            path = cands[0]
        resolve_inside(path, self.root, what="trajectory CSV")
        try:
            with open(path, newline="", encoding="utf-8-sig") as f:
                reader = csv.reader(f)
                header = [h.strip() for h in next(reader, [])]
                rows = [r for r in reader if r and any(c.strip() for c in r)]
        except (OSError, UnicodeDecodeError, csv.Error) as e:
            raise CorruptFileError(path, f"cannot read the trajectory CSV: {e}") from e
        index = {h: i for i, h in enumerate(header)}
        for key in ("timestamp", "x", "y", "z", "rot"):
            if cols[key] not in index:
                raise CorruptFileError(path, f"no column '{cols[key]}' (columns found: {', '.join(header)}); "
                                       f"map yours with columns={{'traj_{key}': 'YourName'}}")
        n = len(rows)
        t = np.empty(n, np.int64)
        pos = np.empty((n, 3))
        rot = np.empty((n, 3, 3))
        ir = index[cols["rot"]]
        for j, r in enumerate(rows):
            line = j + 2
            try:
                ts = r[index[cols["timestamp"]]].strip()
                t[j] = int(ts) * 1_000_000 if _INT_STEM.match(ts) else int(round(float(ts) * 1e6))
                pos[j] = [float(r[index[cols[k]]]) for k in ("x", "y", "z")]
                # rot is one cell, or 9 cells when written with unquoted commas
                cells = r[ir:ir + 9] if len(r) == len(header) + 8 else r[ir:ir + 1]
                vals = [float(v) for v in re.split(r"[\s,;\[\]]+", " ".join(cells)) if v]
            except (ValueError, IndexError) as e:
                raise CorruptFileError(path, f"line {line}: unreadable row ({e})") from e
            if len(vals) != 9:
                raise CorruptFileError(path, f"line {line}: rot has {len(vals)} numbers, expected 9 "
                                       "(a 3x3 rotation, row-major)")
            rot[j] = np.array(vals).reshape(3, 3)
        if n == 0:
            raise CorruptFileError(path, "trajectory CSV has no data rows")
        keep = check_timestamps(t, path, self.report, what="trajectory timestamps")
        t, pos, rot = t[keep], pos[keep], rot[keep]
        self._files.append(path)
        return _align_poses(t, pos, rot, self._t_ns, path, self.report)

    # --- Recording interface ------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._t_ns.shape[0])

    @property
    def timestamps_ns(self) -> np.ndarray:
        return self._t_ns

    def _check(self, index: int) -> int:
        if not 0 <= index < len(self):
            raise IndexError(f"frame index {index} out of range [0, {len(self)})")
        return index

    def frame(self, index: int) -> np.ndarray:
        import cv2

        p = self._frame_paths[self._check(index)]
        img = read_png(p, cv2.IMREAD_COLOR)
        if (img.shape[1], img.shape[0]) != self._size:
            raise FrameSizeError(p, f"decoded frame is {img.shape[1]}x{img.shape[0]}, expected "
                                 f"{self._size[0]}x{self._size[1]}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    @property
    def camera(self) -> CameraModel:
        return self._camera

    @property
    def camera_height_m(self) -> float | None:
        return self._mount_height

    @property
    def camera_pitch_rad(self) -> float | None:
        return self._mount_pitch

    def gps(self) -> GpsStream | None:
        return self._gps

    def imu(self) -> ImuStream | None:
        return self._imu

    def speed(self) -> SpeedStream | None:
        return self._speed

    def disparity(self, index: int) -> np.ndarray | None:
        import cv2

        if self._disp_paths is None:
            return None
        p = self._disp_paths[self._check(index)]
        if p is None:
            return None
        img = read_png(p, cv2.IMREAD_UNCHANGED)
        if img.ndim != 2:
            raise CorruptFileError(p, f"disparity PNG must have one channel, found {img.shape[2]}")
        if (img.shape[1], img.shape[0]) != self._size:
            raise FrameSizeError(p, f"disparity is {img.shape[1]}x{img.shape[0]}, frames are "
                                 f"{self._size[0]}x{self._size[1]}")
        if img.dtype == np.uint16:
            return img.astype(np.float32) / np.float32(256.0)
        return img.astype(np.float32)

    def depth(self, index: int) -> np.ndarray | None:
        bf = self._camera.bf
        if bf is None:
            return None
        disp = self.disparity(index)
        if disp is None:
            return None
        with np.errstate(divide="ignore"):
            return np.where(disp > 0, np.float32(bf) / np.where(disp > 0, disp, 1), 0).astype(np.float32)

    def semantic(self, index: int) -> np.ndarray | None:
        import cv2

        if self._seg_paths is None:
            return None
        p = self._seg_paths[self._check(index)]
        if p is None:
            return None
        img = read_png(p, cv2.IMREAD_COLOR)
        if (img.shape[1], img.shape[0]) != self._size:
            raise FrameSizeError(p, f"segmentation is {img.shape[1]}x{img.shape[0]}, frames are "
                                 f"{self._size[0]}x{self._size[1]}")
        out, unknown = palette_to_classes(img[:, :, ::-1])
        if unknown:
            self.unknown_palette_pixels += unknown
            note = f"seg_img: {self.unknown_palette_pixels} pixels of unknown colours read as background"
            notes = [n for n in self.report.notes if not n.startswith("seg_img: ")]
            self.report.notes[:] = notes + [note]
            log.debug("%s: %d pixels of unknown colours", p, unknown)
        return out

    def poses(self) -> np.ndarray | None:
        return self._poses

    @property
    def capabilities(self) -> frozenset[str]:
        caps = set()
        if self._gps is not None:
            caps.add(CAP_GPS)
        if self._imu is not None:
            caps.add(CAP_IMU)
        if self._speed is not None:
            caps.add(CAP_SPEED)
        if self._disp_paths is not None and all(p is not None for p in self._disp_paths):
            caps.add(CAP_DISPARITY)
            if self._camera.bf is not None:
                caps.add(CAP_DEPTH)
        if self._seg_paths is not None and all(p is not None for p in self._seg_paths):
            caps.add(CAP_SEMANTIC)
        if self._poses is not None:
            caps.add(CAP_POSES)
        return frozenset(caps)

    def files(self) -> list[Path]:
        return sorted(set(self._files))


_PALETTE = np.array(list(BDD_PALETTE.keys()), np.int32)  # (3, 3) RGB
_PALETTE_IDS = np.array([CLASS_ID[name] for name in BDD_PALETTE.values()], np.uint8)


def palette_to_classes(rgb: np.ndarray) -> tuple[np.ndarray, int]:
    """Map an RGB (H, W, 3) palette image to d3nav class ids; returns ``(ids, unknown)``
    with ``unknown`` the number of pixels not within PALETTE_TOLERANCE of a colour."""
    x = rgb.reshape(-1, 3).astype(np.int32)
    dist = np.abs(x[:, None, :] - _PALETTE[None, :, :]).sum(-1)
    best = dist.argmin(1)
    ok = dist[np.arange(x.shape[0]), best] <= PALETTE_TOLERANCE
    ids = np.where(ok, _PALETTE_IDS[best], CLASS_ID["background"]).astype(np.uint8)
    return ids.reshape(rgb.shape[:2]), int((~ok).sum())


def _align_poses(t: np.ndarray, pos: np.ndarray, rot: np.ndarray, frames_t: np.ndarray,
                 path: Path, report) -> np.ndarray:
    """(N, 3, 4) poses at the frame times: exact rows where timestamps match, linear /
    slerp interpolation between rows, NaN outside the trajectory's time range."""
    from scipy.spatial.transform import Rotation, Slerp

    if not (np.isfinite(pos).all() and np.isfinite(rot).all()):
        raise CorruptFileError(path, "trajectory has non-finite values")
    out = np.full((frames_t.shape[0], 3, 4), np.nan)
    j = np.searchsorted(t, frames_t)
    exact = (j < t.shape[0]) & (t[np.minimum(j, t.shape[0] - 1)] == frames_t)
    out[exact, :, :3] = rot[j[exact]]
    out[exact, :, 3] = pos[j[exact]]
    inside = ~exact & (frames_t > t[0]) & (frames_t < t[-1])
    if inside.any():
        fi = np.flatnonzero(inside)
        lo, hi = j[fi] - 1, j[fi]
        w = ((frames_t[fi] - t[lo]) / (t[hi] - t[lo]).astype(np.float64))[:, None]
        out[fi, :, 3] = pos[lo] * (1 - w) + pos[hi] * w
        try:
            r = Rotation.from_matrix(rot)
        except ValueError as e:
            raise CorruptFileError(path, f"rot is not a rotation matrix: {e}") from e
        out[fi, :, :3] = Slerp(t.astype(np.float64), r)(frames_t[fi].astype(np.float64)).as_matrix()
    outside = int((~exact & ~inside).sum())
    if outside:
        msg = f"{path.name}: {outside} frames outside the trajectory's time range have NaN poses"
        log.warning(msg)
        report.notes.append(msg)
    return out


# --- the declaration -----------------------------------------------------------------------


def _open(spec: SpecView, path: Path, cache_dir: Path) -> BddRecording:
    auto = (spec.get("calib") or "").lower() == "auto"
    return BddRecording(
        path, calib="auto" if auto else param_path(spec, "calib", path), columns=spec_columns(spec), rec_id=spec.id
    )


KIND = SourceKind(
    name="bdd",
    help="Bengaluru Driving Dataset folder: rgb_img/<ms>.png, <id>.csv, calibration YAML "
    "(bdd:DIR?calib=calib.yaml)",
    form="bdd:DIR[?calib=YAML|auto]",
    words="Bengaluru Driving Dataset-layout recordings (phone video with GPS / IMU)",
    params={"calib": "path"},
    columns=True,
    open=_open,
    licence=None,  # the user's own recordings: the licence is declared per build
    order=10,
)
