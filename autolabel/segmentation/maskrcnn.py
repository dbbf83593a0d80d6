"""Mask R-CNN (torchvision) with a PointRend-style point head: build, run, save, load.

:class:`Segmenter` = a torchvision ``MaskRCNN`` (``.detector``) + a
:class:`~autolabel.segmentation.pointrend.PointHead` (``.point_head``).

Backbones (:class:`ArchConfig.backbone`), all built with ``weights=None``:

``resnet18_fpn``      ResNet-18 + FPN (``fpn_channels``, default 64), BatchNorm trained
                      from scratch: the default for CPU training.
``mobilenet_v3_fpn``  MobileNetV3-Large + FPN on its stride 4/8/16/32 stages.
``resnet50_fpn``      exactly torchvision's ``maskrcnn_resnet50_fpn`` (FrozenBatchNorm,
                      256-channel FPN, 91 COCO labels), so that the published COCO
                      checkpoint loads into it (:func:`load_coco_maskrcnn`).

Processing resolution (:class:`InferenceConfig`): a frame of any size is resized
(``cv2.INTER_AREA`` when shrinking) so that its shorter side is ``min_size`` unless the
longer side would exceed ``max_size`` (torchvision's rule; the default 384 / 512 turns a 4:3
frame into 512x384, a 16:9 one into 512x288 and a 2:1 one into 512x256); boxes and masks come back in the input frame's pixels.
The detector's own resize is bypassed (we normalise and batch ourselves), so
training targets, boxes and masks share one geometry: pixel ``i`` at coordinate
``i`` (torchvision's ``roi_align(aligned=False)``), ground-truth boxes
``(xmin, ymin, xmax + 1, ymax + 1)``; mapping between resolutions keeps pixel
centres: ``x_out = (x_in + 0.5) * s - 0.5``.

Masks: the 28x28 coarse logits of the box's label, either pasted with bilinear
interpolation (``refine=False``) or refined by adaptive subdivision first
(``refine=True``), thresholded at ``mask_threshold`` (probability).

Checkpoints (:func:`save_segmenter` / :func:`load_segmenter`): ``torch.save`` of a
dict of plain values and tensors (loaded with ``weights_only=True``) with a
``<file>.sha256`` sidecar; loading verifies the sha256 and that every key and shape
matches the architecture stored in the file.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from autolabel.segmentation.classmap import D3NAV_THING_CLASSES, ClassMap, coco_labels
from autolabel.segmentation.pointrend import PointHead, PointHeadConfig, subdivide
from pipelines.contracts.errors import CorruptFileError, D3navError, MissingFileError
from pipelines.contracts.fsutil import sha256_file

log = logging.getLogger(__name__)

BACKBONES = ("resnet18_fpn", "mobilenet_v3_fpn", "resnet50_fpn")
CHECKPOINT_FORMAT = "d3nav-segmenter"
CHECKPOINT_VERSION = 1
# torchvision's published COCO file: maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth (its name
# carries the first 8 hex digits of the file's sha256).
COCO_FILE_NAME = "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth"
COCO_SHA256_PREFIX = "bf2d0c1e"


class CheckpointError(D3navError):
    """A checkpoint has the wrong sha256, incompatible keys or shapes, or a bad format."""


@dataclass(frozen=True)
class ArchConfig:
    """Architecture of a segmenter (stored in its checkpoint)."""

    backbone: str = "resnet18_fpn"
    # Detector label names by index, 0 = background.
    labels: tuple[str, ...] = ("__background__", *D3NAV_THING_CLASSES)
    # FPN / mask-head widths: 64 keeps a training step at ~1.1 CPU-s (batch 2, 512x256);
    # 128 costs ~1.9 CPU-s, mostly in the four 3x3 mask-head convs on every positive RoI.
    fpn_channels: int = 64
    # One anchor size per FPN level (P2..P6, pixels of the processed image) and the
    # aspect ratios h/w: pedestrians at 512x256 are 8-70 px tall and ~3x taller than wide.
    anchor_sizes: tuple[int, ...] = (16, 32, 64, 128, 256)
    aspect_ratios: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)
    box_head_dim: int = 256
    mask_head_channels: int = 64
    mask_head_layers: int = 4
    # Training samples per image (torchvision: 256 anchors, 512 RoIs, 2000 proposals).
    rpn_batch_per_image: int = 256
    box_batch_per_image: int = 256
    rpn_post_nms_train: int = 1000
    point_head: PointHeadConfig = field(default_factory=PointHeadConfig)

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise CheckpointError(f"backbone {self.backbone!r} unknown; expected one of {', '.join(BACKBONES)}")

    @classmethod
    def coco_resnet50(cls) -> ArchConfig:
        """torchvision's ``maskrcnn_resnet50_fpn`` with the 91 COCO labels."""
        return cls(backbone="resnet50_fpn", labels=coco_labels(), fpn_channels=256,
                   anchor_sizes=(32, 64, 128, 256, 512), aspect_ratios=(0.5, 1.0, 2.0),
                   box_head_dim=1024, mask_head_channels=256, mask_head_layers=4,
                   rpn_batch_per_image=256, box_batch_per_image=512, rpn_post_nms_train=2000)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return _plain(d)

    @classmethod
    def from_dict(cls, d: dict) -> ArchConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CheckpointError(f"architecture has unknown keys {unknown}")
        kw = dict(d)
        ph = kw.pop("point_head", None) or {}
        ph_names = {f.name for f in dataclasses.fields(PointHeadConfig)}
        if set(ph) - ph_names:
            raise CheckpointError(f"point head config has unknown keys {sorted(set(ph) - ph_names)}")
        for k in ("labels", "anchor_sizes", "aspect_ratios"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(point_head=PointHeadConfig(**ph), **kw)


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


@dataclass(frozen=True)
class InferenceConfig:
    """Run-time settings (not stored in the checkpoint)."""

    # Processing resolution: shorter side -> min_size unless the longer exceeds max_size. 384
    # processes 4:3 frames (CamVid's 480x360) 512 wide, as the real-frame segmenter trains;
    # frames of 2:1 or wider (the synthetic 512x256, KITTI) are bound by max_size alone.
    min_size: int = 384
    max_size: int = 512
    # Detections below this score are dropped; class-wise NMS IoU threshold.
    score_threshold: float = 0.5
    nms_threshold: float = 0.5
    detections_per_img: int = 100
    rpn_pre_nms_test: int = 1000
    rpn_post_nms_test: int = 500
    # Mask probability threshold.
    mask_threshold: float = 0.5
    # PointRend subdivision (False: bilinear upsampling of the 28x28 masks).
    refine: bool = True
    # Points re-predicted per subdivision step; largest grid side (None: the checkpoint's).
    subdivision_points: int | None = None
    subdivision_max_size: int | None = None


@dataclass
class Detections:
    """Instances of one frame, in the input frame's pixels.

    ``boxes`` (R, 4) float32 ``x0, y0, x1, y1``; ``labels`` (R,) int64 detector labels;
    ``scores`` (R,) float32; ``masks`` (R, H, W) bool. Sorted by decreasing score.
    """

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    masks: np.ndarray

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @classmethod
    def empty(cls, h: int, w: int) -> Detections:
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32),
                   np.zeros((0, h, w), bool))


