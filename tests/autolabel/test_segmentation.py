"""Segmentation: class maps, metrics against exact answers, PointRend against bilinear
upsampling, the Mask R-CNN wrapper, checkpoints (sha256, keys, COCO layout), training
(resume == uninterrupted), ground-truth readers, and the ``segmentation`` stage."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from autolabel.segmentation.classmap import ClassMap, ClassMapError, coco_class_map, d3nav_class_map
from autolabel.segmentation.maskrcnn import (
    ArchConfig,
    CheckpointError,
    InferenceConfig,
    Segmenter,
    boxes_from_masks,
    load_coco_maskrcnn,
    load_segmenter,
    paste_logits,
    save_segmenter,
)
from autolabel.segmentation.metrics import (
    SegmentationMeter,
    boundary_f,
    match_instances,
    semantic_from_instances,
)
from autolabel.segmentation.pointrend import (
    PointHead,
    PointHeadConfig,
    point_labels,
    point_loss,
    steps_needed,
    subdivide,
    training_points,
)
from autolabel.segmentation.train import RunConfig, TrainConfig, train_segmenter
from autolabel.segmentation.truth import ground_truth_instances, read_truth
from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import (
    ConfigError,
    CorruptFileError,
    D3navError,
    MissingFileError,
    StageFailed,
)
from pipelines.sources.spec import open_recording

VEH, TWO, PED = CLASS_ID["vehicle"], CLASS_ID["two_wheeler"], CLASS_ID["pedestrian"]
TINY = "synthetic:seed=5,frames=6,width=256,height=128,fps=2"
TINY_HELDOUT = "synthetic:seed=6,frames=4,width=256,height=128,fps=2"  # another world
# tiny models: 256x128 processing, small heads
TINY_ARCH = ArchConfig(fpn_channels=32, mask_head_channels=32, mask_head_layers=2, box_head_dim=64,
                       rpn_post_nms_train=200, box_batch_per_image=64,
                       point_head=PointHeadConfig(hidden=32, layers=2, train_points=49))
TINY_INF = InferenceConfig(min_size=128, max_size=256)


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sources")


@pytest.fixture(scope="module")
def tiny_rec(cache):
    from pipelines.sources.spec import open_recording

    return open_recording(TINY, cache_dir=cache)


def tiny_train(out: Path, cache: Path, steps: int = 3, progress: bool = False) -> dict:
    cfg = TrainConfig(train=(TINY,), heldout=(), arch=TINY_ARCH, min_size=128, max_size=256, steps=steps,
                      warmup_steps=1)
    return train_segmenter(open_recording, cfg, RunConfig(out=str(out), cache_dir=str(cache), threads=1,
                                                          progress=progress))


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory, cache) -> Path:
    out = tmp_path_factory.mktemp("model") / "seg.pt"
    tiny_train(out, cache, steps=2)
    return out


# ----------------------------------------------------------------------------- class maps


def test_coco_class_map_and_bad_maps():
    cm = coco_class_map()
    names = cm.labels
    to = {n: int(cm.lut[names.index(n)]) for n in ("person", "bicycle", "motorcycle", "car", "bus", "truck",
                                                   "train", "dog")}
    assert to == {"person": PED, "bicycle": TWO, "motorcycle": TWO, "car": VEH, "bus": VEH, "truck": VEH,
                  "train": 0, "dog": 0}
    with pytest.raises(ClassMapError, match="'lorry' is not a d3nav class"):
        coco_class_map({"car": "lorry"})
    with pytest.raises(ClassMapError, match="no label 'autorickshaw'"):
        coco_class_map({"autorickshaw": "vehicle"})
    # an IDD-style label set extends the map
    idd = d3nav_class_map(("__background__", "vehicle", "pedestrian", "autorickshaw"), {"autorickshaw": "vehicle"})
    assert idd.to_d3nav(np.array([0, 1, 2, 3])).tolist() == [0, VEH, PED, VEH]
    with pytest.raises(ClassMapError, match="__background__"):
        ClassMap.build(("car",), {})


# ----------------------------------------------------------------------------- metrics


def test_pixel_iou_matching_and_semantic_painting():
    gt = np.zeros((10, 10), np.uint8)
    gt[0:4, 0:4] = VEH  # 16 px
    gt[6:10, 6:8] = PED  # 8 px
    pred = np.zeros_like(gt)
    pred[0:4, 0:2] = VEH  # 8 px inside the vehicle
    pred[6:10, 6:9] = PED  # 12 px covering the pedestrian
    m = SegmentationMeter()
    m.update_semantic(pred, gt)
    iou = m.pixel_iou()
    assert iou["vehicle"] == pytest.approx(8 / 16) and iou["pedestrian"] == pytest.approx(8 / 12)
    assert np.isnan(iou["two_wheeler"])
    # Hungarian: two vehicles given in swapped order, one pedestrian missed
    a = np.zeros((3, 10, 10), bool)
    a[0, 0:5, 0:5] = True
    a[1, 5:10, 5:10] = True
    a[2, 0:2, 8:10] = True
    p = np.stack([a[1], a[0] & (np.arange(10)[None, :] < 4)])  # second covers 20/25 of the first
    iou_i, match = match_instances(a, np.array([VEH, VEH, PED]), p, np.array([VEH, VEH]))
    assert iou_i.tolist() == pytest.approx([20 / 25, 1.0, 0.0]) and match.tolist() == [1, 0, -1]
    # a prediction of the wrong class never matches
    iou_w, _ = match_instances(a[:1], np.array([VEH]), a[:1], np.array([PED]))
    assert iou_w.tolist() == [0.0]
    # painting: the higher score wins where masks overlap
    sem = semantic_from_instances(np.array([VEH, PED]), np.array([0.9, 0.5]), np.stack([a[0], a[0]]), (10, 10))
    assert (sem[a[0]] == VEH).all() and (sem[~a[0]] == 0).all()
    assert semantic_from_instances(np.zeros(0), np.zeros(0), np.zeros((0, 10, 10), bool), (10, 10)).sum() == 0


def test_boundary_f_tolerance():
    g = np.zeros((40, 40), bool)
    g[10:30, 10:30] = True
    shifted = np.roll(g, 1, axis=1)
    assert boundary_f(g, g, 0.0)[2] == 1.0
    assert boundary_f(shifted, g, 1.0)[2] == 1.0
    p, r, f = boundary_f(shifted, g, 0.0)
    assert 0.3 < f < 0.7 and p == pytest.approx(r, abs=0.1)
    assert boundary_f(np.zeros_like(g), g)[2] == 0.0
    assert boundary_f(np.zeros_like(g), np.zeros_like(g))[2] == 1.0
    # the frame edge is not a boundary: a mask filling the frame has none
    assert boundary_f(np.ones_like(g), np.ones_like(g))[2] == 1.0


def test_rle_round_trip():
    from pipelines.stages.segmentation import rle_decode, rle_encode

    rng = np.random.default_rng(0)
    for m in (rng.uniform(size=(7, 9)) < 0.3, np.ones((4, 5), bool), np.zeros((4, 5), bool)):
        runs = rle_encode(m)
        assert runs.dtype == np.int32 and runs.sum() == m.size
        assert (rle_decode(runs, *m.shape) == m).all()
    with pytest.raises(ValueError, match="sum to"):
        rle_decode(np.array([3, 2]), 2, 2)


# ----------------------------------------------------------------------------- PointRend


def _ellipses(rng, n, size):
    """n random ellipses inside a size x size box: analytic inside() functions."""
    out = []
    for _ in range(n):
        cx, cy = rng.uniform(0.35, 0.65, 2) * size
        ax, ay = rng.uniform(0.15, 0.32, 2) * size
        th = rng.uniform(0, np.pi)
        c, s = np.cos(th), np.sin(th)

        def inside(x, y, cx=cx, cy=cy, ax=ax, ay=ay, c=c, s=s):
            u, v = (x - cx) * c + (y - cy) * s, -(x - cx) * s + (y - cy) * c
            return (u / ax) ** 2 + (v / ay) ** 2 <= 1.0

        out.append(inside)
    return out


def _toy_batch(rng, n, size=64, m=28):
    """GT masks (n, size, size), images (n, 3, size, size), blurry coarse logits (n, 2, m, m)."""
    import cv2

    shapes = _ellipses(rng, n, size - 1)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    gt = np.stack([f(xx, yy) for f in shapes])
    img = np.repeat(gt[:, None].astype(np.float32) * 2 - 1, 3, 1) + rng.normal(0, 0.1, (n, 3, size, size))
    sub = (np.arange(4) + 0.5) / 4
    coarse = np.zeros((n, 2, m, m), np.float32)
    for k, f in enumerate(shapes):  # fraction of each cell inside, then blurred: a soft coarse head
        cu = (np.arange(m)[:, None] + sub[None]).ravel() / m * (size - 1)
        frac = f(cu[None, :], cu[:, None]).reshape(m, 4, m, 4).mean((1, 3))
        logit = cv2.GaussianBlur(6 * (frac - 0.5), (0, 0), 1.2)
        coarse[k, 1], coarse[k, 0] = logit, -logit
    return torch.from_numpy(gt), torch.from_numpy(img.astype(np.float32)), torch.from_numpy(coarse)


def test_pointrend_refinement_beats_bilinear_on_a_toy():
    """Train the point head on ellipses whose coarse 28x28 logits are blurred; subdivision must
    give sharper boundaries than bilinear upsampling of the same logits (coordinates consistent)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    size = 64
    box = torch.tensor([[0.0, 0.0, size - 1.0, size - 1.0]])
    p2 = torch.zeros(1, 4, size // 4, size // 4)
    head = PointHead(4, 2, PointHeadConfig(hidden=32, layers=2, patch=3, patch_channels=16))
    opt = torch.optim.Adam(head.parameters(), 3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(120):
        gt, img, coarse = _toy_batch(rng, 4)
        preds, labels = [], []
        for k in range(4):
            uv = training_points(coarse[k:k + 1, 1:2], 128, 3, 0.75, gen)
            preds.append(head.predict(p2, img[k:k + 1], 0.25, box, uv, coarse[k:k + 1])[:, 1])
            labels.append(point_labels(gt[k:k + 1], box, uv))
        loss = point_loss(torch.cat(preds), torch.cat(labels))
        opt.zero_grad()
        loss.backward()
        opt.step()
    gt, img, coarse = _toy_batch(np.random.default_rng(1), 6)
    f_plain, f_ref = [], []
    with torch.no_grad():
        for k in range(6):
            grids = subdivide(head, p2, img[k:k + 1], 0.25, box, torch.tensor([1]), coarse[k:k + 1], 784, 112)
            assert grids[0].shape == (112, 112)
            ref = paste_logits(grids, box, (size, size))[0]
            plain = paste_logits([coarse[k, 1]], box, (size, size))[0]
            f_plain.append(boundary_f(plain, gt[k].numpy(), 0.0)[2])
            f_ref.append(boundary_f(ref, gt[k].numpy(), 0.0)[2])
    assert np.mean(f_ref) > 1.1 * np.mean(f_plain), (f_ref, f_plain)
    assert np.mean(f_ref) > 0.8


def test_subdivision_steps_follow_box_size():
    boxes = torch.tensor([[0, 0, 20, 10], [0, 0, 60, 30], [0, 0, 100, 200], [0, 0, 900, 10]], dtype=torch.float32)
    assert steps_needed(boxes, 28, 224).tolist() == [0, 2, 3, 3]


# ----------------------------------------------------------------------------- model and checkpoints


def test_predict_any_size_and_empty_frames():
    torch.manual_seed(0)
    model = Segmenter(TINY_ARCH)
    frames = [np.zeros((100, 300, 3), np.uint8), np.full((128, 256, 3), 90, np.uint8)]
    dets = model.predict(frames, InferenceConfig(min_size=128, max_size=256, score_threshold=0.0,
                                                 detections_per_img=5))
    assert [d.masks.shape[1:] for d in dets] == [(100, 300), (128, 256)]
    for d in dets:
        assert len(d) <= 5 and d.boxes.shape == (len(d), 4) and d.masks.dtype == bool
        assert (np.diff(d.scores) <= 0).all()
    none = model.predict(frames, InferenceConfig(min_size=128, max_size=256, score_threshold=1.01))
    assert [len(d) for d in none] == [0, 0] and none[0].masks.shape == (0, 100, 300)
    assert model.predict([], TINY_INF) == []
    # given boxes: bilinear and refined masks of the same coarse logits, in frame pixels
    res = model.masks_for_boxes([frames[1]], [np.array([[10, 20, 90, 100]], np.float32)], [np.array([1])], TINY_INF)
    assert res[0][False].shape == res[0][True].shape == (1, 128, 256)
    assert not res[0][True][0, :, 100:].any()  # nothing outside the box


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(1)
    model = Segmenter(TINY_ARCH)
    path = tmp_path / "m.pt"
    digest = save_segmenter(model, path, meta={"note": "test"})
    assert (tmp_path / "m.pt.sha256").read_text().split()[0] == digest == sha(path)
    loaded, info = load_segmenter(path)
    assert info["meta"]["note"] == "test" and info["sha256"] == digest
    frame = np.random.default_rng(0).integers(0, 255, (128, 256, 3), dtype=np.uint8)
    inf = InferenceConfig(min_size=128, max_size=256, score_threshold=0.0)
    a, b = model.predict([frame], inf)[0], loaded.predict([frame], inf)[0]
    assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.masks, b.masks)
    with pytest.raises(CheckpointError, match="sha256 is .* expected 0{64}"):
        load_segmenter(path, "0" * 64)
    # incompatible keys and shapes
    blob = torch.load(path, weights_only=True)
    blob["state_dict"].pop("point_head.out.bias")
    blob["state_dict"]["point_head.out.weight"] = torch.zeros(3, 3)
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"1 missing \(e.g. point_head.out.bias\).*other shapes"):
        load_segmenter(tmp_path / "bad.pt", sha(tmp_path / "bad.pt"))
    # truncated file (sha256 given for the truncated bytes so the reader is reached)
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CorruptFileError, match="cut.pt"):
        load_segmenter(tmp_path / "cut.pt", sha(tmp_path / "cut.pt"))
    (tmp_path / "nosha.pt").write_bytes(path.read_bytes())
    with pytest.raises(CheckpointError, match="no sha256 given"):
        load_segmenter(tmp_path / "nosha.pt")
    with pytest.raises(MissingFileError):
        load_segmenter(tmp_path / "absent.pt", "0" * 64)
    # a plain state dict is not our format
    torch.save(model.state_dict(), tmp_path / "sd.pt")
    with pytest.raises(CheckpointError, match="not a d3nav segmenter checkpoint"):
        load_segmenter(tmp_path / "sd.pt", sha(tmp_path / "sd.pt"))


