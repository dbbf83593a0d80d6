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
