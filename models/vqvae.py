"""The VQ-VAE frame tokenizer: a 3x128x256 RGB frame <-> an 8x16 grid of codebook indices.

One file, top to bottom: input preparation, the building blocks, the EMA vector
quantizer, the model, the loss, checkpoints (sha256), TorchScript export, reconstruction
metrics. The config, its presets and the errors are in the torch-free
:mod:`models.vqvae_config`.

Contract (DESIGN.md "Frames fed to the tokenizer", "Image tokens"):

- input ``x``: float32 (B, 3, 128, 256) in [-1, 1] (:func:`pipelines.contracts.schema.frame_to_model`
  of uint8 RGB); frames of another size, grey or RGBA images go through
  :func:`prepare_frames` first (the documented resize + crop of :mod:`autolabel.frames`);
- tokens: int64 (B, T) in [0, V_img), the ``grid_h x grid_w`` grid flattened row-major
  (``'b h w -> b (h w)'``); variant ``8x16``: T = 128, downsampling x16 (default);
  ``16x32``: T = 512, downsampling x8. V_img = ``codebook_size`` = 1024.

Architecture (taming-transformers' encoder/decoder, slimmed for CPUs)::

    encoder: stem (k x k conv, stride k = stem_stride, or a 3x3 conv when 1)
             -> per level: res_blocks x ResBlock, then a stride-2 conv (not after the last)
             -> [attention] -> ResBlock -> GroupNorm, SiLU, 1x1 conv -> code_dim
    quantizer: nearest codebook vector (Euclidean), straight-through gradient,
               EMA codebook updates with Laplace smoothing, dead-code restarts;
               optionally importance-weighted (codes go where the importance map is high)
    decoder: 3x3 conv -> ResBlock -> [attention]
             -> per level (coarsest first): res_blocks x ResBlock, then nearest x2 + 3x3 conv
             -> GroupNorm, SiLU, conv to 3 * stem_stride^2 channels + pixel shuffle

The total downsampling is ``stem_stride * 2 ** (levels - 1)``: the ``cpu`` preset patchifies
by 4 and has 3 levels (32x64, 16x32, 8x16); the ``gpu`` preset starts at full resolution
with 5 levels, as taming does.

The quantizer returns taming's triple ``(quantized, loss, info)`` with ``info`` a
:class:`VQInfo` (perplexity, indices, codes used in the batch) and offers
``get_codebook_entry(indices, shape)``, so quantizer variants are drop-in replacements.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from models.vqvae_config import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointHashError,
    CheckpointMismatchError,
    TokenizerError,
    VQVAEConfig,
)
from pipelines.contracts.fsutil import sha256_file
from pipelines.contracts.schema import FRAME_CHANNELS, FRAME_HEIGHT, FRAME_WIDTH

__all__ = [
    "RATIO_EPS", "AttnBlock", "Decoder", "EMAVectorQuantizer", "Encoder", "IndexDecoder", "IndexEncoder",
    "ReconMetrics", "ResBlock", "VQInfo", "VQVAE", "check_config", "checkpoint_bytes", "export_torchscript",
    "load_checkpoint", "prepare_frames", "read_checkpoint", "reconstruction_loss", "save_checkpoint", "to_frames",
    "to_model", "write_atomic",
]

# ---------------------------------------------------------------- input preparation


def prepare_frames(images, horizon_frac: float = 0.45) -> np.ndarray:
    """Any image(s) -> uint8 (B, 128, 256, 3) RGB tokenizer frames.

    Accepts one image or a batch: (H, W) grey, (H, W, 1) grey, (H, W, 3) RGB, (H, W, 4)
    RGBA (alpha dropped), or (B, H, W[, C]) / a list of such (a 3-D array whose last axis
    has 1, 3 or 4 entries is one image). uint8 values, or floats in [0, 1] (NaN -> 0).
    Grey is repeated to three channels. Frames that are not 128x256 are resized and
    cropped by the DESIGN rule (:func:`autolabel.frames.crop_plan` with the principal
    point at the image centre and unknown pitch: scale to cover 256x128, centre the
    columns, put the image's middle row at ``horizon_frac`` of the height). Never
    squashes. Raises :class:`TokenizerError` for other layouts or dtypes.
    """
    from autolabel.frames import apply_crop, crop_plan

    if isinstance(images, (list, tuple)):
        return np.concatenate([prepare_frames(im, horizon_frac) for im in images]) if images else \
            np.zeros((0, FRAME_HEIGHT, FRAME_WIDTH, 3), np.uint8)
    a = np.asarray(images)
    if a.ndim == 2 or (a.ndim == 3 and a.shape[-1] in (1, 3, 4) and a.shape[0] > 4):
        a = a[None]
    if a.ndim == 3:  # (B, H, W) grey batch
        a = a[..., None]
    if a.ndim != 4 or a.shape[-1] not in (1, 3, 4):
        raise TokenizerError(f"images of shape {tuple(a.shape)}: expected (H, W), (H, W, C) or "
                             "(B, H, W[, C]) with C in 1, 3, 4")
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise TokenizerError(f"images of dtype {a.dtype}: expected uint8 or float in [0, 1]")
        a = np.clip(np.nan_to_num(a, nan=0.0) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    elif a.shape[-1] == 4:
        a = a[..., :3]
    b, h, w = a.shape[:3]
    if (h, w) == (FRAME_HEIGHT, FRAME_WIDTH):
        return np.ascontiguousarray(a)
    plan = crop_plan(w, h, fy=float(max(h, w)), cy=(h - 1) / 2.0, pitch_rad=None,
                     horizon_frac=horizon_frac)
    return np.stack([apply_crop(np.ascontiguousarray(a[i]), plan) for i in range(b)])


def to_model(frames_u8: np.ndarray) -> torch.Tensor:
    """uint8 (B, 128, 256, 3) -> float32 (B, 3, 128, 256) in [-1, 1] (schema.frame_to_model)."""
    x = torch.from_numpy(np.array(frames_u8, dtype=np.uint8, copy=True)).permute(0, 3, 1, 2).float()
    return x / 127.5 - 1.0


def to_frames(x: torch.Tensor) -> np.ndarray:
    """float (B, 3, 128, 256) in [-1, 1] -> uint8 (B, 128, 256, 3), clipped and rounded."""
    y = ((x.detach().float().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
    return y.permute(0, 2, 3, 1).cpu().numpy()


# ---------------------------------------------------------------- building blocks


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    g = math.gcd(channels, groups)
    return nn.GroupNorm(g, channels, eps=1e-6)


class ResBlock(nn.Module):
    """GroupNorm, SiLU, 3x3 conv, twice, plus the (1x1-projected) input."""

    def __init__(self, cin: int, cout: int, groups: int):
        super().__init__()
        self.norm1 = _norm(cin, groups)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2 = _norm(cout, groups)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class AttnBlock(nn.Module):
    """Single-head self-attention over the H*W positions, residual ('b c h w -> b (h w) c')."""

    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.norm = _norm(channels, groups)
        self.qkv = nn.Conv2d(channels, 3 * channels, 1)
        self.proj = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        q, k, v = self.qkv(self.norm(x)).reshape(b, 3, c, h * w).transpose(2, 3).unbind(1)  # b (h w) c
        y = F.scaled_dot_product_attention(q, k, v)
        return x + self.proj(y.transpose(1, 2).reshape(b, c, h, w))


class Encoder(nn.Module):
    """(B, 3, 128, 256) -> (B, code_dim, grid_h, grid_w), not yet quantized."""

    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        ws, g, s = cfg.level_widths, cfg.norm_groups, cfg.stem_stride
        self.stem = nn.Conv2d(FRAME_CHANNELS, ws[0], s, stride=s) if s > 1 else \
            nn.Conv2d(FRAME_CHANNELS, ws[0], 3, padding=1)
        layers: list[nn.Module] = []
        for i, w in enumerate(ws):
            layers += [ResBlock(w, w, g) for _ in range(cfg.res_blocks)]
            if i + 1 < len(ws):
                layers.append(nn.Conv2d(w, ws[i + 1], 3, stride=2, padding=1))
        if cfg.attention:
            layers.append(AttnBlock(ws[-1], g))
        layers += [ResBlock(ws[-1], ws[-1], g), _norm(ws[-1], g), nn.SiLU(), nn.Conv2d(ws[-1], cfg.code_dim, 1)]
        self.body = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.stem(x))


class Decoder(nn.Module):
    """(B, code_dim, grid_h, grid_w) -> (B, 3, 128, 256), unbounded (clip for display)."""

    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        ws, g, s = cfg.level_widths, cfg.norm_groups, cfg.stem_stride
        layers: list[nn.Module] = [nn.Conv2d(cfg.code_dim, ws[-1], 3, padding=1), ResBlock(ws[-1], ws[-1], g)]
        if cfg.attention:
            layers.append(AttnBlock(ws[-1], g))
        for i in range(len(ws) - 1, -1, -1):
            layers += [ResBlock(ws[i], ws[i], g) for _ in range(cfg.res_blocks)]
            if i > 0:
                layers += [nn.Upsample(scale_factor=2.0, mode="nearest"), nn.Conv2d(ws[i], ws[i - 1], 3, padding=1)]
        layers += [_norm(ws[0], g), nn.SiLU()]
        if s > 1:
            layers += [nn.Conv2d(ws[0], FRAME_CHANNELS * s * s, 3, padding=1), nn.PixelShuffle(s)]
        else:
            layers.append(nn.Conv2d(ws[0], FRAME_CHANNELS, 3, padding=1))
        self.body = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.body(z)


# ---------------------------------------------------------------- the quantizer


class VQInfo(NamedTuple):
    """What a quantizer reports besides the quantized tensor and its loss."""

    perplexity: torch.Tensor  # scalar: exp(entropy) of the batch's code histogram
    indices: torch.Tensor  # (B, H, W) int64 code indices
    used: torch.Tensor  # scalar int64: distinct codes in the batch


class EMAVectorQuantizer(nn.Module):
    """Nearest-neighbour vector quantizer with an EMA codebook and dead-code restarts.

    ``forward(z)``: z (B, D, H, W) -> ``(z_q, loss, info)`` with z_q (B, D, H, W) carrying
    the straight-through gradient (``z + (e - z).detach()``), ``loss = beta * |z - sg(e)|²``
    (the commitment term; the codebook itself is not trained by gradients) and ``info`` a
    :class:`VQInfo`. In training mode it also

    - initialises the codebook from the first batch's vectors (data-dependent init);
    - updates the codebook by exponential moving averages of the assigned vectors'
      counts ``N_k`` and sums ``m_k`` (decay ``ema_decay``; Laplace-smoothed counts, so
      ``e_k = m_k / N_k``) — van den Oord et al. 2017, appendix;
    - restarts dead codes: every code whose EMA count is below ``dead_code_threshold``
      (vectors per step) is moved onto a random vector of the current batch, with its
      EMA state reset to that vector at the threshold count (Jukebox-style). Random
      draws use ``generator`` when given, so a resumed training draws the same codes.

    ``weights`` (B, H, W), optional: per-vector importance (the mean importance of each
    token's pixels). The EMA then runs a *weighted* k-means (counts and sums weighted,
    restart vectors drawn with probability proportional to weight), so the codebook's
    capacity goes where the importance map says; gradients are unaffected.
    """

    def __init__(self, codebook_size: int, code_dim: int, beta: float = 0.25, decay: float = 0.99,
                 eps: float = 1e-5, dead_code_threshold: float = 0.25):
        super().__init__()
        self.codebook_size, self.code_dim = codebook_size, code_dim
        self.beta, self.decay, self.eps, self.threshold = beta, decay, eps, dead_code_threshold
        self.register_buffer("embedding", torch.zeros(codebook_size, code_dim))
        self.register_buffer("cluster_size", torch.zeros(codebook_size))
        self.register_buffer("embed_sum", torch.zeros(codebook_size, code_dim))
        self.register_buffer("initialised", torch.tensor(False))
        self.register_buffer("restarts", torch.tensor(0, dtype=torch.int64))

    def nearest(self, flat: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N,) int64 indices of the nearest codebook vectors (squared L2)."""
        e = self.embedding
        d = flat.pow(2).sum(1, keepdim=True) - 2.0 * flat @ e.t() + e.pow(2).sum(1)[None]
        return d.argmin(1)

    @torch.no_grad()
    def _init_from(self, flat: torch.Tensor, generator: torch.Generator | None) -> None:
        n = flat.shape[0]
        pick = torch.randperm(n, generator=generator)[: self.codebook_size] if n >= self.codebook_size else \
            torch.randint(n, (self.codebook_size,), generator=generator)
        e = flat[pick].clone()
        if n < self.codebook_size:  # repeated vectors: spread them a little
            e += 1e-3 * flat.std() * torch.randn(e.shape, generator=generator)
        self.embedding.copy_(e)
        self.embed_sum.copy_(e * self.threshold)
        self.cluster_size.fill_(self.threshold)
        self.initialised.fill_(True)

    @torch.no_grad()
    def _ema_update(self, flat: torch.Tensor, idx: torch.Tensor, generator: torch.Generator | None,
                    w: torch.Tensor | None = None) -> None:
        onehot = F.one_hot(idx, self.codebook_size).type(flat.dtype)  # (N, K)
        if w is not None:
            onehot = onehot * w[:, None]
        self.cluster_size.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
        self.embed_sum.mul_(self.decay).add_(onehot.t() @ flat, alpha=1 - self.decay)
        n = self.cluster_size.sum()
        smoothed = (self.cluster_size + self.eps) / (n + self.codebook_size * self.eps) * n
        self.embedding.copy_(self.embed_sum / smoothed[:, None])
        dead = self.cluster_size < self.threshold
        k = int(dead.sum())
        if k:
            pick = torch.randint(flat.shape[0], (k,), generator=generator) if w is None else \
                torch.multinomial(w.clamp_min(1e-6), k, replacement=True, generator=generator)
            new = flat[pick]
            self.embedding[dead] = new
            self.embed_sum[dead] = new * self.threshold
            self.cluster_size[dead] = self.threshold
            self.restarts += k

    def forward(self, z: torch.Tensor, generator: torch.Generator | None = None,
                weights: torch.Tensor | None = None):
        b, d, h, w = z.shape
        flat = z.permute(0, 2, 3, 1).reshape(-1, d)  # 'b d h w -> (b h w) d'
        if self.training and not bool(self.initialised):
            self._init_from(flat.detach(), generator)
        idx = self.nearest(flat.detach())
        e = F.embedding(idx, self.embedding)
        loss = self.beta * F.mse_loss(flat, e.detach())
        if self.training:
            wflat = None if weights is None else weights.reshape(-1).to(flat.dtype)
            self._ema_update(flat.detach(), idx, generator, wflat)
        q = flat + (e - flat).detach()
        z_q = q.reshape(b, h, w, d).permute(0, 3, 1, 2)  # '(b h w) d -> b d h w'
        counts = torch.bincount(idx, minlength=self.codebook_size).float()
        p = counts / counts.sum()
        perplexity = torch.exp(-(p * torch.log(p + 1e-10)).sum())
        return z_q, loss, VQInfo(perplexity, idx.reshape(b, h, w), (counts > 0).sum())

    def get_codebook_entry(self, indices: torch.Tensor, shape: tuple[int, ...] | None = None) -> torch.Tensor:
        """Codebook vectors of ``indices`` as (B, D, H, W).

        ``indices``: (B, H, W) or (B, H*W) / flat with ``shape`` = (B, H, W) or, as in
        taming, (B, H, W, D).
        """
        idx = indices.long()
        if shape is not None:
            if len(shape) == 4 and shape[3] != self.code_dim:
                raise TokenizerError(f"shape {tuple(shape)}: last dimension must be code_dim={self.code_dim}")
            idx = idx.reshape(shape[0], shape[1], shape[2])
        if idx.dim() != 3:
            raise TokenizerError(f"indices of shape {tuple(indices.shape)}: expected (B, H, W) or a shape")
        return F.embedding(idx, self.embedding).permute(0, 3, 1, 2)


# ---------------------------------------------------------------- the model


class VQVAE(nn.Module):
    """Encoder, EMA quantizer, decoder. See the module docstring for shapes."""

    def __init__(self, cfg: VQVAEConfig | None = None):
        super().__init__()
        self.cfg = cfg or VQVAEConfig()
        self.encoder = Encoder(self.cfg)
        self.quantizer = EMAVectorQuantizer(self.cfg.codebook_size, self.cfg.code_dim, self.cfg.beta,
                                            self.cfg.ema_decay, self.cfg.ema_eps, self.cfg.dead_code_threshold)
        self.decoder = Decoder(self.cfg)

    def _check(self, x: torch.Tensor) -> None:
        if x.dim() != 4 or tuple(x.shape[1:]) != (FRAME_CHANNELS, FRAME_HEIGHT, FRAME_WIDTH):
            raise TokenizerError(f"tokenizer input of shape {tuple(x.shape)}: expected (B, 3, 128, 256) in "
                                 "[-1, 1]; use models.vqvae.prepare_frames for other images")

    def encode(self, x: torch.Tensor, generator: torch.Generator | None = None,
               weights: torch.Tensor | None = None):
        """x (B, 3, 128, 256) -> (z_q (B, D, gh, gw), commitment loss, VQInfo).

        ``weights``: optional (B, 128, 256) importance maps; their means over each token's
        pixels weight the codebook's EMA updates (training only).
        """
        self._check(x)
        tw = None
        if weights is not None:
            k = self.cfg.downsample
            tw = F.avg_pool2d(weights[:, None].float(), k, k)[:, 0]  # (B, gh, gw)
        return self.quantizer(self.encoder(x), generator, tw)

    def decode(self, z_q: torch.Tensor) -> torch.Tensor:
        """Quantised latents ``z_q`` (B, D, grid_h, grid_w) → frames (B, 3, 128, 256) in the model
        range, about [-1, 1], not clipped (:func:`pipelines.contracts.schema.model_to_frame` clips and makes uint8)."""
        return self.decoder(z_q)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None,
                weights: torch.Tensor | None = None):
        """x -> (reconstruction (B, 3, 128, 256), commitment loss, VQInfo); see :meth:`encode`."""
        z_q, loss, info = self.encode(x, generator, weights)
        return self.decode(z_q), loss, info

    @torch.no_grad()
    def encode_indices(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3, 128, 256) -> tokens (B, T) int64, row-major over the grid."""
        self._check(x)
        z = self.encoder(x)
        b, d, h, w = z.shape
        return self.quantizer.nearest(z.permute(0, 2, 3, 1).reshape(-1, d)).reshape(b, h * w)

    @torch.no_grad()
    def decode_indices(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, T) -> reconstruction (B, 3, 128, 256), unclipped."""
        gh, gw = self.cfg.grid
        if tokens.dim() != 2 or tokens.shape[1] != gh * gw:
            raise TokenizerError(f"tokens of shape {tuple(tokens.shape)}: expected (B, {gh * gw})")
        if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= self.cfg.codebook_size):
            raise TokenizerError(f"token ids outside [0, {self.cfg.codebook_size})")
        return self.decoder(self.quantizer.get_codebook_entry(tokens, (tokens.shape[0], gh, gw)))


