"""Monocular depth networks of Hugging Face ``transformers`` (DPT, Depth-Anything) from a local
folder, or from the Hugging Face Hub at a pinned revision (:func:`hub_snapshot`).

The user points ``path`` at a folder written by ``save_pretrained`` (``config.json``
plus ``model.safetensors`` or ``pytorch_model.bin``, optionally
``preprocessor_config.json``) and pins ``sha256``, the hash of the weights
(:func:`weights_sha256`). Nothing is downloaded: loading uses
``local_files_only=True``. Refused with :class:`DepthCheckpointError`:

- a missing folder or weights file, or no pinned hash (the message gives the folder's
  hash so the user can check it against the publisher's and pin it);
- a hash that differs from the pinned one;
- an architecture that is not a depth model we handle (``model_type`` outside
  :data:`SUPPORTED`), or weights that do not fit the config (any missing, unexpected
  or mismatched key: ``transformers`` would otherwise initialise those layers at
  random and return plausible-looking garbage).

Pre-processing: the image is resized to the processing size rounded to a multiple of
the network's patch grid (``ensure_multiple_of`` of the preprocessor config, else the
patch size), square for plain-ViT DPT (whose neck assumes a square grid), normalised
by the preprocessor's ``image_mean`` / ``image_std`` (defaults per model type); the
network's ``predicted_depth`` is resized back to the processing size. Relative models
(DPT, Depth-Anything "relative") predict inverse depth up to scale and shift
(:data:`~autolabel.depth.base.RELATIVE_INVERSE`); Depth-Anything "metric" models
predict metres (:data:`~autolabel.depth.base.METRIC`). Non-positive outputs are
invalid. Confidence is 1 on valid pixels (a single network gives no uncertainty).

``transformers`` is optional (the ``transformers`` extra); importing this module
without it works, constructing :class:`TransformersDepth` raises an error that says
how to install it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from pathlib import Path

import numpy as np

from autolabel.depth.base import FLAG_OK, METRIC, RELATIVE_INVERSE, DepthEstimator, Prediction, View
from pipelines.contracts.errors import D3navError, MissingFileError
from pipelines.contracts.fsutil import sha256_file as _sha256_file

log = logging.getLogger(__name__)

SUPPORTED = ("dpt", "depth_anything")
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
# ImageNet statistics (Depth-Anything, DINOv2) and DPT's 0.5 / 0.5.
DEFAULT_NORM = {"dpt": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
                "depth_anything": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))}


class DepthCheckpointError(D3navError):
    """A depth checkpoint folder is missing, has the wrong sha256 or the wrong architecture."""


def weight_files(folder: Path) -> list[Path]:
    """The weights files of a ``save_pretrained`` folder (single file or shards), sorted."""
    folder = Path(folder)
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return [folder / name]
    shards = sorted(folder.glob("model-*-of-*.safetensors")) or sorted(folder.glob("pytorch_model-*-of-*.bin"))
    return shards


def weights_sha256(folder: Path) -> str:
    """sha256 of the weights: of the file itself, or (shards) of the lines ``name sha256`` sorted by name."""
    files = weight_files(folder)
    if not files:
        raise MissingFileError(folder, f"no weights file ({' or '.join(WEIGHT_FILES)}, or shards) in the depth "
                                       "checkpoint folder")
    if len(files) == 1:
        return _sha256_file(files[0])
    text = "".join(f"{p.name} {_sha256_file(p)}\n" for p in files)
    return hashlib.sha256(text.encode()).hexdigest()


HUB_FILES = ("config.json", "preprocessor_config.json", "*.safetensors", "*.bin", "*.json")
_REVISION = re.compile(r"^[0-9a-f]{40}$")


def hub_snapshot(repo: str, revision: str, cache_dir: str | Path | None = None) -> Path:
    """The folder of ``repo`` at ``revision`` (a 40-hex commit: a pinned revision, never a
    branch) from the Hugging Face cache (``HF_HOME`` / ``HF_HUB_CACHE``), downloaded into it
    with ``huggingface_hub.snapshot_download`` when absent and online. Offline and absent:
    a :class:`MissingFileError` saying which files to put where. The weights are still
    checked against ``depth.transformers_sha256`` by :class:`TransformersDepth`."""
    try:
        import huggingface_hub
        from huggingface_hub.errors import LocalEntryNotFoundError
    except ImportError as e:
        raise D3navError("depth.transformers_repo needs huggingface_hub (installed with the transformers extra: "
                         "pip install 'd3nav[transformers]')") from e
    if not _REVISION.match(str(revision or "")):
        raise DepthCheckpointError(f"depth.transformers_revision={revision!r}: expected the 40-hex commit of "
                                   f"{repo} to pin (a branch or tag moves); see the repo's history on the Hub")
    kw = dict(repo_id=repo, revision=revision, cache_dir=None if cache_dir is None else str(cache_dir),
              allow_patterns=list(HUB_FILES))
    try:
        return Path(huggingface_hub.snapshot_download(local_files_only=True, **kw))
    except LocalEntryNotFoundError:
        pass
    cache = Path(cache_dir) if cache_dir is not None else Path(huggingface_hub.constants.HF_HUB_CACHE)
    where = cache / f"models--{repo.replace('/', '--')}" / "snapshots" / revision
    log.warning("depth model %s@%s is not in the Hugging Face cache, downloading it", repo, revision[:8])
    try:
        return Path(huggingface_hub.snapshot_download(**kw))
    except Exception as e:  # noqa: BLE001 - offline (connection, DNS, HTTP) errors of every kind end here
        raise MissingFileError(where, f"{repo} at revision {revision} is not in the Hugging Face cache and could "
                                      f"not be downloaded ({type(e).__name__}: {e}); on a machine with internet run "
                                      f"`huggingface-cli download {repo} --revision {revision}` and copy its cache, "
                                      "or save the model with save_pretrained and set depth.transformers_path") from e


def require_transformers():
    """Import ``transformers`` or raise an error saying how to install it."""
    try:
        import transformers
    except ImportError as e:
        raise D3navError("the 'transformers' depth backend needs the transformers package: "
                         "pip install 'd3nav[transformers]' (or pip install transformers safetensors)") from e
    return transformers


class TransformersDepth(DepthEstimator):
    """A DPT / Depth-Anything network loaded from ``path`` and verified against ``sha256``."""

    name = "transformers"
    receptive_field_px = 384  # ViT attention spans the whole (~384-518 px) input

    def __init__(self, path: str | Path, sha256: str | None, device: str = "cpu"):
        super().__init__()
        folder = Path(path)
        if not folder.is_dir():
            raise DepthCheckpointError(f"depth checkpoint folder {folder} does not exist; point "
                                       "depth.transformers_path at a folder written by save_pretrained")
        cfg_path = folder / "config.json"
        if not cfg_path.is_file():
            raise DepthCheckpointError(f"{cfg_path}: missing; expected a transformers config.json")
        try:
            cfg = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as e:
            raise DepthCheckpointError(f"{cfg_path}: not valid JSON ({e})") from e
        model_type = cfg.get("model_type")
        if model_type not in SUPPORTED:
            raise DepthCheckpointError(f"{cfg_path}: model_type {model_type!r} is not a supported depth "
                                       f"architecture (supported: {', '.join(SUPPORTED)})")
        actual = weights_sha256(folder)
        if sha256 is None:
            raise DepthCheckpointError(f"{folder}: no sha256 pinned for the depth weights; their sha256 is "
                                       f"{actual} — check it against the publisher's and set "
                                       "depth.transformers_sha256")
        if actual.lower() != str(sha256).lower():
            raise DepthCheckpointError(f"{folder}: weights sha256 is {actual}, expected {sha256} "
                                       "(wrong or corrupted checkpoint)")
        transformers = require_transformers()
        import torch

        transformers.utils.logging.disable_progress_bar()
        transformers.utils.logging.set_verbosity_error()
        try:
            model, info = transformers.AutoModelForDepthEstimation.from_pretrained(
                folder, local_files_only=True, output_loading_info=True)
        except (OSError, ValueError, RuntimeError) as e:
            raise DepthCheckpointError(f"{folder}: cannot load the depth model ({e})") from e
        bad = {k: sorted(info.get(k) or []) for k in ("missing_keys", "unexpected_keys", "mismatched_keys")}
        if any(bad.values()):
            summary = "; ".join(f"{k}: {len(v)} (e.g. {v[0]})" for k, v in bad.items() if v)
            raise DepthCheckpointError(f"{folder}: the weights do not fit the {model_type} config ({summary}); "
                                       "wrong architecture for these weights")
        self.model = model.to(device).eval()
        self.device = device
        self.model_type = model_type
        self.config = model.config
        pre = {}
        if (folder / "preprocessor_config.json").is_file():
            pre = json.loads((folder / "preprocessor_config.json").read_text())
        mean, std = DEFAULT_NORM[model_type]
        self.mean = torch.tensor(pre.get("image_mean", mean), dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(pre.get("image_std", std), dtype=torch.float32).view(1, 3, 1, 1)
        patch = getattr(model.config, "patch_size", None)
        bb = getattr(model.config, "backbone_config", None)
        if bb is not None and getattr(bb, "patch_size", None):
            patch = bb.patch_size
        self.multiple = int(pre.get("ensure_multiple_of") or patch or 32)
        self.square = model_type == "dpt" and bb is None and not getattr(model.config, "is_hybrid", False)
        metric = getattr(model.config, "depth_estimation_type", "relative") == "metric"
        self.kind = METRIC if metric else RELATIVE_INVERSE
        self.models = {f"{model_type}:{folder.name}": actual}
        self.path = folder

    def provenance(self) -> str:
        return f"transformers {self.model_type} ({self.path.name}, {self.kind})"

    def _input_size(self, size: tuple[int, int]) -> tuple[int, int]:
        h, w = size
        m = self.multiple
        rh = max(m, int(round(h / m)) * m)
        rw = max(m, int(round(w / m)) * m)
        return (rh, rh) if self.square else (rh, rw)

    def estimate(self, view: View, size: tuple[int, int]) -> Prediction:
        import cv2
        import torch

        v = view.resized(size)
        if view.flag != FLAG_OK:
            return Prediction.invalid(size, v.K, view.flag, self.kind)
        ih, iw = self._input_size(size)
        img = cv2.resize(view.image, (iw, ih), interpolation=cv2.INTER_AREA if iw < view.size[1] else cv2.INTER_CUBIC)
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0
        x = ((x - self.mean) / self.std).to(self.device)
        with torch.no_grad():
            out = self.model(pixel_values=x).predicted_depth
        if out.ndim == 3:
            out = out[:, None]
        out = torch.nn.functional.interpolate(out, size=size, mode="bicubic", align_corners=False)
        pred = out[0, 0].float().cpu().numpy()
        ok = np.isfinite(pred) & (pred > 0)
        return Prediction(np.where(ok, pred, 0), self.kind, ok, ok.astype(np.float32), v.K, FLAG_OK,
                          {"input_size": [ih, iw]})
