"""PointRend-style mask refinement (Kirillov et al., CVPR 2020) on top of Mask R-CNN.

Mask R-CNN predicts a coarse ``M x M`` (28x28) logit grid per box. PointRend
re-predicts only the points where that grid is uncertain, from fine-grained features:

*Inference* (:func:`subdivide`, "adaptive subdivision"): repeat until the grid is as
fine as the box in pixels (or ``max_size``): upsample the current logits 2x
bilinearly, take the ``num_points`` cells with the most uncertain logits
(uncertainty = ``-|logit|``) and overwrite them with the point head's prediction.

*Training* (:func:`training_points`, :func:`point_loss`): per positive box draw
``oversample * N`` random points, keep the ``importance * N`` most uncertain under
the coarse prediction plus ``(1 - importance) * N`` uniform ones, and train the point
head with BCE against the ground-truth mask sampled at those points.

Point features (:class:`PointHead`): the FPN's finest map P2 (stride 4) sampled
bilinearly at the point, the coarse logits of every class at the point (as in the
paper, concatenated again before every hidden layer), and a stride-1 cue the paper
does not need at 1024x2048 but we do at 512x256, where P2 (stride 4) is coarser than
the 28x28 grid on a 60 px object: the ``patch x patch`` RGB neighbourhood of the
point in the normalised image, embedded by one linear layer.

Coordinates: a point is ``(u, v)`` in ``[0, 1]^2`` relative to its box
``(x0, y0, x1, y1)``; its image position is ``(x0 + u (x1 - x0), y0 + v (y1 - y0))`` in
pixel-index coordinates (pixel ``i`` at ``i``, torchvision's ``roi_align(aligned=False)``
convention, which is how the coarse grid and its targets are defined). Coarse grid
cell ``j`` of ``S`` has its centre at ``u = (j + 0.5) / S``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class PointHeadConfig:
    # Hidden width and number of hidden layers of the point MLP (paper: 256 x 3).
    hidden: int = 128
    layers: int = 3
    # Side of the RGB neighbourhood (pixels) and its embedding width.
    patch: int = 5
    patch_channels: int = 32
    # Training: points per box, oversampling factor k and importance ratio beta (paper: 14^2, 3, 0.75).
    train_points: int = 196
    oversample: int = 3
    importance: float = 0.75
    # Inference: points re-predicted per subdivision step and the largest grid side.
    subdivision_points: int = 784
    max_size: int = 224


def grid_sample_points(maps: Tensor, xy: Tensor, mode: str = "bilinear") -> Tensor:
    """Sample ``maps`` (1, C, H, W) at pixel-index positions ``xy`` (P, 2) → (P, C).

    Pixel ``i`` sits at coordinate ``i`` (``align_corners=True``); outside → border value.
    """
    _, _, h, w = maps.shape
    g = torch.empty_like(xy)
    g[:, 0] = xy[:, 0] * (2.0 / max(w - 1, 1)) - 1.0
    g[:, 1] = xy[:, 1] * (2.0 / max(h - 1, 1)) - 1.0
    out = F.grid_sample(maps, g.view(1, 1, -1, 2), mode=mode, padding_mode="border", align_corners=True)
    return out[0, :, 0, :].t()


def sample_grid(grid: Tensor, uv: Tensor) -> Tensor:
    """Sample per-box grids ``grid`` (R, C, S, S) at box coordinates ``uv`` (R, P, 2) → (R, C, P).

    Cell ``j`` has its centre at ``(j + 0.5) / S`` (``align_corners=False``).
    """
    out = F.grid_sample(grid, (2.0 * uv - 1.0).unsqueeze(2), mode="bilinear",
                        padding_mode="border", align_corners=False)
    return out[..., 0]


def box_to_image(boxes: Tensor, uv: Tensor) -> Tensor:
    """Box coordinates ``uv`` (R, P, 2) of boxes (R, 4) → image positions (R, P, 2)."""
    x0, y0, x1, y1 = boxes[:, 0:1], boxes[:, 1:2], boxes[:, 2:3], boxes[:, 3:4]
    return torch.stack([x0 + uv[..., 0] * (x1 - x0), y0 + uv[..., 1] * (y1 - y0)], dim=-1)


class PointHead(nn.Module):
    """MLP that predicts mask logits of ``num_classes`` classes at points.

    Inputs per point: ``fine_channels`` P2 features, a ``patch x patch`` RGB neighbourhood
    and the ``num_classes`` coarse logits (re-concatenated before every layer).
    """

    def __init__(self, fine_channels: int, num_classes: int, cfg: PointHeadConfig = PointHeadConfig()):
        super().__init__()
        self.cfg = cfg
        self.num_classes = num_classes
        k = cfg.patch
        r = (k - 1) / 2.0
        offs = torch.linspace(-r, r, k)
        dy, dx = torch.meshgrid(offs, offs, indexing="ij")
        self.register_buffer("offsets", torch.stack([dx.reshape(-1), dy.reshape(-1)], 1), persistent=False)
        self.patch_embed = nn.Linear(3 * k * k, cfg.patch_channels)
        layers = []
        width = fine_channels + cfg.patch_channels
        for _ in range(cfg.layers):
            layers.append(nn.Linear(width + num_classes, cfg.hidden))
            width = cfg.hidden
        self.hidden = nn.ModuleList(layers)
        self.out = nn.Linear(width + num_classes, num_classes)
        nn.init.normal_(self.out.weight, std=0.001)
        nn.init.zeros_(self.out.bias)

    def point_features(self, p2: Tensor, image: Tensor, xy: Tensor, p2_scale: float) -> Tensor:
        """Fine features at image positions ``xy`` (P, 2) of one image → (P, C_fine + patch_channels).

        ``p2``: (1, C, h, w) FPN map with ``p2_scale`` = h / image height (1/4);
        ``image``: (1, 3, H, W) normalised image the detector saw.
        """
        f = grid_sample_points(p2, xy * p2_scale)
        n = xy.shape[0]
        pts = (xy[:, None, :] + self.offsets[None]).reshape(-1, 2)
        patch = grid_sample_points(image, pts).reshape(n, -1)  # (P, K*K*3), pixel-major
        return torch.cat([f, F.relu(self.patch_embed(patch))], dim=1)

    def forward(self, fine: Tensor, coarse: Tensor) -> Tensor:
        """``fine`` (P, C_f), ``coarse`` (P, num_classes) → logits (P, num_classes)."""
        x = fine
        for layer in self.hidden:
            x = F.relu(layer(torch.cat([x, coarse], dim=1)))
        return self.out(torch.cat([x, coarse], dim=1))

    def predict(self, p2: Tensor, image: Tensor, p2_scale: float, boxes: Tensor, uv: Tensor,
                coarse: Tensor) -> Tensor:
        """Logits at box points of one image: ``boxes`` (R, 4), ``uv`` (R, P, 2),
        ``coarse`` (R, num_classes, M, M) → (R, num_classes, P)."""
        r, p = uv.shape[:2]
        xy = box_to_image(boxes, uv).reshape(-1, 2)
        fine = self.point_features(p2, image, xy, p2_scale)
        c = sample_grid(coarse, uv).permute(0, 2, 1).reshape(r * p, -1)
        return self(fine, c).reshape(r, p, -1).permute(0, 2, 1)


def uncertainty(logits: Tensor) -> Tensor:
    """PointRend's uncertainty of a binary logit: ``-|logit|`` (highest at 0)."""
    return -logits.abs()