# ---------------------------------------------------------------- the loss


def reconstruction_loss(x: torch.Tensor, x_hat: torch.Tensor, weights: torch.Tensor | None = None,
                        gradient_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Importance-weighted squared error (+ an optional image-gradient term).

    ``x``, ``x_hat``: (B, 3, H, W); ``weights``: (B, H, W) importance maps in [0, 1] or
    None (plain mean). ``mse = Σ w e² / Σ w`` with e² the channel-mean squared error per
    pixel, the training counterpart of the masked RMSE metric. The gradient term is the
    same weighted mean of |∂x - ∂x̂| over horizontal and vertical finite differences
    (sharper edges). Returns (loss, {"mse": .., "grad": ..}).
    """
    e2 = (x - x_hat).pow(2).mean(1)
    w = torch.ones_like(e2) if weights is None else weights.to(e2.dtype)
    wsum = w.sum().clamp_min(1e-8)
    mse = (w * e2).sum() / wsum
    parts = {"mse": float(mse.detach())}
    loss = mse
    if gradient_weight > 0:
        gx = ((x[..., :, 1:] - x[..., :, :-1]) - (x_hat[..., :, 1:] - x_hat[..., :, :-1])).abs().mean(1)
        gy = ((x[..., 1:, :] - x[..., :-1, :]) - (x_hat[..., 1:, :] - x_hat[..., :-1, :])).abs().mean(1)
        g = (w[..., :, 1:] * gx).sum() / w[..., :, 1:].sum().clamp_min(1e-8) + \
            (w[..., 1:, :] * gy).sum() / w[..., 1:, :].sum().clamp_min(1e-8)
        loss = loss + gradient_weight * g
        parts["grad"] = float(g.detach())
    return loss, parts


# ---------------------------------------------------------------- checkpoints


def checkpoint_bytes(model: VQVAE, meta: dict | None = None) -> bytes:
    """The checkpoint file's bytes: {format, version, config, state_dict, meta}.

    Saved through an in-memory buffer so the bytes do not depend on the file name
    (torch.save names the zip's entries after the file), and with the config and meta as
    canonical JSON text (pickle's bytes depend on which equal objects are shared), so the
    same weights and meta give the same sha256 however they were produced (e.g. resumed).
    """
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                "config": json.dumps(model.cfg.to_dict(), sort_keys=True),
                "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                "meta": json.dumps(meta or {}, sort_keys=True, default=float)}, buf)
    return buf.getvalue()


def write_atomic(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def save_checkpoint(model: VQVAE, path: str | Path, meta: dict | None = None) -> str:
    """Write the checkpoint atomically to ``path``; returns its sha256 (hex)."""
    data = checkpoint_bytes(model, meta)
    write_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def read_checkpoint(path: str | Path, sha256: str | None = None) -> dict:
    """The checkpoint dict of ``path``, verified against ``sha256`` when given."""
    path = Path(path)
    if not path.is_file():
        raise TokenizerError(f"tokenizer checkpoint {path} does not exist")
    if sha256 is not None:
        got = sha256_file(path)
        if got.lower() != sha256.strip().lower():
            raise CheckpointHashError(f"tokenizer checkpoint {path} has sha256 {got}, but the config pins "
                                      f"{sha256}; pin the right file or fix tokenizer.sha256")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a corrupt file here
        raise TokenizerError(f"tokenizer checkpoint {path} cannot be read ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        what = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise TokenizerError(f"{path} is not a d3nav VQ-VAE checkpoint (found {what!r}, expected {CHECKPOINT_FORMAT!r})")
    if int(ck.get("version", 0)) > CHECKPOINT_VERSION:
        raise TokenizerError(f"{path} is a version {ck['version']} checkpoint; this code reads up to {CHECKPOINT_VERSION}")
    for k in ("config", "meta"):
        if isinstance(ck.get(k), str):
            ck[k] = json.loads(ck[k])
    return ck


def check_config(found: VQVAEConfig, expected: VQVAEConfig, path: str | Path) -> None:
    """Raise :class:`CheckpointMismatchError` naming both configs when they differ."""
    if found != expected:
        diff = {k: (getattr(found, k), getattr(expected, k)) for k in found.to_dict()
                if getattr(found, k) != getattr(expected, k)}
        raise CheckpointMismatchError(
            f"tokenizer checkpoint {path} was made for variant {found.variant} config {found.describe()}, "
            f"but the build asks for variant {expected.variant} config {expected.describe()} "
            f"(differences checkpoint vs asked: {diff})")


def load_checkpoint(path: str | Path, sha256: str | None = None,
                    expect: VQVAEConfig | None = None) -> tuple[VQVAE, dict]:
    """(model in eval mode, meta) from a checkpoint; verifies the hash and the config."""
    ck = read_checkpoint(path, sha256)
    cfg = VQVAEConfig.from_dict(ck["config"])
    if expect is not None:
        check_config(cfg, expect, path)
    model = VQVAE(cfg)
    model.load_state_dict(ck["state_dict"])
    return model.eval(), dict(ck.get("meta") or {})


# ---------------------------------------------------------------- export


class IndexEncoder(nn.Module):
    """Export wrapper: x (B, 3, 128, 256) in [-1, 1] -> tokens (B, T) int64."""

    def __init__(self, model: VQVAE):
        super().__init__()
        self.encoder = model.encoder
        self.register_buffer("embedding", model.quantizer.embedding.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.encoder(x)
        b, d, h, w = z.shape
        flat = z.permute(0, 2, 3, 1).reshape(-1, d)
        e = self.embedding
        dist = flat.pow(2).sum(1, keepdim=True) - 2.0 * flat @ e.t() + e.pow(2).sum(1)[None]
        return dist.argmin(1).reshape(b, h * w)


class IndexDecoder(nn.Module):
    """Export wrapper: tokens (B, T) int64 -> reconstruction (B, 3, 128, 256), clipped to [-1, 1]."""

    def __init__(self, model: VQVAE):
        super().__init__()
        self.decoder = model.decoder
        self.register_buffer("embedding", model.quantizer.embedding.detach().clone())
        self.gh, self.gw = model.cfg.grid

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        z = F.embedding(tokens, self.embedding).reshape(b, self.gh, self.gw, -1).permute(0, 3, 1, 2)
        return self.decoder(z).clamp(-1.0, 1.0)


def export_torchscript(model: VQVAE, out_dir: str | Path) -> dict[str, Path]:
    """Trace the encoder (image -> tokens) and decoder (tokens -> image) to TorchScript.

    Writes ``encoder.ts`` and ``decoder.ts`` (``torch.jit.load``-able without this
    package; ONNX is not installed here). Returns their paths.
    """
    import warnings

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    x = torch.zeros(2, FRAME_CHANNELS, FRAME_HEIGHT, FRAME_WIDTH)
    t = torch.zeros(2, model.cfg.tokens, dtype=torch.int64)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        enc = torch.jit.trace(IndexEncoder(model).eval(), x, check_trace=False)
        dec = torch.jit.trace(IndexDecoder(model).eval(), t, check_trace=False)
        paths = {"encoder": out / "encoder.ts", "decoder": out / "decoder.ts"}
        torch.jit.save(enc, str(paths["encoder"]))
        torch.jit.save(dec, str(paths["decoder"]))
    return paths


# ---------------------------------------------------------------- metrics

# Epsilon added to [0, 1] intensities before the ratio metrics a1/a2/a3, so black pixels
# do not make every ratio infinite: 0.02 is about 5 grey levels of an 8-bit image.
RATIO_EPS = 0.02


class ReconMetrics:
    """Accumulates reconstruction metrics over batches of uint8 frames.

    Per pixel, on intensities in [0, 1] (uint8 / 255), errors averaged over the 3 channels:

    - ``rmse``: sqrt(mean e²) over all pixels;
    - ``masked_rmse``: sqrt(Σ w e² / Σ w), w the importance map (DESIGN.md), when given;
    - ``a1``/``a2``/``a3``: fraction of (pixel, channel) values with
      max((g+ε)/(p+ε), (p+ε)/(g+ε)) < 1.25^i, ε = :data:`RATIO_EPS` (the paper's Table 2);
    - ``abs_rel`` / ``sq_rel``: mean of |p−g| / (g+ε) and (p−g)² / (g+ε) over (pixel,
      channel) values (the paper's Table 3 columns, on intensities);
    - ``psnr``: mean over frames of 10 log10(1 / mse_frame) dB (a perfect frame counts
      as 100 dB);
    - ``codebook_usage``: fraction of the codebook's codes that occur at least once;
      ``perplexity``: exp(entropy) of the code histogram (when tokens are given).
    """

    def __init__(self, codebook_size: int | None = None):
        self.k = codebook_size
        self.sq = 0.0
        self.n = 0
        self.wsq = 0.0
        self.wsum = 0.0
        self.ratio_hits = np.zeros(3)
        self.ratio_n = 0
        self.abs_rel = 0.0
        self.sq_rel = 0.0
        self.psnr: list[float] = []
        self.counts = np.zeros(codebook_size or 1, np.int64)

    def add(self, gt_u8: np.ndarray, pred_u8: np.ndarray, weights: np.ndarray | None = None,
            tokens: np.ndarray | None = None) -> None:
        """gt/pred uint8 (B, H, W, 3); weights (B, H, W) in [0, 1]; tokens (B, T) ints."""
        g = np.asarray(gt_u8, np.float32) / 255.0
        p = np.asarray(pred_u8, np.float32) / 255.0
        if g.shape != p.shape:
            raise TokenizerError(f"ground truth {g.shape} and reconstruction {p.shape} differ in shape")
        e2 = ((g - p) ** 2).mean(-1)  # (B, H, W)
        self.sq += float(e2.sum(dtype=np.float64))
        self.n += e2.size
        if weights is not None:
            w = np.asarray(weights, np.float32)
            self.wsq += float((w * e2).sum(dtype=np.float64))
            self.wsum += float(w.sum(dtype=np.float64))
        r = np.maximum((g + RATIO_EPS) / (p + RATIO_EPS), (p + RATIO_EPS) / (g + RATIO_EPS))
        for i in range(3):
            self.ratio_hits[i] += float((r < 1.25 ** (i + 1)).sum())
        self.ratio_n += r.size
        self.abs_rel += float((np.abs(p - g) / (g + RATIO_EPS)).sum(dtype=np.float64))
        self.sq_rel += float((((p - g) ** 2) / (g + RATIO_EPS)).sum(dtype=np.float64))
        mse_f = e2.reshape(len(e2), -1).mean(1)
        self.psnr += [100.0 if m <= 1e-10 else float(10 * np.log10(1.0 / m)) for m in mse_f]
        if tokens is not None and self.k:
            self.counts += np.bincount(np.asarray(tokens).ravel().astype(np.int64), minlength=self.k)[: self.k]

    def result(self) -> dict[str, float]:
        out = {"frames": len(self.psnr), "rmse": math.sqrt(self.sq / max(self.n, 1)),
               "psnr": float(np.mean(self.psnr)) if self.psnr else float("nan")}
        if self.wsum > 0:
            out["masked_rmse"] = math.sqrt(self.wsq / self.wsum)
        for i in range(3):
            out[f"a{i + 1}"] = float(self.ratio_hits[i] / max(self.ratio_n, 1))
        out["abs_rel"] = self.abs_rel / max(self.ratio_n, 1)
        out["sq_rel"] = self.sq_rel / max(self.ratio_n, 1)
        if self.k and self.counts.sum():
            p = self.counts / self.counts.sum()
            nz = p[p > 0]
            out["codebook_usage"] = float((self.counts > 0).mean())
            out["perplexity"] = float(np.exp(-(nz * np.log(nz)).sum()))
        return out
