"""The dataset card, publishing (folder, fsspec, a stand-in of the Hub) and the build report.

Two builds through the real engine:

- ``fast``: the stand-in stages of ``test_dataset.py`` (kinematic drives, a fake
  tokenizer, test-pattern labels), six recordings in three splits: no RGB frames, no
  decoder, so the report must degrade;
- ``gt``: two synthetic recordings rendered at 256x128 with stages in this file that
  take poses and labels from the synthetic ground truth, and a tiny VQ-VAE (a few
  training steps) as tokenizer: the report shows every panel, and the projected future
  path can be checked against the ground-truth road.

The Hub is exercised against :class:`FakeHub`, a local stand-in of the four ``HfApi``
methods ``publish`` calls, which applies a commit all at once (or not at all when told
to fail half way) like the Hub does.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipelines.contracts.errors import DatasetError
from pipelines.engine import RAW, Pipeline, Stage, StageResult
from tests.pipelines.test_dataset import (
    K_TEST,
    V_TEST,
    TrajectoryQuantizerStage,
    TrajectoryTokens,
    run_build,
    tree,
)

TOKEN = "hf_d3navTESTtoken_0123456789abcdefXYZ"


def _hf_env(monkeypatch, tmp: Path) -> None:
    """Keep the datasets / hub caches inside the test's folder, offline."""
    monkeypatch.setenv("HF_HOME", str(tmp / "hf_home"))
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp / "hf_datasets"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")


def _load(path: Path, cache: Path, config: str | None = None):
    import datasets

    return datasets.load_dataset(str(path), config, cache_dir=str(cache))


@pytest.fixture(scope="module")
def fast(tmp_path_factory):
    """The stand-in build with labels; the exported dataset gets its card."""
    from pipelines.dataset.card_render import write_card

    wd = tmp_path_factory.mktemp("fast") / "w"
    report, cache_copy = run_build(wd, labels=True)
    ds = report.exported
    assert ds == wd / "dataset" and (ds / "meta" / "info.json").is_file()
    write_card(ds, report.manifest_path)
    return {"workdir": wd, "ds": ds, "cache_copy": cache_copy, "manifest": report.manifest_path, "report": report}


def _copy(ds: Path, dst: Path) -> Path:
    shutil.copytree(ds, dst)
    return dst


# ================================================================ ground-truth stand-ins


class GroundTruthDrive(Stage):
    """frames (real 128x256 renders), pose_graph and trajectories from the synthetic ground truth."""

    name = "gt_drive"
    inputs = (RAW,)
    outputs = ("frames", "pose_graph", "trajectories")
    description = "synthetic frames with ground-truth poses and paths (test stand-in)"

    def run(self, ctx):
        import pyarrow as pa
        import pyarrow.parquet as pq

        from autolabel.frames import apply_crop, crop_plan
        from autolabel.geometry import yaw_of
        from autolabel.scale import body_from_camera
        from autolabel.trajectory import trajectories

        rec = ctx.open_recording()
        n, t_ns, cam = len(rec), rec.timestamps_ns, rec.camera
        plan = crop_plan(cam.width, cam.height, cam.fy, cam.cy, rec.camera_pitch_rad)
        cam_out = cam.scaled(plan.sx, plan.sy, plan.resized_w, plan.resized_h).cropped(plan.x0, plan.y0, 256, 128)
        out = ctx.output("frames")
        frames = np.stack([apply_crop(img, plan) for _i, img in rec.frames(list(range(n)))])
        np.save(out / "frames.npy", frames)
        pq.write_table(pa.table({"frame_index": pa.array(np.arange(n, dtype=np.int32)),
                                 "timestamp_ns": pa.array(t_ns.astype(np.int64)),
                                 "source_index": pa.array(np.arange(n, dtype=np.int32)),
                                 "time_error_ns": pa.array(np.zeros(n, np.int64))}), out / "index.parquet")
        (out / "camera.json").write_text(json.dumps({
            "source_camera": cam.to_dict(), "camera_128x256": cam_out.to_dict(), "crop_plan": plan.to_dict(),
            "camera_height_m": rec.camera_height_m, "camera_pitch_rad": rec.camera_pitch_rad, "fps": 10.0}))
        P = rec.ground_truth.poses().reshape(n, 3, 4)
        cam44 = np.tile(np.eye(4), (n, 1, 1))
        cam44[:, :3, :] = P
        body = cam44 @ np.linalg.inv(body_from_camera(rec.camera_height_m, rec.camera_pitch_rad))
        t = t_ns / 1e9
        speed = np.linalg.norm(np.gradient(body[:, :2, 3], t, axis=0), axis=1)
        yaw = np.unwrap([yaw_of(b[:3, :3]) for b in body])
        valid = np.ones(n, bool)
        fut, fv, past, pv = trajectories(body, body, t_ns, valid)
        flat = pa.list_(pa.float64(), 12)
        rows = [list(c[:3].reshape(12)) for c in cam44]
        brow = [list(b[:3].reshape(12)) for b in body]
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)), "timestamp_ns": pa.array(t_ns),
            "pose": pa.array(rows, type=flat), "pose_causal": pa.array(rows, type=flat),
            "body": pa.array(brow, type=flat), "body_causal": pa.array(brow, type=flat),
            "speed_mps": pa.array(speed), "yaw_rate": pa.array(np.gradient(yaw, t)),
            "flag": pa.array(np.zeros(n, np.int8)), "valid": pa.array(valid), "vo_scale": pa.array(np.ones(n)),
            "gps_lat": pa.array(np.full(n, np.nan)), "gps_lon": pa.array(np.full(n, np.nan)),
        }), ctx.output("pose_graph") / "poses.parquet")
        w = pa.list_(pa.float32(), 16)
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "traj_future": pa.array(list(fut), type=w), "traj_past": pa.array(list(past), type=w),
            "traj_future_valid": pa.array(fv), "traj_past_valid": pa.array(pv),
        }), ctx.output("trajectories") / "traj.parquet")
        return StageResult(counts={"frames": n}, provenance={"pose": "synthetic ground truth (test stand-in)"})


