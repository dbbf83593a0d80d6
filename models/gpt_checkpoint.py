"""Checkpoints of the GPT world model: plain dicts written with ``torch.save`` (read back
with ``weights_only=True``) holding the model config, the train config, the weights, the
optimizer, the step and the data sampler's position (see :func:`models.gpt_loop.train`).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from models.gpt import GPT, ConfigMismatchError, GPTConfig, WorldModelError


def save_checkpoint(path: Path, state: dict) -> None:
    """Atomic write: a crash never leaves a half-written file under the final name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """A checkpoint written by :func:`save_checkpoint` (plain dicts; ``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise WorldModelError(f"{path}: no such checkpoint")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a corrupt file here
        raise WorldModelError(f"{path}: not a readable GPT checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ck, dict):
        raise WorldModelError(f"{path}: not a GPT checkpoint (holds a {type(ck).__name__}, expected a dict)")
    for k in ("model_config", "model"):
        if k not in ck:
            raise WorldModelError(f"{path}: not a GPT checkpoint (no {k!r})")
    return ck


def load_model(path: str | Path, device="cpu") -> GPT:
    """The model of a checkpoint, in eval mode."""
    ck = load_checkpoint(path)
    model = GPT(GPTConfig.from_dict(ck["model_config"]))
    model.load_state_dict(ck["model"])
    return model.to(device).eval()


def check_arch(want: GPTConfig, ck_cfg: dict, path: Path) -> None:
    """Raise :class:`ConfigMismatchError` naming both sides when the shapes differ."""
    have = GPTConfig.from_dict(ck_cfg)
    diff = want.arch_diff(have)
    if diff:
        sides = ", ".join(f"{k}: requested {a} vs checkpoint {b}" for k, (a, b) in diff.items())
        raise ConfigMismatchError(f"{path} was trained with a different model ({sides}); use another --out "
                                  f"folder or the checkpoint's size")