def test_coco_checkpoint_loader_with_same_keys_and_shapes(tmp_path):
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    ref = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None)
    path = tmp_path / "coco.pth"
    torch.save(ref.state_dict(), path)
    model, info = load_coco_maskrcnn(path, sha(path), class_map={"train": "vehicle"})
    assert info["sha256"] == sha(path) and not model.refinable
    k = "backbone.body.layer1.0.conv1.weight"
    assert torch.equal(model.detector.state_dict()[k], ref.state_dict()[k])
    cm = model.class_map
    assert int(cm.lut[cm.labels.index("person")]) == PED and int(cm.lut[cm.labels.index("train")]) == VEH
    frame = np.zeros((128, 256, 3), np.uint8)
    out = model.predict([frame], InferenceConfig(min_size=128, max_size=256, refine=True))  # falls back
    assert out[0].masks.shape[1:] == (128, 256)
    with pytest.raises(CheckpointError, match="sha256"):
        load_coco_maskrcnn(path, "f" * 64)
    with pytest.raises(CheckpointError, match="does not start with bf2d0c1e"):
        load_coco_maskrcnn(path)
    with pytest.raises(ClassMapError):
        load_coco_maskrcnn(path, sha(path), class_map={"car": "lorry"})
    # our small model's weights are not the COCO layout
    torch.save(Segmenter(TINY_ARCH).detector.state_dict(), tmp_path / "r18.pth")
    with pytest.raises(CheckpointError, match="does not fit torchvision maskrcnn_resnet50_fpn"):
        load_coco_maskrcnn(tmp_path / "r18.pth", sha(tmp_path / "r18.pth"))