class GroundTruthLabels(Stage):
    """depth / segmentation (ground truth at 128x256) and importance maps computed from them."""

    name = "gt_labels"
    inputs = (RAW, "frames")
    outputs = ("depth", "segmentation", "importance")
    description = "ground-truth depth and semantics, importance from them (test stand-in)"

    def run(self, ctx):
        from autolabel.frames import CropPlan, apply_crop_nearest
        from autolabel.importance import importance_map

        rec = ctx.open_recording()
        plan = CropPlan(**json.loads((ctx.input("frames") / "camera.json").read_text())["crop_plan"])
        n = len(rec)
        depth = np.stack([apply_crop_nearest(rec.ground_truth.depth(i), plan) for i in range(n)]).astype(np.float32)
        sem = np.stack([apply_crop_nearest(rec.ground_truth.semantic(i), plan) for i in range(n)]).astype(np.uint8)
        imp = np.stack([importance_map(sem[i], depth[i]) for i in range(n)])
        np.save(ctx.output("depth") / "depth_128x256.npy", depth.astype(np.float16))
        np.save(ctx.output("segmentation") / "semantic_128x256.npy", sem)
        np.save(ctx.output("importance") / "importance.npy", imp.astype(np.float16))
        return StageResult(provenance={"depth_png": "synthetic ground truth", "semantic_png": "synthetic ground truth",
                                       "importance_png": "autolabel.importance of the ground truth"})


class TinyTokenizer(Stage):
    """A tiny VQ-VAE (``preset('tiny')``) trained for a few steps on the train frames."""

    name = "tiny_tokenizer"
    scope = "global"
    inputs = ("frames",)
    outputs = ("tokenizer",)
    splits = ("train",)
    uses_torch = True

    def run(self, ctx):
        import torch
        import torch.nn.functional as F

        from models.vqvae import VQVAE, save_checkpoint, to_model
        from models.vqvae_config import preset

        frames = np.concatenate([np.load(d / "frames.npy") for _r, d in sorted(ctx.inputs("frames").items())])
        model = VQVAE(preset("tiny"))
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        g = torch.Generator().manual_seed(0)
        model.train()
        for _ in range(60):
            idx = torch.randint(len(frames), (8,), generator=g).numpy()
            x = to_model(frames[idx])
            x_hat, commit, _info = model(x, g)
            loss = F.mse_loss(x_hat, x) + commit
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        out = ctx.output("tokenizer")
        sha = save_checkpoint(model, out / "checkpoint.pt", {"steps": 60})
        c = model.cfg
        (out / "info.json").write_text(json.dumps({"sha256": sha, "variant": c.variant, "T": c.tokens,
                                                   "V_img": c.codebook_size, "grid": list(c.grid)}))
        return StageResult(models={"tokenizer": sha}, counts={"training_steps": 60})


class TinyImageTokens(Stage):
    name = "tiny_image_tokens"
    inputs = ("frames", "tokenizer")
    outputs = ("image_tokens",)
    uses_torch = True

    def run(self, ctx):
        from models.vqvae import load_checkpoint, to_model

        info = json.loads((ctx.input("tokenizer") / "info.json").read_text())
        model, _ = load_checkpoint(ctx.input("tokenizer") / "checkpoint.pt", info["sha256"])
        frames = np.load(ctx.input("frames") / "frames.npy")
        tok = np.concatenate([model.encode_indices(to_model(frames[a:a + 32])).numpy()
                              for a in range(0, len(frames), 32)]).astype(np.uint16)
        out = ctx.output("image_tokens")
        np.save(out / "tokens.npy", tok)
        (out / "info.json").write_text(json.dumps({"T": info["T"], "V_img": info["V_img"],
                                                   "tokenizer_sha256": info["sha256"]}))
        return StageResult(models={"tokenizer": info["sha256"]})


@pytest.fixture(scope="module")
def gt(tmp_path_factory):
    pytest.importorskip("models.vqvae", reason="the VQ-VAE tokenizer module is needed for the reconstruction panel")
    from pipelines.config import load_config
    from pipelines.runner import build
    from pipelines.stages.shards import Shards

    p = Pipeline([GroundTruthDrive(), GroundTruthLabels(), TinyTokenizer(), TinyImageTokens(),
                  TrajectoryQuantizerStage(), TrajectoryTokens(), Shards(labels=("depth", "segmentation",
                                                                                 "importance"))])
    wd = tmp_path_factory.mktemp("gt") / "w"
    recs = [f"synthetic:seed={i},frames=100,width=256,height=128" for i in (1, 2)]
    cfg = load_config(None, [f"build.workdir={wd}", "build.workers=1", f"recordings={json.dumps(recs)}",
                             'splits.train=["synth-s0001"]', 'splits.validation=["synth-s0002"]',
                             "splits.required=[train, validation]", "trajectory_quantizer.k=8"],
                      p.config_classes())
    report = build(p, cfg)
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    return {"workdir": wd, "ds": report.exported, "report": report}


# ================================================================ the card


