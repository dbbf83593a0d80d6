"""``pipelines/configs/real-sample.yaml``: real recordings with ground truth from ../shared/data
(KITTI 06, CamVid, the Cityscapes frame) build a dataset that validates, and its card says
for each label column which labeller or source made it, recording by recording. The
tokenizer is shrunk (the shipped config trains it for 600 steps, ~5 min here)."""

from __future__ import annotations

import json

import pytest

from tests.conftest import REPO, SHARED_DATA

NEEDS = ("kitti06", "camvid", "cityscapes_sample")
TOKENIZER = ["tokenizer.model.stem_stride=8", "tokenizer.model.widths=[16, 16]", "tokenizer.model.code_dim=8",
             "tokenizer.train.steps=4", "tokenizer.train.batch_size=2", "tokenizer.train.ckpt_every=2",
             "tokenizer.train.log_every=2", "tokenizer.train.warmup_steps=1", "tokenizer.train.eval_frames=4",
             "tokenizer.train.grid_frames=2", "image_tokens.eval_stride=3"]


@pytest.mark.skipif(not all((SHARED_DATA / n).exists() for n in NEEDS),
                    reason=f"the real samples {', '.join(NEEDS)} are not all under {SHARED_DATA}")
def test_real_sample_config_builds_a_valid_dataset_whose_card_names_each_labeller(tmp_path):
    import yaml

    from pipelines.config import load_config
    from pipelines.dataset.card_render import write_card
    from pipelines.dataset.validate import validate_dataset
    from pipelines.runner import build
    from pipelines.stages import default_pipeline

    pipe = default_pipeline()
    path = REPO / "pipelines" / "configs" / "real-sample.yaml"
    # the config names ../shared/data from the repo root; the samples may live elsewhere (D3NAV_SHARED_DATA)
    recs = [r.replace("../shared/data", str(SHARED_DATA)) for r in yaml.safe_load(path.read_text())["recordings"]]
    cfg = load_config(path,
                      [f"build.workdir={tmp_path / 'w'}", f"build.output={tmp_path / 'ds'}", "build.workers=1",
                       f"recordings={json.dumps(recs)}",
                       "segmentation.default_checkpoint=" + str(tmp_path / "no-segmenter.pt"), *TOKENIZER],
                      pipe.config_classes())
    report = build(pipe, cfg, base_dir=REPO)
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    ds = tmp_path / "ds"
    assert validate_dataset(ds) == []
    card = write_card(ds, report.manifest_path).read_text()
    rows = [line for line in card.split("### Label provenance")[1].split("## Dataset structure")[0].splitlines()
            if line.startswith("| `")]
    camvid = ", ".join(f"`camvid_{s}`" for s in ("train_0001TP", "train_0006R0", "train_0016E5", "val_0016E5"))
    assert f"| `semantic` | source-provided | {camvid}, `cityscapes_val` |" in rows
    assert any(r.startswith("| `semantic` | none: no segmenter checkpoint") and r.endswith("| `kitti06` |")
               for r in rows)
    assert any(r.startswith("| `pose` | pose graph (camera_height scale)") and r.endswith("| `kitti06` |")
               for r in rows)
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert {s: info["splits"][s]["rows"] > 0 for s in ("train", "validation", "test")} == \
        {"train": True, "validation": True, "test": True}
    assert "CamVid" in card and "Cityscapes" in card and "KITTI" in card  # each source's licence and citation
    assert "The `depth` column is **not boosted** (`depth.boost=false`, the default)" in card
