"""Pictures: instances and semantic maps drawn over the frame (OpenCV, deterministic bytes).

- :func:`draw_instances`: each instance's mask blended in its class colour (shade varied
  per instance), its outline, its box and ``class score`` text;
- :func:`draw_semantic`: the class map blended over the frame (background untouched);
- :func:`overlay_sheet`: one row per frame — instances | semantic | ground truth (when
  given) — written as a PNG.

Colours (:data:`CLASS_COLOURS`, RGB) follow the Cityscapes palette where it has the class.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipelines.contracts.classes import CLASSES, THING_IDS

CLASS_COLOURS = np.array([
    (0, 0, 0),  # background
    (128, 64, 128),  # road
    (244, 35, 232),  # footpath
    (70, 70, 70),  # building
    (107, 142, 35),  # vegetation
    (153, 153, 153),  # pole
    (0, 0, 142),  # vehicle
    (119, 11, 32),  # two_wheeler
    (220, 20, 60),  # pedestrian
    (70, 130, 180),  # sky
], dtype=np.uint8)


def colour_semantic(sem: np.ndarray) -> np.ndarray:
    """(H, W) class ids → (H, W, 3) RGB uint8 (ids beyond the palette drawn white)."""
    lut = np.full((256, 3), 255, np.uint8)
    lut[: len(CLASS_COLOURS)] = CLASS_COLOURS
    return lut[sem]


def draw_semantic(frame: np.ndarray, sem: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """Blend the class colours of ``sem`` (H, W) over ``frame`` (H, W, 3); class 0 untouched."""
    out = frame.astype(np.float32)
    m = sem > 0
    out[m] = (1 - alpha) * out[m] + alpha * colour_semantic(sem)[m].astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def draw_instances(frame: np.ndarray, classes: np.ndarray, scores: np.ndarray, masks: np.ndarray,
                   boxes: np.ndarray | None = None, alpha: float = 0.5, text: bool = True) -> np.ndarray:
    """Instances over ``frame``: ``classes`` (R,) d3nav ids, ``scores`` (R,), ``masks``
    (R, H, W) bool, ``boxes`` (R, 4) ``x0 y0 x1 y1`` (from the masks when None)."""
    import cv2

    from autolabel.segmentation.maskrcnn import boxes_from_masks

    out = frame.astype(np.float32).copy()
    if boxes is None:
        boxes = boxes_from_masks(masks)
    cols = []
    for r in range(len(classes)):
        base = CLASS_COLOURS[int(classes[r]) % len(CLASS_COLOURS)].astype(np.float32)
        shade = 0.6 + 0.8 * ((r * 0.618) % 1.0)  # distinct instances of one class
        col = np.clip(base * shade + 40 * (shade - 0.6), 0, 255)
        cols.append(col)
        m = masks[r]
        out[m] = (1 - alpha) * out[m] + alpha * col
    img = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    for r in range(len(classes)):
        col = tuple(int(c) for c in cols[r])
        cnts, _ = cv2.findContours(masks[r].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cnts, -1, (255, 255, 255), 1)
        x0, y0, x1, y1 = (int(round(v)) for v in boxes[r])
        cv2.rectangle(img, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), col, 1)
        if text and y1 - y0 >= 24:  # label boxes big enough to read
            label = f"{CLASSES[int(classes[r])]} {float(scores[r]):.2f}"
            cv2.putText(img, label, (x0, max(8, y0 - 2)), cv2.FONT_HERSHEY_PLAIN, 0.7, (255, 255, 255), 1,
                        cv2.LINE_8)
    return img


def overlay_sheet(samples: Sequence[tuple], out_png: Path | str, max_width: int = 512) -> Path:
    """Write a contact sheet of ``samples`` = (frame, classes, scores, masks, semantic,
    ground-truth semantic or None): one row per frame, each panel scaled to ``max_width``
    pixels wide (masks nearest-neighbour) before drawing."""
    import cv2

    rows = []
    for frame, classes, scores, masks, sem, gt in samples:
        h, w = frame.shape[:2]
        s = max_width / w
        size = (int(round(w * s)), int(round(h * s)))
        if size != (w, h):  # draw at the panel size so outlines and text stay legible
            frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            masks = np.stack([cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
                              for m in masks]) if len(masks) else np.zeros((0, size[1], size[0]), bool)
            sem = cv2.resize(sem, size, interpolation=cv2.INTER_NEAREST)
            gt = None if gt is None else cv2.resize(gt, size, interpolation=cv2.INTER_NEAREST)
        panels = [draw_instances(frame, classes, scores, masks), draw_semantic(frame, sem)]
        if gt is not None:
            panels.append(draw_semantic(frame, np.where(np.isin(gt, THING_IDS), gt, 0)))
        rows.append(np.concatenate(panels, axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0))) for r in rows]
    sheet = np.concatenate(rows, axis=0)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - encoding a uint8 RGB array does not fail
        raise RuntimeError(f"cannot encode {out_png}")
    out_png.write_bytes(buf.tobytes())
    return out_png