def test_card_parses_offline_and_every_split_loads(fast, tmp_path, monkeypatch):
    import datasets
    from huggingface_hub import DatasetCard

    _hf_env(monkeypatch, tmp_path)
    ds = fast["ds"]
    info = json.loads((ds / "meta/info.json").read_text())
    card = DatasetCard.load(ds / "README.md")
    data = card.data.to_dict()
    assert data["license"] == "cc-by-4.0" and "robotics" in data["task_categories"] and "synthetic" in data["tags"]
    assert [c["config_name"] for c in data["configs"]] == ["default", "labels"]
    d = _load(ds, tmp_path / "c")
    assert set(d) == {"train", "validation", "test"}
    for s in d:
        assert d[s].num_rows == info["splits"][s]["rows"]
    # the card's features are the ones datasets reads (fixed lists keep their length)
    feats = next(x for x in data["dataset_info"] if x["config_name"] == "default")["features"]
    assert datasets.Features._from_yaml_list(feats) == d["train"].features
    assert d["train"].features["image_tokens"] == datasets.List(datasets.Value("uint16"), length=16)
    lab = _load(ds, tmp_path / "c", "labels")
    assert {s: lab[s].num_rows for s in lab} == {s: info["splits"][s]["rows"] for s in info["splits"]}


def test_card_sections_have_content_and_record_the_whole_build(fast):
    from autolabel.importance import FORMULA
    from pipelines.contracts.schema import Vocab
    from pipelines.dataset.build_record import load_build
    from pipelines.dataset.card_check import REQUIRED_SECTIONS, check_card, sections

    ds = fast["ds"]
    text = (ds / "README.md").read_text()
    assert check_card(text, ds, for_publish=True) == []
    body = text.split("\n---\n", 1)[1]
    secs = sections(body)
    for s in REQUIRED_SECTIONS:
        assert len(secs[s]) > 200, s
    manifest = json.loads(Path(fast["manifest"]).read_text())
    build = load_build(ds, fast["manifest"])
    for st in manifest["stages"]:  # every stage, every key, every model hash
        assert f"#### `{st['name']}`" in text
        for r in st["runs"]:
            assert r["key"] in text
    hashes = {v for st in build["stages"] for r in st["runs"] for v in r["models"].values()}
    assert hashes and all(h in text for h in hashes)
    for section, params in manifest["config"].items():  # every parameter of every stage
        if isinstance(params, dict) and section in {s["name"] for s in manifest["stages"]}:
            for k, v in params.items():
                if not isinstance(v, dict):
                    assert f"| `{k}` |" in text, (section, k)
    assert FORMULA in text  # the importance formula from autolabel.importance
    prov = secs["How it was made"].split("### Label provenance", 1)[1]
    for col in ("image_tokens", "traj_future_token", "traj_past_token", "pose", "traj_future", "traj_past",
                "depth_png", "semantic_png", "importance_png"):
        assert f"| `{col}` |" in prov, col
    v = Vocab(image_vocab=V_TEST, traj_vocab=K_TEST)
    layout = secs["Dataset structure"]
    assert f"| BOS_FRAME | {v.bos_frame} |" in layout and f"| PAD | {v.pad} |" in layout
    assert "BOS_TRAJ   future_traj_token(last input frame)" in layout
    cite = secs["Citation"]
    for name in ("Aditya NG", "Dhruval PB", "Jehan Shalabi", "Shubhankar Jape", "Xueji Wang", "Zubin Jacob", "BMVC",
                 "D³Nav: Data-Driven Driving Agents for Autonomous Vehicles in Unstructured Traffic"):
        assert name in cite
    assert "Synthetic, not real" in secs["Limitations and biases"]
    assert "Auto-labels, not ground truth" in secs["Limitations and biases"]


def test_card_load_snippet_runs_literally(fast, tmp_path, monkeypatch):
    from pipelines.dataset.card_check import load_snippet

    _hf_env(monkeypatch, tmp_path)
    monkeypatch.chdir(tmp_path)  # the snippet names the folder, not the working directory
    snippet = load_snippet((fast["ds"] / "README.md").read_text())
    ns: dict = {}
    exec(compile(snippet, "README.md: How to load", "exec"), ns)  # noqa: S102 - the card's code, as a user runs it
    info = json.loads((fast["ds"] / "meta/info.json").read_text())
    assert {s: ns["ds"][s].num_rows for s in ns["ds"]} == {s: v["rows"] for s, v in info["splits"].items()}
    assert ns["ids"] == info["token_ids"] and len(ns["windows"]) > 0 and ns["depth_mm"].dtype == np.uint16


def test_check_card_catches_defects(fast):
    from pipelines.dataset.card_check import check_card

    ds = fast["ds"]
    good = (ds / "README.md").read_text()

    def problems(text):
        return "\n".join(check_card(text, ds, for_publish=True))

    i = good.index("## Intended uses")
    j = good.index("## Limitations and biases")
    assert "'## Intended uses' is empty" in problems(good[:i] + "## Intended uses\n\n" + good[j:])
    assert "placeholder text 'TODO'" in problems(good.replace("## Licence\n", "## Licence\n\nTODO: pick one\n"))
    assert "[More Information Needed]" in problems(good.replace("## Licence\n", "## Licence\n\n[More Information Needed]\n"))
    assert "was not filled" in problems(good.replace("## Licence\n", "## Licence\n\n${licence_section}\n"))
    assert "'license' must be" in problems(good.replace("license: cc-by-4.0\n", ""))
    assert "split sizes" in problems(good.replace("num_examples: 120", "num_examples: 121", 1))
    assert "matches no file" in problems(good.replace("path: data/test-*", "path: data/tset-*"))
    assert "license 'unknown'" in problems(good.replace("license: cc-by-4.0", "license: unknown"))
    assert "does not cite" in problems(good.replace("Zubin Jacob", "Z. J."))
    assert "does not start with YAML" in problems(good.split("\n---\n", 1)[1])
    assert "has no content" in problems(good.replace("### Token layout\n", "### Token layout\n### Nothing\n"))


