"""The VQ-VAE tokenizer's config, its presets and its errors (torch-free).

Apart from :mod:`models.vqvae` so that a build's config loads without importing torch;
the model, the training (:mod:`models.tokenizer_train`) and the ``tokenizer`` stage
import them from here.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Literal

from pipelines.contracts.errors import D3navError
from pipelines.contracts.schema import FRAME_HEIGHT, FRAME_WIDTH

# ---------------------------------------------------------------- errors


class TokenizerError(D3navError, ValueError):
    """Bad input to the tokenizer, its config or its checkpoints (a ValueError)."""


class CheckpointHashError(TokenizerError):
    """A checkpoint file's sha256 is not the one the config pins."""


class CheckpointMismatchError(TokenizerError):
    """A checkpoint was made for another model config (variant, widths, codebook ...)."""


class TrainingDivergedError(TokenizerError):
    """The training loss became NaN or infinite; the last good checkpoint is kept."""


# ---------------------------------------------------------------- config

VARIANTS: dict[str, tuple[int, int]] = {"8x16": (8, 16), "16x32": (16, 32)}
CHECKPOINT_FORMAT = "d3nav-vqvae"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class VQVAEConfig:
    """Architecture of the tokenizer. Every field changes the weights' shapes or meaning."""

    variant: Literal["8x16", "16x32"] = "8x16"  # token grid; 8x16 = T 128 (paper's 256x), 16x32 = T 512 (64x)
    stem_stride: int = 4  # first conv: k x k patches, stride k (1 = 3x3 conv at full resolution)
    widths: tuple[int, ...] = (32, 64, 128)  # channels per level, finest first; a variant uses the first `levels`
    res_blocks: int = 1  # residual blocks per level, in the encoder and in the decoder
    attention: bool = False  # one self-attention block at the lowest resolution (128 positions for 8x16)
    code_dim: int = 32  # dimension of a codebook vector (low dims keep more codes in use)
    codebook_size: int = 1024  # V_img of meta/info.json
    beta: float = 0.25  # commitment loss weight (van den Oord et al.)
    ema_decay: float = 0.99  # codebook EMA decay per step
    ema_eps: float = 1e-5  # Laplace smoothing of the EMA cluster sizes
    dead_code_threshold: float = 0.25  # EMA count (vectors per step) under which a code is restarted
    norm_groups: int = 8  # GroupNorm groups (capped by the channel count)

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise TokenizerError(f"tokenizer variant {self.variant!r}: expected one of {list(VARIANTS)}")
        if self.stem_stride < 1 or self.stem_stride & (self.stem_stride - 1):
            raise TokenizerError(f"stem_stride={self.stem_stride}: expected a power of two >= 1")
        if self.downsample % self.stem_stride:
            raise TokenizerError(f"stem_stride={self.stem_stride} exceeds the variant's downsampling x{self.downsample}")
        if len(self.widths) < self.levels:
            raise TokenizerError(f"widths={list(self.widths)}: variant {self.variant} with stem_stride "
                                 f"{self.stem_stride} needs {self.levels} levels")
        if any(w < 1 for w in self.widths) or self.code_dim < 1 or self.codebook_size < 2:
            raise TokenizerError("widths, code_dim must be positive and codebook_size >= 2")
        if not 0.0 < self.ema_decay < 1.0:
            raise TokenizerError(f"ema_decay={self.ema_decay}: expected a value in (0, 1)")

    # --- derived sizes (taming keeps these as properties too) ---------------
    @property
    def grid(self) -> tuple[int, int]:
        """(grid_h, grid_w) of the token grid."""
        return VARIANTS[self.variant]

    @property
    def tokens(self) -> int:
        """T: tokens per frame."""
        return self.grid[0] * self.grid[1]

    @property
    def downsample(self) -> int:
        """Pixels per token side: 16 for 8x16, 8 for 16x32."""
        return FRAME_HEIGHT // self.grid[0]

    @property
    def levels(self) -> int:
        """Resolutions the encoder works at (stem output down to the grid)."""
        return int(round(math.log2(self.downsample // self.stem_stride))) + 1

    @property
    def level_widths(self) -> tuple[int, ...]:
        return tuple(self.widths[: self.levels])

    @property
    def compression(self) -> int:
        """Pixels per token (the paper's 256x / 64x)."""
        return FRAME_HEIGHT * FRAME_WIDTH // self.tokens

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> VQVAEConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CheckpointMismatchError(f"unknown tokenizer config keys {unknown}; known: {sorted(names)}")
        d = dict(d)
        if "widths" in d:
            d["widths"] = tuple(int(w) for w in d["widths"])
        return cls(**d)

    def describe(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


# Named sizes. ``tiny``: unit tests (a forward pass in milliseconds); ``cpu``: the default
# build on two CPU cores (about 0.12 GFLOP per frame to encode, see the bench); ``gpu``:
# taming-like, for real training on an accelerator.
PRESETS: dict[str, dict] = {
    "tiny": dict(stem_stride=8, widths=(16, 16), res_blocks=1, attention=False, code_dim=8),
    "cpu": dict(stem_stride=4, widths=(32, 64, 128), res_blocks=1, attention=False, code_dim=32),
    "gpu": dict(stem_stride=1, widths=(64, 128, 128, 256, 256), res_blocks=2, attention=True, code_dim=64),
}


def preset(name: str, **overrides) -> VQVAEConfig:
    """The named config (``tiny``, ``cpu``, ``gpu``) with ``overrides`` applied."""
    if name not in PRESETS:
        raise TokenizerError(f"unknown tokenizer preset {name!r}; known: {list(PRESETS)}")
    return VQVAEConfig(**{**PRESETS[name], **overrides})