# ----------------------------------------------------------------------------- training


def train_interrupted(monkeypatch, cfg: TrainConfig, run: RunConfig, at_step: int = 3) -> None:
    """Train ``cfg`` and stop it with a KeyboardInterrupt at step ``at_step`` (1-based), as a
    killed run would stop; the partial checkpoint of the steps before stays behind."""
    from autolabel.segmentation import train as T

    real = T.Segmenter.forward_train
    calls = {"n": 0}

    def boom(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == at_step:
            raise KeyboardInterrupt("simulated interruption")
        return real(self, *a, **k)

    with monkeypatch.context() as m:
        m.setattr(T.Segmenter, "forward_train", boom)
        with pytest.raises(KeyboardInterrupt):
            train_segmenter(open_recording, cfg, run)


def assert_same_weights(a: Path, b: Path) -> None:
    """The two checkpoints hold bit-identical weights."""
    ma, _ = load_segmenter(a)
    mb, _ = load_segmenter(b)
    for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k


def test_training_resume_equals_uninterrupted(tmp_path, cache, monkeypatch):

    run = dict(cache_dir=str(cache), threads=1, progress=False, eval_every=2, checkpoint_every=2)
    # a held-out recording that is also trained on would report training-data metrics
    same = TrainConfig(train=(TINY,), heldout=(TINY.replace("frames=6", "frames=3"),), arch=TINY_ARCH, steps=1)
    with pytest.raises(ConfigError, match="heldout.*'synth-s0005'.*is also a training recording"):
        train_segmenter(open_recording, same, RunConfig(out=str(tmp_path / "same.pt"), **run))
    assert not (tmp_path / "same.pt").exists()
    cfg = TrainConfig(train=(TINY,), heldout=(TINY_HELDOUT,), arch=TINY_ARCH, min_size=128, max_size=256, steps=4,
                      warmup_steps=1)
    full = train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "a.pt"), **run))
    assert [h["step"] for h in full["history"]] == [2, 4]
    assert set(full["final"]["pixel_iou"]) == {"vehicle", "two_wheeler", "pedestrian"}
    assert full["train_frames"] == 6 and full["train_instances"] > 0

    # interrupted after step 2 (its partial checkpoint written), then resumed
    train_interrupted(monkeypatch, cfg, RunConfig(out=str(tmp_path / "b.pt"), **run))
    assert (tmp_path / "b.pt.partial").is_file() and not (tmp_path / "b.pt").exists()
    resumed = train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "b.pt"), **run))
    assert not (tmp_path / "b.pt.partial").exists()
    assert_same_weights(tmp_path / "a.pt", tmp_path / "b.pt")
    assert resumed["history"] == full["history"]
    # a finished run is not trained again; a different config refuses the partial of another
    again = train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "b.pt"), **run))
    assert again["sha256"] == resumed["sha256"]
    (tmp_path / "c.pt.partial").write_bytes((tmp_path / "a.pt").read_bytes())
    (tmp_path / "c.pt.partial.sha256").write_text(sha(tmp_path / "a.pt") + "\n")
    with pytest.raises(CheckpointError, match="different training config"):
        train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "c.pt"), **run))


