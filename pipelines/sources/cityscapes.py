"""Cityscapes / IDD single frames with segmentation ground truth (``cityscapes:DIR``).

Layout of ``DIR``::

    leftImg8bit/<split>/<city>/<name>_leftImg8bit.png      RGB frames (.jpg accepted)
    gtFine/<split>/<city>/<name>_gtFine_labelIds.png        Cityscapes label ids (uint8)
    gtFine/<split>/<city>/<name>_gtFine_instanceIds.png     class*1000 + k (uint16)
    camera/<split>/<city>/<name>_camera.json                optional intrinsics/extrinsics

IDD (India Driving Dataset) uses the same tree; its label PNGs, as written by the
AutoNUE ``createLabels`` helper, are ``*_gtFine_labellevel3Ids.png`` and
``*_gtFine_instancelevel3Ids.png`` in IDD's 26 level-3 ids (``label_set="idd"``;
``auto`` picks whichever files the first frame has). IDD ships no camera json.

Frames are single stills, not a video: they are sorted by file name and given
synthetic timestamps ``i * 1 s`` (1 frame per second), so nothing downstream mistakes
them for a contiguous 10 Hz drive (every trajectory window spans several "seconds"
of unrelated frames and comes out invalid). ``split=None`` is accepted only when the
tree holds one split, so train and validation frames never share a recording;
``city=None`` takes every city of the split.

Label ids map to d3nav classes through :data:`CITYSCAPES_TO_D3NAV` and
:data:`IDD_LEVEL3_TO_D3NAV` (the dicts are the tables; ids not listed are
``background``). IDD's extra classes fold in where a driver would put them
(autorickshaw -> vehicle, curb -> footpath, drivable fallback -> road, animal ->
pedestrian); the IDD map follows the public AutoNUE label definitions and is untested
here for want of a sample.

Both maps are module-level dicts: change them before opening a recording, or pass
``label_map=`` to override per recording.

Instances: pixel values ``>= 1000`` in the instance PNG are ``class*1000 + k``;
each distinct value becomes an instance id 1..M (uint16, in increasing order of the
raw value, i.e. by class then k), 0 = no instance (stuff classes and crowd regions,
whose value is the bare class id < 1000). :meth:`instance_classes` gives the d3nav
class of each id.

Intrinsics: from ``camera/<split>/<city>/<name>_camera.json`` (``intrinsic.fx``,
``fy``, ``u0``, ``v0``; ``extrinsic.baseline``, ``z`` = camera height above the road in
metres, ``pitch`` in radians, positive = looking down) at the native 2048x1024, scaled
to the actual image size. Without json files the Cityscapes default (fx 2262.52,
fy 2265.30, cx 1096.98, cy 513.14 at 2048x1024, no height/pitch) is scaled the same
way, with a logged warning. Frames are used as stored (Cityscapes images are
rectified), so distortion is zero.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.classes import CLASS_ID, CLASSES
from pipelines.contracts.errors import (
    CalibrationError,
    ConfigError,
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
    SourceError,
)
from pipelines.contracts.licence import Licence
from pipelines.sources.base import CAP_INSTANCE, CAP_SEMANTIC, Recording, SourceKind, SpecView
from pipelines.sources.images import png_size, read_image, to_rgb
from pipelines.sources.paths import list_inside, resolve_inside

log = logging.getLogger(__name__)

_C = CLASS_ID
# Cityscapes label id -> d3nav class (unlisted: unlabeled, ego vehicle, ground, parking, rail
# track, guard rail, bridge, tunnel, polegroup, licence plate, ... -> background)
CITYSCAPES_TO_D3NAV: dict[int, int] = {
    7: _C["road"],  # road
    8: _C["footpath"],  # sidewalk
    11: _C["building"],  # building
    12: _C["building"],  # wall
    13: _C["building"],  # fence
    17: _C["pole"],  # pole
    19: _C["pole"],  # traffic light
    20: _C["pole"],  # traffic sign
    21: _C["vegetation"],  # vegetation
    22: _C["vegetation"],  # terrain
    23: _C["sky"],  # sky
    24: _C["pedestrian"],  # person
    25: _C["pedestrian"],  # rider
    26: _C["vehicle"],  # car
    27: _C["vehicle"],  # truck
    28: _C["vehicle"],  # bus
    29: _C["vehicle"],  # caravan
    30: _C["vehicle"],  # trailer
    31: _C["vehicle"],  # train
    32: _C["two_wheeler"],  # motorcycle
    33: _C["two_wheeler"],  # bicycle
}

# IDD level-3 id -> d3nav class (unlisted: 3 non-drivable fallback, 16 guard rail, 17 billboard,
# 21 obs-str-bar-fallback, 23 bridge, 255 void -> background)
IDD_LEVEL3_TO_D3NAV: dict[int, int] = {
    0: _C["road"],  # road
    1: _C["road"],  # drivable fallback (unpaved drivable ground)
    2: _C["footpath"],  # sidewalk
    13: _C["footpath"],  # curb
    4: _C["pedestrian"],  # person (animals too)
    5: _C["pedestrian"],  # rider
    6: _C["two_wheeler"],  # motorcycle
    7: _C["two_wheeler"],  # bicycle
    8: _C["vehicle"],  # autorickshaw
    9: _C["vehicle"],  # car
    10: _C["vehicle"],  # truck
    11: _C["vehicle"],  # bus
    12: _C["vehicle"],  # vehicle fallback (caravan, trailer, train)
    14: _C["building"],  # wall
    15: _C["building"],  # fence
    22: _C["building"],  # building
    18: _C["pole"],  # traffic sign
    19: _C["pole"],  # traffic light
    20: _C["pole"],  # pole
    24: _C["vegetation"],  # vegetation
    25: _C["sky"],  # sky
}

# label set -> (semantic PNG suffix, instance PNG suffix)
LABEL_FILES: dict[str, tuple[str, str]] = {
    "cityscapes": ("_gtFine_labelIds.png", "_gtFine_instanceIds.png"),
    "idd": ("_gtFine_labellevel3Ids.png", "_gtFine_instancelevel3Ids.png"),
}

NATIVE_SIZE = (2048, 1024)  # Cityscapes camera json intrinsics refer to this size
DEFAULT_INTRINSICS = {"fx": 2262.52, "fy": 2265.30, "u0": 1096.98, "v0": 513.14}
FRAME_PERIOD_NS = 1_000_000_000  # synthetic timestamps: one still per second
_IMAGE_SUFFIXES = ("_leftImg8bit.png", "_leftImg8bit.jpg")


def _label_maps() -> dict[str, dict[int, int]]:
    # Looked up when a recording is opened, so reassigning the module dicts takes effect.
    return {"cityscapes": CITYSCAPES_TO_D3NAV, "idd": IDD_LEVEL3_TO_D3NAV}


def _lut(label_map: dict[int, int]) -> np.ndarray:
    """Lookup table label id -> d3nav id; its last entry (background) catches larger ids."""
    for k, v in label_map.items():
        if not (0 <= int(k) < 65536) or not (0 <= int(v) < len(CLASSES)):
            raise ConfigError(
                "label_map",
                f"entry {k} -> {v}: expected 0 <= id < 65536 and a d3nav "
                f"class id in [0, {len(CLASSES)})",
            )
    size = max([255, *map(int, label_map)]) + 2
    lut = np.full(size, CLASS_ID["background"], dtype=np.uint8)
    for k, v in label_map.items():
        lut[int(k)] = int(v)
    return lut


class CityscapesRecording(Recording):
    """A split (and optionally a city) of a Cityscapes / IDD tree as one recording of stills.

    Args:
        root: the dataset folder holding ``leftImg8bit/``.
        split: ``train`` / ``val`` / ``test`` ...; None only when the tree has one split.
        city: one city folder; None = all cities of the split.
        rec_id: recording id (default ``<folder>_<split>[_<city>]``).
        label_set: ``auto``, ``cityscapes`` or ``idd`` (see the module docstring).
        label_map: label id -> d3nav class id, overriding the label set's module-level map.
    """

    source = "cityscapes"

    def __init__(
        self,
        root: Path | str,
        split: str | None = None,
        city: str | None = None,
        rec_id: str | None = None,
        *,
        label_set: str = "auto",
        label_map: dict[int, int] | None = None,
    ):
        super().__init__()
        root = Path(root)
        self.root = root
        img_root = root / "leftImg8bit"
        if not img_root.is_dir():
            raise MissingFileError(
                img_root,
                "not found: expected a Cityscapes/IDD tree "
                "leftImg8bit/<split>/<city>/*_leftImg8bit.png",
            )
        resolve_inside(img_root, root, what="leftImg8bit folder")
        splits = sorted(p.name for p in img_root.iterdir() if p.is_dir())
        if split is None:
            if not splits:
                raise MissingFileError(
                    img_root, "folder is empty: expected split folders (train, val, test)"
                )
            if len(splits) > 1:
                raise SourceError(
                    img_root,
                    f"holds several splits ({', '.join(splits)}); choose one "
                    "with split=NAME so frames of different splits never share a recording",
                )
            split = splits[0]
        elif split not in splits:
            raise MissingFileError(
                img_root / split, f"split not found; splits present: {', '.join(splits) or 'none'}"
            )
        self.split = split
        split_dir = img_root / split
        cities = sorted(p.name for p in split_dir.iterdir() if p.is_dir())
        if city is not None:
            if city not in cities:
                raise MissingFileError(
                    split_dir / city,
                    f"city not found; cities present: {', '.join(cities) or 'none'}",
                )
            cities = [city]
        self.city = city
        self.id = rec_id or "_".join(x for x in (root.resolve().name, split, city) if x)

        images: list[tuple[str, str, Path]] = []  # (name, city, path)
        for c in cities:
            for p in list_inside(split_dir / c, root, _IMAGE_SUFFIXES, what="image"):
                images.append((p.name, c, p))
        if not images:
            raise MissingFileError(split_dir, "no *_leftImg8bit.png frames found (folder empty?)")
        images.sort()
        self._images = [p for _, _, p in images]
        self._prefixes = [(c, n[: -len("_leftImg8bit.png")]) for n, c, _ in images]

        # frame size: all frames must match the first (PNG headers, no decoding)
        first = self._images[0]
        self._size = png_size(first) if first.suffix == ".png" else self._decoded_size(first)
        for p in self._images[1:]:
            if p.suffix == ".png":
                self._check_size(p, png_size(p))

        # labels
        self.label_set = self._pick_label_set(label_set)
        base_map = (
            _label_maps()[self.label_set] if self.label_set in LABEL_FILES else CITYSCAPES_TO_D3NAV
        )
        self._lut = _lut(dict(base_map if label_map is None else label_map))
        self._semantic = self._label_files(0)
        self._instance = self._label_files(1)
        self._inst_cache: tuple[int, np.ndarray, dict[int, int]] | None = None

        self._camera, self._height_m, self._pitch_rad, self._jsons = self._load_camera()
        log.info(
            "cityscapes %s: %d frames %dx%d, labels %s (semantic %d, instance %d)",
            self.id,
            len(self._images),
            *self._size,
            self.label_set,
            sum(p is not None for p in self._semantic),
            sum(p is not None for p in self._instance),
        )

    # --- construction helpers -------------------------------------------------------------
    def _decoded_size(self, path: Path) -> tuple[int, int]:
        img = read_image(path)
        return int(img.shape[1]), int(img.shape[0])

    def _check_size(self, path: Path, size: tuple[int, int]) -> None:
        if size != self._size:
            raise FrameSizeError(
                path,
                f"is {size[0]}x{size[1]}; expected {self._size[0]}x{self._size[1]} "
                f"like {self._images[0].name}",
            )

    def _gt_path(self, i: int, suffix: str) -> Path:
        city, prefix = self._prefixes[i]
        return self.root / "gtFine" / self.split / city / (prefix + suffix)

    def _pick_label_set(self, label_set: str) -> str:
        if label_set != "auto":
            if label_set not in LABEL_FILES:
                raise SourceError(
                    self.root,
                    f"label set '{label_set}' unknown; expected auto, {', '.join(LABEL_FILES)}",
                )
            return label_set
        for name, suffixes in LABEL_FILES.items():  # either file tells the label set
            if any(self._gt_path(0, suffix).is_file() for suffix in suffixes):
                return name
        return "none"

    def _label_files(self, which: int) -> list[Path | None]:
        """Per-frame label file (semantic: which=0, instance: which=1) or None where absent."""
        if self.label_set not in LABEL_FILES:
            return [None] * len(self._images)
        suffix = LABEL_FILES[self.label_set][which]
        out: list[Path | None] = []
        for i in range(len(self._images)):
            p = self._gt_path(i, suffix)
            if p.is_file():
                resolve_inside(p, self.root, what="label file")
                self._check_size(p, png_size(p))
                out.append(p)
            else:
                out.append(None)
        missing = sum(p is None for p in out)
        if 0 < missing < len(out):
            msg = f"{missing} of {len(out)} frames have no *{suffix}; those frames return None"
            log.warning("%s: %s", self.root, msg)
            self.report.notes.append(msg)
        return out

    def _load_camera(self) -> tuple[CameraModel, float | None, float | None, list[Path]]:
        jsons: list[Path] = []
        for city, prefix in self._prefixes:
            p = self.root / "camera" / self.split / city / (prefix + "_camera.json")
            if p.is_file():
                resolve_inside(p, self.root, what="camera json")
                jsons.append(p)
        w, h = self._size
        sx, sy = w / NATIVE_SIZE[0], h / NATIVE_SIZE[1]
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            log.warning(
                "%s: frames are %dx%d, not 2:1 like Cityscapes' 2048x1024; intrinsics scaled "
                "by %.4f x %.4f",
                self.root,
                w,
                h,
                sx,
                sy,
            )
        if not jsons:
            msg = (
                f"no camera/{self.split}/<city>/*_camera.json; using the Cityscapes default "
                f"intrinsics (fx {DEFAULT_INTRINSICS['fx']} at 2048x1024) scaled to {w}x{h}"
            )
            log.warning("%s: %s", self.root, msg)
            self.report.notes.append(msg)
            native = self._camera_from(DEFAULT_INTRINSICS, None)
            return native.scaled(sx, sy, w, h), None, None, []
        cams = [self._read_json(p) for p in jsons]
        (intr, extr), p0 = cams[0], jsons[0]
        for (other, _), p in zip(cams[1:], jsons[1:], strict=True):
            if abs(other["fx"] - intr["fx"]) > 0.005 * intr["fx"]:
                msg = f"intrinsics differ between frames ({p0.name}: fx {intr['fx']}, {p.name}: fx {other['fx']}); using {p0.name}"
                log.warning("%s: %s", self.root, msg)
                self.report.notes.append(msg)
                break
        if len(jsons) < len(self._images):
            self.report.notes.append(
                f"{len(self._images) - len(jsons)} frames have no camera json; using {p0.name}"
            )
        bf = None if extr.get("baseline") is None else float(extr["baseline"]) * intr["fx"]
        native = self._camera_from(intr, bf)
        height = None if extr.get("z") is None else float(extr["z"])
        pitch = None if extr.get("pitch") is None else float(extr["pitch"])
        return native.scaled(sx, sy, w, h), height, pitch, jsons

    def _camera_from(self, intr: dict[str, float], bf: float | None) -> CameraModel:
        return CameraModel(
            fx=intr["fx"],
            fy=intr["fy"],
            cx=intr["u0"],
            cy=intr["v0"],
            width=NATIVE_SIZE[0],
            height=NATIVE_SIZE[1],
            bf=bf,
        )

    @staticmethod
    def _read_json(path: Path) -> tuple[dict[str, float], dict]:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CalibrationError(path, f"cannot read the camera json: {e}") from e
        intr = doc.get("intrinsic") if isinstance(doc, dict) else None
        if not isinstance(intr, dict):
            raise CalibrationError(
                path, "no 'intrinsic' object; expected {'intrinsic': {'fx', 'fy', 'u0', 'v0'}}"
            )
        out = {}
        for k in ("fx", "fy", "u0", "v0"):
            try:
                out[k] = float(intr[k])
            except (KeyError, TypeError, ValueError):
                raise CalibrationError(
                    path, f"missing or non-numeric key 'intrinsic.{k}'"
                ) from None
        if out["fx"] <= 0 or out["fy"] <= 0:
            raise CalibrationError(
                path, f"intrinsic.fx/fy must be positive, found {out['fx']}, {out['fy']}"
            )
        extr = doc.get("extrinsic") if isinstance(doc.get("extrinsic"), dict) else {}
        return out, extr

    # --- Recording interface ------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._images)

    @property
    def timestamps_ns(self) -> np.ndarray:
        """Synthetic: frame ``i`` at ``i`` seconds (int64 ns)."""
        return np.arange(len(self._images), dtype=np.int64) * FRAME_PERIOD_NS

    def frame(self, index: int) -> np.ndarray:
        """Frame ``index`` (sorted by name): RGB uint8 (H, W, 3)."""
        p = self._images[index]
        img = to_rgb(read_image(p), p)
        self._check_size(p, (img.shape[1], img.shape[0]))
        return img

    @property
    def camera(self) -> CameraModel:
        return self._camera

    @property
    def camera_height_m(self) -> float | None:
        return self._height_m

    @property
    def camera_pitch_rad(self) -> float | None:
        return self._pitch_rad

    def _read_ids(self, path: Path) -> np.ndarray:
        img = read_image(path)
        if img.ndim != 2:
            raise CorruptFileError(
                path, f"label image has shape {img.shape}; expected single-channel ids"
            )
        self._check_size(path, (img.shape[1], img.shape[0]))
        return img

    def semantic(self, index: int) -> np.ndarray | None:
        """d3nav class ids, uint8 (H, W), mapped from the label ids; None without a label file."""
        p = self._semantic[index]
        if p is None:
            return None
        ids = self._read_ids(p)
        if ids.dtype == np.uint8:  # the LUT has >= 257 entries
            return self._lut[ids]
        return self._lut[np.minimum(ids.astype(np.int64), len(self._lut) - 1)]

    def _decode_instances(self, index: int) -> tuple[np.ndarray, dict[int, int]] | None:
        if self._inst_cache is not None and self._inst_cache[0] == index:
            return self._inst_cache[1], self._inst_cache[2]
        p = self._instance[index]
        if p is None:
            return None
        raw = self._read_ids(p).astype(np.int64)
        mask = raw >= 1000
        values = np.unique(raw[mask])
        if values.size > 65535:
            raise CorruptFileError(p, f"{values.size} instances; at most 65535 fit uint16 ids")
        ids = np.zeros(raw.shape, dtype=np.uint16)
        ids[mask] = (np.searchsorted(values, raw[mask]) + 1).astype(np.uint16)
        classes = {
            k + 1: int(self._lut[min(int(v) // 1000, len(self._lut) - 1)])
            for k, v in enumerate(values)
        }
        self._inst_cache = (index, ids, classes)
        return ids, classes

    def instances(self, index: int) -> np.ndarray | None:
        """Instance ids, uint16 (H, W), 1..M per frame, 0 = none; None without an instance file."""
        dec = self._decode_instances(index)
        return None if dec is None else dec[0].copy()

    def instance_classes(self, index: int) -> dict[int, int] | None:
        """Instance id -> d3nav class id for frame ``index``; None without an instance file."""
        dec = self._decode_instances(index)
        return None if dec is None else dict(dec[1])

    @property
    def capabilities(self) -> frozenset[str]:
        caps = set()
        if self._semantic and all(p is not None for p in self._semantic):
            caps.add(CAP_SEMANTIC)
        if self._instance and all(p is not None for p in self._instance):
            caps.add(CAP_INSTANCE)
        return frozenset(caps)

    def files(self) -> list[Path]:
        out = list(self._images) + [p for p in self._semantic + self._instance if p is not None]
        return sorted(out + self._jsons)


# --- the declaration -----------------------------------------------------------------------


def _open(spec: SpecView, path: Path, cache_dir: Path) -> CityscapesRecording:
    return CityscapesRecording(
        path,
        split=spec.get("split"),
        city=spec.get("city"),
        rec_id=spec.id,
        label_set=spec.get("labels", "auto"),
    )


KIND = SourceKind(
    name="cityscapes",
    help="Cityscapes / IDD tree: leftImg8bit/<split>/<city>/, gtFine/ labels "
    "(cityscapes:DIR?split=val)",
    form="cityscapes:DIR[?split=val][&city=NAME]",
    words="Cityscapes-layout image sequences",
    params={"split": "str", "city": "str", "labels": "str"},
    open=_open,
    licence=Licence(
        "other",
        name="cityscapes-terms",
        link="https://www.cityscapes-dataset.com/license/",
        text="derived from Cityscapes-layout data (Cityscapes or IDD), whose terms allow "
        "non-commercial research and teaching use only and forbid redistributing the images; "
        "check that your use of the derived tokens and labels is covered",
    ),
    citation='Cordts, M. et al. "The Cityscapes Dataset for Semantic Urban Scene '
    'Understanding". CVPR 2016.',
    order=40,
)
