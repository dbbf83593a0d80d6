"""Instance ground truth of a recording, read the same way for training and evaluation.

- synthetic world: ``rec.ground_truth.instances(i)`` (agent ids) with the class of each
  instance taken from ``rec.ground_truth.semantic(i)`` (majority of its pixels);
- Cityscapes / IDD: ``rec.instances(i)`` + ``rec.instance_classes(i)``;
- any other source with ``rec.instances(i)`` + ``rec.semantic(i)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pipelines.contracts.errors import SourceError

# Opens a recording spec (``synthetic:seed=1``, ``cityscapes:DIR?split=val``), called as
# ``open_recording(spec, cache_dir=folder for generated sources)``: the DAG's
# ``pipelines.sources.spec.open_recording``.
OpenRecording = Callable[..., object]


@dataclass
class FrameTruth:
    """One frame with its instance ground truth at the source resolution.

    ``frame`` (H, W, 3) uint8 RGB; ``ids`` (H, W) uint16 instance ids, 0 = none;
    ``classes`` {id: d3nav class id}; ``semantic`` (H, W) uint8 d3nav ids or None;
    ``valid`` (H, W) bool, the pixels the ground truth labels (None: all; CamVid's
    unlabelled pixels are False and the pixel metrics skip them).
    """

    frame: np.ndarray
    ids: np.ndarray
    classes: dict[int, int]
    semantic: np.ndarray | None
    source: str = ""
    valid: np.ndarray | None = None


def ground_truth_semantic(rec, index: int) -> np.ndarray | None:
    """The best semantic ground truth: the synthetic world's full classes, else the source's."""
    gt = getattr(rec, "ground_truth", None)
    if gt is not None:
        return gt.semantic(index)
    return rec.semantic(index)


def ground_truth_instances(rec, index: int) -> tuple[np.ndarray, dict[int, int]]:
    """Instance ids (H, W) uint16 and {id: d3nav class id} of frame ``index``.

    Raises :class:`SourceError` when the recording has no instance ground truth.
    """
    gt = getattr(rec, "ground_truth", None)
    if gt is not None:
        ids, sem = gt.instances(index), gt.semantic(index)
    else:
        ids = rec.instances(index)
        if ids is None:
            raise SourceError(None, f"recording '{rec.id}' frame {index} has no instance ground truth "
                                    "(needs rec.instances(i): synthetic, Cityscapes/IDD gtFine)")
        if hasattr(rec, "instance_classes"):
            return ids, {int(k): int(v) for k, v in (rec.instance_classes(index) or {}).items()}
        sem = rec.semantic(index)
        if sem is None:
            raise SourceError(None, f"recording '{rec.id}' frame {index} has instances but no classes")
    if ids.shape != sem.shape:
        raise SourceError(None, f"recording '{rec.id}' frame {index}: instance map {ids.shape} and "
                                f"semantic map {sem.shape} differ")
    return ids, majority_classes(ids, sem)


def majority_classes(ids: np.ndarray, sem: np.ndarray) -> dict[int, int]:
    """{instance id: most frequent class of its pixels} (id 0 skipped)."""
    flat_ids = ids.ravel().astype(np.int64)
    sel = flat_ids > 0
    if not sel.any():
        return {}
    uid, inv = np.unique(flat_ids[sel], return_inverse=True)
    counts = np.zeros((len(uid), 256), np.int64)
    np.add.at(counts, (inv, sem.ravel()[sel].astype(np.int64)), 1)
    return {int(k): int(c) for k, c in zip(uid, counts.argmax(1), strict=True)}


def read_truth(rec, indices: Sequence[int]) -> list[FrameTruth]:
    out = []
    for i in indices:
        ids, classes = ground_truth_instances(rec, int(i))
        valid = rec.semantic_valid(int(i)) if hasattr(rec, "semantic_valid") else None
        out.append(FrameTruth(rec.frame(int(i)), ids, classes, ground_truth_semantic(rec, int(i)),
                              f"{rec.id}#{int(i)}", valid))
    return out