def test_train_cli_main(tmp_path, cache, capsys):
    from autolabel.segmentation.train import main

    rc = main(open_recording=open_recording, argv=["--out", str(tmp_path / "cli.pt"), "--train", TINY, "--no-heldout", "--steps", "1",
               "--min-size", "128", "--max-size", "256", "--cache-dir", str(cache), "--threads", "1",
               "--no-progress", "--fpn-channels", "32"])
    assert rc == 0 and (tmp_path / "cli.pt.sha256").is_file()
    capsys.readouterr()
    assert main(["--out", str(tmp_path / "x.pt"), "--train", "kitti:/nonexistent", "--no-heldout",
                 "--steps", "1", "--no-progress"], open_recording) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "/nonexistent" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- ground truth


def test_synthetic_ground_truth_and_corrupt_label_png(tiny_rec, tmp_path):
    ids, classes = ground_truth_instances(tiny_rec, 0)
    sem = tiny_rec.ground_truth.semantic(0)
    assert ids.shape == sem.shape == (128, 256)
    for k, c in classes.items():  # each instance's class is its pixels' class
        assert np.bincount(sem[ids == k]).argmax() == c
    assert set(classes.values()) <= {VEH, TWO, PED}
    # a corrupt instance PNG is a clear error naming the file
    from pipelines.sources.synthetic import SyntheticRecording

    root = tmp_path / "copy"
    shutil.copytree(tiny_rec.root, root)
    name = sorted((root / "gt" / "instance").iterdir())[1]
    name.write_bytes(name.read_bytes()[:60])
    rec = SyntheticRecording(root)
    with pytest.raises(CorruptFileError, match=name.name):
        read_truth(rec, [1])