# ----------------------------------------------------------------------------- building


def _backbone(arch: ArchConfig) -> nn.Module:
    import torchvision
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    if arch.backbone == "resnet18_fpn":
        trunk = torchvision.models.resnet18(weights=None, norm_layer=nn.BatchNorm2d)
        ret = {"layer1": "0", "layer2": "1", "layer3": "2", "layer4": "3"}
        chans = [64, 128, 256, 512]
    elif arch.backbone == "mobilenet_v3_fpn":
        trunk = torchvision.models.mobilenet_v3_large(weights=None, norm_layer=nn.BatchNorm2d).features
        # ends of the stride 4 / 8 / 16 / 32 stages
        ret = {"3": "0", "6": "1", "12": "2", "16": "3"}
        chans = [24, 40, 112, 960]
    else:  # pragma: no cover - resnet50_fpn is built by torchvision directly
        raise CheckpointError(f"no custom backbone for {arch.backbone}")
    return BackboneWithFPN(trunk, ret, chans, arch.fpn_channels, extra_blocks=LastLevelMaxPool(),
                           norm_layer=nn.BatchNorm2d)


def build_maskrcnn(arch: ArchConfig) -> nn.Module:
    """The torchvision ``MaskRCNN`` of ``arch``, randomly initialised (no download)."""
    from torchvision.models.detection import MaskRCNN, maskrcnn_resnet50_fpn
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

    n = len(arch.labels)
    if arch.backbone == "resnet50_fpn":
        return maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=n)
    if len(arch.anchor_sizes) != 5:
        raise CheckpointError(f"anchor_sizes needs one size per FPN level (5), got {arch.anchor_sizes}")
    backbone = _backbone(arch)
    c = arch.fpn_channels
    anchors = AnchorGenerator(tuple((int(s),) for s in arch.anchor_sizes),
                              (tuple(float(a) for a in arch.aspect_ratios),) * 5)
    return MaskRCNN(
        backbone, num_classes=None, rpn_anchor_generator=anchors,
        box_head=TwoMLPHead(c * 7 * 7, arch.box_head_dim),
        box_predictor=FastRCNNPredictor(arch.box_head_dim, n),
        mask_head=MaskRCNNHeads(c, [arch.mask_head_channels] * arch.mask_head_layers, 1,
                                norm_layer=nn.BatchNorm2d),
        mask_predictor=MaskRCNNPredictor(arch.mask_head_channels, arch.mask_head_channels, n),
        rpn_batch_size_per_image=arch.rpn_batch_per_image,
        box_batch_size_per_image=arch.box_batch_per_image,
        rpn_post_nms_top_n_train=arch.rpn_post_nms_train,
        rpn_pre_nms_top_n_train=max(arch.rpn_post_nms_train, 1000),
    )


