"""Stage ``segmentation`` (per recording): instances and semantic maps of vehicles,
two-wheelers and pedestrians.

Inputs: the raw recording (``RAW``) and ``frames`` (which source frame each dataset
frame is, and the crop plan to 128x256). Output ``segmentation/``:

``instances.parquet``      one row per instance: ``frame_index`` int32, ``instance`` int32
                           (0.. within the frame, by decreasing score), ``class_id`` uint8
                           (d3nav id), ``class_name`` string, ``score`` float32 (1.0 for
                           source labels), ``box`` 4 float32 ``x0 y0 x1 y1`` (source pixels,
                           pixel i at coordinate i, x1/y1 exclusive), ``area`` int64
                           pixels, ``mask_rle`` list<int32> (see :func:`rle_encode`)
``semantic/<k:06d>.png``   the semantic map of dataset frame k at the source resolution,
                           uint8 d3nav class ids (only background and thing classes)
``semantic_128x256.npy``   uint8 (N, 128, 256): the same maps through the frames' crop
                           plan (nearest neighbour)
``info.json``              labeller, checkpoint (path, sha256), inference settings, counts
``overlay.png``            a few frames with instances and semantic maps drawn over them

Labeller (``mode``): ``auto`` uses ``checkpoint`` when set, else torchvision's COCO file
``coco_checkpoint`` when set, else the default checkpoint ``work/models/segmenter.pt`` (the
real-frame model of ``make segmenter``: CamVid + the synthetic world), or failing that the
synthetic-only ``work/models/segmenter-synthetic.pt`` (``make segmenter-synthetic``), each
verified by its ``.sha256`` sidecar, when present, else the
recording's own labels (``rec.semantic(i)``; instances from ``rec.instances(i)`` when the
source has them, else connected components of each class); ``model`` requires a
checkpoint; ``source`` always uses the recording's labels; ``none`` labels nothing (every
pixel background, no instances: importance then comes from depth and the road alone). With
neither a checkpoint nor source labels, ``auto`` goes on as ``none``: it says once, loudly,
how to provide weights, and the run's warnings and provenance say which labeller was used.
``StageResult.provenance`` says which labeller made ``semantic`` and ``instances``.

Caching: the cache key covers this config and the identity of the checkpoint in use
(:meth:`Segmentation.key_material`: the pinned sha256, else the ``.sha256`` sidecar, else
the file's hash), so retraining the segmenter re-runs the stage and what depends on it.
Sizes: 300 frames at 512x256 → 9.8 MB of semantic_128x256.npy, ~1 MB of PNGs.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from autolabel.segmentation.checkpoints import (
    REAL_CHECKPOINT,
    preferred_checkpoint,
    resolve,
)
from pipelines.contracts.errors import D3navError, SourceError
from pipelines.engine import RAW, Stage, StageResult
from pipelines.stages.ingest import CAMERA_FILE, INDEX_FILE

log = logging.getLogger(__name__)

# Files this stage writes.
RUN_INFO = "info.json"  # labeller, checkpoint and counts of the run
SEMANTIC_FILE = "semantic_128x256.npy"  # uint8 (N, 128, 256) class ids
INSTANCES_FILE = "instances.parquet"  # one row per instance

# The real-frame model (make segmenter). When it is absent and the config keeps this default,
# the synthetic-only one (make segmenter-synthetic): checkpoints.preferred_checkpoint.
DEFAULT_CHECKPOINT = REAL_CHECKPOINT
THING_NAMES = ("vehicle", "two_wheeler", "pedestrian")


@dataclass(frozen=True)
class SegmentationConfig:
    # auto: checkpoint > coco_checkpoint > default checkpoint if present > source labels > none.
    # none: no labeller (every pixel background, no instances; importance from depth and the road).
    mode: Literal["auto", "model", "source", "none"] = "auto"
    # Our checkpoint (train-segmenter) and its sha256 (None: its .sha256 sidecar).
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    # torchvision's maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth and its sha256.
    coco_checkpoint: str | None = None
    coco_sha256: str | None = None
    # coco: torchvision's COCO Mask R-CNN through its weights API, from torch hub's cache
    # (downloaded into it when online; offline, the message says which file to put where).
    weights: Literal["none", "coco"] = "none"
    # Extra detector label -> d3nav class entries (e.g. {autorickshaw: vehicle}).
    class_map: dict[str, str] = field(default_factory=dict)
    # Used in auto mode when present (relative paths: from the build's base folder); left at
    # its default, the synthetic-only model is the fall-back (autolabel.segmentation.checkpoints).
    default_checkpoint: str = DEFAULT_CHECKPOINT
    # PointRend refinement of the masks (False: bilinear upsampling of the 28x28 masks).
    refine: bool = True
    # Processing resolution (shorter side, longer-side cap), pixels: 4:3 frames 512 wide as the
    # default segmenter trains (InferenceConfig), 16:9 ones at 512x288 (256 until the real-frame
    # segmenter: 455x256); 2:1 and wider frames are bound by max_size and unchanged.
    min_size: int = 384
    max_size: int = 512
    score_threshold: float = 0.5
    nms_threshold: float = 0.5
    batch_size: int = 2
    # Frames drawn in overlay.png (0 = none).
    overlay_frames: int = 4


# ----------------------------------------------------------------------------- RLE


def rle_encode(mask: np.ndarray) -> np.ndarray:
    """Run lengths of a (H, W) bool mask in row-major order, starting with a run of
    False (possibly 0): ``[n_false, n_true, n_false, ...]`` int32, summing to H * W."""
    flat = np.asarray(mask, bool).ravel()
    if flat.size == 0:
        return np.zeros(1, np.int32)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds)
    if flat[0]:
        runs = np.concatenate([[0], runs])
    return runs.astype(np.int32)


def rle_decode(runs: np.ndarray, height: int, width: int) -> np.ndarray:
    """Inverse of :func:`rle_encode` → (height, width) bool."""
    runs = np.asarray(runs, np.int64)
    if runs.sum() != height * width:
        raise ValueError(f"run lengths sum to {int(runs.sum())}, expected {height * width}")
    vals = np.arange(len(runs)) % 2 == 1
    return np.repeat(vals, runs).reshape(height, width)


# ----------------------------------------------------------------------------- labellers


def default_checkpoint(cfg: SegmentationConfig, base: Path) -> Path:
    """The default checkpoint auto mode uses: ``cfg.default_checkpoint``, or the synthetic-only
    model when that is absent and the config keeps the default (may not exist); the same
    choice as ``d3nav eval-segmentation`` makes (:func:`preferred_checkpoint`)."""
    return preferred_checkpoint(base, cfg.default_checkpoint)


def how_to_get_a_segmenter(cfg: SegmentationConfig) -> str:
    return ("train the segmenter with `make segmenter` (CamVid + the synthetic world; writes "
            f"{cfg.default_checkpoint} and its .sha256; `make segmenter-synthetic` without CamVid), or set segmentation.checkpoint=PATH "
            "(+ segmentation.checkpoint_sha256=HEX), or segmentation.weights=coco for torchvision's COCO Mask "
            "R-CNN (downloaded into torch hub's cache when online), or segmentation.coco_checkpoint=PATH to "
            "torchvision's maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth (+ segmentation.coco_sha256=HEX)")


_told_no_labeller = False  # the loud message is logged once per process, not once per recording


def choose_labeller(cfg: SegmentationConfig, base_dir: Path, rec) -> tuple[str, Path | None]:
    """``("model", path)``, ``("coco", path)``, ``("source", None)`` or ``("none", None)`` per
    ``cfg.mode``; ``auto`` falls back to ``none`` (and says so, loudly) when there is neither a
    checkpoint nor source labels. An explicit ``model`` / ``source`` that cannot be met is an error."""
    global _told_no_labeller
    from pipelines.sources.base import CAP_SEMANTIC

    if cfg.mode == "none":
        return "none", None
    has_source = CAP_SEMANTIC in rec.capabilities
    if cfg.mode != "source":
        if cfg.checkpoint:
            return "model", resolve(cfg.checkpoint, base_dir)
        if cfg.coco_checkpoint:
            return "coco", resolve(cfg.coco_checkpoint, base_dir)
        if cfg.weights == "coco":
            from autolabel.weights import coco_maskrcnn, fetch

            return "coco", fetch(coco_maskrcnn())[0]
        default = default_checkpoint(cfg, base_dir)
        if default.is_file():
            return "model", default
    if cfg.mode != "model" and has_source:
        return "source", None
    how = how_to_get_a_segmenter(cfg)
    if cfg.mode == "model":
        raise D3navError(f"segmentation.mode=model but no checkpoint is configured and "
                         f"{default} does not exist: {how}")
    if cfg.mode == "source":
        raise D3navError(f"segmentation.mode=source but recording '{rec.id}' has no source "
                         f"segmentation labels: {how}")
    if not _told_no_labeller:
        _told_no_labeller = True
        log.warning("\n%s\nNO SEGMENTER: no segmenter checkpoint was found (%s is absent) and recording '%s' has no "
                    "source labels, so the build goes on with segmentation.mode=none: no vehicle, two-wheeler or "
                    "pedestrian labels, importance from depth and the road alone. To label instances, %s.\n%s",
                    "=" * 78, default, rec.id, how, "=" * 78)
    return "none", None


def source_instances(rec, index: int, sem: np.ndarray) -> tuple[list[tuple[int, float, np.ndarray]], str]:
    """Instances of a frame from the source's labels: ``[(class id, 1.0, mask)]`` and how.

    ``rec.instances(i)`` (classes from ``instance_classes`` or the semantic majority) when
    the source has it, else 8-connected components of each thing class of ``sem``.
    """
    from autolabel.segmentation.truth import majority_classes
    from pipelines.contracts.classes import CLASS_ID, thing_components
    from pipelines.sources.base import CAP_INSTANCE

    things = {CLASS_ID[n] for n in THING_NAMES}
    out = []
    if CAP_INSTANCE in rec.capabilities:
        ids = rec.instances(index)
        if ids is not None:
            if ids.shape != sem.shape:
                raise SourceError(None, f"recording '{rec.id}' frame {index}: instance map {ids.shape} "
                                        f"and semantic map {sem.shape} differ")
            cls = (rec.instance_classes(index) if hasattr(rec, "instance_classes") else None) \
                or majority_classes(ids, sem)
            for k in sorted(cls):
                if int(cls[k]) in things:
                    m = ids == k
                    if m.any():
                        out.append((int(cls[k]), 1.0, m))
            return out, "source-provided instance ids"
    ids, cls = thing_components(sem)
    return [(cls[k], 1.0, ids == k) for k in sorted(cls)], "connected components of the source semantic map"


class Segmentation(Stage):
    name = "segmentation"
    version = "1"
    scope = "recording"
    inputs = (RAW, "frames")
    outputs = ("segmentation",)
    Config = SegmentationConfig
    uses_torch = True
    description = "instances and semantic maps of vehicles, two-wheelers and pedestrians"

    def key_material(self, cfg: SegmentationConfig, base_dir: Path):
        """The identity of the weights the stage would use: a replaced checkpoint re-runs it.

        The pinned sha256 when the config has one, else the checkpoint's ``.sha256`` sidecar,
        else the file's own sha256; None when no checkpoint applies (source labels)."""
        from autolabel.segmentation.maskrcnn import read_sidecar, sha256_file

        if cfg.mode in ("source", "none"):
            return None
        if cfg.checkpoint:
            path, pinned = resolve(cfg.checkpoint, base_dir), cfg.checkpoint_sha256
        elif cfg.coco_checkpoint:
            path, pinned = resolve(cfg.coco_checkpoint, base_dir), cfg.coco_sha256
        elif cfg.weights == "coco":  # identified by what torchvision publishes, fetched only when it runs
            from autolabel.weights import coco_maskrcnn

            w = coco_maskrcnn()
            return {"weights": w.url, "sha256_prefix": w.sha256}
        else:
            path, pinned = default_checkpoint(cfg, base_dir), None
            if not path.is_file():
                return None
        if pinned:
            return {"checkpoint_sha256": pinned.strip().lower()}
        if not path.is_file():
            return {"checkpoint_missing": str(path)}  # run() reports it
        return {"checkpoint_sha256": read_sidecar(path) or sha256_file(path)}

    def run(self, ctx) -> StageResult:
        import pyarrow.parquet as pq

        cfg: SegmentationConfig = ctx.config
        frames_dir = ctx.input("frames")
        src_idx = pq.read_table(frames_dir / INDEX_FILE).column("source_index").to_numpy()
        cam = json.loads((frames_dir / CAMERA_FILE).read_text())
        rec = ctx.open_recording()
        kind, path = choose_labeller(cfg, Path(ctx.base_dir), rec)
        writer = _Writer(ctx.output("segmentation"), len(src_idx), cam["crop_plan"], cfg.overlay_frames)
        warnings: list[str] = []
        models: dict[str, str] = {}
        info: dict = {"labeller": kind}
        if kind == "none":
            plan = writer.plan
            empty = np.zeros((plan.src_h, plan.src_w), np.uint8)
            for k in range(len(src_idx)):
                writer.add(k, empty, [])
            why = ("segmentation.mode=none" if cfg.mode == "none" else
                   "no segmenter checkpoint and no source labels (segmentation.mode=auto fell back to none)")
            prov = {"semantic": f"none: {why}", "instances": f"none: {why}"}
            info["why"] = why
            if cfg.mode != "none":
                warnings.append(f"no labeller: {why}; every frame is labelled background with no instances. To "
                                f"label instances, {how_to_get_a_segmenter(cfg)}")
        elif kind == "source":
            how = self._from_source(ctx, rec, src_idx, writer)
            prov = {"semantic": "source-provided", "instances": f"source-provided ({how})"}
            info["instances_from"] = how
        else:
            sha, desc, refined = self._from_model(ctx, cfg, kind, path, rec, src_idx, writer, warnings)
            models["segmenter"] = sha
            label = f"{desc} {path.name} sha256:{sha}" + (" + PointRend" if refined else "")
            prov = {"semantic": label, "instances": label}
            info.update(checkpoint=str(path), sha256=sha, refine=refined,
                        processing=[cfg.min_size, cfg.max_size], score_threshold=cfg.score_threshold,
                        nms_threshold=cfg.nms_threshold)
        counts = writer.finish(info)
        if kind != "none" and counts["frames_without_objects"] == counts["frames"] and counts["frames"]:
            warnings.append("no vehicle, two-wheeler or pedestrian found in any frame")
        metrics = {f"pixel_fraction.{n}": v for n, v in writer.fractions.items()}
        return StageResult(counts=counts, metrics=metrics, models=models, provenance=prov,
                           warnings=warnings)

    # --- labellers -------------------------------------------------------------------
    def _from_source(self, ctx, rec, src_idx, writer) -> str:
        from pipelines.contracts.classes import CLASS_ID

        keep = np.zeros(256, np.uint8)
        for n in THING_NAMES:
            keep[CLASS_ID[n]] = CLASS_ID[n]
        how = ""
        for k, i in enumerate(ctx.bar(src_idx, total=len(src_idx), desc="segmentation (source)")):
            sem = rec.semantic(int(i))
            if sem is None:
                raise SourceError(None, f"recording '{rec.id}' has no segmentation label for source "
                                        f"frame {int(i)} (dataset frame {k})")
            sem = keep[sem]
            inst, how = source_instances(rec, int(i), sem)
            frame = rec.frame(int(i)) if writer.wants_overlay(k) else None
            writer.add(k, sem, inst, frame)
        return how

    def _from_model(self, ctx, cfg, kind, path, rec, src_idx, writer, warnings):
        from autolabel.segmentation.maskrcnn import (
            InferenceConfig,
            load_coco_maskrcnn,
            load_segmenter,
        )
        from autolabel.segmentation.metrics import semantic_from_instances

        if kind == "coco":
            model, info = load_coco_maskrcnn(path, cfg.coco_sha256, cfg.class_map or None)
            desc = "torchvision COCO Mask R-CNN"
        else:
            model, info = load_segmenter(path, cfg.checkpoint_sha256 if cfg.checkpoint else None,
                                         cfg.class_map or None)
            desc = f"Mask R-CNN {model.arch.backbone}"
        refine = bool(cfg.refine and model.refinable)
        if cfg.refine and not model.refinable:
            warnings.append(f"{path.name} has no trained point head: masks are bilinear (no PointRend)")
        inf = InferenceConfig(min_size=cfg.min_size, max_size=cfg.max_size, refine=refine,
                              score_threshold=cfg.score_threshold, nms_threshold=cfg.nms_threshold)
        bs = max(1, cfg.batch_size)
        order = [int(i) for i in src_idx]

        def flush(start: int, frames: list[np.ndarray]) -> None:
            for j, (img, det) in enumerate(zip(frames, model.predict(frames, inf), strict=True)):
                classes = model.class_map.to_d3nav(det.labels)
                keep = np.flatnonzero(classes > 0)
                sem = semantic_from_instances(classes[keep], det.scores[keep], det.masks[keep], img.shape[:2])
                inst = [(int(classes[r]), float(det.scores[r]), det.masks[r]) for r in keep]
                k = start + j
                writer.add(k, sem, inst, img if writer.wants_overlay(k) else None, det.boxes[keep])

        pending: list[np.ndarray] = []
        # one pass over the frames (sequential decoders), inference in batches of bs
        for k, (_i, img) in enumerate(ctx.bar(rec.frames(order), total=len(order), desc="segmentation")):
            pending.append(img)
            if len(pending) == bs:
                flush(k + 1 - bs, pending)
                pending = []
        if pending:
            flush(len(order) - len(pending), pending)
        return info["sha256"], desc, refine