def test_card_is_deterministic_and_recovers_values_the_manifest_redacted(fast, tmp_path):
    from pipelines.dataset.card_render import render_card, write_card
    from pipelines.dataset.layout import BUILD_FILE

    ds = _copy(fast["ds"], tmp_path / "ds")
    before = (ds / BUILD_FILE).read_bytes()
    write_card(ds, fast["manifest"])
    assert (ds / BUILD_FILE).read_bytes() == before  # no timings or dates in the record
    a, b = render_card(ds), render_card(ds, fast["manifest"])
    assert a == b
    # a manifest whose redaction hit harmless keys ("tokenizer", "image_tokens"): the card reads the cache
    m = json.loads(Path(fast["manifest"]).read_text())
    sha = json.loads((ds / "meta/info.json").read_text())["tokenizer"]["sha256"]
    for st in m["stages"]:
        for r in st["runs"]:
            if "tokenizer" in r["models"]:
                r["models"]["tokenizer"] = "***"
    m["config"]["fake_tokenizer"] = "***"
    red = tmp_path / "redacted.json"
    red.write_text(json.dumps(m))
    text = render_card(ds, red)
    assert "***" not in text and sha in text
    assert "| `model.fake` | `true` |" in text and "read from the stage's output info.json" in text


def test_licences_follow_the_sources():
    from pipelines.contracts.licence import Licence
    from pipelines.dataset.licences import licences_for

    assert licences_for(["synthetic"])[0].id == "cc-by-4.0"
    assert licences_for(["kitti", "kitti"])[0].id == "cc-by-nc-sa-3.0"
    lic, _ = licences_for(["cityscapes"])
    assert lic.id == "other" and lic.name == "cityscapes-terms" and "cityscapes-dataset.com" in lic.link
    lic, per = licences_for(["bdd"])
    assert lic.id == "unknown" and "--license bdd=ID" in per["bdd"].text
    assert licences_for(["bdd"], {"bdd": "cc-by-nc-4.0"})[0].id == "cc-by-nc-4.0"
    lic, per = licences_for(["synthetic", "kitti"])
    assert lic.id == "other" and lic.name == "mixed-source-licences" and per["kitti"].id == "cc-by-nc-sa-3.0"
    custom = Licence.coerce({"license": "other", "license_name": "fleet-terms", "license_link": "https://x.y/t"},
                            "video")
    assert licences_for(["video"], {"video": custom})[0].name == "fleet-terms"
    with pytest.raises(DatasetError, match="not a Hugging Face licence id"):
        Licence.coerce("CC BY 4.0!", "bdd")
    with pytest.raises(DatasetError, match="needs a license_name"):
        Licence.coerce({"license": "other"}, "bdd")


def test_own_recordings_need_a_declared_licence_to_be_published(fast, tmp_path, monkeypatch):
    import pipelines.dataset.card_render as card_mod
    from pipelines.dataset.publish import publish

    real = card_mod.read_recordings

    def as_bdd(root):
        return [{**r, "source": "bdd"} for r in real(root)]

    monkeypatch.setattr(card_mod, "read_recordings", as_bdd)
    with pytest.raises(DatasetError, match=r"(?s)license 'unknown'.*--license bdd=ID"):
        publish(fast["ds"], tmp_path / "pub")
    assert not (tmp_path / "pub").exists()
    res = publish(fast["ds"], tmp_path / "pub", licences={"bdd": "cc-by-nc-4.0"})
    assert res["status"] == "uploaded"
    text = (tmp_path / "pub" / "README.md").read_text()
    assert "license: cc-by-nc-4.0" in text
    stored = json.loads((tmp_path / "pub" / "meta/build.json").read_text())["card"]["licences"]
    assert stored == {"bdd": "cc-by-nc-4.0"}  # a re-render of the published copy keeps it


def test_card_refuses_the_cache_copy(fast):
    from pipelines.dataset.card_render import write_card

    with pytest.raises(DatasetError, match="cache's copy"):
        write_card(fast["cache_copy"], fast["manifest"])


# ================================================================ publishing to folders


def test_publish_to_a_folder_gives_a_copy_datasets_reads_identically(fast, tmp_path, monkeypatch):
    from pipelines.dataset.publish import format_result, publish
    from pipelines.dataset.validate import validate_dataset

    _hf_env(monkeypatch, tmp_path)
    src = fast["ds"]
    dest = tmp_path / "published" / "bengaluru"
    dry = publish(src, f"file://{dest}", dry_run=True)
    assert dry["status"] == "dry-run" and not dest.exists()
    listed = {f["path"]: f["bytes"] for f in dry["files"]}
    assert listed["data/train-00000-of-00001.parquet"] == (src / "data/train-00000-of-00001.parquet").stat().st_size
    assert {"README.md", "meta/info.json", "meta/build.json"} <= set(listed)
    assert "dry run: nothing was written" in format_result(dry)
    res = publish(src, str(dest))
    assert res["status"] == "uploaded" and res["verified"]["files"] == len(res["files"])
    assert validate_dataset(dest) == []
    a, b = tree(src), tree(dest)
    assert set(a) == set(b) and all(a[k] == b[k] for k in a if k != "README.md")
    assert f'REPO = "{dest}"' in (dest / "README.md").read_text()  # the copy's card loads the copy
    for config in (None, "labels"):
        x, y = _load(src, tmp_path / "c1", config), _load(dest, tmp_path / "c2", config)
        assert set(x) == set(y)
        for s in x:
            assert x[s].features == y[s].features and x[s].data.table.equals(y[s].data.table)
    # again: unchanged; a folder with other files is refused unless overwrite
    assert publish(src, str(dest))["status"] == "unchanged"
    (dest / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="holds other files.*--overwrite"):
        publish(src, str(dest))
    assert (dest / "notes.txt").read_text() == "mine"
    assert publish(src, str(dest), overwrite=True)["status"] == "uploaded"
    assert not (dest / "notes.txt").exists() and tree(dest) == b
    assert sorted(p.name for p in dest.parent.iterdir()) == ["bengaluru"]  # no temporary folders left
    # a folder that holds no dataset, or a file, is never replaced, even with overwrite
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    with pytest.raises(DatasetError, match="holds no d3nav dataset; refusing to replace it, even with --overwrite"):
        publish(src, str(mine), overwrite=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="is not a folder; refusing"):
        publish(src, str(tmp_path / "file"), overwrite=True)
    assert (mine / "thesis.tex").read_text() == "years of work" and (tmp_path / "file").read_text() == "x"


