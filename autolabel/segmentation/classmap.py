"""Detector labels -> d3nav classes.

A detector predicts its own label set: ours (trained on the synthetic world or on a
Cityscapes/IDD tree) predicts :data:`D3NAV_THING_CLASSES` directly; torchvision's
published COCO Mask R-CNN predicts the 91 COCO categories (index 0 background, 'N/A'
gaps included, the order of ``MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta``). A
:class:`ClassMap` maps detector label *names* to d3nav class *names*
(:data:`pipelines.contracts.classes.CLASSES`); labels it does not name are dropped.

Default COCO map (:data:`COCO_TO_D3NAV`)::

    person -> pedestrian; bicycle, motorcycle -> two_wheeler; car, bus, truck -> vehicle

Extend it by passing more pairs, e.g. ``{"autorickshaw": "vehicle"}`` for a detector
trained on IDD's level-3 classes. A map that names a d3nav class that does not exist,
or a detector label the detector does not have, raises :class:`ClassMapError`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pipelines.contracts.classes import CLASS_ID, CLASSES
from pipelines.contracts.errors import D3navError

# The thing classes a d3nav segmenter predicts (detector labels 1..3, in this order).
D3NAV_THING_CLASSES: tuple[str, ...] = ("vehicle", "two_wheeler", "pedestrian")

COCO_TO_D3NAV: dict[str, str] = {
    "person": "pedestrian",
    "bicycle": "two_wheeler",
    "motorcycle": "two_wheeler",
    "car": "vehicle",
    "bus": "vehicle",
    "truck": "vehicle",
}


class ClassMapError(D3navError):
    """A class map names an unknown d3nav class or a label the detector does not have."""


def coco_labels() -> tuple[str, ...]:
    """The 91 COCO label names of torchvision's detection models (index 0 = background)."""
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    return tuple(MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"])


@dataclass(frozen=True)
class ClassMap:
    """Which d3nav class each detector label becomes.

    ``labels``: the detector's label names by index (index 0 = background);
    ``mapping``: detector label name -> d3nav class name. :attr:`lut` is the
    (len(labels),) uint8 array label index -> d3nav class id, 0 (background) for
    labels that are not mapped.
    """

    labels: tuple[str, ...]
    mapping: tuple[tuple[str, str], ...]

    @classmethod
    def build(cls, labels: Sequence[str], mapping: Mapping[str, str] | None = None) -> ClassMap:
        """Validate ``mapping`` against ``labels`` and the d3nav classes.

        ``mapping=None`` maps every label whose name is a d3nav class to itself.
        """
        labels = tuple(str(x) for x in labels)
        if not labels or labels[0] != "__background__":
            raise ClassMapError(f"detector labels must start with '__background__', got {labels[:3]}")
        if mapping is None:
            mapping = {n: n for n in labels[1:] if n in CLASS_ID}
        known = set(labels[1:])
        for src, dst in mapping.items():
            if dst not in CLASS_ID:
                raise ClassMapError(
                    f"class map entry {src!r} -> {dst!r}: {dst!r} is not a d3nav class "
                    f"(classes: {', '.join(CLASSES)})")
            if src not in known:
                raise ClassMapError(
                    f"class map entry {src!r} -> {dst!r}: the detector has no label {src!r} "
                    f"(it has {len(known)} labels, e.g. {', '.join(sorted(known)[:8])})")
        return cls(labels, tuple(sorted((str(k), str(v)) for k, v in mapping.items())))

    @property
    def lut(self) -> np.ndarray:
        out = np.zeros(len(self.labels), dtype=np.uint8)
        idx = {n: i for i, n in enumerate(self.labels)}
        for src, dst in self.mapping:
            out[idx[src]] = CLASS_ID[dst]
        return out

    def to_d3nav(self, labels: np.ndarray) -> np.ndarray:
        """Detector label indices (any int array) -> d3nav class ids (uint8), 0 = dropped."""
        return self.lut[np.asarray(labels, dtype=np.int64)]

    def to_dict(self) -> dict[str, str]:
        return dict(self.mapping)


def d3nav_class_map(labels: Sequence[str] = ("__background__", *D3NAV_THING_CLASSES),
                    extra: Mapping[str, str] | None = None) -> ClassMap:
    """Identity map for a detector whose labels are d3nav class names (plus ``extra``)."""
    mapping = {n: n for n in labels[1:] if n in CLASS_ID}
    mapping.update(extra or {})
    return ClassMap.build(labels, mapping)


def coco_class_map(extra: Mapping[str, str] | None = None) -> ClassMap:
    """The COCO -> d3nav map of the module docstring, extended by ``extra``."""
    mapping = dict(COCO_TO_D3NAV)
    mapping.update(extra or {})
    return ClassMap.build(coco_labels(), mapping)
