"""A segmenter checkpoint measured against the instance ground truth of recordings
(``d3nav eval-segmentation``): the metrics of :mod:`~autolabel.segmentation.metrics` per
recording and overall, with an overlay sheet to look at."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from autolabel.segmentation.checkpoints import preferred_checkpoint
from autolabel.segmentation.metrics import evaluate_truths
from autolabel.segmentation.truth import read_truth


def eval_segmentation(recordings: Sequence, checkpoint: str | None = None, sha256: str | None = None,
                      out: str | None = None, refine: bool = True, max_frames: int | None = None,
                      min_size: int = 384, max_size: int = 512, score_threshold: float = 0.5,
                      coco: bool = False) -> dict:
    """``d3nav eval-segmentation``: a checkpoint against the ground truth of recordings.

    ``recordings``: opened recordings with instance ground truth (the CLI opens specs
    such as ``synthetic:seed=2001,frames=20``); ``checkpoint``: ours
    (default ``work/models/segmenter.pt`` when present, else ``work/models/segmenter-synthetic.pt``,
    verified by ``sha256`` or its
    sidecar) or torchvision's COCO file with ``coco=True``. Writes ``metrics.json`` and
    ``overlay.png`` into ``out`` when given. Returns ``{"recordings": {id: metrics},
    "all": metrics, "checkpoint": ..., "sha256": ...}``.
    """
    from autolabel.segmentation.maskrcnn import InferenceConfig, load_coco_maskrcnn, load_segmenter
    from autolabel.segmentation.overlay import overlay_sheet

    # the build's choice too (preferred_checkpoint): the real-frame model, else the synthetic-only one
    ckpt = checkpoint or str(preferred_checkpoint(Path(".")))
    model, info = (load_coco_maskrcnn if coco else load_segmenter)(ckpt, sha256)
    inf = InferenceConfig(min_size=min_size, max_size=max_size, refine=refine,
                          score_threshold=score_threshold)
    per, all_truths, pics = {}, [], []
    for rec in recordings:
        n = len(rec) if max_frames is None else min(len(rec), max_frames)
        truths = read_truth(rec, range(n))
        res = evaluate_truths(model, truths, inf, pictures=2)
        per[rec.id] = res["metrics"]
        all_truths += truths
        pics += res["samples"]
    overall = evaluate_truths(model, all_truths, inf)["metrics"] if len(per) > 1 else next(iter(per.values()))
    result = {"recordings": per, "all": overall, "checkpoint": str(ckpt), "sha256": info["sha256"],
              "refine": refine, "processing": [min_size, max_size]}
    if out is not None:
        o = Path(out)
        o.mkdir(parents=True, exist_ok=True)
        (o / "metrics.json").write_text(json.dumps(result, indent=1, sort_keys=True, default=float))
        if pics:
            overlay_sheet(pics[:6], o / "overlay.png")
    return result