def test_folder_upload_failing_half_way_leaves_nothing_and_a_retry_succeeds(fast, tmp_path, monkeypatch):
    from pipelines.dataset.publish import publish

    src, dest = fast["ds"], tmp_path / "out" / "ds"
    real = shutil.copyfile
    calls = {"n": 0}

    def flaky(a, b, *args, **kw):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError(28, "No space left on device")
        return real(a, b, *args, **kw)

    monkeypatch.setattr(shutil, "copyfile", flaky)
    with pytest.raises(DatasetError) as e:
        publish(src, dest)
    msg = str(e.value)
    assert "failed after 3 of" in msg and "No space left on device" in msg
    assert "Nothing partial was placed" in msg and "run the same command again" in msg.lower()
    assert not dest.exists() and list(dest.parent.iterdir()) == []
    monkeypatch.setattr(shutil, "copyfile", real)
    assert publish(src, dest)["status"] == "uploaded"
    # replacing an existing copy that fails half way keeps the old copy intact
    (dest / "extra.txt").write_text("x")
    before = tree(dest)
    calls["n"] = 0
    monkeypatch.setattr(shutil, "copyfile", flaky)
    with pytest.raises(DatasetError, match="it still holds the previous content"):
        publish(src, dest, overwrite=True)
    assert tree(dest) == before and sorted(p.name for p in dest.parent.iterdir()) == ["ds"]


def test_publish_refuses_a_dataset_that_fails_validation(fast, tmp_path):
    from pipelines.dataset.publish import publish

    bad = _copy(fast["ds"], tmp_path / "bad")
    f = bad / "data/train-00000-of-00001.parquet"
    f.write_bytes(f.read_bytes()[:1000])
    with pytest.raises(DatasetError, match=r"(?s)refusing to publish .* fails validation.*truncated"):
        publish(bad, tmp_path / "pub")
    assert not (tmp_path / "pub").exists()


def test_publish_to_an_fsspec_file_system(fast):
    import fsspec
    import pyarrow.parquet as pq

    from pipelines.dataset.publish import publish

    url = "memory://d3nav-test/bengaluru"
    fs = fsspec.filesystem("memory")
    if fs.exists("/d3nav-test"):
        fs.rm("/d3nav-test", recursive=True)
    res = publish(fast["ds"], url)
    assert res["status"] == "uploaded"
    got = {p.split("/bengaluru/", 1)[1]: hashlib.sha256(fs.cat_file(p)).hexdigest() for p in fs.find("/d3nav-test/bengaluru")}
    assert got == {f["path"]: f["sha256"] for f in res["files"]}
    assert fs.ls("/d3nav-test", detail=False) == ["/d3nav-test/bengaluru"]  # no temporary copy left
    with fs.open("/d3nav-test/bengaluru/data/test-00000-of-00001.parquet") as fh:
        assert pq.read_table(fh).num_rows == 120
    assert publish(fast["ds"], url)["status"] == "unchanged"


def test_publish_never_shows_a_password_in_the_target_url(fast, caplog):
    """ftp://user:password@host/... style targets: the password reaches the file system only,
    never the log, the result, the printed listing or the published card."""
    import logging

    import fsspec

    from pipelines.dataset.publish import format_result, publish

    url = "memory://alice:s3cretPW@d3nav-pw/bengaluru"  # the memory fs takes it all as a path
    fs = fsspec.filesystem("memory")
    with caplog.at_level(logging.INFO):
        res = publish(fast["ds"], url)
    assert res["status"] == "uploaded" and res["target"] == "memory://alice:***@d3nav-pw/bengaluru"
    readme = next(p for p in fs.find("/") if "d3nav-pw" in p and p.endswith("/bengaluru/README.md"))
    card = fs.cat_file(readme).decode()
    assert "s3cretPW" not in card and 'REPO = "memory://d3nav-pw/bengaluru"' in card
    assert "s3cretPW" not in caplog.text and "s3cretPW" not in format_result(res) and "s3cretPW" not in str(res)


# ================================================================ publishing to the Hub (stand-in)