def test_cityscapes_sample_reader_and_metrics(cityscapes_sample, tmp_path, tiny_ckpt, cache):
    from autolabel.segmentation.evaluate import eval_segmentation
    from autolabel.segmentation.metrics import instances_from_ids
    from pipelines.sources.cityscapes import CityscapesRecording

    rec = CityscapesRecording(cityscapes_sample, split="val")
    t = read_truth(rec, [0])[0]
    gm, gc = instances_from_ids(t.ids, t.classes)
    # the sample's instanceIds hold 4 persons (24000-24003) and 3 cars (26000-26002)
    assert sorted(gc.tolist()) == [VEH] * 3 + [PED] * 4
    sem_gt = t.semantic
    # perfect predictions score 1 everywhere; an empty prediction 0
    m = SegmentationMeter()
    m.update_semantic(np.where(np.isin(sem_gt, [VEH, TWO, PED]), sem_gt, 0), sem_gt)
    m.update_instances(gm, gc, gm, gc)
    s = m.summary()
    assert s["pixel_iou"]["vehicle"] == 1.0 and s["pixel_iou"]["pedestrian"] == 1.0
    assert s["instance_mask_iou_mean"] == 1.0 and s["boundary_f_mean"] == 1.0
    e = SegmentationMeter()
    e.update_instances(gm, gc, np.zeros((0, *t.ids.shape), bool), np.zeros(0))
    assert e.summary()["instance_mask_iou_mean"] == 0.0
    # the evaluation entry point runs end to end on the Cityscapes layout
    res = eval_segmentation([open_recording(f"cityscapes:{cityscapes_sample}?split=val", cache_dir=cache)],
                            str(tiny_ckpt), out=str(tmp_path / "ev"), min_size=128, max_size=256)
    assert res["all"]["frames"] == 1 and (tmp_path / "ev" / "metrics.json").is_file()
    assert (tmp_path / "ev" / "overlay.png").stat().st_size > 1000
    # ... and so does training on it (instances + instance_classes of the reader)
    cs_cfg = TrainConfig(train=(f"cityscapes:{cityscapes_sample}?split=val",), heldout=(), arch=TINY_ARCH,
                         min_size=128, max_size=256, steps=1, warmup_steps=1)
    rep = train_segmenter(open_recording, cs_cfg, RunConfig(out=str(tmp_path / "cs.pt"), cache_dir=str(cache), threads=1,
                                            progress=False))
    assert rep["train_frames"] == 1 and rep["train_instances"] == 7
    # a corrupt label PNG in that layout is a clear error
    bad = tmp_path / "cs"
    shutil.copytree(cityscapes_sample, bad)
    p = next((bad / "gtFine").rglob("*_instanceIds.png"))
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(D3navError, match="instanceIds"):
        read_truth(CityscapesRecording(bad, split="val"), [0])