def training_points(coarse: Tensor, num_points: int, oversample: int, importance: float,
                    generator: torch.Generator | None = None) -> Tensor:
    """Importance-sampled training points of boxes with coarse logits (R, 1, M, M) → (R, N, 2).

    ``oversample * N`` uniform candidates, the ``importance * N`` most uncertain of them,
    then ``N - that`` fresh uniform points (the paper's k = 3, beta = 0.75).
    """
    r = coarse.shape[0]
    dev = coarse.device
    n_cand = max(num_points * oversample, num_points)
    cand = torch.rand(r, n_cand, 2, generator=generator, device=dev)
    n_imp = int(importance * num_points)
    n_rand = num_points - n_imp
    parts = []
    if n_imp > 0:
        unc = uncertainty(sample_grid(coarse, cand)[:, 0, :])  # (R, n_cand)
        idx = unc.topk(n_imp, dim=1).indices
        parts.append(torch.gather(cand, 1, idx[..., None].expand(-1, -1, 2)))
    if n_rand > 0:
        parts.append(torch.rand(r, n_rand, 2, generator=generator, device=dev))
    return torch.cat(parts, dim=1)


def point_labels(gt_masks: Tensor, boxes: Tensor, uv: Tensor) -> Tensor:
    """Ground truth at box points: ``gt_masks`` (R, H, W) the matched instance of each box,
    ``boxes`` (R, 4), ``uv`` (R, P, 2) → (R, P) float in {0, 1} (nearest pixel)."""
    xy = box_to_image(boxes, uv)
    h, w = gt_masks.shape[-2:]
    g = torch.stack([xy[..., 0] * (2.0 / max(w - 1, 1)) - 1.0, xy[..., 1] * (2.0 / max(h - 1, 1)) - 1.0], -1)
    out = F.grid_sample(gt_masks[:, None].float(), g.unsqueeze(2), mode="nearest",
                        padding_mode="zeros", align_corners=True)
    return out[:, 0, :, 0]


