"""Training the segmenter (``d3nav train-segmenter``, ``make segmenter``).

Any recording with instance ground truth (:mod:`~autolabel.segmentation.truth`) trains it.

Frames and instance maps are resized to the processing resolution (INTER_AREA /
nearest), instances smaller than ``min_instance_px`` pixels there or of classes the
detector does not predict are dropped. Each step draws ``batch_size`` frames
(deterministic from ``seed``), flips half of them and jitters brightness/contrast,
and minimises torchvision's Mask R-CNN losses + the PointRend point loss with AdamW
(linear warm-up, cosine decay). ``freeze_detector`` trains the point head only, on
top of a detector loaded with ``init`` (ours or torchvision's COCO file).

Outputs: ``out`` (a checkpoint, :func:`~autolabel.segmentation.maskrcnn.save_segmenter`)
+ ``out.sha256`` + ``out.json`` (config, loss and held-out metrics against steps,
timings). Every ``checkpoint_every`` steps ``out.partial`` (weights, optimizer, RNG
states, history) is written; a re-run with the same config resumes from it, and a
re-run after completion returns the finished report without training again.

The real-frame recipe (``make segmenter``, ``--camvid DIR``, :func:`real_recipe`): CamVid's
train drives (367 frames, 480x360, processed at 512x384) together with the synthetic training
seeds below, :data:`REAL_SHARE` of each batch drawn from the real frames, :data:`REAL_STEPS`
steps, held out: CamVid's val drive. Its checkpoint ``work/models/segmenter.pt`` is the one the
build uses by default. Figures: ``tests/bench/RESULTS.md`` (group ``real``, ``real.camvid_iou.*``).

Synthetic-only data (``make segmenter-synthetic``, the default here): synthetic seeds
1001-1012 (50 frames at 2 Hz, so consecutive frames differ; 600 frames, about 4500
instances), held out: seeds 2001-2003
(20 frames at 1 Hz). None of them is a recording of the default build (seeds 1-10).

The default schedule (ResNet-18-FPN, 64 channels, 512x256, batch 2, 2000 steps) is the real
recipe's, so the synthetic-only model is the same recipe without the real frames and the two
compare like with like on CamVid (the domain gap). It was 1600 steps until the real recipe
came, then 1000 (the real recipe's first schedule: CamVid val pedestrian IoU was still
moving at its end, 0.23), then 2000. Measured figures:
``tests/bench/RESULTS.md`` (group ``segmentation``; the comparison: group ``real``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from autolabel.segmentation.checkpoints import REAL_CHECKPOINT, SYNTHETIC_CHECKPOINT
from autolabel.segmentation.maskrcnn import (
    ArchConfig,
    CheckpointError,
    InferenceConfig,
    Segmenter,
    boxes_from_masks,
    load_coco_maskrcnn,
    load_segmenter,
    processing_size,
    resize_frame,
    save_segmenter,
)
from autolabel.segmentation.truth import FrameTruth, OpenRecording, read_truth
from pipelines.contracts.errors import ConfigError, D3navError

log = logging.getLogger(__name__)

DEFAULT_OUT = SYNTHETIC_CHECKPOINT
DEFAULT_TRAIN = tuple(f"synthetic:seed={s},frames=50,fps=2" for s in range(1001, 1013))
DEFAULT_HELDOUT = tuple(f"synthetic:seed={s},frames=20,fps=1" for s in range(2001, 2004))
# The real-frame recipe (``--camvid DIR``, ``make segmenter``): CamVid's train drives with the
# synthetic training seeds, held out: CamVid's val drive. CamVid's 480x360 frames are processed
# 512 wide (512x384, so the shorter side is 384); the synthetic 512x256 frames stay as they are.
REAL_OUT = REAL_CHECKPOINT
REAL_MIN_SIZE = 384
REAL_SHARE = 0.75
# 2000 steps of batch 2 (~8 passes over CamVid's 367 train frames at REAL_SHARE): about an
# hour of this 2-core machine with two torch threads at 512x384, inside the 90 min budget (see
# the bench note; 1000 steps left pedestrians short); the synthetic-only default
# (TrainConfig.steps) is the same schedule.
REAL_STEPS = 2000


@dataclass(frozen=True)
class TrainConfig:
    """Everything that changes the trained weights (stored in the checkpoint)."""

    train: tuple[str, ...] = DEFAULT_TRAIN
    heldout: tuple[str, ...] = DEFAULT_HELDOUT
    arch: ArchConfig = field(default_factory=ArchConfig)
    # Processing resolution of training and evaluation (see InferenceConfig).
    min_size: int = 256
    max_size: int = 512
    # 2000 steps of batch 2, the real recipe's schedule too (see the module docstring).
    steps: int = 2000
    batch_size: int = 2
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 150
    grad_clip: float = 10.0
    # Every k-th frame of each training recording; instances below this many pixels dropped.
    frame_stride: int = 1
    min_instance_px: int = 6
    flip: bool = True
    jitter: float = 0.2
    freeze_detector: bool = False
    # Share of each batch drawn from real (non-synthetic) recordings when training on both;
    # None draws uniformly over all frames. Real frames are the scarce domain the model is
    # for, so drawing them by their count alone would spend most steps on the synthetic world.
    real_share: float | None = None
    # Start from this checkpoint (ours, or torchvision's COCO file) instead of scratch.
    init: str | None = None
    init_sha256: str | None = None
    seed: int = 0

    def __post_init__(self):
        if self.real_share is not None and not 0.0 <= self.real_share <= 1.0:
            raise ConfigError("real_share", f"must be in [0, 1], got {self.real_share}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["arch"] = self.arch.to_dict()
        return json.loads(json.dumps(d))


@dataclass(frozen=True)
class RunConfig:
    """How a run executes (does not change the weights' meaning)."""

    out: str = DEFAULT_OUT
    cache_dir: str = "work/sources"
    # Torch threads. 1 by default: on a small, busy CPU two threads spin on each other
    # (a step was several times slower with 2 than with 1). Alone on this 2-core machine, 2
    # were about 1.5x faster, so make segmenter and make segmenter-synthetic pass SEG_THREADS=2.
    threads: int = 1
    eval_every: int = 400
    checkpoint_every: int = 100
    progress: bool = True
    # Evaluate on at most this many held-out frames per recording (None = all).
    eval_frames: int | None = None


@dataclass
class Sample:
    """A training frame at the processing resolution: ``image`` (h, w, 3) uint8,
    ``ids`` (h, w) uint16 relabelled 1..R, ``labels`` (R,) detector labels."""

    image: np.ndarray
    ids: np.ndarray
    labels: np.ndarray
    real: bool = False  # from a recorded (not synthetic) source


def label_lookup(arch: ArchConfig, class_map: dict[str, str] | None = None) -> dict[int, int]:
    """d3nav class id -> detector label: the first label (by index) mapped to that class."""
    from autolabel.segmentation.classmap import ClassMap, coco_class_map

    cm = coco_class_map() if arch.backbone == "resnet50_fpn" and class_map is None else \
        ClassMap.build(arch.labels, class_map)
    out: dict[int, int] = {}
    for lab, cid in enumerate(cm.lut):
        if lab > 0 and cid > 0 and int(cid) not in out:
            out[int(cid)] = lab
    return out


def to_sample(t: FrameTruth, lookup: dict[int, int], min_size: int, max_size: int,
              min_px: int) -> Sample:
    import cv2

    h, w = t.frame.shape[:2]
    ph, pw = processing_size(h, w, min_size, max_size)
    img = resize_frame(t.frame, (ph, pw))
    ids = t.ids if t.ids.shape == (ph, pw) else cv2.resize(t.ids, (pw, ph), interpolation=cv2.INTER_NEAREST_EXACT)
    new = np.zeros(ids.shape, np.uint16)
    labels = []
    present, counts = np.unique(ids, return_counts=True)
    for k, n in zip(present, counts, strict=True):
        c = t.classes.get(int(k))
        if k == 0 or c not in lookup or n < min_px:
            continue
        labels.append(lookup[c])
        new[ids == k] = len(labels)
    return Sample(img, new, np.array(labels, np.int64))


def augment(s: Sample, rng: np.random.Generator, flip: bool, jitter: float) -> tuple[np.ndarray, np.ndarray]:
    img, ids = s.image, s.ids
    if flip and rng.uniform() < 0.5:
        img, ids = img[:, ::-1], ids[:, ::-1]
    if jitter > 0:
        gain = 1.0 + rng.uniform(-jitter, jitter) + rng.uniform(-jitter / 2, jitter / 2, size=3)
        bias = rng.uniform(-jitter, jitter) * 40.0
        img = np.clip(img.astype(np.float32) * gain + bias, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img), np.ascontiguousarray(ids)


def to_target(img: np.ndarray, ids: np.ndarray, labels: np.ndarray):
    """(image tensor (3, h, w) in [0, 1], target dict) of one augmented sample."""
    r = len(labels)
    masks = ids[None] == np.arange(1, r + 1, dtype=np.uint16)[:, None, None]
    present = masks.reshape(r, -1).any(1) if r else np.zeros(0, bool)
    masks, labels = masks[present], labels[present]
    boxes = boxes_from_masks(masks)
    x = torch.from_numpy(img).permute(2, 0, 1).float().div_(255.0)
    return x, {"boxes": torch.from_numpy(boxes).reshape(-1, 4),
               "labels": torch.from_numpy(labels.astype(np.int64)),
               "masks": torch.from_numpy(masks.astype(np.uint8)).reshape(-1, *ids.shape)}


def load_samples(open_recording: OpenRecording, specs: Sequence[str], arch: ArchConfig, cfg: TrainConfig,
                 cache_dir, bar, ids: list[str] | None = None) -> list[Sample]:
    """Training samples of the recordings ``specs``; their recording ids are appended to ``ids``."""
    lookup = label_lookup(arch)
    samples: list[Sample] = []
    for rec in (open_recording(s, cache_dir=Path(cache_dir)) for s in specs):
        if ids is not None:
            ids.append(rec.id)
        idx = range(0, len(rec), max(1, cfg.frame_stride))
        real = rec.source != "synthetic"
        for i in bar(idx, desc=f"read {rec.id}"):
            t = read_truth(rec, [i])[0]
            s = to_sample(t, lookup, cfg.min_size, cfg.max_size, cfg.min_instance_px)
            s.real = real
            samples.append(s)
    if not samples:
        raise D3navError("no training frames: give recordings with instance ground truth")
    return samples


# ----------------------------------------------------------------------------- training


def batch_pools(samples: Sequence[Sample], cfg: TrainConfig) -> list[np.ndarray]:
    """Indices of ``samples`` to draw batches from: one pool, or (real, synthetic) when
    ``cfg.real_share`` is set and both domains are present."""
    every = np.arange(len(samples))
    if cfg.real_share is None:
        return [every]
    real = np.array([s.real for s in samples], bool)
    if real.all() or not real.any():
        log.warning("real_share=%g asked for, but the training frames are all %s: drawing uniformly",
                    cfg.real_share, "real" if real.any() else "synthetic")
        return [every]
    log.info("batches draw %.0f %% real frames (%d real, %d synthetic)", 100 * cfg.real_share,
             int(real.sum()), int((~real).sum()))
    return [every[real], every[~real]]


def draw_batch(rng: np.random.Generator, pools: Sequence[np.ndarray], cfg: TrainConfig) -> list[int]:
    """``batch_size`` distinct frame indices (deterministic from ``rng``)."""
    if len(pools) == 1:
        n = len(pools[0])
        return [int(pools[0][k]) for k in rng.choice(n, size=min(cfg.batch_size, n), replace=False)]
    picked: list[int] = []
    while len(picked) < min(cfg.batch_size, sum(len(p) for p in pools)):
        pool = pools[0] if rng.uniform() < cfg.real_share else pools[1]
        if all(int(k) in picked for k in pool):  # that domain is used up in this batch
            pool = pools[1] if pool is pools[0] else pools[0]
        k = int(pool[rng.integers(len(pool))])
        if k not in picked:
            picked.append(k)
    return picked


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up over ``warmup_steps``, then cosine decay to 5 % at ``steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def _bar(progress: bool):
    """``bar(iterable, **kw)``: progress as :mod:`pipelines.progress` shows it (a bar in a
    terminal, a log line every ~10 s otherwise), or the plain iterable."""
    if not progress:
        return lambda it, **kw: it
    from pipelines.progress import track

    return lambda it, **kw: track(it, leave=False, **kw)


def _init_model(cfg: TrainConfig) -> Segmenter:
    if cfg.init is None:
        return Segmenter(cfg.arch)
    import torch as _t

    from autolabel.segmentation.maskrcnn import CHECKPOINT_FORMAT

    if cfg.init == "coco":  # torchvision's weights API + torch hub's cache (autolabel.weights)
        from autolabel.weights import coco_maskrcnn, fetch

        model = load_coco_maskrcnn(fetch(coco_maskrcnn())[0], cfg.init_sha256)[0]
        model.refinable = True
        return model
    path = Path(cfg.init)
    try:
        head = _t.load(path, map_location="cpu", weights_only=True)
        ours = isinstance(head, dict) and head.get("format") == CHECKPOINT_FORMAT
    except Exception:  # noqa: BLE001 - the loaders below report the problem properly
        ours = True
    model = (load_segmenter if ours else load_coco_maskrcnn)(path, cfg.init_sha256)[0]
    if model.arch != cfg.arch:
        log.info("init checkpoint %s: using its architecture (%s)", path, model.arch.backbone)
    model.refinable = True
    return model


def train_segmenter(open_recording: OpenRecording, cfg: TrainConfig = TrainConfig(),
                    run: RunConfig = RunConfig()) -> dict:
    """Train (or resume, or return the finished) segmenter of ``cfg``; see the module docstring.

    ``open_recording(spec, cache_dir) -> Recording`` opens the specs of ``cfg.train`` and
    ``cfg.heldout`` (``pipelines.sources.spec.open_recording``).

    Returns the report written to ``<out>.json``: ``config``, ``history`` (per eval:
    step, mean losses since the last eval, held-out metrics), ``final`` metrics,
    ``sha256``, ``wall_s`` and ``cpu_s``.
    """
    out = Path(run.out)
    report_path = out.with_name(out.name + ".json")
    partial = out.with_name(out.name + ".partial")
    cdict = cfg.to_dict()
    if out.is_file() and report_path.is_file():
        rep = json.loads(report_path.read_text())
        if rep.get("config") == cdict:
            log.info("%s is already trained with this config (sha256 %s)", out, rep.get("sha256"))
            return rep
    torch.set_num_threads(max(1, run.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    bar = _bar(run.progress)
    t_wall, t_cpu = time.perf_counter(), time.process_time()

    model = _init_model(cfg)
    arch = model.arch
    params = [p for p in (model.point_head.parameters() if cfg.freeze_detector else model.parameters())
              if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history, spent = 0, [], {"wall_s": 0.0, "cpu_s": 0.0}
    if partial.is_file():
        m, info = load_segmenter(partial)
        ex = info["extra"] or {}
        if ex.get("config") != json.dumps(cdict, sort_keys=True):
            raise CheckpointError(f"{partial} was written by a different training config; delete it "
                                  "to start again")
        model.load_state_dict(m.state_dict())
        opt.load_state_dict(ex["optimizer"])
        step = int(ex["step"])
        history = json.loads(ex["history"])
        spent = json.loads(ex["spent"])
        rng.bit_generator.state = json.loads(ex["np_rng"])
        gen.set_state(ex["torch_gen"])
        torch.set_rng_state(ex["torch_rng"])
        log.info("resuming %s at step %d", out, step)

    train_ids: list[str] = []
    samples = load_samples(open_recording, cfg.train, arch, cfg, run.cache_dir, bar, train_ids)
    heldout = _heldout(open_recording, cfg, run, set(train_ids))
    n_inst = int(sum(len(s.labels) for s in samples))
    pools = batch_pools(samples, cfg)
    log.info("training on %d frames (%d instances), %d held-out frames", len(samples), n_inst,
             sum(len(v) for v in heldout.values()))

    def save_partial():
        extra = {"optimizer": opt.state_dict(), "step": step, "history": json.dumps(history),
                 "spent": json.dumps({"wall_s": spent["wall_s"] + time.perf_counter() - t_wall,
                                      "cpu_s": spent["cpu_s"] + time.process_time() - t_cpu}),
                 "np_rng": json.dumps(rng.bit_generator.state), "torch_gen": gen.get_state(),
                 "torch_rng": torch.get_rng_state(), "config": json.dumps(cdict, sort_keys=True)}
        save_segmenter(model, partial, meta={"partial": True}, extra=extra)

    sums: dict[str, float] = {}
    n_sum = 0
    steps_bar = None
    if run.progress:
        from pipelines.progress import progress_bar

        steps_bar = progress_bar(cfg.steps, "train-segmenter", "step", initial=step, leave=False)
    try:
        for s in range(step, cfg.steps):
            model.train()
            if cfg.freeze_detector:
                model.detector.eval()
            for g in opt.param_groups:
                g["lr"] = lr_at(s, cfg)
            pick = draw_batch(rng, pools, cfg)
            batch = [to_target(*augment(samples[int(k)], rng, cfg.flip, cfg.jitter), samples[int(k)].labels)
                     for k in pick]
            losses = model.forward_train([b[0] for b in batch], [b[1] for b in batch],
                                         freeze_detector=cfg.freeze_detector, generator=gen)
            loss = sum(losses.values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            n_sum += 1
            step = s + 1
            if steps_bar is not None:
                steps_bar.update(1)
                steps_bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
            if step % run.eval_every == 0 or step == cfg.steps:
                entry = {"step": step, "loss": {k: v / n_sum for k, v in sums.items()}}
                entry.update(evaluate_heldout(model, heldout, cfg))
                history.append(entry)
                sums, n_sum = {}, 0
                log.info("step %d: %s", step, json.dumps(entry))
            if step % run.checkpoint_every == 0 and step < cfg.steps:
                save_partial()
    finally:  # a failed step still ends the bar (its closing log line, a cleared terminal line)
        if steps_bar is not None:
            steps_bar.close()

    model.refinable = True
    wall = spent["wall_s"] + time.perf_counter() - t_wall
    cpu = spent["cpu_s"] + time.process_time() - t_cpu
    final = history[-1] if history else evaluate_heldout(model, heldout, cfg)
    meta = {"config": cdict, "final": final, "frames": len(samples), "instances": n_inst}
    digest = save_segmenter(model, out, meta=meta)
    rep = {"config": cdict, "history": history, "final": final, "sha256": digest,
           "train_frames": len(samples), "train_instances": n_inst, "wall_s": wall, "cpu_s": cpu,
           "threads": run.threads, "checkpoint": str(out)}
    report_path.write_text(json.dumps(rep, indent=1, sort_keys=True))
    if partial.is_file():
        partial.unlink()
        p_side = partial.with_name(partial.name + ".sha256")
        if p_side.is_file():
            p_side.unlink()
    return rep


def _heldout(open_recording: OpenRecording, cfg: TrainConfig, run: RunConfig,
             train_ids: set[str] = frozenset()) -> dict[str, list[FrameTruth]]:
    out = {}
    for spec in cfg.heldout:
        rec = open_recording(spec, cache_dir=Path(run.cache_dir))
        if rec.id in train_ids:
            raise ConfigError("heldout", f"recording {rec.id!r} ({spec}) is also a training recording: its "
                              "metrics would be on the training data (give another recording, or --no-heldout)")
        n = len(rec) if run.eval_frames is None else min(len(rec), run.eval_frames)
        out[rec.id] = read_truth(rec, range(n))
    return out


def evaluate_heldout(model: Segmenter, heldout: dict[str, list[FrameTruth]], cfg: TrainConfig,
                     refine: bool = True) -> dict:
    """Held-out metrics of ``model`` at the training processing resolution."""
    from autolabel.segmentation.metrics import evaluate_truths

    if not heldout:
        return {}
    inf = InferenceConfig(min_size=cfg.min_size, max_size=cfg.max_size, refine=refine)
    frames = [t for v in heldout.values() for t in v]
    return evaluate_truths(model, frames, inf)["metrics"]


# ----------------------------------------------------------------------------- CLI


def real_recipe(train_specs: Sequence[str], heldout_specs: Sequence[str], synthetic: Sequence[str] = DEFAULT_TRAIN,
                base: TrainConfig = TrainConfig()) -> TrainConfig:
    """The real-frame recipe: ``train_specs`` (real recordings) + ``synthetic``, held out on
    ``heldout_specs``, at :data:`REAL_MIN_SIZE` with :data:`REAL_SHARE` of each batch real."""
    if not train_specs:
        raise ConfigError("train", "the real-frame recipe needs real training recordings")
    return dataclasses.replace(base, train=(*train_specs, *synthetic), heldout=tuple(heldout_specs),
                               min_size=REAL_MIN_SIZE, real_share=REAL_SHARE, steps=REAL_STEPS)


def parse_args(argv: Sequence[str] | None,
               camvid_specs: Callable[[str, str], list[str]] | None = None) -> tuple[TrainConfig, RunConfig]:
    """The configs of a command line; ``camvid_specs(dir, split)`` lists a CamVid folder's
    recordings (``pipelines.sources.camvid.camvid_specs``) for ``--camvid``."""
    p = argparse.ArgumentParser(
        prog="d3nav train-segmenter",
        description="Train the Mask R-CNN + PointRend segmenter on recordings with instance "
                    "ground truth (default: the synthetic world, the `make segmenter-synthetic` model; --camvid DIR: the `make segmenter` model).",
        epilog="Examples:\n  d3nav train-segmenter --camvid ../shared/data/camvid --out work/models/segmenter.pt\n"
               "  d3nav train-segmenter --out work/models/segmenter-synthetic.pt\n"
               "  d3nav train-segmenter --train cityscapes:data/cs?split=train "
               "--heldout cityscapes:data/cs?split=val --out work/models/seg-cs.pt\n"
               "  d3nav train-segmenter --init maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth "
               "--freeze-detector --steps 300 --out work/models/seg-coco-pointrend.pt",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    d, r = TrainConfig(), RunConfig()
    p.add_argument("--out", default=None,
                   help=f"checkpoint to write (default {r.out}; with --camvid {REAL_OUT})")
    p.add_argument("--camvid", metavar="DIR", default=None,
                   help="the real-frame recipe (make segmenter): CamVid's train drives (SegNet layout) with the "
                        "synthetic world, held out on its val drive, CamVid processed 512 wide, "
                        f"{100 * REAL_SHARE:.0f} %% of each batch real; --train adds synthetic/other recordings "
                        "in place of the default seeds, --heldout replaces the val drive")
    p.add_argument("--train", action="append", help="training recording spec (repeatable)")
    p.add_argument("--heldout", action="append", help="held-out recording spec (repeatable)")
    p.add_argument("--no-heldout", action="store_true", help="skip held-out evaluation")
    p.add_argument("--steps", type=int, default=None, help=f"default {d.steps}; with --camvid {REAL_STEPS}")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--backbone", default=d.arch.backbone, choices=["resnet18_fpn", "mobilenet_v3_fpn"])
    p.add_argument("--fpn-channels", type=int, default=d.arch.fpn_channels)
    p.add_argument("--min-size", type=int, default=None,
                   help=f"processing resolution: short side (default {d.min_size}; with --camvid {REAL_MIN_SIZE})")
    p.add_argument("--max-size", type=int, default=d.max_size, help="processing resolution: long side cap")
    p.add_argument("--frame-stride", type=int, default=d.frame_stride)
    p.add_argument("--init", default=None, help="start from this checkpoint (ours or torchvision's COCO file), "
                                                "or 'coco': torchvision's COCO weights from torch hub's cache")
    p.add_argument("--init-sha256", default=None)
    p.add_argument("--freeze-detector", action="store_true", help="train the point head only")
    p.add_argument("--real-share", type=float, default=d.real_share,
                   help="share of each batch drawn from real recordings when training on real and "
                        f"synthetic ones (default: uniform over frames; with --camvid {REAL_SHARE})")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=r.threads)
    p.add_argument("--eval-every", type=int, default=r.eval_every)
    p.add_argument("--eval-frames", type=int, default=None)
    p.add_argument("--checkpoint-every", type=int, default=r.checkpoint_every)
    p.add_argument("--cache-dir", default=r.cache_dir, help="where synthetic recordings are generated")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(list(argv) if argv is not None else None)
    arch = dataclasses.replace(d.arch, backbone=a.backbone, fpn_channels=a.fpn_channels)
    train, heldout, min_size, steps, real_share = (tuple(a.train) if a.train else d.train, d.heldout,
                                                   d.min_size, d.steps, a.real_share)
    if a.camvid is not None:
        if camvid_specs is None:
            raise ConfigError("camvid", "this entry point cannot list CamVid folders; run `d3nav train-segmenter`")
        root = str(Path(a.camvid).resolve())  # the same folder reads as the same config from anywhere
        real_train = camvid_specs(root, "train")
        val = () if a.heldout or a.no_heldout else camvid_specs(root, "val")
        real = real_recipe(real_train, val, synthetic=train)
        train, heldout, min_size, steps = real.train, real.heldout, real.min_size, real.steps
        real_share = real.real_share if a.real_share is None else a.real_share
    if a.heldout:
        heldout = tuple(a.heldout)
    cfg = TrainConfig(train=train, heldout=() if a.no_heldout else heldout,
                      arch=arch, min_size=min_size if a.min_size is None else a.min_size, max_size=a.max_size,
                      steps=steps if a.steps is None else a.steps,
                      batch_size=a.batch_size, lr=a.lr, frame_stride=a.frame_stride, init=a.init,
                      init_sha256=a.init_sha256, freeze_detector=a.freeze_detector, seed=a.seed,
                      real_share=real_share)
    out = a.out or (REAL_OUT if a.camvid is not None else r.out)
    run = RunConfig(out=out, cache_dir=a.cache_dir, threads=a.threads, eval_every=a.eval_every,
                    checkpoint_every=a.checkpoint_every, progress=not a.no_progress,
                    eval_frames=a.eval_frames)
    return cfg, run


def main(argv: Sequence[str] | None, open_recording: OpenRecording,
         camvid_specs: Callable[[str, str], list[str]] | None = None) -> int:
    """``d3nav train-segmenter``: returns the exit code (1 with a one-line message on bad input)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg, run = parse_args(argv, camvid_specs)
        rep = train_segmenter(open_recording, cfg, run)
    except D3navError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    fin = rep.get("final", {})
    iou = fin.get("pixel_iou", {})
    print(f"checkpoint {rep['checkpoint']} (sha256 {rep['sha256']})")
    print("held-out pixel IoU: " + ", ".join(f"{k} {v:.3f}" for k, v in iou.items()))
    print(f"{cfg.steps} steps in {rep['wall_s'] / 60:.1f} min wall, {rep['cpu_s'] / 60:.1f} min CPU "
          f"({run.threads} threads)")
    return 0