def test_camvid_frames_evaluate_and_train_like_any_source(tmp_path, tiny_ckpt, cache):
    from autolabel.segmentation.evaluate import eval_segmentation
    from tests.conftest import SHARED_DATA

    root = SHARED_DATA / "camvid"
    if not root.exists():
        pytest.skip(f"{root} absent")
    spec = f"camvid:{root}?split=val"
    res = eval_segmentation([open_recording(spec, cache_dir=cache)], str(tiny_ckpt), out=str(tmp_path / "ev"),
                            min_size=128, max_size=256, max_frames=2)
    assert res["all"]["frames"] == 2 and set(res["all"]["pixel_iou"]) >= {"vehicle", "pedestrian", "two_wheeler"}
    assert (tmp_path / "ev" / "overlay.png").is_file()
    cfg = TrainConfig(train=(f"camvid:{root}?split=train&seq=0001TP",), heldout=(), arch=TINY_ARCH,
                      min_size=128, max_size=256, steps=1, warmup_steps=1, frame_stride=30)
    rep = train_segmenter(open_recording, cfg, RunConfig(out=str(tmp_path / "cv.pt"), cache_dir=str(cache), threads=1,
                                                         progress=False))
    assert rep["train_frames"] == 3 and rep["train_instances"] > 0


# ----------------------------------------------------------------------------- the stage


def _build(workdir: Path, spec: str, overrides=(), **kw):
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages.ingest import Ingest
    from pipelines.stages.segmentation import Segmentation

    pipe = Pipeline([Ingest(), Segmentation()])
    cfg = load_config(None, [f"build.workdir={workdir}", "build.workers=1", f"recordings={json.dumps([spec])}",
                             "splits.required=[]", "ingest.fps=2",
                             "segmentation.default_checkpoint=" + str(workdir / "none.pt"), *overrides],
                      pipe.config_classes())
    return build(pipe, cfg, base_dir=workdir, **kw)


