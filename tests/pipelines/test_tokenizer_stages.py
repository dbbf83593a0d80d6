"""Stages importance -> tokenizer -> image_tokens in a small pipeline on short synthetic recordings."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from pipelines.config import load_config
from pipelines.contracts.errors import StageFailed
from pipelines.engine import Pipeline
from pipelines.runner import build
from pipelines.stages.image_tokens import ImageTokens
from pipelines.stages.importance import Importance
from pipelines.stages.ingest import Ingest
from pipelines.stages.tokenizer import Tokenizer

IDS = ["synth-s0001", "synth-s0002", "synth-s0003"]
TINY = ["tokenizer.model.stem_stride=8", "tokenizer.model.widths=[16, 16]", "tokenizer.model.code_dim=8"]
FAST = ["tokenizer.train.steps=4", "tokenizer.train.batch_size=2", "tokenizer.train.ckpt_every=2",
        "tokenizer.train.log_every=2", "tokenizer.train.warmup_steps=1", "tokenizer.train.eval_frames=4",
        "tokenizer.train.grid_frames=2", "tokenizer.holdout_frac=0.25", "image_tokens.eval_stride=3"]


def pipeline() -> Pipeline:
    return Pipeline([Ingest(), Importance(), Tokenizer(), ImageTokens()])


def config(workdir: Path, extra: list[str] = ()):
    recs = [f"synthetic:seed={i},frames=12,width=256,height=128" for i in (1, 2, 3)]
    base = [f"build.workdir={workdir}", "build.workers=1", f"recordings={json.dumps(recs)}",
            f"splits.train={json.dumps(IDS[:2])}", f"splits.validation={json.dumps(IDS[2:])}",
            "splits.required=[train, validation]"]
    return load_config(None, base + TINY + FAST + list(extra), pipeline().config_classes())


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


# ---------------------------------------------------------------- the importance map itself


def test_importance_map_formula_on_hand_made_labels():
    from autolabel.importance import ImportanceParams, formula, importance_map
    from pipelines.contracts.classes import CLASS_ID

    sem = np.full((9, 9), CLASS_ID["road"], np.uint8)
    sem[0, :] = CLASS_ID["sky"]
    sem[4, 4] = CLASS_ID["pedestrian"]
    depth = np.full((9, 9), 10.0, np.float32)
    depth[0, :] = 0.0  # sky: invalid depth
    p = ImportanceParams(dilate_px=0)
    w = importance_map(sem, depth, p)
    assert w.dtype == np.float32 and w.shape == (9, 9)
    f10 = np.exp(-10 / 20)
    assert w[8, 8] == pytest.approx(0.05 + 0.95 * 0.5 * f10)  # road at 10 m
    assert w[4, 4] == pytest.approx(0.05 + 0.95 * 1.0 * f10)  # pedestrian at 10 m
    assert np.allclose(w[0], 0.05)  # sky / invalid depth: the floor, never zero
    inv = importance_map(sem, depth, ImportanceParams(dilate_px=0, falloff="inverse"))
    assert inv[4, 4] == pytest.approx(0.05 + 0.95 / (1 + 10 / 20))
    # dilation gives the pedestrian's weight to a margin around it, not further
    wd = importance_map(sem, depth, ImportanceParams(dilate_px=2))
    assert wd[4, 6] == pytest.approx(w[4, 4]) and wd[4, 7] == pytest.approx(w[4, 7])
    # no depth at all: the class weights alone; overrides change one class only
    nd = importance_map(sem, None, ImportanceParams(dilate_px=0, class_weights={"road": 0.2}))
    assert nd[8, 8] == pytest.approx(0.05 + 0.95 * 0.2) and nd[4, 4] == pytest.approx(1.0)
    far = importance_map(sem, np.full((9, 9), 200.0), p)
    assert float(far.max()) < 0.06  # everything 200 m away is background
    text = formula(p)
    assert "exp(-d/d0)" in text["formula"] and text["parameters"]["class_weights"]["vehicle"] == 1.0
    with pytest.raises(ValueError, match="unknown class"):
        ImportanceParams(class_weights={"lorry": 1.0})
    with pytest.raises(ValueError, match="floor"):
        ImportanceParams(floor=0.0)
    with pytest.raises(ValueError, match="differ in shape"):
        importance_map(sem, depth[:4], p)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    work = tmp_path_factory.mktemp("tok") / "w"
    report = build(pipeline(), config(work), base_dir=work.parent)
    assert report.ok, report.failed_recordings
    return work, report


def test_importance_outputs_follow_the_ground_truth(built):
    work, report = built
    from autolabel.frames import CropPlan, apply_crop_nearest
    from autolabel.importance import ground_mask
    from pipelines.contracts.classes import CLASS_ID
    from pipelines.sources.spec import open_recording, parse_spec

    obj_w, sky_w, road_w = [], [], []
    tp = fp = fn = 0
    for rid in IDS:
        out = report.output_dir("importance", rid) / "importance"
        imp = np.load(out / "importance.npy")
        assert imp.dtype == np.float16 and imp.shape == (12, 128, 256)
        assert float(imp.min()) >= 0.05 - 1e-3 and float(imp.max()) <= 1.0
        assert (out / "figure.png").stat().st_size > 0
        assert json.loads((out / "formula.json").read_text())["parameters"]["floor"] == 0.05
        fdir = report.output_dir("ingest", rid) / "frames"
        plan = CropPlan(**json.loads((fdir / "camera.json").read_text())["crop_plan"])
        rec = open_recording(parse_spec(f"synthetic:seed={int(rid[-4:])},frames=12,width=256,height=128"),
                             base_dir=work.parent, cache_dir=work / "sources")
        for k in range(0, 12, 4):
            gt = apply_crop_nearest(rec.ground_truth.semantic(k), plan)
            depth = apply_crop_nearest(rec.ground_truth.depth(k), plan)
            near_obj = np.isin(gt, [CLASS_ID["vehicle"], CLASS_ID["pedestrian"], CLASS_ID["two_wheeler"]]) & \
                (depth > 0) & (depth < 15)
            obj_w += list(imp[k][near_obj].astype(float))
            sky_w += list(imp[k][gt == CLASS_ID["sky"]].astype(float))
            road_w += list(imp[k][(gt == CLASS_ID["road"]) & (depth > 0) & (depth < 15)].astype(float))
            cam = json.loads((fdir / "camera.json").read_text())
            c = cam["camera_128x256"]
            g = ground_mask(apply_crop_nearest(rec.depth(k), plan), c["fx"], c["fy"], c["cx"], c["cy"],
                            cam["camera_height_m"], cam["camera_pitch_rad"])
            flat = np.isin(gt, [CLASS_ID["road"], CLASS_ID["footpath"]])
            tp, fp, fn = tp + (g & flat).sum(), fp + (g & ~flat).sum(), fn + (~g & flat).sum()
    # the ground plane from source depth finds the true road and footpath; its false
    # positives are mostly the flat ground beside the road (ground-truth 'background')
    assert tp / (tp + fn) > 0.95 and tp / (tp + fp) > 0.6
    res = report.outcomes
    prov = [o.result.provenance for o in res if o.task.stage == "importance"]
    assert all(p["importance"] == "source-provided" for p in prov)
    assert all(p["importance.depth"] in ("source-provided (depth)", "source-provided (disparity and Camera.bf)")
               for p in prov), prov
    # the bdd palette has no road class: road comes from the ground plane (depth + camera height)
    assert all("ground plane" in p["importance.road"] for p in prov)
    assert all(o.result.counts["road_from_depth"] == 12 for o in res if o.task.stage == "importance")
    # near agents matter most, the sky least (ground-truth classes, not the labels used)
    assert len(obj_w) > 50 and np.mean(obj_w) > 0.5
    assert np.mean(sky_w) < 0.1 and np.mean(obj_w) > np.mean(road_w) > np.mean(sky_w)


def test_tokenizer_and_tokens(built):
    work, report = built
    tdir = report.output_dir("tokenizer") / "tokenizer"
    info = json.loads((tdir / "info.json").read_text())
    assert info["sha256"] == sha(tdir / "checkpoint.pt")
    assert (info["variant"], info["T"], info["V_img"], info["grid"]) == ("8x16", 128, 1024, [8, 16])
    assert info["training_steps"] == 4 and info["recordings"] == IDS[:2]  # train split only
    assert {"psnr", "rmse", "masked_rmse", "codebook_usage", "perplexity"} <= set(info["validation_metrics"])
    assert (tdir / "recon.png").is_file()
    tok_out = next(o for o in report.outcomes if o.task.stage == "tokenizer")
    assert tok_out.result.models == {"tokenizer": info["sha256"]}
    from models.vqvae import load_checkpoint, to_model

    model, _ = load_checkpoint(tdir / "checkpoint.pt", info["sha256"])
    for rid in IDS:  # every split gets tokens
        out = report.output_dir("image_tokens", rid) / "image_tokens"
        tokens = np.load(out / "tokens.npy")
        assert tokens.dtype == np.uint16 and tokens.shape == (12, 128) and int(tokens.max()) < 1024
        meta = json.loads((out / "info.json").read_text())
        assert meta["T"] == 128 and meta["V_img"] == 1024 and meta["tokenizer_sha256"] == info["sha256"]
        frames = np.load(report.output_dir("ingest", rid) / "frames" / "frames.npy")
        direct = model.encode_indices(to_model(frames[:5])).numpy()
        assert np.array_equal(direct, tokens[:5])  # batching does not change tokens


def test_rebuild_elsewhere_is_byte_identical(built, tmp_path):
    work, report = built
    other = build(pipeline(), config(tmp_path / "w2"), base_dir=tmp_path)
    assert other.ok
    for stage, name, rid in (("importance", "importance/importance.npy", IDS[0]),
                             ("tokenizer", "tokenizer/checkpoint.pt", None),
                             ("image_tokens", "image_tokens/tokens.npy", IDS[2])):
        assert sha(report.output_dir(stage, rid) / name) == sha(other.output_dir(stage, rid) / name), stage


def test_pinned_checkpoint_wrong_hash_and_wrong_variant(built, tmp_path):
    work, report = built
    ck = report.output_dir("tokenizer") / "tokenizer" / "checkpoint.pt"
    pinned = tmp_path / "pinned.pt"
    pinned.write_bytes(ck.read_bytes())
    good = build(pipeline(), config(work, [f"tokenizer.checkpoint={pinned}", f"tokenizer.sha256={sha(ck)}"]),
                 base_dir=work.parent)
    st = {o.task.label: o.status for o in good.outcomes}
    assert st["tokenizer"] == "ran" and st[f"ingest[{IDS[0]}]"] == "cached"
    info = json.loads((good.output_dir("tokenizer") / "tokenizer" / "info.json").read_text())
    assert info["sha256"] == sha(ck) and info["pinned"] == str(pinned) and info["training_steps"] == 4
    for rid in IDS:
        a = report.output_dir("image_tokens", rid) / "image_tokens" / "tokens.npy"
        b = good.output_dir("image_tokens", rid) / "image_tokens" / "tokens.npy"
        assert sha(a) == sha(b)
    with pytest.raises(StageFailed, match="sha256"):
        build(pipeline(), config(work, [f"tokenizer.checkpoint={pinned}", "tokenizer.sha256=" + "f" * 64]),
              base_dir=work.parent)
    with pytest.raises(StageFailed) as e:
        build(pipeline(), config(work, [f"tokenizer.checkpoint={pinned}", f"tokenizer.sha256={sha(ck)}",
                                        "tokenizer.model.variant=16x32"]), base_dir=work.parent)
    assert "variant 8x16" in str(e.value) and "variant 16x32" in str(e.value)


def test_interrupted_training_restarts_from_its_checkpoint(built, tmp_path, monkeypatch, caplog):
    import logging

    import models.vqvae as vq

    work, _ = built
    six = ["tokenizer.train.steps=6"]
    real = vq.reconstruction_loss
    calls = {"n": 0}

    def dies_at_step_5(*a, **k):
        calls["n"] += 1
        if calls["n"] == 6:
            raise RuntimeError("simulated crash during step 5")
        return real(*a, **k)

    monkeypatch.setattr(vq, "reconstruction_loss", dies_at_step_5)
    with pytest.raises(StageFailed, match="simulated crash"):
        build(pipeline(), config(work, six), base_dir=work.parent)
    states = list((work / "cache" / "tokenizer").glob(".work-*/train_state.pt"))
    assert len(states) == 1
    monkeypatch.setattr(vq, "reconstruction_loss", real)
    with caplog.at_level(logging.INFO, logger="models.tokenizer_train"):
        resumed = build(pipeline(), config(work, six), base_dir=work.parent)
    assert any("resuming tokenizer training" in r.message and "step 4" in r.message for r in caplog.records)
    clean = build(pipeline(), config(tmp_path / "clean", six), base_dir=tmp_path)
    a = resumed.output_dir("tokenizer") / "tokenizer" / "checkpoint.pt"
    b = clean.output_dir("tokenizer") / "tokenizer" / "checkpoint.pt"
    assert sha(a) == sha(b)
    assert not states[0].parent.exists()  # the run's scratch is removed once its output is committed


def test_importance_from_the_depth_and_segmentation_stages(built):
    """The variant the lead switches to once the depth and segmentation stages land."""
    from autolabel.frames import CropPlan, apply_crop_nearest
    from autolabel.importance import ImportanceParams, importance_map
    from pipelines.engine import RAW, Stage
    from pipelines.stages.importance import ImportanceFromLabels

    class GtLabels(Stage):  # stands in for the depth + segmentation stages: ground truth at 128x256
        name = "gt_labels"
        inputs = (RAW, "frames")
        outputs = ("depth", "segmentation")

        def run(self, ctx):
            plan = CropPlan(**json.loads((ctx.input("frames") / "camera.json").read_text())["crop_plan"])
            gt = ctx.open_recording().ground_truth
            d = np.stack([apply_crop_nearest(gt.depth(i), plan) for i in range(12)]).astype(np.float16)
            s = np.stack([apply_crop_nearest(gt.semantic(i), plan) for i in range(12)])
            np.save(ctx.output("depth") / "depth_128x256.npy", d)
            np.save(ctx.output("segmentation") / "semantic_128x256.npy", s)

    work, _ = built
    pipe = Pipeline([Ingest(), GtLabels(), ImportanceFromLabels()])
    recs = [f"synthetic:seed={i},frames=12,width=256,height=128" for i in (1, 2, 3)]
    cfg = load_config(None, [f"build.workdir={work}", "build.workers=1", f"recordings={json.dumps(recs)}",
                             f"splits.train={json.dumps(IDS[:2])}", f"splits.validation={json.dumps(IDS[2:])}",
                             "splits.required=[train, validation]"], pipe.config_classes())
    report = build(pipe, cfg, base_dir=work.parent)
    assert report.ok
    st = {o.task.label: o.status for o in report.outcomes}
    assert st[f"ingest[{IDS[0]}]"] == "cached"
    lab = report.output_dir("gt_labels", IDS[0])
    imp = np.load(report.output_dir("importance", IDS[0]) / "importance" / "importance.npy")
    d = np.load(lab / "depth" / "depth_128x256.npy")
    s = np.load(lab / "segmentation" / "semantic_128x256.npy")
    want = importance_map(s[5], d[5].astype(np.float32), ImportanceParams())
    assert np.allclose(imp[5].astype(np.float32), want, atol=1e-3)
    prov = next(o.result.provenance for o in report.outcomes if o.task.stage == "importance")
    assert prov["importance"] == "derived from the depth and segmentation stages"
