"""Segmentation metrics (DESIGN.md "Metric definitions").

- **Per-class pixel IoU** of the semantic map: for class c, over all evaluated frames,
  ``sum |pred == c & gt == c| / sum |pred == c | gt == c|`` (NaN when c never occurs),
  over the labelled pixels only where the ground truth has unlabelled ones (CamVid).
- **Instance-matched mask IoU**: per frame and class, ground-truth and predicted
  instances are matched one-to-one by the Hungarian algorithm maximising the summed
  mask IoU; each ground-truth instance scores the IoU of its match, 0 when unmatched
  (or matched at IoU 0). Reported as the mean over ground-truth instances.
- **Boundary F-score** at a tolerance of ``tol_px`` pixels (of the evaluated frame):
  a mask's boundary is its pixels with a 4-neighbour outside it (the frame edge is
  not a boundary); precision = share of predicted boundary pixels within ``tol_px``
  (Euclidean) of a ground-truth boundary pixel, recall the converse,
  F = 2PR / (P + R); two empty masks score 1, one empty mask 0. Per ground-truth
  instance against its match (0 when unmatched), averaged.

Masks are (H, W) bool; class ids are d3nav ids (``pipelines.contracts.classes.CLASS_ID``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipelines.contracts.classes import CLASSES, THING_IDS

# The boundary tolerance used for reported figures, pixels at the evaluated resolution.
BOUNDARY_TOL_PX = 1.0


def semantic_from_instances(classes: np.ndarray, scores: np.ndarray, masks: np.ndarray,
                            shape: tuple[int, int]) -> np.ndarray:
    """Paint instance masks into a (H, W) uint8 class map, higher scores on top; 0 elsewhere."""
    out = np.zeros(shape, dtype=np.uint8)
    if len(classes) == 0:
        return out
    for r in np.argsort(np.asarray(scores), kind="stable"):
        c = int(classes[r])
        if c > 0:
            out[masks[r]] = c
    return out


def mask_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every pair of (A, H, W) and (B, H, W) bool masks → (A, B) float64."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0).astype(np.float64)


def match_instances(gt_masks: np.ndarray, gt_classes: np.ndarray, pred_masks: np.ndarray,
                    pred_classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching within each class on mask IoU.

    Returns ``(iou, match)``: per ground-truth instance the IoU of its match (0 if none)
    and the index of the matched prediction (-1 if none).
    """
    from scipy.optimize import linear_sum_assignment

    g = len(gt_masks)
    iou = np.zeros(g)
    match = np.full(g, -1, dtype=np.int64)
    gt_classes = np.asarray(gt_classes)
    pred_classes = np.asarray(pred_classes)
    for c in np.unique(gt_classes):
        gi = np.flatnonzero(gt_classes == c)
        pi = np.flatnonzero(pred_classes == c)
        if len(pi) == 0:
            continue
        m = mask_iou_matrix(gt_masks[gi], pred_masks[pi])
        rows, cols = linear_sum_assignment(-m)
        for r, k in zip(rows, cols, strict=True):
            if m[r, k] > 0:
                iou[gi[r]] = m[r, k]
                match[gi[r]] = pi[k]
    return iou, match


def boundary(mask: np.ndarray) -> np.ndarray:
    """Boundary pixels of a (H, W) bool mask: inside, with a 4-neighbour outside."""
    import cv2

    m = mask.astype(np.uint8)
    if not m.any():
        return np.zeros(mask.shape, bool)
    k = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    er = cv2.erode(m, k, borderType=cv2.BORDER_REPLICATE)
    return (m > 0) & (er == 0)


