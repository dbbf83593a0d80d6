"""CamVid in SegNet's 11-class layout (``camvid:DIR?split=train&seq=0016E5``).

Layout of ``DIR``::

    <split>/<prefix>_<number>.png|.jpg      RGB frames (e.g. train/0001TP_006690.png)
    <split>annot/<prefix>_<number>.png      class ids, same stem (single channel, 0-11)

Each file prefix (``0001TP``, ``0006R0``, ``0016E5``, ``Seq05VD``) within a split is one
drive and one recording: ``seq=PREFIX`` picks it, and may be left out only when the split
holds one prefix (so frames of different drives never share a recording). The number
after the prefix is the frame of the drive's 30 Hz video (digits after an optional
letter: ``Seq05VD_f00000``); frames are ordered by it and stamped ``number / 30`` seconds
from the first, so a 1 Hz subsample keeps its true timing (``video_fps=`` for another rate).

Labels: SegNet's ids 0 sky, 1 building, 2 pole, 3 road, 4 pavement, 5 tree, 6 sign/symbol,
7 fence, 8 car, 9 pedestrian, 10 bicyclist, 11 unlabelled map to d3nav classes through
:data:`CAMVID_TO_D3NAV` (car -> vehicle, bicyclist -> two_wheeler, pavement -> footpath,
tree -> vegetation; sign/symbol -> pole and fence -> building as for Cityscapes). Unlabelled
pixels read as ``background`` in :meth:`semantic` (what a build stores) and are *ignored* by
the metrics through :meth:`semantic_valid`. Instances: the connected components
(8-neighbour) of each thing class (vehicle, two_wheeler, pedestrian) of a frame; CamVid has
no instance ids, so touching cars are one instance.

Camera: CamVid publishes no intrinsics for these frames, so the camera is the assumed one of
:mod:`pipelines.sources.camera_prior` (recorded as such, like a video without calibration).

Bad input: a frame without its label file (or a label without its frame), a label of
another size than its frame, a class id outside 0-11, an empty split: errors naming the file.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from pipelines.contracts.camera import CameraModel
from pipelines.contracts.classes import CLASS_ID, thing_components
from pipelines.contracts.errors import (
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
    SourceError,
)
from pipelines.contracts.licence import Licence
from pipelines.sources.base import CAP_INSTANCE, CAP_SEMANTIC, Recording, SourceKind, SpecView
from pipelines.sources.camera_prior import (
    PRIOR_HFOV_DEG,
    announce,
    prior_camera,
    prior_record,
    prior_words,
)
from pipelines.sources.images import read_image, to_rgb
from pipelines.sources.paths import list_inside, resolve_inside

log = logging.getLogger(__name__)

_C = CLASS_ID
CAMVID_CLASSES: tuple[str, ...] = ("sky", "building", "pole", "road", "pavement", "tree", "sign_symbol", "fence",
                                   "car", "pedestrian", "bicyclist", "unlabelled")
UNLABELLED = 11
# SegNet CamVid id -> d3nav class (unlabelled -> background, and ignored by the metrics)
CAMVID_TO_D3NAV: dict[int, int] = {
    0: _C["sky"],
    1: _C["building"],
    2: _C["pole"],
    3: _C["road"],
    4: _C["footpath"],  # pavement
    5: _C["vegetation"],  # tree
    6: _C["pole"],  # sign / symbol
    7: _C["building"],  # fence
    8: _C["vehicle"],  # car
    9: _C["pedestrian"],
    10: _C["two_wheeler"],  # bicyclist (rider and bicycle)
    11: _C["background"],  # unlabelled
}
VIDEO_FPS = 30.0  # the frame numbers count frames of CamVid's 30 Hz videos
_NAME = re.compile(r"^(?P<prefix>.+)_[A-Za-z]?(?P<number>\d+)$")
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _lut() -> np.ndarray:
    lut = np.full(256, CLASS_ID["background"], np.uint8)
    for k, v in CAMVID_TO_D3NAV.items():
        lut[k] = v
    return lut


def _parse(path: Path) -> tuple[str, int]:
    m = _NAME.match(path.stem)
    if m is None:
        raise SourceError(path, "file name is not <prefix>_<frame number> (e.g. 0016E5_07959.png)")
    return m.group("prefix"), int(m.group("number"))


class CamVidRecording(Recording):
    """One drive (file prefix) of one split of a SegNet-layout CamVid folder.

    Args:
        root: the folder holding ``<split>/`` and ``<split>annot/``.
        split: ``train``, ``val``, ``test`` (any folder name with its ``annot`` twin).
        seq: the file prefix (drive) to read; None only when the split holds one.
        rec_id: recording id (default ``camvid_<split>_<prefix>``).
        video_fps: the frame rate the file numbers count, Hz.
    """

    source = "camvid"

    def __init__(self, root: Path | str, split: str, seq: str | None = None, rec_id: str | None = None,
                 video_fps: float = VIDEO_FPS):
        super().__init__()
        root = Path(root)
        self.root = root
        if not root.is_dir():
            raise MissingFileError(root, "not found: expected a CamVid folder with <split>/ and <split>annot/")
        img_dir, ann_dir = root / split, root / f"{split}annot"
        for d, what in ((img_dir, "frames"), (ann_dir, "labels")):
            if not d.is_dir():
                present = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.endswith("annot"))
                raise MissingFileError(d, f"split folder for the {what} not found; splits present: "
                                          f"{', '.join(present) or 'none'} (expected {split}/ and {split}annot/)")
            resolve_inside(d, root, what="split folder")
        images = list_inside(img_dir, root, _IMAGE_SUFFIXES, what="frame")
        labels = list_inside(ann_dir, root, (".png",), what="label")
        if not images:
            raise MissingFileError(img_dir, "no frames (*.png, *.jpg): the split is empty")
        by_seq: dict[str, list[tuple[int, Path]]] = {}
        for p in images:
            prefix, number = _parse(p)
            by_seq.setdefault(prefix, []).append((number, p))
        if seq is None:
            if len(by_seq) > 1:
                raise SourceError(img_dir, f"holds {len(by_seq)} drives ({', '.join(sorted(by_seq))}); choose one "
                                           "with seq=PREFIX so frames of different drives never share a recording")
            seq = next(iter(by_seq))
        elif seq not in by_seq:
            raise MissingFileError(img_dir / f"{seq}_*", f"no frames of drive '{seq}'; drives present: "
                                                          f"{', '.join(sorted(by_seq))}")
        if not (np.isfinite(video_fps) and video_fps > 0):
            raise SourceError(root, f"video_fps={video_fps}: expected a positive frame rate in Hz")
        self.split, self.seq = split, seq
        self.id = rec_id or f"camvid_{split}_{seq}"
        frames = sorted(by_seq[seq])
        numbers = [n for n, _ in frames]
        if len(set(numbers)) != len(numbers):
            dup = next(n for n in numbers if numbers.count(n) > 1)
            raise SourceError(img_dir, f"drive '{seq}' has two frames numbered {dup} (e.g. a .png and a .jpg)")
        self._images = [p for _, p in frames]
        label_of = {p.stem: p for p in labels}
        self._labels = []
        for p in self._images:
            lab = label_of.get(p.stem)
            if lab is None:
                raise MissingFileError(ann_dir / f"{p.stem}.png", f"label file of frame {p.name} not found")
            self._labels.append(lab)
        stems = {p.stem for p in self._images}
        orphans = sorted(p.name for p in labels if _parse(p)[0] == seq and p.stem not in stems)
        if orphans:
            raise MissingFileError(img_dir / Path(orphans[0]).with_suffix(".png").name,
                                   f"frame of label {orphans[0]} not found ({len(orphans)} labels of drive '{seq}' "
                                   "have no frame)")
        self._t_ns = np.round((np.asarray(numbers, np.float64) - numbers[0]) / video_fps * 1e9).astype(np.int64)
        first = to_rgb(read_image(self._images[0]), self._images[0])
        self._size = (int(first.shape[1]), int(first.shape[0]))
        w, h = self._size
        self._camera = prior_camera(w, h)
        self._calibration = prior_record(
            w, PRIOR_HFOV_DEG, False, None, False,
            how=f"CamVid publishes no intrinsics for these frames: assumed {PRIOR_HFOV_DEG:g} deg horizontal field "
                "of view, square pixels, centred principal point, no distortion")
        # expected for every CamVid drive: a note for the manifest and card, no warning
        announce(root, f"camera assumed: {prior_words(self._calibration)}", self.report, loud=False)
        self._lut = _lut()
        self._cache: tuple[int, np.ndarray] | None = None
        self._inst_cache: tuple[int, np.ndarray, dict[int, int]] | None = None
        log.info("camvid %s: %d frames %dx%d (%s/%s), %.1f s", self.id, len(self._images), w, h, split, seq,
                 self._t_ns[-1] / 1e9)

    # --- frames -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._images)

    @property
    def timestamps_ns(self) -> np.ndarray:
        """``(number - first number) / video_fps`` seconds, int64 ns."""
        return self._t_ns.copy()

    def _check_size(self, path: Path, img: np.ndarray) -> None:
        if (img.shape[1], img.shape[0]) != self._size:
            raise FrameSizeError(path, f"is {img.shape[1]}x{img.shape[0]}; expected {self._size[0]}x{self._size[1]} "
                                       f"like {self._images[0].name}")

    def frame(self, index: int) -> np.ndarray:
        p = self._images[index]
        img = to_rgb(read_image(p), p)
        self._check_size(p, img)
        return img

    @property
    def camera(self) -> CameraModel:
        return self._camera

    # --- labels -------------------------------------------------------------------------
    def camvid_ids(self, index: int) -> np.ndarray:
        """The SegNet class ids of frame ``index``, uint8 (H, W), 0-11 (checked)."""
        if self._cache is not None and self._cache[0] == index:
            return self._cache[1]
        p = self._labels[index]
        ids = read_image(p)
        if ids.ndim != 2:
            raise CorruptFileError(p, f"label image has shape {ids.shape}; expected single-channel class ids 0-11")
        self._check_size(p, ids)
        bad = ids > UNLABELLED
        if bad.any():
            vals = sorted(int(v) for v in np.unique(ids[bad]))[:5]
            raise CorruptFileError(p, f"class ids {vals} outside 0-11 (SegNet CamVid: 0 sky ... 10 bicyclist, "
                                      "11 unlabelled)")
        ids = ids.astype(np.uint8)
        self._cache = (index, ids)
        return ids

    def semantic(self, index: int) -> np.ndarray:
        """d3nav class ids, uint8 (H, W); unlabelled pixels are ``background`` (see :meth:`semantic_valid`)."""
        return self._lut[self.camvid_ids(index)]

    def semantic_valid(self, index: int) -> np.ndarray:
        """bool (H, W): pixels with a CamVid label (False = unlabelled, ignored by the metrics)."""
        return self.camvid_ids(index) != UNLABELLED

    def instances(self, index: int) -> np.ndarray:
        """Instance ids, uint16 (H, W): connected components of each thing class, 1..M, 0 = none."""
        return self._instances(index)[0]

    def instance_classes(self, index: int) -> dict[int, int]:
        """Instance id -> d3nav class id of frame ``index``."""
        return self._instances(index)[1]

    def _instances(self, index: int) -> tuple[np.ndarray, dict[int, int]]:
        # instances() and instance_classes() are asked in turn for the same frame
        if self._inst_cache is None or self._inst_cache[0] != index:
            self._inst_cache = (index, *thing_components(self.semantic(index)))
        return self._inst_cache[1], self._inst_cache[2]

    @property
    def capabilities(self) -> frozenset[str]:
        return frozenset({CAP_SEMANTIC, CAP_INSTANCE})

    def files(self) -> list[Path]:
        return sorted(self._images + self._labels)


def camvid_drives(root: Path | str, split: str) -> list[str]:
    """The drive prefixes of ``root/<split>/`` (sorted), e.g. ``['0001TP', '0006R0', '0016E5']``."""
    img_dir = Path(root) / split
    if not img_dir.is_dir():
        raise MissingFileError(img_dir, f"CamVid split folder not found (expected {split}/ and {split}annot/)")
    drives = sorted({_parse(p)[0] for p in list_inside(img_dir, Path(root), _IMAGE_SUFFIXES, what="frame")})
    if not drives:
        raise MissingFileError(img_dir, "no frames (*.png, *.jpg): the split is empty")
    return drives


def camvid_specs(root: Path | str, split: str) -> list[str]:
    """One recording spec per drive of ``root/<split>/`` (``camvid:ROOT?split=S&seq=P``)."""
    return [f"camvid:{Path(root)}?split={split}&seq={d}" for d in camvid_drives(root, split)]


# --- the declaration -----------------------------------------------------------------------


def _open(spec: SpecView, path: Path, cache_dir: Path) -> CamVidRecording:
    split = spec.get("split")
    if split is None:
        raise SourceError(path, "camvid needs split=NAME (train, val or test): the folder holds several splits")
    fps = spec.get("video_fps")
    return CamVidRecording(path, split, seq=spec.get("seq"), rec_id=spec.id,
                           video_fps=VIDEO_FPS if fps is None else float(fps))


KIND = SourceKind(
    name="camvid",
    help="CamVid, SegNet's 11-class layout: <split>/, <split>annot/ (camvid:DIR?split=train&seq=0016E5)",
    form="camvid:DIR?split=NAME[&seq=PREFIX][&video_fps=30]",
    words="CamVid drives with SegNet's 11-class labels",
    params={"split": "str", "seq": "str", "video_fps": "positive"},
    open=_open,
    licence=Licence(
        "other",
        name="camvid-research",
        link="http://mi.eng.cam.ac.uk/research/projects/VideoRec/CamVid/",
        text="derived from CamVid (Cambridge-driving Labeled Video Database), released for research use; the "
        "images are not to be redistributed, so check that your use of the derived tokens and labels is covered "
        "and cite Brostow et al.",
    ),
    citation='Brostow, G. J., Fauqueur, J., Cipolla, R. "Semantic object classes in video: A high-definition '
    'ground truth database". Pattern Recognition Letters 30(2), 2009.',
    order=45,
)
