"""The ``image_tokens`` stage (per recording): every frame as T integer tokens.

Inputs ``frames``, ``tokenizer``. Output ``image_tokens/``: ``tokens.npy`` uint16 (N, T), row-major over the grid, values in
[0, V_img); ``info.json`` ({T, V_img, grid, variant, tokenizer_sha256, frames}).
Metrics: reconstruction PSNR / RMSE / a1 on every ``eval_stride``-th frame, codebook
usage and perplexity of the recording's tokens. Encoding is a few hundred frames per
second on one core (batch 32), plus the reconstructions of the evaluated frames.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np

from pipelines.contracts.errors import D3navError
from pipelines.engine import Stage, StageResult
from pipelines.stages.ingest import FRAMES_FILE
from pipelines.stages.tokenizer import CHECKPOINT_FILE
from pipelines.stages.tokenizer import RUN_INFO as TOKENIZER_INFO

log = logging.getLogger(__name__)

# Files this stage writes.
RUN_INFO = "info.json"  # T, V_img, grid, variant, tokenizer_sha256, frames
IMAGE_TOKENS_FILE = "tokens.npy"  # uint16 (N, T) image tokens


@dataclass(frozen=True)
class ImageTokensConfig:
    batch_size: int = 32  # frames per encoder call (fixed: part of the determinism contract)
    eval_stride: int = 5  # reconstruction metrics on every n-th frame (0 = none)


class ImageTokens(Stage):
    """Encode every frame of a recording to T tokens."""

    name = "image_tokens"
    version = "1"
    inputs = ("frames", "tokenizer")
    outputs = ("image_tokens",)
    Config = ImageTokensConfig
    uses_torch = True
    description = "every frame encoded by the tokenizer to T codebook indices"

    def run(self, ctx) -> StageResult:
        import torch

        from models.tokenizer_train import reconstruct
        from models.vqvae import ReconMetrics, load_checkpoint, prepare_frames, to_model

        cfg: ImageTokensConfig = ctx.config
        tdir = ctx.input("tokenizer")
        tinfo = json.loads((tdir / TOKENIZER_INFO).read_text())
        model, _ = load_checkpoint(tdir / CHECKPOINT_FILE, tinfo["sha256"])
        mc = model.cfg
        if mc.codebook_size > 65536:
            raise D3navError(f"codebook of {mc.codebook_size} codes does not fit uint16 tokens")
        frames = np.load(ctx.input("frames") / FRAMES_FILE, mmap_mode="r")
        n = len(frames)
        out = ctx.output("image_tokens")
        tokens = np.lib.format.open_memmap(out / IMAGE_TOKENS_FILE, mode="w+", dtype=np.uint16, shape=(n, mc.tokens))
        acc = ReconMetrics(mc.codebook_size)
        b = max(1, cfg.batch_size)
        with torch.no_grad():
            for a in ctx.bar(range(0, n, b), total=(n + b - 1) // b, desc="encode", unit="batch"):
                batch = prepare_frames(np.asarray(frames[a:a + b]))
                t = model.encode_indices(to_model(batch)).numpy()
                tokens[a:a + len(t)] = t.astype(np.uint16)
                acc.counts += np.bincount(t.ravel(), minlength=mc.codebook_size)
        tokens.flush()
        del tokens
        metrics = {}
        if cfg.eval_stride > 0 and n:
            sel = np.arange(0, n, cfg.eval_stride)
            ev = prepare_frames(np.asarray(frames[sel]))
            _, rec = reconstruct(model, ev, b)
            acc.add(ev, rec)
        res = acc.result()
        metrics = {k: float(v) for k, v in res.items() if k != "frames" and (cfg.eval_stride > 0 or k in
                                                                             ("codebook_usage", "perplexity"))}
        info = {"T": mc.tokens, "V_img": mc.codebook_size, "grid": list(mc.grid), "variant": mc.variant,
                "tokenizer_sha256": tinfo["sha256"], "frames": n, "dtype": "uint16", "layout": "row-major (h w)"}
        (out / RUN_INFO).write_text(json.dumps(info, indent=1, sort_keys=True))
        return StageResult(counts={"frames": n, "tokens": n * mc.tokens}, metrics=metrics,
                           models={"tokenizer": tinfo["sha256"]})
