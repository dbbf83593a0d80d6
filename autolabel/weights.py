"""Published pretrained weights, fetched the way their ecosystem does and checked by sha256.

A user who is online gets them the usual way: torchvision's weights API names the file
(:data:`MaskRCNN_ResNet50_FPN_Weights.COCO_V1`), torch hub's cache
(``$TORCH_HOME/hub/checkpoints``, ``~/.cache/torch/hub/checkpoints`` by default) keeps it, and
a download goes through ``torch.hub.download_url_to_file``, which writes a temporary file and
moves it into the cache only when its sha256 matches, so a wrong or truncated download
leaves nothing under the weights' name. A user who is offline is told which file to put
where. A file already in the cache with another sha256 is refused (named, with what to do).

The digest pinned for torchvision's files is the prefix torchvision publishes in their
names (``maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth``: the first 8 hex digits of its sha256),
which is also what ``torch.hub`` itself checks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from pipelines.contracts.errors import D3navError, MissingFileError
from pipelines.contracts.fsutil import sha256_file

log = logging.getLogger(__name__)


_VERIFIED: dict[tuple[str, int, int], str] = {}  # (path, size, mtime_ns) -> sha256 of a checked file


class WeightsError(D3navError):
    """Pretrained weights whose sha256 does not match what was published."""


@dataclass(frozen=True)
class PublishedWeights:
    """A weights file someone publishes at ``url`` whose sha256 starts with ``sha256``
    (the full 64 hex digits, or the published prefix)."""

    name: str
    url: str
    sha256: str

    @property
    def file_name(self) -> str:
        return self.url.rstrip("/").rsplit("/", 1)[-1]


def coco_maskrcnn() -> PublishedWeights:
    """torchvision's COCO Mask R-CNN ResNet-50-FPN, as its weights API names it."""
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    from autolabel.segmentation.maskrcnn import COCO_SHA256_PREFIX

    w = MaskRCNN_ResNet50_FPN_Weights.COCO_V1
    return PublishedWeights("torchvision's COCO Mask R-CNN ResNet-50-FPN (MaskRCNN_ResNet50_FPN_Weights.COCO_V1)",
                            w.url, COCO_SHA256_PREFIX)


def hub_cache_path(weights: PublishedWeights) -> Path:
    """Where torch hub keeps ``weights``: ``<torch.hub.get_dir()>/checkpoints/<file name>``."""
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints" / weights.file_name


def fetch(weights: PublishedWeights, download: bool = True) -> tuple[Path, str]:
    """The cached file of ``weights`` and its sha256, downloading it into torch hub's cache
    when absent and ``download`` (no network: a :class:`MissingFileError` saying which file
    to place where). Raises :class:`WeightsError` for a cached or downloaded file with another
    sha256 (a download is then not kept)."""
    import torch

    path = hub_cache_path(weights)
    want = weights.sha256.lower()
    place = (f"download {weights.url} (on a machine with internet) and place it at {path} "
             f"(its sha256 starts with {want[:8]}); TORCH_HOME moves the cache")
    if path.is_file():
        st = path.stat()
        key = (str(path), st.st_size, st.st_mtime_ns)
        # the segmentation stage asks once per recording: hash a 170 MB file once per process
        digest = _VERIFIED.get(key) or sha256_file(path)
        if not digest.startswith(want):
            raise WeightsError(f"{path}: sha256 {digest} is not that of {weights.name} ({want}...): the file is "
                               f"corrupt or another model; delete it and {place}")
        _VERIFIED[key] = digest
        return path, digest
    if not download:
        raise MissingFileError(path, f"{weights.name} is not in torch hub's cache: {place}")
    path.parent.mkdir(parents=True, exist_ok=True)
    log.warning("%s: not in torch hub's cache, downloading %s to %s", weights.name, weights.url, path)
    try:
        torch.hub.download_url_to_file(weights.url, str(path), hash_prefix=want, progress=False)
    except RuntimeError as e:  # torch.hub: "invalid hash value"; the temporary file is removed
        if path.exists():
            path.unlink()
        raise WeightsError(f"{weights.url}: the download's sha256 is not that of {weights.name} ({want}...), "
                           f"so nothing was cached under {path.name} ({e})") from e
    except OSError as e:  # no network (URLError is an OSError), disk full, ...
        raise MissingFileError(path, f"{weights.name} is not in torch hub's cache and could not be downloaded "
                                     f"({e}): {place}") from e
    return path, sha256_file(path)