class _Writer:
    """Collects per-frame outputs and writes them (see the module docstring)."""

    def __init__(self, out: Path, n: int, crop_plan: dict, overlay_frames: int):
        from autolabel.frames import CropPlan

        self.out = out
        self.n = n
        self.plan = CropPlan(**crop_plan)
        (out / "semantic").mkdir(parents=True, exist_ok=True)
        self.small = np.lib.format.open_memmap(out / SEMANTIC_FILE, mode="w+", dtype=np.uint8,
                                               shape=(n, self.plan.out_h, self.plan.out_w))
        self.rows: dict[str, list] = {k: [] for k in ("frame_index", "instance", "class_id", "class_name",
                                                      "score", "box", "area", "mask_rle")}
        self.empty = 0
        self.shape: tuple[int, int] | None = None
        picks = np.unique(np.linspace(0, n - 1, overlay_frames).round().astype(int)) if n and overlay_frames else []
        self.overlay_at = {int(k) for k in picks}
        self.overlays: list[tuple] = []

    def wants_overlay(self, k: int) -> bool:
        return k in self.overlay_at

    def add(self, k: int, sem: np.ndarray, inst: list[tuple[int, float, np.ndarray]],
            frame: np.ndarray | None = None, boxes: np.ndarray | None = None) -> None:
        import cv2

        from autolabel.frames import apply_crop_nearest
        from autolabel.segmentation.maskrcnn import boxes_from_masks
        from pipelines.contracts.classes import CLASSES

        self.shape = sem.shape
        ok, buf = cv2.imencode(".png", sem)
        if not ok:  # pragma: no cover - uint8 single-channel PNGs always encode
            raise D3navError(f"cannot encode the semantic map of frame {k}")
        (self.out / "semantic" / f"{k:06d}.png").write_bytes(buf.tobytes())
        self.small[k] = apply_crop_nearest(sem, self.plan)
        order = sorted(range(len(inst)), key=lambda r: (-inst[r][1], r))
        masks = np.stack([inst[r][2] for r in order]) if inst else np.zeros((0, *sem.shape), bool)
        bx = boxes_from_masks(masks) if boxes is None else np.asarray(boxes, np.float32)[order]
        for j, r in enumerate(order):
            c, score, m = inst[r]
            self.rows["frame_index"].append(k)
            self.rows["instance"].append(j)
            self.rows["class_id"].append(c)
            self.rows["class_name"].append(CLASSES[c])
            self.rows["score"].append(score)
            self.rows["box"].append(bx[j].astype(np.float32))
            self.rows["area"].append(int(m.sum()))
            self.rows["mask_rle"].append(rle_encode(m))
        if not inst:
            self.empty += 1
        if frame is not None:
            cls = np.array([inst[r][0] for r in order], np.int64)
            sc = np.array([inst[r][1] for r in order], np.float32)
            self.overlays.append((frame, cls, sc, masks, sem, None))

    def pixel_fractions(self) -> dict[str, float]:
        from pipelines.contracts.classes import CLASS_ID

        total = max(1, self.small.size)
        return {n: float((np.asarray(self.small) == CLASS_ID[n]).sum() / total) for n in THING_NAMES}

    def finish(self, info: dict) -> dict:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from autolabel.segmentation.overlay import overlay_sheet

        self.small.flush()
        self.fractions = self.pixel_fractions()
        r = self.rows
        table = pa.table({
            "frame_index": pa.array(r["frame_index"], pa.int32()),
            "instance": pa.array(r["instance"], pa.int32()),
            "class_id": pa.array(r["class_id"], pa.uint8()),
            "class_name": pa.array(r["class_name"], pa.string()),
            "score": pa.array(r["score"], pa.float32()),
            "box": pa.array([list(map(float, b)) for b in r["box"]], pa.list_(pa.float32(), 4)),
            "area": pa.array(r["area"], pa.int64()),
            "mask_rle": pa.array([x.tolist() for x in r["mask_rle"]], pa.list_(pa.int32())),
        })
        pq.write_table(table, self.out / INSTANCES_FILE)
        counts = {"frames": self.n, "instances": len(r["frame_index"]), "frames_without_objects": self.empty}
        for n in THING_NAMES:
            counts[f"instances.{n}"] = int(sum(1 for x in r["class_name"] if x == n))
        info = dict(info, counts=counts, mask_shape=list(self.shape) if self.shape else None,
                    rle="row-major run lengths starting with background (pipelines.stages.segmentation.rle_decode)")
        (self.out / RUN_INFO).write_text(json.dumps(info, indent=1, sort_keys=True))
        if self.overlays:
            overlay_sheet(self.overlays, self.out / "overlay.png")
        del self.small
        return counts