class FakeHub:
    """Local stand-in of the ``HfApi`` methods :func:`pipelines.dataset.publish.publish` calls.

    Repos live under ``root``; a repo starts with a ``.gitattributes`` that tracks
    ``*.parquet`` by LFS, as the Hub's does; ``list_repo_tree`` gives ``RepoFile`` entries
    (size, git blob id, LFS sha256) and ``RepoFolder`` entries; ``create_commit``
    applies all its operations at once and, with ``fail_after = N``, raises after N
    uploaded files with nothing applied (the uploaded blobs stay in the blob store,
    referenced by no commit), like the Hub. It checks the token it is given.
    """

    GITATTRIBUTES = b"*.parquet filter=lfs diff=lfs merge=lfs -text\n*.npy filter=lfs diff=lfs merge=lfs -text\n"

    def __init__(self, root: Path, token: str):
        self.root, self.token = Path(root), token
        self.fail_after: int | None = None
        self.calls: list[str] = []
        self.commits = 0

    def _auth(self, token):
        if token != self.token:
            raise PermissionError("401 Client Error: Unauthorized (invalid credentials)")

    def _repo(self, repo_id: str) -> Path:
        return self.root / "repos" / repo_id.replace("/", "__")

    def _snapshot(self, repo_id: str, revision: str | None) -> Path:
        d = self._repo(repo_id)
        oid = revision or (d / "HEAD").read_text().strip()
        return d / "commits" / oid

    @staticmethod
    def _lfs(path: str) -> bool:
        return path.endswith((".parquet", ".npy"))

    def repo_exists(self, repo_id, *, repo_type=None, token=None):
        self.calls.append("repo_exists")
        assert repo_type == "dataset"
        return self._repo(repo_id).is_dir()

    def create_repo(self, repo_id, *, token=None, private=None, repo_type=None, exist_ok=False, **kw):
        self.calls.append("create_repo")
        self._auth(token)
        assert repo_type == "dataset"
        if self._repo(repo_id).exists():
            if not exist_ok:
                raise FileExistsError(repo_id)
            return
        self._write_commit(repo_id, {".gitattributes": self.GITATTRIBUTES})

    def _write_commit(self, repo_id: str, files: dict[str, bytes]) -> str:
        oid = hashlib.sha1(json.dumps({p: hashlib.sha256(b).hexdigest() for p, b in sorted(files.items())})
                           .encode() + str(self.commits).encode()).hexdigest()
        snap = self._repo(repo_id) / "commits" / oid
        for p, data in files.items():
            (snap / p).parent.mkdir(parents=True, exist_ok=True)
            (snap / p).write_bytes(data)
        head = self._repo(repo_id) / "HEAD"
        tmp = head.with_suffix(".tmp")
        tmp.write_text(oid)
        tmp.replace(head)  # the commit becomes visible at once
        self.commits += 1
        return oid

    def files(self, repo_id: str, revision: str | None = None) -> dict[str, bytes]:
        snap = self._snapshot(repo_id, revision)
        return {p.relative_to(snap).as_posix(): p.read_bytes() for p in sorted(snap.rglob("*")) if p.is_file()}

    def list_repo_tree(self, repo_id, path_in_repo=None, *, recursive=False, expand=False, revision=None,
                       repo_type=None, token=None):
        from huggingface_hub.hf_api import RepoFile, RepoFolder

        from pipelines.dataset.publish import git_blob_id

        self.calls.append("list_repo_tree")
        self._auth(token)
        assert recursive and repo_type == "dataset"
        folders = set()
        for path, data in self.files(repo_id, revision).items():
            parts = path.split("/")
            folders |= {"/".join(parts[:i]) for i in range(1, len(parts))}
            if self._lfs(path):
                sha = hashlib.sha256(data).hexdigest()
                pointer = f"version https://git-lfs.github.com/spec/v1\noid sha256:{sha}\nsize {len(data)}\n".encode()
                yield RepoFile(path=path, size=len(data), oid=git_blob_id(pointer),
                               lfs={"size": len(data), "oid": sha, "pointerSize": len(pointer)})
            else:
                yield RepoFile(path=path, size=len(data), oid=git_blob_id(data))
        for f in sorted(folders):
            yield RepoFolder(path=f, oid=hashlib.sha1(f.encode()).hexdigest())

    def create_commit(self, repo_id, operations, *, commit_message, commit_description=None, token=None,
                      repo_type=None, revision=None, **kw):
        from huggingface_hub import CommitOperationAdd, CommitOperationDelete
        from huggingface_hub.hf_api import CommitInfo

        self.calls.append("create_commit")
        self._auth(token)
        assert repo_type == "dataset" and commit_message
        staged = self.files(repo_id)
        uploaded = 0
        for op in operations:
            if isinstance(op, CommitOperationAdd):
                if self.fail_after is not None and uploaded >= self.fail_after:
                    # a client library that echoes the request in its error: publish must scrub it
                    raise ConnectionError(f"Connection reset by peer while uploading {op.path_in_repo} "
                                          f"(headers: {{'authorization': 'Bearer {token}'}})")
                src = op.path_or_fileobj
                data = src if isinstance(src, bytes) else Path(src).read_bytes()
                blob = self.root / "blobs" / hashlib.sha256(data).hexdigest()
                blob.parent.mkdir(parents=True, exist_ok=True)
                blob.write_bytes(data)  # uploaded, not yet referenced by any commit
                staged[op.path_in_repo] = data
                uploaded += 1
            elif isinstance(op, CommitOperationDelete):
                staged.pop(op.path_in_repo, None)
        oid = self._write_commit(repo_id, staged)
        return CommitInfo(commit_url=f"https://huggingface.co/datasets/{repo_id}/commit/{oid}",
                          commit_message=commit_message, commit_description=commit_description or "", oid=oid)


def _everything_written(*folders: Path) -> str:
    out = []
    for d in folders:
        for p in sorted(Path(d).rglob("*")):
            if p.is_file():
                out.append(p.read_bytes().decode("latin-1"))
    return "\n".join(out)