def test_stage_source_labels_then_model(tmp_path, tiny_rec, tiny_ckpt):
    import pyarrow.parquet as pq

    from autolabel.frames import CropPlan, apply_crop_nearest
    from pipelines.stages.segmentation import rle_decode

    r = _build(tmp_path / "w", TINY)
    res = r.by_status("ran")[-1].result
    assert res.provenance["semantic"] == "source-provided"
    assert "connected components" in res.provenance["instances"] and not res.models
    out = r.output_dir("segmentation", "synth-s0005") / "segmentation"
    small = np.load(out / "semantic_128x256.npy")
    assert small.shape == (6, 128, 256) and small.dtype == np.uint8
    plan = CropPlan(**json.loads((r.output_dir("ingest", "synth-s0005") / "frames" / "camera.json")
                                 .read_text())["crop_plan"])
    for k in range(6):  # the source's 3-class palette through the crop plan
        assert np.array_equal(small[k], apply_crop_nearest(tiny_rec.semantic(k), plan))
    t = pq.read_table(out / "instances.parquet").to_pydict()
    assert len(t["frame_index"]) == res.counts["instances"] > 0
    full = [np.zeros((128, 256), np.uint8) for _ in range(6)]
    for f, c, rle in zip(t["frame_index"], t["class_id"], t["mask_rle"], strict=True):
        full[f][rle_decode(rle, 128, 256)] = c
    for k in range(6):  # instances repaint the semantic map exactly
        import cv2

        assert np.array_equal(full[k], cv2.imread(str(out / "semantic" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED))
    assert (out / "overlay.png").is_file()

    # with a checkpoint: provenance names its sha256; a second build is byte-identical
    ov = [f"segmentation.checkpoint={tiny_ckpt}", "segmentation.min_size=128", "segmentation.max_size=256",
          "segmentation.score_threshold=0.0"]
    r1 = _build(tmp_path / "m1", TINY, ov)
    r2 = _build(tmp_path / "m2", TINY, ov)
    res = r1.by_status("ran")[-1].result
    assert res.models == {"segmenter": sha(tiny_ckpt)} and sha(tiny_ckpt) in res.provenance["semantic"]
    o1 = r1.output_dir("segmentation", "synth-s0005") / "segmentation"
    o2 = r2.output_dir("segmentation", "synth-s0005") / "segmentation"
    files = sorted(p.relative_to(o1) for p in o1.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(o2) for p in o2.rglob("*") if p.is_file())
    assert all(sha(o1 / f) == sha(o2 / f) for f in files)
    # the default checkpoint is used when present; a wrong sha256 fails the stage with the reason
    shutil.copy(tiny_ckpt, tmp_path / "d.pt")
    shutil.copy(str(tiny_ckpt) + ".sha256", tmp_path / "d.pt.sha256")
    rd = _build(tmp_path / "d", TINY, [f"segmentation.default_checkpoint={tmp_path / 'd.pt'}",
                                       "segmentation.min_size=128", "segmentation.max_size=256"])
    assert rd.by_status("ran")[-1].result.models == {"segmenter": sha(tiny_ckpt)}
    with pytest.raises(StageFailed, match="sha256 is"):
        _build(tmp_path / "bad", TINY, ov + ["segmentation.checkpoint_sha256=" + "ab" * 32])


def test_stage_without_labels_or_weights_and_frames_without_objects(tmp_path, tiny_rec, tiny_ckpt, caplog):
    import logging

    import pyarrow.parquet as pq

    import pipelines.stages.segmentation as seg_stage

    # a bdd-layout recording without seg_img/ and no checkpoint: no dead end. The build goes on
    # with mode=none, says once (loudly) how to get weights, and the provenance says so
    root = tmp_path / "nolabels"
    shutil.copytree(tiny_rec.root, root, ignore=shutil.ignore_patterns("seg_img", "gt"))
    seg_stage._told_no_labeller = False
    with caplog.at_level(logging.WARNING, logger="pipelines.stages.segmentation"):
        r = _build(tmp_path / "w", f"bdd:{root}")
    assert sum("NO SEGMENTER" in m.getMessage() and "make segmenter" in m.getMessage() for m in caplog.records) == 1
    res = r.by_status("ran")[-1].result
    assert res.provenance["semantic"].startswith("none: no segmenter checkpoint and no source labels")
    assert any("no labeller" in w and "make segmenter" in w for w in res.warnings) and not res.models
    out = r.output_dir("segmentation", r.by_status("ran")[-1].task.recording) / "segmentation"
    assert not np.load(out / "semantic_128x256.npy").any() and pq.read_table(out / "instances.parquet").num_rows == 0
    assert json.loads((out / "info.json").read_text())["labeller"] == "none"
    # chosen explicitly: the same labels, no warning; an explicit mode=model without weights still fails
    r = _build(tmp_path / "wn", TINY, ["segmentation.mode=none"])
    res = r.by_status("ran")[-1].result
    assert res.provenance["semantic"] == "none: segmentation.mode=none" and not res.warnings
    with pytest.raises(StageFailed, match="mode=model"):
        _build(tmp_path / "w2", TINY, ["segmentation.mode=model"])
    # no objects at all: empty outputs, not an error
    empty = "synthetic:seed=6,frames=3,width=256,height=128,fps=2,n_vehicles=0,n_two_wheelers=0," \
            "n_pedestrians=0,n_parked=0,n_cut_ins=0"
    r = _build(tmp_path / "e", empty)
    res = r.by_status("ran")[-1].result
    out = r.output_dir("segmentation", "synth-s0006") / "segmentation"
    assert res.counts["instances"] == 0 and res.counts["frames_without_objects"] == 3
    assert pq.read_table(out / "instances.parquet").num_rows == 0
    assert not np.load(out / "semantic_128x256.npy").any()
    r = _build(tmp_path / "e2", empty, [f"segmentation.checkpoint={tiny_ckpt}", "segmentation.min_size=128",
                                        "segmentation.max_size=256", "segmentation.score_threshold=1.0"])
    assert r.by_status("ran")[-1].result.counts["instances"] == 0


def test_boxes_from_masks_convention():
    m = np.zeros((1, 5, 6), bool)
    m[0, 1:3, 2:5] = True
    assert boxes_from_masks(m).tolist() == [[2, 1, 5, 3]]


def test_stage_cityscapes_layout_uses_source_instances(tmp_path, cityscapes_sample):
    import pyarrow.parquet as pq

    r = _build(tmp_path / "cs", f"cityscapes:{cityscapes_sample}?split=val", ["ingest.fps=1"])
    res = r.by_status("ran")[-1].result
    assert res.provenance["instances"] == "source-provided (source-provided instance ids)"
    t = pq.read_table(r.output_dir("segmentation", r.registry.ids[0]) / "segmentation" / "instances.parquet")
    assert sorted(t.column("class_name").to_pylist()) == ["pedestrian"] * 4 + ["vehicle"] * 3


def test_mobilenet_backbone_trains_and_predicts(tiny_rec):
    import dataclasses

    from autolabel.segmentation.train import label_lookup, to_sample, to_target

    arch = dataclasses.replace(TINY_ARCH, backbone="mobilenet_v3_fpn")
    model = Segmenter(arch)
    s = to_sample(read_truth(tiny_rec, [0])[0], label_lookup(arch), 128, 256, 6)
    x, t = to_target(s.image, s.ids, s.labels)
    losses = model.forward_train([x], [t])
    assert set(losses) >= {"loss_mask", "loss_point", "loss_classifier"}
    sum(losses.values()).backward()
    assert model.predict([tiny_rec.frame(0)], TINY_INF)[0].masks.shape[1:] == (128, 256)


def test_segmentation_stage_key_covers_the_checkpoint(tmp_path):
    """Replacing the segmenter file (its sha256 sidecar) changes the stage's cache key."""
    from pipelines.stages.segmentation import Segmentation, SegmentationConfig

    st = Segmentation()
    cfg = SegmentationConfig(default_checkpoint="seg.pt")
    assert st.key_material(cfg, tmp_path) is None  # no checkpoint: source labels, key unchanged
    (tmp_path / "seg.pt").write_bytes(b"weights")
    (tmp_path / "seg.pt.sha256").write_text("ab" * 32 + "  seg.pt\n")
    a = st.key_material(cfg, tmp_path)
    (tmp_path / "seg.pt.sha256").write_text("cd" * 32 + "  seg.pt\n")
    assert a == {"checkpoint_sha256": "ab" * 32} != st.key_material(cfg, tmp_path)
    assert st.key_material(SegmentationConfig(mode="source", default_checkpoint="seg.pt"), tmp_path) is None
    pinned = SegmentationConfig(checkpoint="other.pt", checkpoint_sha256="EF" * 32)
    assert st.key_material(pinned, tmp_path) == {"checkpoint_sha256": "ef" * 32}


def test_training_progress_in_a_log_is_lines_not_redraws(tmp_path, cache, caplog, capsys):
    # stderr is not a terminal under pytest, as under nohup or `make segmenter 2> log`
    with caplog.at_level(logging.INFO, logger="d3nav.progress"):
        tiny_train(tmp_path / "seg.pt", cache, steps=2, progress=True)
    assert "\r" not in capsys.readouterr().err
    lines = [r.getMessage() for r in caplog.records]
    assert "train-segmenter: 2 step in" in " ".join(lines)
