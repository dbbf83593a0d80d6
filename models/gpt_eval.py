"""Evaluation of a trained GPT world model on a held-out split of a dataset folder.

``evaluate_dataset(ckpt, data_dir, tokenizer_ckpt, split="test")`` gives the columns of
the D³Nav paper's Table 1 and Table 3 on the split's windows (the test split by
default: recordings never used to fit a model or to choose a checkpoint), with the
baselines measured in the same call:

- **cross-entropy** per loss component (image / video / trajectory, nats per token) and
  perplexity, teacher-forced (:func:`models.gpt_train.evaluate`);
- **trajectory token**: the future-trajectory template of the window's last input
  frame, predicted greedily after one KV-cached forward pass over the input frames
  (:func:`models.gpt.sample_trajectory`). Macro precision / recall / F1 over templates
  (:func:`models.gpt_train.traj_prf`) against the row's ``traj_future_token``; the
  decoded template path against the row's ``traj_future`` (metres, ego frame at t): mean
  DTW (:func:`models.gpt_train.dtw`), ADE and FDE (mean / final waypoint distance);
- **baselines** of the trajectory: the most frequent future template of the training
  windows (F1 and DTW; :func:`models.gpt_train.most_frequent_paths`); constant-velocity
  extrapolation of the row's ``traj_past`` (:func:`models.gpt_train.constant_velocity_paths`:
  the last past step repeated) and its yaw-rate variant (:func:`constant_turn_rate_paths`:
  constant speed and constant turn rate from the last two past steps); two more that
  need no images: the count table "future template given the last input frame's past
  template" (:func:`past_token_table`) and the training windows' mean future path; the
  path baselines' nearest templates are scored as tokens too (F1, accuracy); and the
  ground-truth template itself (the quantization floor of any token predictor);
- **subsets** of the ground truth (:func:`motion_subsets`): *turning* = the heading of
  the true future path's last segment differs from the current heading (x forward) by
  more than ``turn_deg`` (15 deg); *stopping* = the speed over the true path's last
  segment is below ``stop_mps`` (1 m/s; stopped vehicles are included); DTW of every
  method on each and on their union;
- **next frame** (Table 3 / Figure 4): the first output frame (``stride_s`` after the
  last input frame), generated after the input frames, ``BOS_TRAJ`` and the predicted
  trajectory token (its past-trajectory slot predicted too, as a deployed agent would:
  :func:`models.gpt.sample_frames` with temperature ``frame_temperature``, 0 = greedy),
  decoded with the tokenizer's decoder and compared (PSNR in dB, RMSE of intensities in
  [0, 1]) with the decoded ground-truth tokens, so the figure measures the world model,
  not the tokenizer; baseline: copying the last input frame (decoded the same way). The
  dataset holds tokens, not RGB frames, so the comparison with real frames is not made
  here (the driving agent's Figure-4 grids show them). Optionally a Figure-4 PNG grid
  (:func:`write_figure`);
- **speed**: trajectory predictions/s and next frames/s, batched over the split and for
  one window (batch 1, the agent's case, with one torch thread by default).

Windows are cut exactly as :class:`models.gpt_data.ShardWindows` cuts them (the same runs
of ``meta/windows.parquet``, the same order; a test checks the token sequences are equal)
but keep each window's float paths, so :class:`EvalWindows` is both the source of the
teacher-forced CE and the table of ground truth. The window shape (``n_in``, ``n_out``,
``stride_s``) is not stored in a checkpoint: pass the values the model was trained with
(``d3nav train-gpt``'s defaults 3, 3, 0.5 s are the defaults here).

``main(argv)`` is the command line (``d3nav eval-gpt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.gpt import WorldModelError
from models.gpt_data import (
    DatasetError,
    ShardSchemaError,
    ShardWindows,
    VocabMismatchError,
    check_vocab,
    full_sequence,
)
from pipelines.contracts.schema import Vocab

log = logging.getLogger(__name__)

# the frame-row columns the evaluation reads (models.gpt_data.SHARD_COLUMNS plus the float paths)
EVAL_COLUMNS = ("recording_id", "frame_index", "image_tokens", "traj_past_token", "traj_future_token",
                "traj_future", "traj_past", "traj_future_valid")
DEFAULT_LOSS_WEIGHTS = (0.1, 0.3, 0.6)  # only when a checkpoint carries no train_config


class TokenizerMismatchError(WorldModelError):
    """The tokenizer given for decoding is not the one the dataset was encoded with."""


# ---------------------------------------------------------------- windows with their ground truth


@dataclass
class EvalWindows:
    """The windows of one split, as arrays (W windows, F = n_in + n_out frames, N waypoints).

    ``tokens`` (W, L) int64 and ``components`` (W, L) int8: DESIGN.md layout of each
    window (unpadded, L = its own length); ``image_tokens`` (W, F, T); ``past_tokens``
    (W, F) past-trajectory templates per frame; ``future_token`` (W,) the last input
    frame's future template; ``future_path`` / ``past_path`` (W, N, 2) that frame's
    ``traj_future`` / ``traj_past`` in metres (ego frame at t, x forward, y left; past
    oldest first); ``recording`` (W,) ids and ``frame`` (W,) the last input frame's index.
    Indexing gives ``(tokens, components)`` as the training sources do.
    """

    vocab: Vocab
    n_in: int
    n_out: int
    step: int  # frames between window frames
    waypoint_dt: float  # seconds between waypoints (horizon / N)
    tokens: np.ndarray
    components: np.ndarray
    image_tokens: np.ndarray
    past_tokens: np.ndarray
    future_token: np.ndarray
    future_path: np.ndarray
    past_path: np.ndarray
    recording: np.ndarray
    frame: np.ndarray

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.tokens[i], self.components[i]

    @property
    def seq_len(self) -> int:
        return int(self.tokens.shape[1])

    @property
    def context_len(self) -> int:
        """Tokens of the input frame blocks (up to and excluding BOS_TRAJ)."""
        return self.n_in * (2 + self.image_tokens.shape[2])

    def context(self, templates: np.ndarray | None = None, device="cpu"):
        """(W, P) torch prefixes: the input frame blocks, and with ``templates`` (W,) also
        ``BOS_TRAJ`` and that future-trajectory token (the prefix of the output frames)."""
        import torch

        ctx = self.tokens[:, :self.context_len]
        if not (self.tokens[:, self.context_len] == self.vocab.bos_traj).all():
            raise WorldModelError("window layout: BOS_TRAJ is not after the input frames (DESIGN.md layout)")
        if templates is not None:
            extra = np.stack([np.full(len(ctx), self.vocab.bos_traj),
                              np.asarray(templates, np.int64) + self.vocab.traj_offset], 1)
            ctx = np.concatenate([ctx, extra], 1)
        return torch.from_numpy(np.ascontiguousarray(ctx, dtype=np.int64)).to(device)

    def subset(self, idx: np.ndarray) -> EvalWindows:
        idx = np.asarray(idx, dtype=np.int64)
        arrays = {k: getattr(self, k)[idx] for k in ("tokens", "components", "image_tokens", "past_tokens",
                                                      "future_token", "future_path", "past_path", "recording",
                                                      "frame")}
        return EvalWindows(self.vocab, self.n_in, self.n_out, self.step, self.waypoint_dt, **arrays)


def _fixed_list(col, width: int, dtype) -> np.ndarray:
    """A pyarrow fixed-size-list column → (rows, width) array."""
    flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, dtype=dtype).reshape(-1, width)


def load_windows(data_dir: str | Path, split: str = "test", n_in: int = 3, n_out: int = 3, stride_s: float = 0.5,
                 window_stride: int = 1, max_windows: int | None = None) -> EvalWindows:
    """Every window of ``split`` (``n_in`` + ``n_out`` frames ``stride_s`` seconds apart,
    starts ``window_stride`` frames apart) with its ground-truth paths.

    ``max_windows`` keeps that many, evenly spaced over the split (deterministic).
    Raises :class:`ShardSchemaError` naming the shard when a column is missing and
    :class:`DatasetError` when the split has no window.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    sw = ShardWindows(data_dir, split, n_in, n_out, stride_s, "full", window_stride=window_stride)
    info, vocab, t = sw.info, sw.vocab, sw.info.tokens_per_frame
    for f in sw.files:
        names = set(pq.read_schema(f).names)
        missing = [c for c in EVAL_COLUMNS if c not in names]
        if missing:
            raise ShardSchemaError(f"{f}: missing column(s) {missing}; the evaluation reads {list(EVAL_COLUMNS)} "
                                   f"(pipelines.contracts.schema.frame_schema())")
    table = pa.concat_tables([pq.read_table(f, columns=list(EVAL_COLUMNS)) for f in sw.files])
    width = table.schema.field("traj_future").type.list_size
    if width <= 0 or width % 2:
        raise ShardSchemaError(f"{sw.files[0]}: traj_future is not a fixed-size list of 2N floats (x1, y1, ...)")
    n_wp = width // 2
    horizon = float(info.info.get("horizon_s", 4.0))
    rid = np.asarray(table.column("recording_id").to_pylist(), dtype=object)
    cols = {
        "frame_index": table.column("frame_index").to_numpy().astype(np.int64),
        "image_tokens": _fixed_list(table.column("image_tokens"), t, np.int64),
        "traj_past_token": table.column("traj_past_token").to_numpy().astype(np.int64),
        "traj_future_token": table.column("traj_future_token").to_numpy().astype(np.int64),
        "traj_future": _fixed_list(table.column("traj_future"), width, np.float64).reshape(-1, n_wp, 2),
        "traj_past": _fixed_list(table.column("traj_past"), width, np.float64).reshape(-1, n_wp, 2),
        "traj_future_valid": np.asarray(table.column("traj_future_valid").to_numpy(zero_copy_only=False), bool),
    }

    out: dict[str, list] = {k: [] for k in ("tokens", "components", "image_tokens", "past_tokens", "future_token",
                                            "future_path", "past_path", "recording", "frame")}
    order = list(dict.fromkeys(rid.tolist()))  # recordings in shard order, as ShardWindows streams them
    for r in order:
        rows = np.flatnonzero(rid == r)
        rows = rows[np.argsort(cols["frame_index"][rows], kind="stable")]
        for loc in sw.window_rows(r, cols["frame_index"][rows]):
            idx = rows[loc]
            past, last = cols["traj_past_token"][idx], idx[n_in - 1]
            fut = int(cols["traj_future_token"][last])
            if past.min() < 0 or fut < 0 or not cols["traj_future_valid"][last]:
                if sw.runs is not None:
                    raise DatasetError(f"meta/windows.parquet lists frame {int(cols['frame_index'][idx[0]])} of "
                                       f"recording {r!r} as valid, but a trajectory of the window is invalid")
                continue
            img = cols["image_tokens"][idx]
            if img.min() < 0 or img.max() >= vocab.image_vocab:
                raise DatasetError(f"recording {r!r}: image tokens in [{img.min()}, {img.max()}] outside "
                                   f"[0, V_img={vocab.image_vocab})")
            seq, comp = full_sequence(vocab, img, past, fut, n_in, None)
            for k, v in (("tokens", seq), ("components", comp), ("image_tokens", img), ("past_tokens", past),
                         ("future_token", fut), ("future_path", cols["traj_future"][last]),
                         ("past_path", cols["traj_past"][last]), ("recording", r),
                         ("frame", int(cols["frame_index"][last]))):
                out[k].append(v)
    if not out["tokens"]:
        raise DatasetError(f"{sw.info.root}: the {split} split has no window of {n_in}+{n_out} frames "
                           f"{stride_s} s apart with valid trajectories")
    w = EvalWindows(vocab, n_in, n_out, sw.step, horizon / n_wp,
                    **{k: np.stack(v) if k in ("tokens", "components", "image_tokens", "past_tokens", "future_path",
                                               "past_path") else np.asarray(v) for k, v in out.items()})
    if max_windows is not None and max_windows < len(w):
        w = w.subset(np.unique(np.linspace(0, len(w) - 1, max(1, max_windows)).round().astype(np.int64)))
    return w


