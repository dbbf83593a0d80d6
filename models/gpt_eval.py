"""Evaluation of a trained GPT world model on a held-out split of a dataset folder.

``evaluate_dataset(ckpt, data_dir, tokenizer_ckpt, split="test")`` gives the columns of
the D³Nav paper's Table 1 and Table 3 on the split's windows (the test split by
default: recordings never used to fit a model or to choose a checkpoint), with the
baselines measured in the same call:

- **cross-entropy** per loss component (image / video / trajectory, nats per token) and
  perplexity, teacher-forced (:func:`models.gpt_loop.evaluate`);
- **trajectory token**: the future-trajectory template of the window's last input
  frame, predicted greedily after one KV-cached forward pass over the input frames
  (:func:`models.gpt_sample.sample_trajectory`). Macro precision / recall / F1 over templates
  (:func:`models.traj_metrics.traj_prf`) against the row's ``traj_future_token``; the
  decoded template path against the row's ``traj_future`` (metres, ego frame at t): mean
  DTW (:func:`models.traj_metrics.dtw`), ADE and FDE (mean / final waypoint distance);
- **baselines** of the trajectory: the most frequent future template of the training
  windows (F1 and DTW; :func:`models.traj_baselines.most_frequent_paths`); constant-velocity
  extrapolation of the row's ``traj_past`` (:func:`models.traj_baselines.constant_velocity_paths`:
  the last past step repeated) and its yaw-rate variant (:func:`models.traj_baselines.constant_turn_rate_paths`:
  constant speed and constant turn rate from the last two past steps); two more that
  need no images: the count table "future template given the last input frame's past
  template" (:func:`models.traj_baselines.past_token_table`) and the training windows' mean future path; the
  path baselines' nearest templates are scored as tokens too (F1, accuracy); and the
  ground-truth template itself (the quantization floor of any token predictor);
- **subsets** of the ground truth (:func:`models.traj_metrics.motion_subsets`): *turning* = the heading of
  the true future path's last segment differs from the current heading (x forward) by
  more than ``turn_deg`` (15 deg); *stopping* = the speed over the true path's last
  segment is below ``stop_mps`` (1 m/s; stopped vehicles are included); DTW of every
  method on each and on their union; and where the dataset has a ``cause`` column (the
  synthetic world), by the cause ahead (:func:`models.traj_metrics.cause_subsets`):
  *cause_stop* (a stop for a visible cause), *cause_turn*, *cause_free*;
- **next frame** (Table 3 / Figure 4): the first output frame (``stride_s`` after the
  last input frame), generated after the input frames, ``BOS_TRAJ`` and the predicted
  trajectory token (its past-trajectory slot predicted too, as a deployed agent would:
  :func:`models.gpt_sample.sample_frames` with temperature ``frame_temperature``, 0 = greedy),
  decoded with the tokenizer's decoder and compared (PSNR in dB, RMSE of intensities in
  [0, 1]) with the decoded ground-truth tokens, so the figure measures the world model,
  not the tokenizer; baseline: copying the last input frame (decoded the same way). The
  dataset holds tokens, not RGB frames, so the comparison with real frames is not made
  here (the driving agent's Figure-4 grids show them). Optionally a Figure-4 PNG grid
  (:func:`models.next_frame.write_figure`);
- **speed**: trajectory predictions/s and next frames/s, batched over the split and for
  one window (batch 1, the agent's case, with one torch thread by default).

The windows (:class:`models.eval_windows.EvalWindows`) keep each window's float paths
beside its tokens. The window shape (``n_in``, ``n_out``, ``stride_s``) is not stored in
a checkpoint: pass the values the model was trained with (``d3nav train-gpt``'s defaults
3, 3, 0.5 s are the defaults here).

``main(argv)`` is the command line (``d3nav eval-gpt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from models.eval_windows import EvalWindows, batched, load_windows
from models.gpt import GPT, WorldModelError
from models.gpt_data import DatasetError, check_vocab, dataset_quantizer
from models.gpt_sample import sample_frames, sample_trajectory
from models.next_frame import load_tokenizer, next_frame_metrics
from models.traj_baselines import (
    constant_turn_rate_paths,
    constant_velocity_paths,
    most_frequent_paths,
    past_token_table,
)
from models.traj_metrics import (
    cause_subsets,
    motion_subsets,
    path_metrics,
    template_paths,
    traj_prf,
)

log = logging.getLogger(__name__)

DEFAULT_LOSS_WEIGHTS = (0.1, 0.3, 0.6)  # only when a checkpoint carries no train_config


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


def predict_trajectories(model, win: EvalWindows, batch_size: int = 32) -> tuple[np.ndarray, float]:
    """Greedy future template (W,) of every window after one KV-cached pass over its input
    frames, and the seconds it took."""
    from models.gpt_sample import sample_trajectory

    ctx = win.context()
    t0 = time.perf_counter()
    pred = batched(lambda x: sample_trajectory(model, x, temperature=0.0), ctx, batch_size).cpu().numpy()
    return pred, time.perf_counter() - t0


def predict_template_probabilities(model, win: EvalWindows, batch_size: int = 32) -> np.ndarray:
    """(W, K) template probabilities of every window (:func:`models.gpt_sample.trajectory_probabilities`)."""
    from models.gpt_sample import trajectory_probabilities

    return batched(lambda x: trajectory_probabilities(model, x), win.context(), batch_size).cpu().numpy()


def past_table_mean_paths(train_past: np.ndarray, train_future_paths: np.ndarray, past: np.ndarray) -> np.ndarray:
    """Baseline: the training windows' mean future path after each past template (``train_past``
    (M,) ids, ``train_future_paths`` (M, N, 2) metres), looked up for ``past`` (W,) ids; a past
    template never seen gets the overall mean path. (W, N, 2) metres."""
    train_past, past = np.asarray(train_past, np.int64), np.asarray(past, np.int64)
    fut = np.asarray(train_future_paths, np.float64)
    out = np.repeat(fut.mean(0, keepdims=True), len(past), axis=0)
    for t in np.unique(past):
        m = train_past == t
        if m.any():
            out[past == t] = fut[m].mean(0)
    return out


def trajectory_metrics(pred: np.ndarray, win: EvalWindows, train: EvalWindows, quant, turn_deg: float = 15.0,
                       stop_mps: float = 1.0, probs: np.ndarray | None = None) -> tuple[dict, dict]:
    """(per method: macro P/R/F1 of the tokens and DTW / ADE / FDE in metres of the paths,
    per subset: DTW of every method, their ADE / FDE under ``ade_m`` / ``fde_m``, the model's macro F1
    and top-1 accuracy and the past-token table's accuracy) for predicted templates ``pred`` (W,) on ``win``,
    the baselines fitted on the ``train`` windows; ``quant``: the dataset's
    :class:`models.trajectory_quantizer.TrajectoryQuantizer`."""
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
        # the decodings that minimise the expected squared error rather than pick one template
        "past_table_mean": past_table_mean_paths(train.past_tokens[:, n_in - 1], train.future_path,
                                                 win.past_tokens[:, n_in - 1]),
    }
    if probs is not None:  # the model's probability-weighted mix of the templates
        paths["model_expected"] = np.einsum("wk,knd->wnd", np.asarray(probs, np.float64), templates)
    tokens = {"model": pred, "mostfreq": np.full(n, mf_id), "past_table": table_pred}
    traj: dict = {}
    for name, p in paths.items():
        traj[name] = path_metrics(p, win.future_path)
        if name in tokens:
            traj[name] = {**traj_prf(tokens[name], true, k), **traj[name]}
        elif name in ("cv", "ctrv", "mean_path", "past_table_mean", "model_expected"):
            # the path's nearest template, scored as a token
            near = quant.encode(p.reshape(n, -1).astype(np.float32)).astype(np.int64)
            prf = traj_prf(near, true, k)
            traj[name]["f1_nearest_template"] = prf["f1"]
            traj[name]["accuracy_nearest_template"] = prf["accuracy"]
    traj["mostfreq"]["template"] = mf_id

    masks = motion_subsets(win.future_path, win.waypoint_dt, turn_deg, stop_mps)
    subsets: dict = {"definition": (f"from the ground-truth future path: turning = its last segment heads more "
                                    f"than {turn_deg:g} deg from the current heading while moving; stopping = speed "
                                    f"over its last segment < {stop_mps:g} m/s (standing vehicles included)")}
    if win.future_cause is not None:
        masks.update(cause_subsets(win.future_cause))
        subsets["definition"] += ("; from the dataset's cause column over the future horizon: cause_stop = a stop "
                                  "for a visible cause ahead (stop_pedestrian, stop_vehicle), cause_turn = a bend "
                                  "or a swerve and no such stop, cause_free = only free driving")
    for name, m in masks.items():
        per = {k_: path_metrics(p[m], win.future_path[m]) for k_, p in paths.items()}
        prf = traj_prf(pred[m], true[m], k) if m.any() else {"f1": None, "accuracy": None}
        subsets[name] = {"n": int(m.sum()), **{k_: v["dtw_m"] for k_, v in per.items()},
                         "ade_m": {k_: v["ade_m"] for k_, v in per.items()},
                         "fde_m": {k_: v["fde_m"] for k_, v in per.items()},
                         "model_f1": prf["f1"], "model_accuracy": prf["accuracy"],
                         "past_table_accuracy": traj_prf(table_pred[m], true[m], k)["accuracy"] if m.any() else None}
    return traj, subsets


def evaluate_dataset(ckpt: str | Path, data_dir: str | Path, tokenizer_ckpt: str | Path | None = None,
                     split: str = "test", n_in: int = 3, n_out: int = 3, stride_s: float = 0.5,
                     batch_size: int = 32, window_stride: int = 1, max_windows: int | None = None,
                     frames: bool = True, frame_temperature: float = 0.0, top_k: int | None = None,
                     figure: str | Path | None = None, figure_windows: int = 4, turn_deg: float = 15.0,
                     stop_mps: float = 1.0, speed_repeats: int = 2, seed: int = 0, threads: int | None = None,
                     speed_threads: int | None = 1, device: str = "cpu",
                     train_recordings: list[str] | None = None) -> dict:
    """Metrics of checkpoint ``ckpt`` on ``split`` of dataset folder ``data_dir`` (module doc).

    ``tokenizer_ckpt``: the VQ-VAE the dataset was encoded with (verified by sha256
    against ``meta/info.json``); None skips the next-frame metrics, as ``frames=False``
    does (:func:`pipelines.manifest.dataset_tokenizer` finds the build's own). ``figure``:
    write a Figure-4 grid PNG of ``figure_windows`` windows there (needs the tokenizer). The
    baselines are fitted on the ``train`` split's windows (only those of ``train_recordings``
    when given: a model trained on some of the drives is compared with baselines fitted on
    the same drives). Returns a JSON-ready dict: ``ce`` (nats), ``traj`` (F1 etc. and path
    metrics in metres per method), ``subsets`` (DTW per method on the turning / stopping windows),
    ``next_frame`` (PSNR dB, RMSE, token accuracy, model vs copy-last), ``speed`` (per second;
    batch 1 timed with ``speed_threads`` torch threads, the batched figures with ``threads``).
    """
    import torch

    from models.gpt_checkpoint import load_checkpoint, load_model
    from models.gpt_data import read_info
    from models.gpt_loop import evaluate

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
    quant = dataset_quantizer(data_dir, info.vocab.traj_vocab)
    weights = tuple((ck.get("train_config") or {}).get("loss_weights") or DEFAULT_LOSS_WEIGHTS)
    n = len(win)
    log.info("%s: %d %s windows of %d+%d frames (%d recordings)", data_dir, n, split, n_in, n_out,
             len(set(win.recording.tolist())))

    ce = evaluate(model, win, weights, batch_size, device=device)  # teacher-forced
    pred, traj_s = predict_trajectories(model, win, batch_size)
    probs = predict_template_probabilities(model, win, batch_size)
    train = load_windows(data_dir, "train", n_in, n_out, stride_s)
    if train_recordings is not None:
        keep = np.flatnonzero(np.isin(train.recording, list(train_recordings)))
        if keep.size == 0:
            raise WorldModelError(f"{data_dir}: none of the training recordings {sorted(train_recordings)} has a "
                                  f"window; the train split holds {sorted(set(train.recording.tolist()))}")
        train = train.subset(keep)
    traj, subsets = trajectory_metrics(pred, win, train, quant, turn_deg, stop_mps, probs)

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
        "checkpoint_step": ck.get("step"), "baseline_train_windows": len(train),
        "baseline_train_recordings": sorted(set(train.recording.tolist())), "ce": ce, "traj": traj,
        "subsets": subsets, "next_frame": next_frame,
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
    """Template ids (B,) → paths (B, N, 2) metres (:func:`models.traj_metrics.template_paths`)."""
    return template_paths(templates, ids).astype(np.float64)


# ---------------------------------------------------------------- speed


@torch.no_grad()
def throughput(model: GPT, context: torch.Tensor, what: str = "frame", n: int = 1, use_cache: bool = True,
               repeats: int = 1) -> float:
    """Frames/s of next-frame generation (``what='frame'``: ``n`` frames after ``context``)
    or predictions/s of the trajectory token (``what='traj'``), over batch and repeats."""
    fn = {"frame": lambda: sample_frames(model, context, n, temperature=1.0, use_cache=use_cache,
                                         generator=torch.Generator(device=context.device).manual_seed(0)),
          "traj": lambda: sample_trajectory(model, context, use_cache=use_cache)}[what]
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    dt = time.perf_counter() - t0
    return context.shape[0] * repeats * (n if what == "frame" else 1) / dt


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