def point_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """Mean BCE of point logits (R, P) against labels (R, P); 0 without points."""
    if logits.numel() == 0:
        return logits.sum() * 0.0
    return F.binary_cross_entropy_with_logits(logits, labels)


def steps_needed(boxes: Tensor, coarse_size: int, max_size: int) -> Tensor:
    """Subdivision steps per box (R,): until the grid side ``coarse_size * 2^s`` reaches the
    larger box side in pixels, capped so that it does not exceed ``max_size``."""
    side = torch.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]).clamp(min=1.0)
    s = torch.ceil(torch.log2(side / coarse_size)).clamp(min=0)
    cap = max(0, int(math.floor(math.log2(max(max_size, coarse_size) / coarse_size))))
    return s.clamp(max=cap).to(torch.int64)


def subdivide(head: PointHead, p2: Tensor, image: Tensor, p2_scale: float, boxes: Tensor,
              labels: Tensor, coarse: Tensor, num_points: int, max_size: int) -> list[Tensor]:
    """Adaptive subdivision of one image's boxes → refined logits per box.

    ``boxes`` (R, 4) in the processed image, ``labels`` (R,) class index per box,
    ``coarse`` (R, num_classes, M, M). Returns a list of R tensors (S_r, S_r) with
    ``S_r = M * 2^steps_r`` (:func:`steps_needed`): the label's logits, refined.
    """
    r, _, m, _ = coarse.shape
    if r == 0:
        return []
    idx = torch.arange(r, device=coarse.device)
    current = coarse[idx, labels][:, None]  # (R, 1, M, M)
    steps = steps_needed(boxes, m, max_size)
    out: list[Tensor | None] = [None] * r
    for i in torch.nonzero(steps == 0).flatten().tolist():
        out[i] = current[i, 0]
    active = torch.nonzero(steps > 0).flatten()
    size = m
    step = 0
    while active.numel():
        step += 1
        size *= 2
        current = F.interpolate(current[active] if step == 1 else current, scale_factor=2,
                                mode="bilinear", align_corners=False)
        n = min(num_points, size * size)
        flat = uncertainty(current[:, 0].reshape(current.shape[0], -1))
        pick = flat.topk(n, dim=1).indices  # (A, n) cell index = row * size + col
        uv = torch.stack([(pick % size).float() + 0.5, (pick // size).float() + 0.5], -1) / size
        a = active
        pred = head.predict(p2, image, p2_scale, boxes[a], uv, coarse[a])  # (A, C, n)
        pred = pred[torch.arange(a.numel(), device=pred.device), labels[a]]  # (A, n)
        current = current.reshape(a.numel(), -1).scatter(1, pick, pred).reshape(a.numel(), 1, size, size)
        done = steps[a] == step
        for j in torch.nonzero(done).flatten().tolist():
            out[int(a[j])] = current[j, 0]
        keep = ~done
        active = a[keep]
        current = current[keep]
    return out  # type: ignore[return-value]