def processing_size(h: int, w: int, min_size: int, max_size: int) -> tuple[int, int]:
    """(h', w') of a ``h x w`` frame at the processing resolution (torchvision's rule)."""
    s = min(min_size / min(h, w), max_size / max(h, w))
    return max(1, int(round(h * s))), max(1, int(round(w * s)))


def resize_frame(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 (H, W, 3) → (h, w, 3): INTER_AREA when shrinking, else INTER_LINEAR."""
    import cv2

    h, w = size
    if img.shape[:2] == (h, w):
        return img
    interp = cv2.INTER_AREA if h < img.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def rescale_boxes(boxes: Tensor, sx: float, sy: float) -> Tensor:
    """Boxes between resolutions keeping pixel centres: ``x' = (x + 0.5) s - 0.5``."""
    out = boxes.clone()
    out[:, 0::2] = (boxes[:, 0::2] + 0.5) * sx - 0.5
    out[:, 1::2] = (boxes[:, 1::2] + 0.5) * sy - 0.5
    return out


def paste_logits(logits: Sequence[Tensor], boxes: Tensor, size: tuple[int, int],
                 threshold: float = 0.0) -> np.ndarray:
    """Per-box logit grids (S_r, S_r) → (R, H, W) bool masks of a ``size`` = (H, W) frame.

    Pixel ``(x, y)`` inside box ``(x0, y0, x1, y1)`` reads the grid bilinearly at
    ``u = (x - x0) / (x1 - x0)`` (cell ``j`` centred at ``(j + 0.5) / S``); pixels outside
    the box are False. ``threshold`` is a logit.
    """
    h, w = size
    out = np.zeros((len(logits), h, w), dtype=bool)
    b = boxes.detach().cpu().double().numpy()
    for r, grid in enumerate(logits):
        x0, y0, x1, y1 = b[r]
        if not (x1 > x0 and y1 > y0):
            continue
        xa, xb = max(0, int(math.ceil(x0))), min(w - 1, int(math.floor(x1)))
        ya, yb = max(0, int(math.ceil(y0))), min(h - 1, int(math.floor(y1)))
        if xb < xa or yb < ya:
            continue
        xs = torch.arange(xa, xb + 1, dtype=torch.float64)
        ys = torch.arange(ya, yb + 1, dtype=torch.float64)
        gx = (2.0 * (xs - x0) / (x1 - x0) - 1.0).float()
        gy = (2.0 * (ys - y0) / (y1 - y0) - 1.0).float()
        gyy, gxx = torch.meshgrid(gy, gx, indexing="ij")
        g = torch.stack([gxx, gyy], -1)[None]
        v = F.grid_sample(grid[None, None].float(), g, mode="bilinear", padding_mode="border",
                          align_corners=False)[0, 0]
        out[r, ya:yb + 1, xa:xb + 1] = (v > threshold).numpy()
    return out


def boxes_from_masks(masks: np.ndarray) -> np.ndarray:
    """(R, H, W) bool → (R, 4) float32 ``(xmin, ymin, xmax + 1, ymax + 1)``."""
    out = np.zeros((len(masks), 4), np.float32)
    for r, m in enumerate(masks):
        ys = np.flatnonzero(m.any(1))
        xs = np.flatnonzero(m.any(0))
        if len(xs):
            out[r] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return out


# ----------------------------------------------------------------------------- the model


class Segmenter(nn.Module):
    """Mask R-CNN + point head. See the module docstring.

    ``refinable`` is False when the point head carries no trained weights (a COCO
    checkpoint alone): ``refine=True`` then falls back to bilinear masks with a warning.
    """

    def __init__(self, arch: ArchConfig = ArchConfig()):
        super().__init__()
        self.arch = arch
        self.detector = build_maskrcnn(arch)
        self.point_head = PointHead(self._fpn_channels(), len(arch.labels), arch.point_head)
        self.refinable = True
        self.class_map = ClassMap.build(arch.labels, None)
        self._warned = False

    def _fpn_channels(self) -> int:
        return int(self.detector.backbone.out_channels)

    @property
    def num_classes(self) -> int:
        return len(self.arch.labels)

    # --- shared pieces ---------------------------------------------------------------
    def _batch(self, images: Sequence[Tensor]):
        """Normalise (3, h, w) float [0, 1] images and pad them into one ImageList."""
        from torchvision.models.detection.image_list import ImageList

        t = self.detector.transform
        x = [t.normalize(img) for img in images]
        sizes = [(int(img.shape[-2]), int(img.shape[-1])) for img in images]
        return ImageList(t.batch_images(x, size_divisible=t.size_divisible), sizes)

    def _coarse(self, feats, boxes: list[Tensor], sizes) -> Tensor:
        rh = self.detector.roi_heads
        return rh.mask_predictor(rh.mask_head(rh.mask_roi_pool(feats, boxes, sizes)))

    def _configure(self, inf: InferenceConfig) -> None:
        rh = self.detector.roi_heads
        rh.score_thresh = float(inf.score_threshold)
        rh.nms_thresh = float(inf.nms_threshold)
        rh.detections_per_img = int(inf.detections_per_img)
        rpn = self.detector.rpn
        rpn._pre_nms_top_n["testing"] = int(inf.rpn_pre_nms_test)
        rpn._post_nms_top_n["testing"] = int(inf.rpn_post_nms_test)

    def _prepare(self, frames: Sequence[np.ndarray], inf: InferenceConfig):
        tens, scales = [], []
        for f in frames:
            if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
                raise ValueError(f"frames must be RGB uint8 (H, W, 3), got {f.dtype} {f.shape}")
            h, w = f.shape[:2]
            ph, pw = processing_size(h, w, inf.min_size, inf.max_size)
            small = resize_frame(f, (ph, pw))
            tens.append(torch.from_numpy(np.ascontiguousarray(small)).permute(2, 0, 1).float().div_(255.0))
            scales.append((w / pw, h / ph))
        return tens, scales

    def _masks(self, il, feats, b: int, boxes: Tensor, labels: Tensor, coarse: Tensor,
               inf: InferenceConfig, out_size: tuple[int, int], scale: tuple[float, float],
               refine: bool) -> np.ndarray:
        """Masks of image ``b``'s boxes (processed-image coordinates) in the output frame."""
        if refine:
            ph = self.arch.point_head
            grids = subdivide(self.point_head, feats["0"][b:b + 1], il.tensors[b:b + 1],
                              feats["0"].shape[-1] / il.tensors.shape[-1], boxes, labels, coarse,
                              inf.subdivision_points or ph.subdivision_points,
                              inf.subdivision_max_size or ph.max_size)
        else:
            grids = list(coarse[torch.arange(len(labels)), labels])
        p = min(max(inf.mask_threshold, 1e-6), 1 - 1e-6)
        return paste_logits(grids, rescale_boxes(boxes, *scale), out_size, math.log(p / (1 - p)))

    def _want_refine(self, inf: InferenceConfig) -> bool:
        if inf.refine and not self.refinable:
            if not self._warned:
                log.warning("the point head of this segmenter is untrained: masks are bilinear "
                            "(refine=False); train one with train_segmenter(freeze_detector=True)")
                self._warned = True
            return False
        return inf.refine

    # --- inference -------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, frames: Sequence[np.ndarray], inf: InferenceConfig = InferenceConfig()) -> list[Detections]:
        """Detect and segment RGB uint8 frames (H, W, 3) each (any sizes, one batch) → one
        Detections each, in that frame's own pixel coordinates (boxes x0, y0, x1, y1; masks (H, W))."""
        if not frames:
            return []
        self.eval()
        self._configure(inf)
        refine = self._want_refine(inf)
        tens, scales = self._prepare(frames, inf)
        il = self._batch(tens)
        det = self.detector
        feats = det.backbone(il.tensors)
        proposals, _ = det.rpn(il, feats)
        rh = det.roi_heads
        bf = rh.box_head(rh.box_roi_pool(feats, proposals, il.image_sizes))
        cls_logits, box_reg = rh.box_predictor(bf)
        boxes, scores, labels = rh.postprocess_detections(cls_logits, box_reg, proposals, il.image_sizes)
        coarse_all = self._coarse(feats, boxes, il.image_sizes) if sum(len(x) for x in boxes) else None
        out, start = [], 0
        for b, f in enumerate(frames):
            h, w = f.shape[:2]
            n = len(boxes[b])
            if n == 0:
                out.append(Detections.empty(h, w))
                continue
            coarse = coarse_all[start:start + n]
            start += n
            masks = self._masks(il, feats, b, boxes[b], labels[b], coarse, inf, (h, w), scales[b], refine)
            out.append(Detections(rescale_boxes(boxes[b], *scales[b]).numpy().astype(np.float32),
                                  labels[b].numpy().astype(np.int64), scores[b].numpy().astype(np.float32),
                                  masks))
        return out

    @torch.no_grad()
    def masks_for_boxes(self, frames: Sequence[np.ndarray], boxes: Sequence[np.ndarray],
                        labels: Sequence[np.ndarray], inf: InferenceConfig = InferenceConfig(),
                        modes: Sequence[bool] = (False, True)) -> list[dict[bool, np.ndarray]]:
        """Masks for given boxes (frame pixels, (R, 4)) and labels (R,), detection held fixed.

        Returns per frame ``{refine: (R, H, W) bool}`` for each entry of ``modes``, all from
        the same coarse logits (for comparing bilinear and PointRend masks).
        """
        self.eval()
        if True in modes and not self.refinable:
            raise CheckpointError("this segmenter's point head is untrained; cannot refine")
        tens, scales = self._prepare(frames, inf)
        il = self._batch(tens)
        feats = self.detector.backbone(il.tensors)
        pboxes = [rescale_boxes(torch.as_tensor(np.asarray(bx, np.float32).reshape(-1, 4)), 1 / sx, 1 / sy)
                  for bx, (sx, sy) in zip(boxes, scales, strict=True)]
        plabels = [torch.as_tensor(np.asarray(lb, np.int64).reshape(-1)) for lb in labels]
        n_all = sum(len(x) for x in pboxes)
        coarse_all = self._coarse(feats, pboxes, il.image_sizes) if n_all else None
        out, start = [], 0
        for b, f in enumerate(frames):
            h, w = f.shape[:2]
            n = len(pboxes[b])
            res = {}
            for mode in modes:
                if n == 0:
                    res[mode] = np.zeros((0, h, w), bool)
                else:
                    res[mode] = self._masks(il, feats, b, pboxes[b], plabels[b], coarse_all[start:start + n],
                                            inf, (h, w), scales[b], mode)
            start += n
            out.append(res)
        return out

    # --- training --------------------------------------------------------------------
    def forward_train(self, images: Sequence[Tensor], targets: list[dict[str, Tensor]],
                      freeze_detector: bool = False, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Losses of one batch at the processing resolution.

        ``images``: (3, h, w) float in [0, 1]; ``targets``: ``boxes`` (R, 4) float32,
        ``labels`` (R,) int64 (1..K), ``masks`` (R, h, w) uint8, in the same pixels.
        Returns torchvision's RPN / box / mask losses plus ``loss_point`` (PointRend BCE);
        with ``freeze_detector`` only ``loss_point`` (the detector runs in eval mode).
        """
        from torchvision.models.detection.roi_heads import fastrcnn_loss, maskrcnn_loss

        from autolabel.segmentation.pointrend import point_labels, point_loss, training_points

        det = self.detector
        rh = det.roi_heads
        ph = self.arch.point_head
        il = self._batch(images)
        losses: dict[str, Tensor] = {}
        ctx = torch.no_grad() if freeze_detector else torch.enable_grad()
        if freeze_detector:
            det.eval()
        with ctx:
            feats = det.backbone(il.tensors)
            proposals, rpn_losses = det.rpn(il, feats, targets)
            proposals, matched, labels, reg_targets = rh.select_training_samples(proposals, targets)
            if not freeze_detector:
                losses.update(rpn_losses)
                bf = rh.box_head(rh.box_roi_pool(feats, proposals, il.image_sizes))
                cls_logits, box_reg = rh.box_predictor(bf)
                lc, lb = fastrcnn_loss(cls_logits, box_reg, labels, reg_targets)
                losses.update(loss_classifier=lc, loss_box_reg=lb)
            pos = [torch.where(lab > 0)[0] for lab in labels]
            mboxes = [p[i] for p, i in zip(proposals, pos, strict=True)]
            mmatched = [m[i] for m, i in zip(matched, pos, strict=True)]
            gt_masks = [t["masks"] for t in targets]
            gt_labels = [t["labels"] for t in targets]
            n_pos = sum(len(x) for x in mboxes)
            coarse = self._coarse(feats, mboxes, il.image_sizes) if n_pos else None
            if not freeze_detector:
                losses["loss_mask"] = (maskrcnn_loss(coarse, mboxes, gt_masks, gt_labels, mmatched)
                                       if n_pos else feats["0"].sum() * 0.0)
        p2 = feats["0"]
        p2_scale = p2.shape[-1] / il.tensors.shape[-1]
        preds, labs, start = [], [], 0
        for b in range(len(images)):
            n = len(mboxes[b])
            if n == 0:
                continue
            cb = coarse[start:start + n].detach()
            start += n
            lab = gt_labels[b][mmatched[b]]
            own = cb[torch.arange(n), lab][:, None]
            uv = training_points(own, ph.train_points, ph.oversample, ph.importance, generator)
            pr = self.point_head.predict(p2[b:b + 1], il.tensors[b:b + 1], p2_scale, mboxes[b].detach(), uv, cb)
            preds.append(pr[torch.arange(n), lab])
            labs.append(point_labels(gt_masks[b][mmatched[b]], mboxes[b].detach(), uv))
        if preds:
            losses["loss_point"] = point_loss(torch.cat(preds), torch.cat(labs))
        else:
            losses["loss_point"] = sum(p.sum() for p in self.point_head.parameters()) * 0.0
        return losses


# ----------------------------------------------------------------------------- checkpoints


def sidecar(path: Path | str) -> Path:
    """``<checkpoint>.sha256``: the expected sha256 (``sha256sum`` format)."""
    return Path(str(path) + ".sha256")


def read_sidecar(path: Path | str) -> str | None:
    p = sidecar(path)
    if not p.is_file():
        return None
    text = p.read_text().strip().split()
    if not text or len(text[0]) != 64:
        raise CheckpointError(f"{p}: expected a 64-hex-digit sha256 (sha256sum format)")
    return text[0].lower()


def verify_sha256(path: Path | str, expected: str | None) -> str:
    """Check ``path`` against ``expected`` (or its sidecar); returns the actual sha256."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "checkpoint not found")
    want = (expected or "").strip().lower() or read_sidecar(path)
    if want is None:
        raise CheckpointError(f"{path}: no sha256 given and no {sidecar(path).name} next to it; "
                              f"pass the expected sha256 (sha256sum {path.name})")
    got = sha256_file(path)
    if got != want:
        raise CheckpointError(f"{path}: sha256 is {got}, expected {want}; the file is corrupt, "
                              "truncated or not the checkpoint you meant")
    return got


def check_state_dict(model: nn.Module, sd: dict, path: Path | str, what: str) -> None:
    """Raise :class:`CheckpointError` listing missing, unexpected and mis-shaped keys."""
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(k for k in set(own) & set(sd)
                    if not isinstance(sd[k], Tensor) or tuple(sd[k].shape) != tuple(own[k].shape))
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {', '.join(unexpected[:3])})")
        if shapes:
            k = shapes[0]
            got = tuple(sd[k].shape) if isinstance(sd[k], Tensor) else type(sd[k]).__name__
            parts.append(f"{len(shapes)} with other shapes (e.g. {k}: {got} vs {tuple(own[k].shape)})")
        raise CheckpointError(f"{path}: state dict does not fit {what}: " + "; ".join(parts))


def save_segmenter(model: Segmenter, path: Path | str, meta: dict | None = None,
                   extra: dict | None = None) -> str:
    """Write ``path`` atomically plus its ``.sha256`` sidecar; returns the sha256.

    ``meta``: plain JSON-able values (training steps, data, metrics); ``extra``: more
    plain values or tensors stored beside the weights (optimizer state for resuming).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "arch": model.arch.to_dict(),
            "point_head_trained": bool(model.refinable), "class_map": model.class_map.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "meta": _plain(meta or {})}
    if extra:
        blob["extra"] = extra
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    digest = sha256_file(path)
    sidecar(path).write_text(f"{digest}  {path.name}\n")
    return digest


def _torch_load(path: Path):
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise CorruptFileError(path, f"cannot be read as a weights-only torch checkpoint: "
                                     f"{type(e).__name__}: {e}") from e


def load_segmenter(path: Path | str, sha256: str | None = None,
                   class_map: dict[str, str] | None = None) -> tuple[Segmenter, dict]:
    """Load a checkpoint written by :func:`save_segmenter`, verified by sha256.

    ``sha256``: the expected digest (else the ``.sha256`` sidecar must exist);
    ``class_map``: detector label -> d3nav class entries added to (or replacing
    entries of) the map stored in the checkpoint.
    Returns ``(model in eval mode, info)`` with info = sha256, arch, meta, extra.
    """
    path = Path(path)
    digest = verify_sha256(path, sha256)
    blob = _torch_load(path)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a d3nav segmenter checkpoint (no format "
                              f"'{CHECKPOINT_FORMAT}'); for torchvision's COCO file use "
                              "load_coco_maskrcnn / the stage's coco_checkpoint")
    if int(blob.get("version", 0)) > CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {blob.get('version')} is newer than "
                              f"this code ({CHECKPOINT_VERSION})")
    arch = ArchConfig.from_dict(blob["arch"])
    model = Segmenter(arch)
    sd = blob["state_dict"]
    check_state_dict(model, sd, path, f"a {arch.backbone} segmenter")
    model.load_state_dict(sd)
    model.refinable = bool(blob.get("point_head_trained", True))
    stored = blob.get("class_map")
    mapping = dict(stored) if stored is not None else {n: n for n in arch.labels[1:]}
    mapping.update(class_map or {})
    model.class_map = ClassMap.build(arch.labels, mapping)
    model.eval()
    return model, {"sha256": digest, "arch": arch.to_dict(), "meta": blob.get("meta", {}),
                   "extra": blob.get("extra")}


def load_coco_maskrcnn(path: Path | str, sha256: str | None = None,
                       class_map: dict[str, str] | None = None) -> tuple[Segmenter, dict]:
    """torchvision's published COCO Mask R-CNN (ResNet-50-FPN) from a local file.

    The file is a plain state dict (``maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth``); it is
    verified against ``sha256`` (or its sidecar; without either, the published file
    name's prefix ``bf2d0c1e`` must match) and against the keys and shapes of
    ``maskrcnn_resnet50_fpn(weights=None)``. ``class_map`` extends :data:`COCO_TO_D3NAV`.
    The point head is untrained, so masks are bilinear until one is trained.
    """
    from autolabel.segmentation.classmap import COCO_TO_D3NAV

    path = Path(path)
    if sha256 or (path.is_file() and read_sidecar(path) is not None):
        digest = verify_sha256(path, sha256)
    else:
        if not path.is_file():
            raise MissingFileError(path, "COCO checkpoint not found")
        digest = sha256_file(path)
        if not digest.startswith(COCO_SHA256_PREFIX):
            raise CheckpointError(f"{path}: sha256 {digest} does not start with {COCO_SHA256_PREFIX}, "
                                  f"the published {COCO_FILE_NAME}; pass its full sha256 to be sure")
    sd = _torch_load(path)
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path}: expected a state dict (mapping of tensors), got {type(sd).__name__}")
    if "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    arch = ArchConfig.coco_resnet50()
    model = Segmenter(arch)
    check_state_dict(model.detector, sd, path, "torchvision maskrcnn_resnet50_fpn (91 COCO labels)")
    model.detector.load_state_dict(sd)
    model.refinable = False
    mapping = dict(COCO_TO_D3NAV)
    mapping.update(class_map or {})
    model.class_map = ClassMap.build(arch.labels, mapping)
    model.eval()
    return model, {"sha256": digest, "arch": arch.to_dict(), "meta": {"source": "torchvision COCO"},
                   "extra": None}
