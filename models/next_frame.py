"""Next-frame metrics of the world model, on the tokenizer's side: the tokenizer checked
against the dataset, decoding tokens to images, PSNR / RMSE of decoded frames, the
first output frame generated and compared with copying the last input frame, and the
Figure-4 grid PNG.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from models.eval_windows import EvalWindows, batched
from models.gpt import WorldModelError

log = logging.getLogger(__name__)


class TokenizerMismatchError(WorldModelError):
    """The tokenizer given for decoding is not the one the dataset was encoded with."""


# ---------------------------------------------------------------- frame metrics


def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 2.0) -> float:
    """PSNR in dB of images in [-1, 1] (``data_range`` = 2); inf when equal."""
    mse = float(np.mean((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(data_range ** 2 / mse)


def predicted_frame_psnr(pred_tokens: np.ndarray, target: np.ndarray,
                         decode: Callable[[np.ndarray], np.ndarray]) -> dict:
    """PSNR of decoded predicted frames against decoded ground-truth tokens (or frames).

    ``pred_tokens``: (B, T); ``target``: (B, T) tokens (decoded too, so the figure
    measures the world model, not the tokenizer) or (B, 3, H, W) frames in [-1, 1];
    ``decode(tokens (B, T)) -> images (B, 3, H, W)`` in [-1, 1] (the tokenizer's
    decoder). Returns mean and per-frame PSNR.
    """
    pred_img = np.asarray(decode(np.asarray(pred_tokens)))
    tgt = np.asarray(target)
    tgt_img = np.asarray(decode(tgt)) if tgt.ndim == 2 else tgt
    if pred_img.shape != tgt_img.shape:
        raise WorldModelError(f"decoded predictions {pred_img.shape} vs targets {tgt_img.shape}")
    per = [psnr(p, t) for p, t in zip(pred_img, tgt_img, strict=True)]
    finite = [x for x in per if math.isfinite(x)]
    return {"psnr": float(np.mean(finite)) if finite else float("inf"), "per_frame": per}


# ---------------------------------------------------------------- tokenizer


def load_tokenizer(path: str | Path, info: dict, info_path: Path):
    """The VQ-VAE of ``path``, checked against the dataset: sha256 (``info["tokenizer"]``),
    codebook size V_img and tokens per frame T. Raises :class:`TokenizerMismatchError`."""
    from models.vqvae import load_checkpoint
    from pipelines.contracts.fsutil import sha256_file

    path = Path(path)
    if not path.is_file():
        raise TokenizerMismatchError(f"tokenizer checkpoint {path} does not exist")
    want = (info.get("tokenizer") or {}).get("sha256")
    got = sha256_file(path)
    if want and got != want.lower():
        raise TokenizerMismatchError(f"tokenizer checkpoint {path} has sha256 {got}, but {info_path} says the dataset "
                                     f"was encoded with {want}: its decoder would not invert these tokens")
    if not want:
        log.warning("%s names no tokenizer sha256: %s is used unverified", info_path, path)
    model, _ = load_checkpoint(path, got)
    if model.cfg.codebook_size != int(info["V_img"]) or model.cfg.tokens != int(info["T"]):
        raise TokenizerMismatchError(f"tokenizer {path} has codebook {model.cfg.codebook_size} and T="
                                     f"{model.cfg.tokens}, {info_path} says V_img={info['V_img']}, T={info['T']}")
    return model


def decode_tokens(tokenizer, tokens: np.ndarray, batch: int = 32) -> np.ndarray:
    """(B, T) image tokens → (B, 3, 128, 256) float32 images in [-1, 1] (clipped)."""
    import torch

    out = []
    with torch.no_grad():
        for a in range(0, len(tokens), batch):
            x = torch.from_numpy(np.asarray(tokens[a:a + batch], dtype=np.int64))
            out.append(tokenizer.decode_indices(x).clamp(-1, 1).numpy())
    return np.concatenate(out) if out else np.zeros((0, 3, 128, 256), np.float32)


def image_errors(pred: np.ndarray, target: np.ndarray) -> dict:
    """PSNR (dB, per frame then averaged over frames with a finite value) and RMSE of
    intensities in [0, 1] between images (B, 3, H, W) in [-1, 1]; ``table3``: the
    paper's Table 3 columns (Abs Rel, Sq Rel, RMSE, a1-a3 of
    :class:`models.vqvae.ReconMetrics`, on the images as 8-bit intensities)."""
    from models.vqvae import ReconMetrics

    per = [psnr(a, b) for a, b in zip(pred, target, strict=True)]
    finite = [x for x in per if math.isfinite(x)]
    rmse = [float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2))) / 2.0 for a, b in zip(pred, target,
                                                                                                    strict=True)]
    out = {"psnr_db": float(np.mean(finite)) if finite else None, "rmse": float(np.mean(rmse)) if rmse else None,
           "identical_frames": int(len(per) - len(finite))}
    if len(pred):
        def u8(x: np.ndarray) -> np.ndarray:  # (B, 3, H, W) in [-1, 1] -> (B, H, W, 3) uint8
            return np.clip(np.rint((np.asarray(x, np.float32) + 1.0) * 127.5), 0, 255).astype(np.uint8).transpose(
                0, 2, 3, 1)

        acc = ReconMetrics()
        acc.add(u8(target), u8(pred))
        r = acc.result()
        out["table3"] = {k: r[k] for k in ("abs_rel", "sq_rel", "rmse", "a1", "a2", "a3")}
    return out


def write_figure(path: str | Path, inputs: np.ndarray, pred: np.ndarray, truth: np.ndarray,
                 labels: list[str], row_labels: list[str] | None = None) -> Path:
    """A Figure-4 style grid PNG: one row per window, the input frames, the predicted next
    frame and the ground truth. ``inputs`` (R, n_in, 3, H, W), ``pred`` / ``truth``
    (R, 3, H, W), all in [-1, 1]; ``labels``: the column titles."""
    from PIL import Image, ImageDraw

    tiles = np.concatenate([inputs, pred[:, None], truth[:, None]], axis=1)  # (R, C, 3, H, W)
    r, c, _, h, w = tiles.shape
    if len(labels) != c:
        raise WorldModelError(f"{len(labels)} column labels for {c} columns")
    head, gap = 16, 2
    canvas = Image.new("RGB", (c * (w + gap) - gap, head + r * (h + gap) - gap), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for j, text in enumerate(labels):
        draw.text((j * (w + gap) + 4, 2), text, fill=(0, 0, 0))
    for i in range(r):
        for j in range(c):
            u8 = ((np.clip(tiles[i, j], -1, 1) + 1) * 127.5).round().astype(np.uint8).transpose(1, 2, 0)
            canvas.paste(Image.fromarray(u8), (j * (w + gap), head + i * (h + gap)))
        if row_labels:
            draw.text((4, head + i * (h + gap) + 2), row_labels[i], fill=(255, 255, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path


# ---------------------------------------------------------------- the next frame


def next_frame_metrics(model, win: EvalWindows, pred: np.ndarray, tokenizer, fps: float, batch_size: int = 32,
                       temperature: float = 0.0, top_k: int | None = None, seed: int = 0,
                       figure: str | Path | None = None, figure_windows: int = 4) -> tuple[dict, float]:
    """The first output frame generated after the input frames, BOS_TRAJ and the predicted
    template ``pred`` (W,), decoded and compared with the decoded ground truth, against
    copying the last (and the first) input frame; optionally the Figure-4 grid. Returns
    (metrics, seconds of generation)."""
    import torch

    from models.gpt_sample import sample_frames

    n, n_in = len(win), win.n_in
    prefix = win.context(pred)
    g = torch.Generator(device=prefix.device).manual_seed(seed)
    t0 = time.perf_counter()
    gen = batched(lambda x: sample_frames(model, x, 1, temperature=temperature, top_k=top_k, generator=g)[:, 0],
                   prefix, batch_size).cpu().numpy()
    gen_s = time.perf_counter() - t0
    gt_tok, last_tok, first_tok = (win.image_tokens[:, j] for j in (n_in, n_in - 1, 0))
    img_pred, img_gt, img_last = (decode_tokens(tokenizer, x, batch_size) for x in (gen, gt_tok, last_tok))
    dt = win.step / fps
    out = {
        "skipped": None, "horizon_s": dt,
        "sampling": "greedy" if temperature <= 0 else f"temperature {temperature}, top_k {top_k}",
        "target": "decoded ground-truth tokens of the first output frame",
        "real_frames": "not compared: the dataset's shards hold tokens, not RGB frames",
        "model": {**image_errors(img_pred, img_gt), "token_accuracy": float(np.mean(gen == gt_tok))},
        "copy_last": {**image_errors(img_last, img_gt), "token_accuracy": float(np.mean(last_tok == gt_tok))},
    }
    if n_in > 1:  # copying an older frame: how fast the scene changes
        out["copy_first"] = {**image_errors(decode_tokens(tokenizer, first_tok, batch_size), img_gt),
                             "token_accuracy": float(np.mean(first_tok == gt_tok)), "age_s": n_in * dt}
    if figure is not None:
        rows = np.unique(np.linspace(0, n - 1, max(1, min(figure_windows, n))).round().astype(np.int64))
        inputs = np.stack([decode_tokens(tokenizer, win.image_tokens[rows, j], batch_size) for j in range(n_in)], 1)
        labels = [f"input t{-(n_in - 1 - j) * dt:+.1f} s" if j < n_in - 1 else "input t" for j in range(n_in)]
        labels += [f"predicted t+{dt:.1f} s", f"ground truth t+{dt:.1f} s"]
        rl = [f"{win.recording[i]} #{win.frame[i]}" for i in rows]
        out["figure"] = str(write_figure(figure, inputs, img_pred[rows], img_gt[rows], labels, rl))
    return out, gen_s