def test_publish_to_the_hub_stand_in_in_one_verified_commit(fast, tmp_path, monkeypatch, caplog):
    import logging

    from pipelines.dataset.publish import format_result, publish

    monkeypatch.setenv("HF_TOKEN", TOKEN)
    caplog.set_level(logging.DEBUG)
    hub = FakeHub(tmp_path / "hub", TOKEN)
    repo = "d3nav/bengaluru-test"
    dry = publish(fast["ds"], f"hf://datasets/{repo}", dry_run=True, api=hub)
    assert dry["status"] == "dry-run" and hub.calls == []  # a dry run contacts nothing
    res = publish(fast["ds"], f"hf://datasets/{repo}", api=hub)
    assert res["status"] == "uploaded" and hub.commits == 2  # the repo's creation, then one commit of everything
    files = hub.files(repo)
    assert {p: hashlib.sha256(b).hexdigest() for p, b in files.items() if p != ".gitattributes"} == \
        {f["path"]: f["sha256"] for f in res["files"]}
    n_parquet = sum(p.endswith(".parquet") for p in files)
    assert res["verified"] == {"files": len(res["files"]), "sha256": n_parquet,
                               "git_blob_id": len(res["files"]) - n_parquet}
    assert res["commit"]["oid"] and res["commit"]["oid"] in res["commit"]["url"]
    card = files["README.md"].decode()
    assert f'REPO = "{repo}"' in card and "hf_hub_download(REPO, \"meta/info.json\"" in card
    assert "published to hf://datasets/" in format_result(res)
    # the same dataset again (also by the alias): nothing to do, no commit
    assert publish(fast["ds"], f"hub:{repo}", api=hub)["status"] == "unchanged" and hub.commits == 2
    # other files in the repo: refused unless overwrite, which deletes them in the same single commit
    hub._write_commit(repo, {**hub.files(repo), "old/stale.parquet": b"PAR1 stale"})
    with pytest.raises(DatasetError, match="differ from this dataset.*--overwrite"):
        publish(fast["ds"], f"hf://datasets/{repo}", api=hub)
    n = hub.commits
    res2 = publish(fast["ds"], f"hf://datasets/{repo}", api=hub, overwrite=True)
    assert res2["deleted"] == ["old/stale.parquet"] and hub.commits == n + 1 and "old/stale.parquet" not in hub.files(repo)
    # the token: passed to the API (the stand-in checks it), never logged, stored or in a result
    assert TOKEN not in caplog.text and TOKEN not in json.dumps([dry, res, res2])
    assert TOKEN not in _everything_written(tmp_path / "hub", fast["ds"], fast["workdir"] / "manifests")
    assert TOKEN not in (fast["workdir"] / "manifest.json").read_text()


def test_hub_upload_failing_half_way_shows_nothing_and_a_retry_succeeds(fast, tmp_path, monkeypatch, caplog):
    import logging

    from pipelines.dataset.publish import publish

    monkeypatch.setenv("HF_TOKEN", TOKEN)
    caplog.set_level(logging.DEBUG)
    hub = FakeHub(tmp_path / "hub", TOKEN)
    repo = "d3nav/half-way"
    hub.fail_after = 5
    with pytest.raises(DatasetError) as e:
        publish(fast["ds"], f"hf://datasets/{repo}", api=hub)
    msg = str(e.value)
    assert "upload to hf://datasets/d3nav/half-way failed: ConnectionError" in msg
    assert "Nothing of this upload is visible" in msg and "holds no dataset files" in msg and "retry" in msg
    assert TOKEN not in msg and "Bearer ***" in msg  # the echoed header was scrubbed
    assert e.value.__cause__ is None and e.value.__suppress_context__  # the raw error is not printed with it
    assert list(hub.files(repo)) == [".gitattributes"]  # nothing that looks like a dataset
    assert len(list((tmp_path / "hub" / "blobs").iterdir())) == 5  # what was uploaded is referenced by no commit
    hub.fail_after = None
    res = publish(fast["ds"], f"hf://datasets/{repo}", api=hub)
    assert res["status"] == "uploaded" and "meta/info.json" in hub.files(repo)
    assert TOKEN not in caplog.text and TOKEN not in _everything_written(tmp_path / "hub")


def test_hub_needs_a_token_from_the_environment(fast, monkeypatch):
    from pipelines.dataset.publish import parse_target, publish

    monkeypatch.delenv("HF_TOKEN", raising=False)
    with pytest.raises(DatasetError, match="needs a Hugging Face write token in the environment variable HF_TOKEN"):
        publish(fast["ds"], "hf://datasets/d3nav/x")
    monkeypatch.setenv("MY_TOKEN", "wrong")
    with pytest.raises(DatasetError, match="Unauthorized"):  # a wrong token reaches the API and is refused there
        publish(fast["ds"], "hf://datasets/d3nav/x", api=FakeHub(Path("/nonexistent"), TOKEN), token_env="MY_TOKEN")
    t = parse_target("hub:me/ds")
    assert (t.kind, t.location) == ("hub", "me/ds") and parse_target("hf://datasets/me/ds").location == "me/ds"
    for bad in ("hf://me/ds", "hf://datasets/me", "hub:me/a--b", "hf://datasets/me/x/y"):
        with pytest.raises(DatasetError):
            parse_target(bad)
    assert parse_target("file:///tmp/x").kind == "folder" and parse_target("memory://a/b").kind == "fsspec"


# ================================================================ the report


def _page_images(page: str) -> list[np.ndarray]:
    import cv2

    out = []
    for b64 in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None
        out.append(img)
    return out


