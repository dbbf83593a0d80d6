"""The d3nav semantic classes (DESIGN.md): the ids every label PNG, segmenter and
importance map uses."""

from __future__ import annotations

CLASSES: tuple[str, ...] = (
    "background",
    "road",
    "footpath",
    "building",
    "vegetation",
    "pole",
    "vehicle",
    "two_wheeler",
    "pedestrian",
    "sky",
)
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}

# The thing classes: counted as instances (segmenter, instance metrics, overlays).
THING_IDS: tuple[int, ...] = (CLASS_ID["vehicle"], CLASS_ID["two_wheeler"], CLASS_ID["pedestrian"])


def thing_components(semantic):
    """Instances of a semantic map that has no instance ids: the 8-connected components of
    each thing class, numbered 1..M class by class in :data:`THING_IDS` order.

    ``semantic`` (H, W) uint8 d3nav ids. Returns ``(ids (H, W) uint16, 0 = none, {id: class id})``.
    """
    import cv2
    import numpy as np

    ids = np.zeros(semantic.shape, np.uint16)
    classes: dict[int, int] = {}
    for c in THING_IDS:
        n, comp = cv2.connectedComponents((semantic == c).astype(np.uint8), connectivity=8)
        for k in range(1, n):
            ids[comp == k] = len(classes) + 1
            classes[len(classes) + 1] = int(c)
    return ids, classes