def boundary_f(pred: np.ndarray, gt: np.ndarray, tol_px: float = BOUNDARY_TOL_PX) -> tuple[float, float, float]:
    """(precision, recall, F) of the boundary of ``pred`` against ``gt`` at ``tol_px`` pixels."""
    import cv2

    bp, bg = boundary(pred), boundary(gt)
    n_p, n_g = int(bp.sum()), int(bg.sum())
    if n_p == 0 and n_g == 0:
        return 1.0, 1.0, 1.0
    if n_p == 0 or n_g == 0:
        return 0.0, 0.0, 0.0
    d_to_g = cv2.distanceTransform((~bg).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_to_p = cv2.distanceTransform((~bp).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    prec = float((d_to_g[bp] <= tol_px + 1e-6).mean())
    rec = float((d_to_p[bg] <= tol_px + 1e-6).mean())
    f = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
    return prec, rec, f


def instances_from_ids(ids: np.ndarray, classes: dict[int, int],
                       keep: Iterable[int] = THING_IDS) -> tuple[np.ndarray, np.ndarray]:
    """Instance-id map (H, W) + {id: class} → (R, H, W) bool masks and (R,) classes,
    keeping the classes in ``keep``, in increasing id order."""
    keep = set(int(k) for k in keep)
    sel = [k for k in sorted(classes) if int(classes[k]) in keep and k != 0]
    if not sel:
        return np.zeros((0, *ids.shape), bool), np.zeros(0, np.int64)
    masks = np.stack([ids == k for k in sel])
    present = masks.reshape(len(sel), -1).any(1)
    return masks[present], np.array([classes[k] for k in sel], np.int64)[present]


@dataclass
class SegmentationMeter:
    """Accumulates the three metrics over frames; :meth:`summary` reports them."""

    classes: tuple[int, ...] = THING_IDS
    tol_px: float = BOUNDARY_TOL_PX
    inter: dict[int, int] = field(default_factory=dict)
    union: dict[int, int] = field(default_factory=dict)
    inst_iou: dict[int, list[float]] = field(default_factory=dict)
    inst_bf: dict[int, list[float]] = field(default_factory=dict)
    frames: int = 0

    def update_semantic(self, pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> None:
        """One frame's predicted and ground-truth class maps (H, W), same shape; ``valid`` (H, W)
        bool marks the labelled pixels (None: all), the others count for no class."""
        if pred.shape != gt.shape or (valid is not None and valid.shape != gt.shape):
            raise ValueError(f"prediction {pred.shape}, ground truth {gt.shape} and valid mask "
                             f"{None if valid is None else valid.shape} differ in shape")
        for c in self.classes:
            p, g = pred == c, gt == c
            if valid is not None:
                p, g = p & valid, g & valid
            self.inter[c] = self.inter.get(c, 0) + int((p & g).sum())
            self.union[c] = self.union.get(c, 0) + int((p | g).sum())
        self.frames += 1

    def update_instances(self, gt_masks: np.ndarray, gt_classes: np.ndarray,
                         pred_masks: np.ndarray, pred_classes: np.ndarray) -> None:
        """One frame's instances: (G, H, W) / (G,) ground truth, (P, H, W) / (P,) predictions."""
        iou, match = match_instances(gt_masks, gt_classes, pred_masks, pred_classes)
        for j in range(len(gt_masks)):
            c = int(gt_classes[j])
            self.inst_iou.setdefault(c, []).append(float(iou[j]))
            bf = boundary_f(pred_masks[match[j]], gt_masks[j], self.tol_px)[2] if match[j] >= 0 else 0.0
            self.inst_bf.setdefault(c, []).append(bf)

    def pixel_iou(self) -> dict[str, float]:
        return {CLASSES[c]: (self.inter.get(c, 0) / self.union[c] if self.union.get(c, 0) else float("nan"))
                for c in self.classes}

    def summary(self) -> dict:
        def mean(d: dict[int, list[float]]) -> tuple[dict[str, float], float]:
            per = {CLASSES[c]: float(np.mean(v)) for c, v in sorted(d.items()) if v}
            allv = [x for v in d.values() for x in v]
            return per, (float(np.mean(allv)) if allv else float("nan"))

        iou_c, iou_all = mean(self.inst_iou)
        bf_c, bf_all = mean(self.inst_bf)
        return {
            "frames": self.frames,
            "pixel_iou": self.pixel_iou(),
            "instance_mask_iou": iou_c, "instance_mask_iou_mean": iou_all,
            "boundary_f": bf_c, "boundary_f_mean": bf_all,
            "boundary_tol_px": self.tol_px,
            "gt_instances": {CLASSES[c]: len(v) for c, v in sorted(self.inst_iou.items())},
        }


def mean_boundary_f(preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], tol_px: float = BOUNDARY_TOL_PX) -> float:
    """Mean boundary F over paired masks (NaN without pairs)."""
    fs = [boundary_f(p, g, tol_px)[2] for p, g in zip(preds, gts, strict=True)]
    return float(np.mean(fs)) if fs else float("nan")


# ----------------------------------------------------------------------------- evaluation runs


def evaluate_truths(model, truths: Sequence, inf, batch_size: int = 2, pictures: int = 0) -> dict:
    """Run ``model`` (a :class:`~autolabel.segmentation.maskrcnn.Segmenter`) on frames with
    ground truth (:class:`~autolabel.segmentation.truth.FrameTruth`) and measure it.

    Returns ``{"metrics": SegmentationMeter.summary(), "seconds": model time,
    "samples": [(frame, classes, scores, masks, semantic, gt semantic)] for the first
    ``pictures`` frames}``.
    """
    import time

    meter = SegmentationMeter()
    samples = []
    seconds = 0.0
    for start in range(0, len(truths), batch_size):
        chunk = truths[start:start + batch_size]
        t0 = time.perf_counter()
        dets = model.predict([t.frame for t in chunk], inf)
        seconds += time.perf_counter() - t0
        for t, d in zip(chunk, dets, strict=True):
            classes = model.class_map.to_d3nav(d.labels).astype(np.int64)
            keep = classes > 0
            masks, scores, classes = d.masks[keep], d.scores[keep], classes[keep]
            sem = semantic_from_instances(classes, scores, masks, t.frame.shape[:2])
            if t.semantic is not None:
                meter.update_semantic(sem, t.semantic, t.valid)
            gm, gc = instances_from_ids(t.ids, t.classes)
            meter.update_instances(gm, gc, masks, classes)
            if len(samples) < pictures:
                samples.append((t.frame, classes, scores, masks, sem, t.semantic))
    return {"metrics": meter.summary(), "seconds": seconds, "samples": samples}
