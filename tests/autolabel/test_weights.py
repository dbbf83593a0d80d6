"""Published weights through torch hub's cache (autolabel.weights): a file the test writes is
"published" at a file:// URL, so torch's own download code runs with no network."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from autolabel.weights import PublishedWeights, WeightsError, coco_maskrcnn, fetch, hub_cache_path
from pipelines.contracts.errors import MissingFileError


@pytest.fixture
def hub(tmp_path):
    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    yield tmp_path / "hub"
    torch.hub.set_dir(before)


def published(tmp_path: Path) -> tuple[Path, str]:
    src = tmp_path / "server" / "tiny-weights.pth"
    src.parent.mkdir(parents=True)
    torch.save({"w": torch.arange(10.0)}, src)
    return src, hashlib.sha256(src.read_bytes()).hexdigest()


def test_download_into_the_hub_cache_then_reuse_it(hub, tmp_path):
    src, digest = published(tmp_path)
    w = PublishedWeights("tiny weights", src.as_uri(), digest[:8])
    with pytest.raises(MissingFileError, match="tiny weights is not in torch hub's cache: download file://.*"
                                               "tiny-weights.pth .*place it at .*hub/checkpoints/tiny-weights.pth"):
        fetch(w, download=False)
    path, got = fetch(w)
    assert path == hub / "checkpoints" / "tiny-weights.pth" == hub_cache_path(w) and got == digest
    assert torch.load(path, weights_only=True)["w"].tolist() == list(range(10))
    src.unlink()  # the cache answers now
    assert fetch(w, download=False) == (path, digest)


def test_a_wrong_download_or_cached_file_is_refused_and_not_kept(hub, tmp_path):
    src, digest = published(tmp_path)
    wrong = PublishedWeights("tiny weights", src.as_uri(), "0" * 8 if not digest.startswith("0") else "1" * 8)
    with pytest.raises(WeightsError, match="nothing was cached under tiny-weights.pth"):
        fetch(wrong)
    assert not hub_cache_path(wrong).exists() and not any((hub / "checkpoints").iterdir())
    # a file already cached under the name with another digest: refused, named, with what to do
    hub_cache_path(wrong).write_bytes(b"not the weights")
    with pytest.raises(WeightsError, match="tiny-weights.pth: sha256 .* is not that of tiny weights.*delete it"):
        fetch(wrong)
    # no network: the message says which file to put where
    far = PublishedWeights("far weights", "http://127.0.0.1:9/models/far-12345678.pth", "12345678")
    with pytest.raises(MissingFileError, match="could not be downloaded .*place it at .*far-12345678.pth"):
        fetch(far)


def test_coco_weights_are_torchvisions_and_the_stage_keys_on_them(hub, tmp_path):
    from pipelines.stages.segmentation import (
        Segmentation,
        SegmentationConfig,
        how_to_get_a_segmenter,
    )

    w = coco_maskrcnn()
    assert w.file_name == "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth" and w.sha256 == "bf2d0c1e"
    assert w.url.startswith("https://download.pytorch.org/models/")
    with pytest.raises(MissingFileError, match=f"place it at {hub}/checkpoints/maskrcnn_resnet50_fpn_coco-bf2d0c1e"):
        fetch(w, download=False)
    cfg = SegmentationConfig(weights="coco")
    # the cache key names the published weights without fetching them
    assert Segmentation().key_material(cfg, tmp_path) == {"weights": w.url, "sha256_prefix": "bf2d0c1e"}
    assert not (hub / "checkpoints").exists()
    assert "segmentation.weights=coco" in how_to_get_a_segmenter(cfg)