def test_report_degrades_gracefully_without_frames_or_decoder(fast, tmp_path):
    from pipelines.report import report

    out = report(fast["ds"], tmp_path / "r.html")
    page = out.read_text()
    assert "src=\"http" not in page and "<script" not in page and "<link" not in page  # self-contained
    imgs = _page_images(page)
    assert len(imgs) == 3 + 3  # three samples, token and template histograms, stage timings
    assert all(float(i.std()) > 10 for i in imgs)
    assert "fake_drive wrote no frames.npy" in page  # said on the page, panel by panel
    assert "has no checkpoint.pt in the cache" in page
    for st in ("fake_drive", "trajectory_quantizer", "shards"):
        assert f"<td>{st}</td>" in page
    for s in ("train", "validation", "test"):
        assert f"<td>{s}</td>" in page
    # the workdir works too and the default page goes beside it, never into the dataset
    p2 = report(fast["workdir"])
    assert p2 == fast["workdir"] / "report.html" and p2.is_file()
    with pytest.raises(DatasetError, match="inside the dataset folder"):
        report(fast["ds"], fast["ds"] / "report.html")


def test_projection_lands_on_the_ground_truth_road(gt):
    """The future path projected into the frame lies on the road, at the road's ground-truth depth."""
    import pyarrow.parquet as pq

    from autolabel.scale import body_from_camera
    from pipelines.contracts.classes import CLASS_ID
    from pipelines.dataset.build_record import load_build
    from pipelines.report import intrinsics, project_path
    from pipelines.report_data import BuildOutputs

    ds = gt["ds"]
    rec = pq.read_table(ds / "meta/recordings.parquet").to_pylist()[0]
    K, dist = intrinsics(rec)
    h0, p0 = rec["camera_height_m"], rec["camera_pitch_rad"]
    # analytic: camera level (pitch 0), a road point d ahead is fy * h / d below the principal point
    uv, front = project_path(np.array([[10.0, 0.0], [-3.0, 0.0]]), K, dist, 1.5, 0.0)
    assert front.tolist() == [True, False] and np.allclose(uv[0], [K[0, 2], K[1, 2] + K[1, 1] * 1.5 / 10.0])
    outputs = BuildOutputs(load_build(ds), [])
    sem = np.load(outputs.get("segmentation", rec["recording_id"]) / "semantic_128x256.npy")
    depth = np.load(outputs.get("depth", rec["recording_id"]) / "depth_128x256.npy").astype(np.float32)
    rows = [r for r in pq.read_table(ds / "data/train-00000-of-00001.parquet").to_pylist() if r["traj_future_valid"]]
    drivable = [CLASS_ID[c] for c in ("road", "vehicle", "two_wheeler", "pedestrian")]
    T_cb = np.linalg.inv(body_from_camera(h0, p0))

    def measure(height, pitch, dy=0.0):
        """(fraction of waypoints in the image on drivable pixels, median relative depth error on road pixels)."""
        on, total, errs = 0, 0, []
        for row in rows:
            path = np.asarray(row["traj_future"], np.float64).reshape(-1, 2) + [0.0, dy]
            path = path[path[:, 0] > 3.0]  # nearer than that is below the image
            z = (np.c_[path, np.zeros(len(path))] @ T_cb[:3, :3].T + T_cb[:3, 3])[:, 2]  # true camera depth
            uv, ok = project_path(path, K, dist, height, pitch)
            for (u, v), zk, o in zip(uv, z, ok, strict=True):
                ui, vi = int(round(u)) if o else -1, int(round(v)) if o else -1
                if not (0 <= ui < 256 and 0 <= vi < 128):
                    continue
                c = sem[row["frame_index"], vi, ui]
                total += 1
                on += int(c in drivable)
                if c == CLASS_ID["road"]:
                    errs.append(abs(depth[row["frame_index"], vi, ui] - zk) / zk)
        return on / max(total, 1), float(np.median(errs)) if errs else np.inf, total

    frac, err, total = measure(h0, p0)
    # at least 60 waypoints in view (the drive stops for a while, so fewer lie over 3 m ahead)
    assert total > 60 and frac >= 0.95 and err < 0.03, (frac, err, total)
    # wrong mountings put the path at the wrong depth; a lateral offset puts it off the road
    assert measure(h0, 0.0)[1] > 4 * err and measure(1.2, p0)[1] > 4 * err and measure(3 * h0, p0)[1] > 4 * err
    assert measure(h0, p0, dy=4.0)[0] < 0.5


def test_report_shows_every_figure_and_renders_in_chromium(gt, tmp_path):
    import cv2

    from pipelines.report import find_chromium, report, screenshot

    out = report(gt["ds"], tmp_path / "report.html")
    page = out.read_text()
    for missing in ("wrote no frames.npy", "no decoder", "no depth output", "no segmentation output",
                    "no importance output", "no projection"):
        assert missing not in page, missing
    imgs = _page_images(page)
    assert len(imgs) == 2 + 3 and all(float(i.std()) > 10 for i in imgs)
    if find_chromium() is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install -y chromium); the page was checked "
                    "without rendering it")
    png = screenshot(out, tmp_path / "report.png", width=1200, height=3000)
    shot = cv2.imread(str(png))
    assert shot.shape[:2] == (3000, 1200)
    # not blank: the figures give the screenshot variance and many colours
    assert float(shot.std()) > 20
    colours = len(np.unique(shot.reshape(-1, 3)[::7], axis=0))
    assert colours > 500, colours
    keep = Path(gt["workdir"]).parent / "report.png"
    shutil.copyfile(png, keep)  # kept beside the build for a look