def past_token_table(past: np.ndarray, future: np.ndarray, k: int) -> np.ndarray:
    """Baseline: the most frequent future template after each past template (K,) in the
    training pairs ``past`` (M,) → ``future`` (M,); past templates never seen get the overall
    most frequent future template (the count-table baseline of the trajectory token)."""
    counts = np.zeros((k, k), np.int64)
    np.add.at(counts, (np.asarray(past, np.int64), np.asarray(future, np.int64)), 1)
    overall = int(np.bincount(np.asarray(future, np.int64), minlength=k).argmax())
    return np.where(counts.sum(1) > 0, counts.argmax(1), overall)


# ---------------------------------------------------------------- trajectory baselines and subsets


def constant_turn_rate_paths(past: np.ndarray) -> np.ndarray:
    """Baseline: constant speed and constant turn rate from the last two past steps.

    ``past`` (B, N, 2), oldest first, at t − H … t − H/N in the ego frame at t (origin =
    now). The last step (past[-1] → origin) gives the speed and heading θ; the turn per
    step Δθ is the heading change from the step before it (past[-2] → past[-1]), wrapped
    to (−π, π]. Future waypoint k = Σ_{j=1..k} |step| (cos, sin)(θ + j Δθ), metres, (B, N, 2).
    With Δθ = 0 it equals :func:`models.gpt_train.constant_velocity_paths`.
    """
    p = np.asarray(past, dtype=np.float64)
    if p.ndim != 3 or p.shape[1] < 2 or p.shape[2] != 2:
        raise WorldModelError(f"past paths must be (B, N >= 2, 2), got {p.shape}")
    last = -p[:, -1]  # origin - past[-1]
    prev = p[:, -1] - p[:, -2]
    theta = np.arctan2(last[:, 1], last[:, 0])
    dtheta = np.angle(np.exp(1j * (theta - np.arctan2(prev[:, 1], prev[:, 0]))))
    # a near-zero step has no heading: no turn then
    dtheta = np.where((np.linalg.norm(prev, axis=1) > 1e-3) & (np.linalg.norm(last, axis=1) > 1e-3), dtheta, 0.0)
    speed = np.linalg.norm(last, axis=1)  # metres per waypoint interval
    j = np.arange(1, p.shape[1] + 1, dtype=np.float64)[None]
    ang = theta[:, None] + j * dtheta[:, None]
    steps = speed[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.cumsum(steps, axis=1)


def motion_subsets(future: np.ndarray, waypoint_dt: float, turn_deg: float = 15.0,
                   stop_mps: float = 1.0) -> dict[str, np.ndarray]:
    """Boolean masks (B,) of the *turning* and *stopping* ground-truth futures.

    ``future`` (B, N, 2) metres at t + dt … t + N dt (``waypoint_dt`` = dt seconds).
    turning: the last segment (waypoint N−1 → N; from the origin when N = 1) heads more
    than ``turn_deg`` away from the current heading (+x), counted only while that segment
    moves at ``stop_mps`` or more (a standing vehicle has no heading); stopping: that
    segment's speed is below ``stop_mps`` m/s (vehicles already standing included).
    """
    f = np.asarray(future, dtype=np.float64)
    prev = f[:, -2] if f.shape[1] >= 2 else np.zeros_like(f[:, -1])
    seg = f[:, -1] - prev
    speed = np.linalg.norm(seg, axis=1) / waypoint_dt
    heading = np.degrees(np.abs(np.arctan2(seg[:, 1], seg[:, 0])))
    stopping = speed < stop_mps
    turning = ~stopping & (heading > turn_deg)
    return {"turning": turning, "stopping": stopping, "turning_or_stopping": turning | stopping}


def path_metrics(pred: np.ndarray, true: np.ndarray) -> dict:
    """Mean DTW, ADE and FDE (metres) of paths (B, N, 2) against the true paths."""
    from models.gpt_train import dtw

    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if len(pred) == 0:
        return {"dtw_m": None, "ade_m": None, "fde_m": None}
    d = np.linalg.norm(pred - true, axis=-1)
    return {"dtw_m": float(np.mean([dtw(a, b) for a, b in zip(pred, true, strict=True)])),
            "ade_m": float(d.mean()), "fde_m": float(d[:, -1].mean())}


# ---------------------------------------------------------------- tokenizer


def load_tokenizer(path: str | Path, info: dict, info_path: Path):
    """The VQ-VAE of ``path``, checked against the dataset: sha256 (``info["tokenizer"]``),
    codebook size V_img and tokens per frame T. Raises :class:`TokenizerMismatchError`."""
    from models.vqvae import load_checkpoint, sha256_file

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
    intensities in [0, 1] between images (B, 3, H, W) in [-1, 1]."""
    from models.gpt_train import psnr

    per = [psnr(a, b) for a, b in zip(pred, target, strict=True)]
    finite = [x for x in per if math.isfinite(x)]
    rmse = [float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2))) / 2.0 for a, b in zip(pred, target,
                                                                                                    strict=True)]
    return {"psnr_db": float(np.mean(finite)) if finite else None, "rmse": float(np.mean(rmse)) if rmse else None,
            "identical_frames": int(len(per) - len(finite))}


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


# ---------------------------------------------------------------- the evaluation


def _check_model(model, ckpt: Path, windows: EvalWindows) -> None:
    """The checkpoint can score these windows (trajectory slots, block size, frames)."""
    from models.gpt import ContextTooLongError

    if not model.cfg.traj_slots:
        raise WorldModelError(f"checkpoint {ckpt} is a frames-only (pre-training) model without trajectory slots; "
                              f"evaluate the fine-tuned checkpoint (<out>/finetune/best.pt)")
    if windows.seq_len - 1 > model.cfg.block_size:
        raise ContextTooLongError(f"windows of {windows.seq_len} tokens exceed checkpoint {ckpt}'s block size "
                                  f"{model.cfg.block_size}")
    if windows.n_in + windows.n_out > model.cfg.max_frames:
        raise ContextTooLongError(f"windows of {windows.n_in}+{windows.n_out} frames exceed checkpoint {ckpt}'s "
                                  f"max_frames={model.cfg.max_frames}")


def _batched(fn, x, batch_size: int):
    import torch

    return torch.cat([fn(x[a:a + batch_size]) for a in range(0, x.shape[0], batch_size)])


def predict_trajectories(model, win: EvalWindows, batch_size: int = 32) -> tuple[np.ndarray, float]:
    """Greedy future template (W,) of every window after one KV-cached pass over its input
    frames, and the seconds it took."""
    from models.gpt import sample_trajectory

    ctx = win.context()
    t0 = time.perf_counter()
    pred = _batched(lambda x: sample_trajectory(model, x, temperature=0.0), ctx, batch_size).cpu().numpy()
    return pred, time.perf_counter() - t0


def trajectory_metrics(pred: np.ndarray, win: EvalWindows, train: EvalWindows, quant, turn_deg: float = 15.0,
                       stop_mps: float = 1.0) -> tuple[dict, dict]:
    """(per method: macro P/R/F1 of the tokens and DTW / ADE / FDE in metres of the paths,
    per subset: DTW of every method) for predicted templates ``pred`` (W,) on ``win``,
    the baselines fitted on the ``train`` windows; ``quant``: the dataset's
    :class:`models.trajectory_quantizer.TrajectoryQuantizer`."""
    from models.gpt_train import constant_velocity_paths, most_frequent_paths, traj_prf

    n, k, true, n_in = len(win), quant.K, win.future_token, win.n_in
    templates = quant.templates.reshape(k, -1, 2).astype(np.float64)
    if templates.shape[1] != win.future_path.shape[1]:
        raise DatasetError(f"templates have {templates.shape[1]} waypoints, traj_future {win.future_path.shape[1]}")
    train_ids = train.future_token
    mf_id = int(np.bincount(train_ids, minlength=k).argmax())
    table_pred = past_token_table(train.past_tokens[:, n_in - 1], train_ids, k)[win.past_tokens[:, n_in - 1]]
    paths = {
        "model": template_paths_of(templates, pred),
        "mostfreq": most_frequent_paths(train_ids, templates, n).astype(np.float64),
        "past_table": template_paths_of(templates, table_pred),
        "mean_path": np.repeat(train.future_path.mean(0, keepdims=True), n, axis=0),
        "cv": constant_velocity_paths(win.past_path),
        "ctrv": constant_turn_rate_paths(win.past_path),
        "oracle_template": template_paths_of(templates, true),
    }
    tokens = {"model": pred, "mostfreq": np.full(n, mf_id), "past_table": table_pred}
    traj: dict = {}
    for name, p in paths.items():
        traj[name] = path_metrics(p, win.future_path)
        if name in tokens:
            traj[name] = {**traj_prf(tokens[name], true, k), **traj[name]}
        elif name in ("cv", "ctrv", "mean_path"):  # the path's nearest template, scored as a token
            near = quant.encode(p.reshape(n, -1).astype(np.float32)).astype(np.int64)
            prf = traj_prf(near, true, k)
            traj[name]["f1_nearest_template"] = prf["f1"]
            traj[name]["accuracy_nearest_template"] = prf["accuracy"]
    traj["mostfreq"]["template"] = mf_id

    masks = motion_subsets(win.future_path, win.waypoint_dt, turn_deg, stop_mps)
    subsets: dict = {"definition": (f"from the ground-truth future path: turning = its last segment heads more "
                                    f"than {turn_deg:g} deg from the current heading while moving; stopping = speed "
                                    f"over its last segment < {stop_mps:g} m/s (standing vehicles included)")}
    for name, m in masks.items():
        subsets[name] = {"n": int(m.sum()), **{k_: path_metrics(p[m], win.future_path[m])["dtw_m"]
                                               for k_, p in paths.items()},
                         "model_f1": traj_prf(pred[m], true[m], k)["f1"] if m.any() else None}
    return traj, subsets


def next_frame_metrics(model, win: EvalWindows, pred: np.ndarray, tokenizer, fps: float, batch_size: int = 32,
                       temperature: float = 0.0, top_k: int | None = None, seed: int = 0,
                       figure: str | Path | None = None, figure_windows: int = 4) -> tuple[dict, float]:
    """The first output frame generated after the input frames, BOS_TRAJ and the predicted
    template ``pred`` (W,), decoded and compared with the decoded ground truth, against
    copying the last (and the first) input frame; optionally the Figure-4 grid. Returns
    (metrics, seconds of generation)."""
    import torch

    from models.gpt import sample_frames

    n, n_in = len(win), win.n_in
    prefix = win.context(pred)
    g = torch.Generator(device=prefix.device).manual_seed(seed)
    t0 = time.perf_counter()
    gen = _batched(lambda x: sample_frames(model, x, 1, temperature=temperature, top_k=top_k, generator=g)[:, 0],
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


def evaluate_dataset(ckpt: str | Path, data_dir: str | Path, tokenizer_ckpt: str | Path | None = None,
                     split: str = "test", n_in: int = 3, n_out: int = 3, stride_s: float = 0.5,
                     batch_size: int = 32, window_stride: int = 1, max_windows: int | None = None,
                     frames: bool = True, frame_temperature: float = 0.0, top_k: int | None = None,
                     figure: str | Path | None = None, figure_windows: int = 4, turn_deg: float = 15.0,
                     stop_mps: float = 1.0, speed_repeats: int = 2, seed: int = 0, threads: int | None = None,
                     speed_threads: int | None = 1, device: str = "cpu") -> dict:
    """Metrics of checkpoint ``ckpt`` on ``split`` of dataset folder ``data_dir`` (module doc).

    ``tokenizer_ckpt``: the VQ-VAE the dataset was encoded with (verified by sha256
    against ``meta/info.json``); None skips the next-frame metrics, as ``frames=False``
    does (:func:`pipelines.manifest.dataset_tokenizer` finds the build's own). ``figure``: write a Figure-4 grid PNG of ``figure_windows``
    windows there (needs the tokenizer). The baselines are fitted on the ``train`` split's
    windows. Returns a JSON-ready dict: ``ce`` (nats), ``traj`` (F1 etc. and path metrics
    in metres per method), ``subsets`` (DTW per method on the turning / stopping windows),
    ``next_frame`` (PSNR dB, RMSE, token accuracy, model vs copy-last), ``speed`` (per second;
    batch 1 timed with ``speed_threads`` torch threads, the batched figures with ``threads``).
    """
    import torch

    from models.gpt_data import read_info
    from models.gpt_train import evaluate, load_checkpoint, load_model, throughput
    from models.trajectory_quantizer import TemplateError, TrajectoryQuantizer

    if threads:
        torch.set_num_threads(threads)
    data_dir, ckpt = Path(data_dir), Path(ckpt)
    t_start = time.perf_counter()
    info = read_info(data_dir)
    ck = load_checkpoint(ckpt)
    model = load_model(ckpt, device)
    check_vocab(info.vocab, info.tokens_per_frame, model.cfg, f"dataset {data_dir}/meta/info.json", f"checkpoint {ckpt}")
    win = load_windows(data_dir, split, n_in, n_out, stride_s, window_stride, max_windows)
    _check_model(model, ckpt, win)
    try:
        quant = TrajectoryQuantizer.from_dataset(data_dir)
    except TemplateError as e:
        raise DatasetError(str(e)) from e
    if quant.K != info.vocab.traj_vocab:
        raise VocabMismatchError(f"{data_dir}/meta/trajectory_templates.parquet holds {quant.K} templates, "
                                 f"meta/info.json says K={info.vocab.traj_vocab}")
    weights = tuple((ck.get("train_config") or {}).get("loss_weights") or DEFAULT_LOSS_WEIGHTS)
    n = len(win)
    log.info("%s: %d %s windows of %d+%d frames (%d recordings)", data_dir, n, split, n_in, n_out,
             len(set(win.recording.tolist())))

    ce = evaluate(model, win, weights, batch_size, device=device)  # teacher-forced
    pred, traj_s = predict_trajectories(model, win, batch_size)
    train = load_windows(data_dir, "train", n_in, n_out, stride_s)
    traj, subsets = trajectory_metrics(pred, win, train, quant, turn_deg, stop_mps)

    next_frame: dict = {"skipped": "frames=False"}
    gen_s = None
    tok_path = None if tokenizer_ckpt is None else Path(tokenizer_ckpt)
    if frames and tok_path is None:
        next_frame["skipped"] = (f"no tokenizer: pass tokenizer_ckpt / --tokenizer (the build's tokenizer of "
                                 f"{data_dir} was not found)")
        log.warning("next-frame metrics skipped: %s", next_frame["skipped"])
    elif frames:
        tokenizer = load_tokenizer(tok_path, info.info, data_dir / "meta" / "info.json")
        next_frame, gen_s = next_frame_metrics(model, win, pred, tokenizer, info.fps, batch_size, frame_temperature,
                                               top_k, seed, figure, figure_windows)
        next_frame["tokenizer"] = str(tok_path)

    # speed: the whole split batched, and one window as the agent runs it (``speed_threads``
    # intra-op threads: on two shared cores one thread is ~40x faster at batch 1 than two)
    speed = {"traj_per_s_batched": n / traj_s, "batch_size": batch_size, "threads_batched": torch.get_num_threads()}
    before = torch.get_num_threads()
    if speed_threads:
        torch.set_num_threads(speed_threads)
    try:
        speed["traj_per_s_batch1"] = throughput(model, win.context()[:1], "traj", repeats=speed_repeats)
        if gen_s is not None:
            speed["frames_per_s_batched"] = n / gen_s
            speed["frames_per_s_batch1"] = throughput(model, win.context(pred)[:1], "frame", n=1,
                                                      repeats=max(1, speed_repeats - 1))
        speed["threads_batch1"] = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)

    return {
        "checkpoint": str(ckpt), "data_dir": str(data_dir), "split": split, "windows": n,
        "recordings": sorted(set(win.recording.tolist())), "n_in": n_in, "n_out": n_out, "stride_s": stride_s,
        "waypoint_dt_s": win.waypoint_dt, "model_config": model.cfg.to_dict(), "loss_weights": list(weights),
        "checkpoint_step": ck.get("step"), "ce": ce, "traj": traj, "subsets": subsets, "next_frame": next_frame,
        "speed": speed, "seconds": time.perf_counter() - t_start,
        "baselines": {"mostfreq": f"template {traj['mostfreq']['template']}, the most frequent future template of "
                                  f"the {len(train)} training windows",
                      "past_table": "most frequent future template after the last input frame's past template in "
                                    "the training windows (else mostfreq)",
                      "mean_path": "the mean future path (metres) of the training windows",
                      "cv": "last past step repeated (traj_past); F1 / accuracy of its nearest template",
                      "ctrv": "constant speed + turn rate of the last two past steps (traj_past)",
                      "oracle_template": "the ground-truth template (quantization floor of any token predictor)"},
    }


def template_paths_of(templates: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Template ids (B,) → paths (B, N, 2) metres (:func:`models.gpt_train.template_paths`)."""
    from models.gpt_train import template_paths

    return template_paths(templates, ids).astype(np.float64)


# ---------------------------------------------------------------- the synthetic dataset's recipe


def synthetic_recipe(quick: bool = False):
    """The :class:`models.gpt_train.GPTTrainConfig` of the GPT trained on the default
    synthetic build (6 train recordings of 200 frames at 10 Hz, 570 windows of 3 + 3 frames
    0.5 s apart, 783 tokens each), for a CPU budget of at most 30 min of wall time on two
    shared cores: size ``cpu`` (4 layers x 128, ~1.0 M parameters), 150 pre-training steps
    then 150 fine-tuning steps of 16 windows, each phase capped by ``max_time_s`` (10 + 15
    min). No dropout: attention dropout makes PyTorch's CPU attention fall back to the math
    kernel (8x slower per step, measured) and the data are too few for the steps it would
    cost; held-out selection of ``best.pt`` on the validation split guards against
    over-fitting (with 350 fine-tuning steps the held-out loss was best at step 100 and rose
    after it). Fine-tuning weights the trajectory loss 0.6 (its tokens are 0.9 % of a
    window). ``quick``: size ``tiny``, a few steps (benchmark smoke runs). The same recipe as
    a file: ``python -m models.gpt_train --data work/dataset --out work/gpt-synth --config
    recipe.json`` with these fields.

    Measured (2026-12-12, 2-core machine, ``nice -n 5``, the default build of this commit's
    stages): 5 min 35 s wall in all (pre-training 150 steps in 146 s, held-out best 4.882 at
    step 100; fine-tuning 150 steps in 179 s, held-out best 4.579 at step 150; 10 min 16 s with
    the test suite running beside it). Test-split figures: ``tests/bench/RESULTS.md`` (group
    ``gpt_synth``).
    """
    from models.gpt_train import GPTTrainConfig, TrainConfig

    common = dict(batch_size=16, weight_decay=0.1, eval_batch_size=32, threads=2, seed=0, progress=False)
    if quick:
        common.update(batch_size=4)
        return GPTTrainConfig(size="tiny", dropout=0.0, history_frames=3,
                              pretrain=TrainConfig(max_steps=3, lr=2e-3, warmup_steps=1, loss_weights=(0.3, 0.7, 0.0),
                                                   eval_interval=3, checkpoint_interval=3, eval_batches=1,
                                                   max_time_s=120, **common),
                              finetune=TrainConfig(max_steps=8, lr=2e-3, warmup_steps=2, loss_weights=(0.1, 0.3, 0.6),
                                                   eval_interval=4, checkpoint_interval=4, eval_batches=1,
                                                   max_time_s=180, **common))
    return GPTTrainConfig(size="cpu", n_in=3, n_out=3, stride_s=0.5, dropout=0.0, history_frames=3,
                          pretrain=TrainConfig(max_steps=150, lr=2e-3, warmup_steps=10, loss_weights=(0.3, 0.7, 0.0),
                                               eval_interval=50, checkpoint_interval=50, max_time_s=600, **common),
                          finetune=TrainConfig(max_steps=150, lr=1e-3, warmup_steps=10, loss_weights=(0.1, 0.3, 0.6),
                                               eval_interval=25, checkpoint_interval=25, max_time_s=900, **common))


# ---------------------------------------------------------------- command line


def _finite(x):
    """JSON without NaN / Infinity (strict readers reject them)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def main(argv: list[str] | None = None, find_tokenizer=None) -> int:
    """``python -m models.gpt_eval --ckpt CKPT --data DIR`` (``d3nav eval-gpt``): prints the metrics as JSON.

    ``find_tokenizer(data_dir) -> Path | None`` supplies the tokenizer when ``--tokenizer``
    is not given (``d3nav eval-gpt`` passes the build cache's lookup)."""
    ap = argparse.ArgumentParser(
        prog="d3nav eval-gpt",
        description="Evaluate a GPT world-model checkpoint on a dataset split (default: test): CE per component, "
                    "trajectory macro F1 and DTW against the most-frequent-template and constant-velocity / "
                    "yaw-rate baselines, next-frame PSNR against copying the last frame, frames/s.",
        epilog="examples:\n  d3nav eval-gpt --ckpt work/gpt-synth/finetune/best.pt --data work/dataset\n"
               "  d3nav eval-gpt --ckpt runs/gpt/finetune/best.pt --data build/dataset --tokenizer tok.pt "
               "--figure fig4.png --out metrics.json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", type=Path, required=True, help="fine-tuned checkpoint (<train-gpt --out>/finetune/best.pt)")
    ap.add_argument("--data", type=Path, required=True, help="dataset folder (meta/info.json, data/<split>-*.parquet)")
    ap.add_argument("--tokenizer", type=Path, default=None,
                    help="VQ-VAE checkpoint the dataset was encoded with (default: the build's, via its manifest)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--n-in", type=int, default=3, help="input frames the model was trained with")
    ap.add_argument("--n-out", type=int, default=3, help="output frames the model was trained with")
    ap.add_argument("--stride", type=float, default=0.5, help="seconds between window frames (as trained)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--window-stride", type=int, default=1, help="frames between window starts")
    ap.add_argument("--max-windows", type=int, default=None, help="evaluate this many evenly spaced windows")
    ap.add_argument("--temperature", type=float, default=0.0, help="next-frame sampling temperature (0 = greedy)")
    ap.add_argument("--top-k", type=int, default=None)
    ap.add_argument("--no-frames", action="store_true", help="skip next-frame generation and decoding")
    ap.add_argument("--figure", type=Path, default=None, help="write a Figure-4 grid PNG here")
    ap.add_argument("--figure-windows", type=int, default=4)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from pipelines.contracts.errors import D3navError

    tokenizer = args.tokenizer
    if tokenizer is None and find_tokenizer is not None and not args.no_frames:
        tokenizer = find_tokenizer(args.data)
    try:
        res = evaluate_dataset(args.ckpt, args.data, tokenizer, args.split, args.n_in, args.n_out, args.stride,
                               args.batch_size, args.window_stride, args.max_windows, frames=not args.no_frames,
                               frame_temperature=args.temperature, top_k=args.top_k, figure=args.figure,
                               figure_windows=args.figure_windows, threads=args.threads)
    except D3navError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(_finite(res), indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
