"""World-model evaluation on a dataset split: baselines and subsets on hand-made paths,
image errors, windows equal to the training loader's, the whole evaluation on a tiny
dataset with a tiny GPT and a tiny VQ-VAE, a trained tiny GPT beating the
most-frequent template, and the errors on bad input (also through ``d3nav eval-gpt``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from models.eval_windows import load_windows
from models.gpt import GPT, GPTConfig, WorldModelError
from models.gpt_checkpoint import save_checkpoint
from models.gpt_data import DatasetError, ShardSchemaError, ShardWindows, VocabMismatchError
from models.gpt_eval import evaluate_dataset, main
from models.gpt_loop import TrainConfig
from models.gpt_train import GPTTrainConfig, train_gpt
from models.next_frame import TokenizerMismatchError, image_errors
from models.traj_baselines import constant_turn_rate_paths, constant_velocity_paths
from models.traj_metrics import motion_subsets, path_metrics, traj_prf
from models.trajectory_quantizer import TrajectoryQuantizer
from pipelines.contracts.schema import Vocab

N_WP, DT = 8, 0.5  # waypoints, seconds between them (H = 4 s)



# ---------------------------------------------------------------- a small dataset with paths


def straight(speed: float) -> np.ndarray:
    """Future path (N, 2) of constant speed (m/s) straight ahead."""
    return np.stack([speed * DT * np.arange(1, N_WP + 1), np.zeros(N_WP)], 1)


def left_arc(speed: float, turn_rate: float) -> np.ndarray:
    """Future path (N, 2) on a circle: constant speed and yaw rate (rad/s), starting along +x."""
    s, w = speed * DT, turn_rate * DT
    ang = w * np.arange(1, N_WP + 1)
    return np.cumsum(s * np.stack([np.cos(ang), np.sin(ang)], 1), axis=0)


TEMPLATES = np.stack([straight(0.0), straight(2.0), straight(6.0), left_arc(4.0, 0.5)])  # K = 4


def write_dataset(root: Path, recordings: dict[str, tuple[str, list[int]]], v_img: int = 16, t: int = 128,
                  grid=(8, 16), seed: int = 0, tokenizer_sha: str | None = None, drop: str | None = None,
                  keep: float = 0.8, causes: dict[str, list[str | None]] | None = None) -> None:
    """A dataset folder whose frames move along ``TEMPLATES[kind]``.

    ``recordings``: id -> (split, template kind of every frame). A frame's future path is
    its kind's template (token = kind), its past path the same motion behind it (straight
    kinds: exact constant velocity), its past token the kind. Image tokens persist from
    frame to frame with probability ``keep`` per cell. ``causes``: id -> the ``cause``
    column of that recording (null when absent).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipelines.contracts.schema import frame_schema

    rng = np.random.default_rng(seed)
    k = len(TEMPLATES)
    vocab = Vocab(v_img, k)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "data").mkdir(parents=True, exist_ok=True)
    quant = TrajectoryQuantizer(TEMPLATES.reshape(k, -1).astype(np.float32))
    info = {"fps": 10.0, "T": t, "V_img": v_img, "K": k, "N_waypoints": N_WP, "horizon_s": N_WP * DT,
            "grid": list(grid), "token_ids": vocab.to_dict(),
            "trajectory_templates": {"K": k, "sha256": quant.sha256}}
    if tokenizer_sha:
        info["tokenizer"] = {"sha256": tokenizer_sha, "variant": "8x16"}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"template": pa.array(np.arange(k), pa.int16()),
                             "path": pa.FixedSizeListArray.from_arrays(
                                 pa.array(TEMPLATES.reshape(-1).astype(np.float32)), 2 * N_WP)}),
                   root / "meta" / "trajectory_templates.parquet")
    by_split: dict[str, list[str]] = {}
    for rid, (split, _) in recordings.items():
        by_split.setdefault(split, []).append(rid)
    for split, rids in by_split.items():
        tables = []
        for rid in rids:
            kinds = np.asarray(recordings[rid][1])
            n = len(kinds)
            img = np.zeros((n, t), np.uint16)
            img[0] = rng.integers(0, v_img, t)
            for i in range(1, n):
                img[i] = np.where(rng.random(t) < keep, img[i - 1], rng.integers(0, v_img, t))
            fut = TEMPLATES[kinds]
            past = -fut[:, ::-1]  # oldest first; straight kinds: the same constant velocity behind
            schema = frame_schema(tokens_per_frame=t)
            cols = {
                "recording_id": pa.array([rid] * n, pa.string()),
                "frame_index": pa.array(np.arange(n), pa.int32()),
                "timestamp_ns": pa.array(np.arange(n, dtype=np.int64) * 100_000_000, pa.int64()),
                "image_tokens": pa.FixedSizeListArray.from_arrays(pa.array(img.ravel(), pa.uint16()), t),
                "traj_future": pa.FixedSizeListArray.from_arrays(pa.array(fut.ravel().astype(np.float32)), 16),
                "traj_past": pa.FixedSizeListArray.from_arrays(pa.array(past.ravel().astype(np.float32)), 16),
                "traj_future_valid": pa.array(np.ones(n, bool)),
                "traj_past_valid": pa.array(np.ones(n, bool)),
                "traj_future_token": pa.array(kinds, pa.int16()),
                "traj_past_token": pa.array(kinds, pa.int16()),
                "pose": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(n * 12), pa.float32()), 12),
                "speed_mps": pa.array(np.zeros(n), pa.float32()),
                "yaw_rate": pa.array(np.zeros(n), pa.float32()),
                "gps_lat": pa.array([None] * n, pa.float64()),
                "gps_lon": pa.array([None] * n, pa.float64()),
                "cause": pa.array((causes or {}).get(rid, [None] * n), pa.string()),
            }
            tables.append(pa.Table.from_pydict(cols, schema=schema))
        table = pa.concat_tables(tables)
        if drop:
            table = table.drop_columns([drop])
        pq.write_table(table, root / "data" / f"{split}-00000-of-00001.parquet", row_group_size=7)


def gpt_cfg(v_img=16, t=128, grid=(8, 16), **kw) -> GPTConfig:
    base = dict(image_vocab=v_img, traj_vocab=len(TEMPLATES), tokens_per_frame=t, grid_h=grid[0], grid_w=grid[1],
                block_size=1024, max_frames=8, n_layer=1, n_head=2, n_embd=16, history_frames=1)
    return GPTConfig(**{**base, **kw})


def save_gpt(path: Path, cfg: GPTConfig, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    save_checkpoint(path, {"model_config": cfg.to_dict(), "model": GPT(cfg).state_dict(), "step": 0,
                           "train_config": {"loss_weights": [0.2, 0.3, 0.5]}})
    return path


def save_tokenizer(path: Path, codebook: int = 16) -> str:
    from models.vqvae import VQVAE
    from models.vqvae import save_checkpoint as save_vq
    from models.vqvae_config import preset

    torch.manual_seed(0)
    model = VQVAE(preset("tiny", codebook_size=codebook))
    with torch.no_grad():  # an untrained codebook is all zeros: give every code its own vector
        model.quantizer.embedding.normal_()
        model.quantizer.initialised.fill_(True)
    return save_vq(model, path)


# ---------------------------------------------------------------- baselines and subsets by hand


def test_constant_turn_rate_continues_an_arc_and_reduces_to_constant_velocity():
    # 2N steps of 2 m turning 0.15 rad each; step k = 0 ends at the origin heading along +x (the ego frame at t)
    s, w = 4.0 * DT, 0.3 * DT
    ang = w * np.arange(-N_WP + 1, N_WP + 1)
    pts = np.cumsum(s * np.stack([np.cos(ang), np.sin(ang)], 1), axis=0)
    pts -= pts[N_WP - 1]
    start = pts[0] - s * np.array([np.cos(ang[0]), np.sin(ang[0])])
    past = np.concatenate([start[None], pts[:N_WP - 1]])  # t - N dt ... t - dt, oldest first
    future = pts[N_WP:]  # t + dt ... t + N dt
    assert np.allclose(constant_turn_rate_paths(past[None])[0], future, atol=1e-9)
    # constant velocity on the same past goes straight along the last step (2 m along +x per step)
    cv = constant_velocity_paths(past[None])[0]
    assert np.allclose(cv, straight(4.0)) and not np.allclose(cv, future, atol=0.1)
    # a straight past: both baselines agree and are exact
    p = -straight(3.0)[::-1]
    assert np.allclose(constant_turn_rate_paths(p[None]), constant_velocity_paths(p[None]))
    assert np.allclose(constant_velocity_paths(p[None])[0], straight(3.0))
    with pytest.raises(WorldModelError, match="past paths must be"):
        constant_turn_rate_paths(np.zeros((2, 1, 2)))


def test_motion_subsets_by_hand():
    stopping = straight(4.0).copy()
    stopping[5:] = stopping[4]  # stands still from waypoint 5 on
    paths = np.stack([straight(5.0), left_arc(4.0, 0.5), stopping, straight(0.0), left_arc(4.0, 0.01)])
    m = motion_subsets(paths, DT)
    # left_arc(4, 0.5): last segment heads 8 * 0.25 rad = 115 deg off +x; left_arc(4, 0.01) only 2.3 deg
    assert m["turning"].tolist() == [False, True, False, False, False]
    assert m["stopping"].tolist() == [False, False, True, True, False]
    assert m["turning_or_stopping"].tolist() == [False, True, True, True, False]
    assert motion_subsets(paths, DT, turn_deg=1.0)["turning"].tolist() == [False, True, False, False, True]


def test_path_metrics_and_image_errors_by_hand():
    a, b = straight(2.0), straight(2.0) + np.array([0.0, 1.0])  # 1 m to the side everywhere
    pm = path_metrics(a[None], b[None])
    assert pm["ade_m"] == pytest.approx(1.0) and pm["fde_m"] == pytest.approx(1.0) and pm["dtw_m"] == pytest.approx(8.0)
    x = np.zeros((2, 3, 4, 4))
    y = x.copy()
    y[0] += 0.2  # an error of 0.2 in [-1, 1] = 0.1 of the [0, 1] range
    e = image_errors(x, y)
    assert e["rmse"] == pytest.approx(0.05)  # mean of 0.1 and 0
    assert e["psnr_db"] == pytest.approx(10 * math.log10(4 / 0.04)) and e["identical_frames"] == 1


# ---------------------------------------------------------------- windows and the whole evaluation


def test_windows_equal_the_training_loader_and_keep_paths(tmp_path):
    kinds = [1] * 10 + [3] * 10
    write_dataset(tmp_path / "ds", {"a": ("test", kinds), "b": ("test", [2] * 12)}, t=8, grid=(2, 4))
    w = load_windows(tmp_path / "ds", "test", 3, 3, 0.2)
    ref = list(ShardWindows(tmp_path / "ds", "test", 3, 3, 0.2, "full"))
    assert len(w) == len(ref) == (20 - 10) + (12 - 10)
    for i, (tok, comp) in enumerate(ref):
        assert np.array_equal(w.tokens[i], tok) and np.array_equal(w.components[i], comp)
    # window 7 of recording a: frames 7, 9, 11 | 13, 15, 17; the last input frame (11) moves along template 3
    assert w.frame[7] == 11 and w.recording[7] == "a" and w.future_token[7] == 3
    assert np.allclose(w.future_path[7], TEMPLATES[3]) and np.allclose(w.past_path[0], -TEMPLATES[1][::-1])
    assert len(load_windows(tmp_path / "ds", "test", 3, 3, 0.2, max_windows=3)) == 3


def test_evaluate_dataset_end_to_end(tmp_path):
    tok = tmp_path / "tok.pt"
    sha = save_tokenizer(tok)
    ds = tmp_path / "ds"
    write_dataset(ds, {"tr": ("train", [1] * 12 + [2] * 4), "te1": ("test", [1] * 14), "te2": ("test", [2] * 12)},
                  tokenizer_sha=sha)
    ck = save_gpt(tmp_path / "gpt.pt", gpt_cfg())
    res = evaluate_dataset(ck, ds, tok, "test", 3, 3, 0.1, batch_size=8, figure=tmp_path / "fig.png",
                           figure_windows=3, speed_repeats=1)
    n = (14 - 5) + (12 - 5)
    assert res["windows"] == n and res["recordings"] == ["te1", "te2"]
    assert res["ce"]["n_traj"] == n * 7 and res["ce"]["ppl"] == pytest.approx(math.exp(res["ce"]["ce"]))
    tr = res["traj"]
    # straight constant-velocity motion: both extrapolations and the true template are exact
    assert tr["cv"]["dtw_m"] == pytest.approx(0, abs=1e-5) and tr["ctrv"]["dtw_m"] == pytest.approx(0, abs=1e-5)
    assert tr["oracle_template"]["dtw_m"] == pytest.approx(0, abs=1e-5)
    # most frequent training template: 1 (the train windows' last input frames 2..12 are kind 1 but frame 12)
    assert tr["mostfreq"]["template"] == 1
    true = np.array([1] * 9 + [2] * 7)
    p1 = 9 / n  # predicting 1 everywhere: precision 9/16, recall 1 on template 1; template 2 scores 0
    assert tr["mostfreq"]["f1"] == pytest.approx((2 * p1 / (1 + p1)) / 2)
    assert tr["mostfreq"]["dtw_m"] == pytest.approx(7 * path_metrics(TEMPLATES[1][None], TEMPLATES[2][None])["dtw_m"] / n)
    assert 0 <= tr["model"]["f1"] <= 1 and tr["model"]["dtw_m"] >= 0
    assert traj_prf(np.full(n, 1), true)["f1"] == pytest.approx(tr["mostfreq"]["f1"])
    sub = res["subsets"]
    assert sub["stopping"]["n"] == 0 and sub["turning"]["n"] == 0 and sub["turning_or_stopping"]["n"] == 0
    nf = res["next_frame"]
    assert nf["skipped"] is None and nf["horizon_s"] == pytest.approx(0.1)
    assert 0 <= nf["model"]["token_accuracy"] <= 1
    assert nf["copy_last"]["token_accuracy"] == pytest.approx(0.8, abs=0.05)  # cells persist with p = 0.8
    assert nf["copy_last"]["psnr_db"] > 0 and 0 < nf["copy_last"]["rmse"] < 1
    from PIL import Image

    im = Image.open(nf["figure"])
    assert im.size == (5 * 256 + 4 * 2, 16 + 3 * 128 + 2 * 2)  # 3 inputs + predicted + truth, 3 rows
    sp = res["speed"]
    assert sp["traj_per_s_batched"] > 0 and sp["frames_per_s_batch1"] > 0 and sp["frames_per_s_batched"] > 0
    # without a tokenizer the next-frame part is skipped, the rest stays
    res2 = evaluate_dataset(ck, ds, None, "test", 3, 3, 0.1, frames=False, speed_repeats=1)
    assert res2["next_frame"]["skipped"] and res2["traj"]["mostfreq"] == tr["mostfreq"]


def test_stopping_and_turning_subsets_in_the_evaluation(tmp_path):
    ds = tmp_path / "ds"
    write_dataset(ds, {"tr": ("train", [2] * 14), "te": ("test", [0] * 8 + [3] * 8 + [2] * 8)}, t=8, grid=(2, 4))
    res = evaluate_dataset(save_gpt(tmp_path / "g.pt", gpt_cfg(t=8, grid=(2, 4))), ds, None, "test", 3, 3, 0.1,
                           frames=False, speed_repeats=1)
    w = load_windows(ds, "test", 3, 3, 0.1)
    sub = res["subsets"]
    assert sub["stopping"]["n"] == int((w.future_token == 0).sum()) > 0
    assert sub["turning"]["n"] == int((w.future_token == 3).sum()) > 0
    assert sub["stopping"]["cv"] == pytest.approx(0, abs=1e-6)  # standing still: zero velocity is exact
    assert sub["turning"]["cv"] > 1.0 and sub["turning"]["oracle_template"] == pytest.approx(0, abs=1e-5)


def test_cause_subsets_follow_the_cause_column(tmp_path):
    """Windows are grouped by the causes over their future horizon (4 s = 40 frames at
    10 Hz): a stop ahead wins over a bend; only-free is free; a dataset without causes
    gets no cause subsets."""
    ds = tmp_path / "ds"
    causes = ["free"] * 50 + ["stop_pedestrian"] * 10 + ["bend"] * 40
    write_dataset(ds, {"tr": ("train", [2] * 14), "te": ("test", [2] * 100)}, t=8, grid=(2, 4),
                  causes={"te": causes})
    w = load_windows(ds, "test", 3, 3, 0.1)
    horizon = int(N_WP * DT * 10)
    for last, got in zip(w.frame, w.future_cause, strict=True):
        ahead = sorted({c for c in causes[last + 1:last + 1 + horizon]})
        assert got == "+".join(ahead)
    res = evaluate_dataset(save_gpt(tmp_path / "g.pt", gpt_cfg(t=8, grid=(2, 4))), ds, None, "test", 3, 3, 0.1,
                           frames=False, speed_repeats=1)
    sub = res["subsets"]
    stop = np.array(["stop_pedestrian" in c for c in w.future_cause])
    free = np.array([c == "free" for c in w.future_cause])
    assert sub["cause_stop"]["n"] == int(stop.sum()) > 0 and sub["cause_free"]["n"] == int(free.sum()) > 0
    assert sub["cause_turn"]["n"] == int(sum(c == "bend" or c == "bend+free" for c in w.future_cause)) > 0
    assert "cause_stop" in sub["definition"]
    # ADE / FDE of every method per cause, on exactly the subset's windows
    from models.traj_baselines import constant_velocity_paths
    from models.traj_metrics import path_metrics

    cv = path_metrics(constant_velocity_paths(w.past_path[stop]), w.future_path[stop])
    assert sub["cause_stop"]["ade_m"]["cv"] == pytest.approx(cv["ade_m"])
    assert sub["cause_stop"]["fde_m"]["cv"] == pytest.approx(cv["fde_m"])
    assert set(sub["cause_free"]["fde_m"]) == {"model", "mostfreq", "past_table", "mean_path", "cv", "ctrv",
                                               "oracle_template", "past_table_mean", "model_expected"}
    assert 0.0 <= sub["cause_stop"]["model_accuracy"] <= 1.0
    plain = tmp_path / "plain"
    write_dataset(plain, {"tr": ("train", [2] * 14), "te": ("test", [2] * 20)}, t=8, grid=(2, 4))
    assert load_windows(plain, "test", 3, 3, 0.1).future_cause is None


def _copy_task(tmp_path, smoothing: float = 0.0):
    """A tiny GPT trained on a task whose future template equals the last input frame's past
    template (a copy the model can learn); (dataset, recipe, train summary, test trajectory metrics)."""
    rng = np.random.default_rng(0)

    def kinds(n):
        return np.repeat(rng.integers(0, 4, n // 6 + 1), 6)[:n].tolist()

    ds = tmp_path / "ds"
    write_dataset(ds, {**{f"tr{i}": ("train", kinds(40)) for i in range(4)}, "va": ("validation", kinds(30)),
                       "te": ("test", kinds(40))}, t=8, grid=(2, 4), keep=0.9)
    tc = dict(batch_size=8, lr=3e-3, warmup_steps=5, eval_interval=25, checkpoint_interval=25, progress=False,
              eval_batch_size=32)
    cfg = GPTTrainConfig(size="tiny", n_in=3, n_out=3, stride_s=0.1, block_size=64, dropout=0.0, history_frames=1,
                         pretrain=TrainConfig(max_steps=10, loss_weights=(0.3, 0.7, 0.0), **tc),
                         finetune=TrainConfig(max_steps=80, loss_weights=(0.05, 0.15, 0.8), traj_smoothing=smoothing,
                                              **tc))
    out = train_gpt(ds, tmp_path / "run", cfg)
    res = evaluate_dataset(tmp_path / "run" / "finetune" / "best.pt", ds, None, "test", 3, 3, 0.1, frames=False,
                           speed_repeats=1)
    return ds, cfg, out, res["traj"]


def test_trained_tiny_gpt_beats_the_most_frequent_template(tmp_path):
    """Measured: F1 0.85 vs 0.10, DTW 10 vs 62 m after 80 steps; ~20 s on a loaded 2-core machine."""
    _, _, _, tr = _copy_task(tmp_path)
    assert tr["model"]["f1"] > tr["mostfreq"]["f1"] + 0.3
    assert tr["model"]["dtw_m"] < 0.5 * tr["mostfreq"]["dtw_m"]


def test_smoothed_trajectory_targets_train_from_the_dataset_templates(tmp_path):
    """The same copy task with geometric label smoothing (the CPU recipe's fine-tuning): the
    templates are read from the dataset, the model still learns the copy, and the held-out CE
    is the one-hot one. A dataset without its templates file is named."""
    ds, cfg, out, tr = _copy_task(tmp_path, smoothing=0.3)
    assert tr["model"]["f1"] > tr["mostfreq"]["f1"] + 0.3
    assert tr["model"]["dtw_m"] < 0.5 * tr["mostfreq"]["dtw_m"]
    assert math.isfinite(out["heldout"]["traj"])
    (ds / "meta" / "trajectory_templates.parquet").unlink()
    with pytest.raises(DatasetError, match="trajectory_templates"):
        train_gpt(ds, tmp_path / "run2", cfg)


# ---------------------------------------------------------------- bad input


def test_bad_input_is_named(tmp_path):
    tok = tmp_path / "tok.pt"
    sha = save_tokenizer(tok)
    ds = tmp_path / "ds"
    write_dataset(ds, {"tr": ("train", [1] * 12), "te": ("test", [1] * 12)}, tokenizer_sha=sha)
    ck = save_gpt(tmp_path / "gpt.pt", gpt_cfg())
    # a checkpoint with another vocabulary
    other = save_gpt(tmp_path / "other.pt", gpt_cfg(v_img=32))
    with pytest.raises(VocabMismatchError, match=r"V_img=16, K=4, T=128 \(vocab 24\).*V_img=32, K=4, T=128"):
        evaluate_dataset(other, ds, tok, "test", 3, 3, 0.1, frames=False)
    # a tokenizer the dataset was not encoded with
    tok2 = tmp_path / "tok2.pt"
    torch.manual_seed(1)
    from models.vqvae import VQVAE
    from models.vqvae import save_checkpoint as save_vq
    from models.vqvae_config import preset

    save_vq(VQVAE(preset("tiny", codebook_size=16, code_dim=4)), tok2)
    with pytest.raises(TokenizerMismatchError, match=f"tok2.pt has sha256 .* was encoded with {sha}"):
        evaluate_dataset(ck, ds, tok2, "test", 3, 3, 0.1, speed_repeats=1)
    # a frames-only (pre-training) checkpoint
    pre = save_gpt(tmp_path / "pre.pt", gpt_cfg(traj_slots=False))
    with pytest.raises(WorldModelError, match="frames-only"):
        evaluate_dataset(pre, ds, tok, "test", 3, 3, 0.1, frames=False)
    # a shard without the float paths
    write_dataset(tmp_path / "ds2", {"tr": ("train", [1] * 12), "te": ("test", [1] * 12)}, drop="traj_future")
    with pytest.raises(ShardSchemaError, match=r"test-00000-of-00001.parquet: missing column\(s\) \['traj_future'\]"):
        evaluate_dataset(ck, tmp_path / "ds2", None, "test", 3, 3, 0.1, frames=False)


def test_command_line(tmp_path, capsys):
    ds = tmp_path / "ds"
    write_dataset(ds, {"tr": ("train", [1] * 12), "te": ("test", [2] * 12)}, t=8, grid=(2, 4))
    ck = save_gpt(tmp_path / "gpt.pt", gpt_cfg(t=8, grid=(2, 4)))
    out = tmp_path / "m.json"
    assert main(["--ckpt", str(ck), "--data", str(ds), "--stride", "0.1", "--no-frames", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["windows"] == 7 and res["traj"]["cv"]["dtw_m"] == pytest.approx(0, abs=1e-5)
    assert json.loads(capsys.readouterr().out)["windows"] == 7
    # the d3nav command: a vocabulary mismatch is a one-line error and exit code 2
    from typer.testing import CliRunner

    from pipelines.cli import app

    bad = save_gpt(tmp_path / "bad.pt", gpt_cfg(t=8, grid=(2, 4), image_vocab=20))
    r = CliRunner().invoke(app, ["eval-gpt", "--ckpt", str(bad), "--data", str(ds), "--stride", "0.1", "--no-frames"])
    assert r.exit_code == 2 and "V_img=20" in r.output and "Traceback" not in r.output


def test_past_token_table_by_hand():
    from models.traj_baselines import past_token_table

    past = np.array([0, 0, 0, 1, 1, 2])
    fut = np.array([3, 3, 1, 2, 2, 2])
    # 0 -> 3 (twice vs once), 1 -> 2, 2 -> 2, 3 never seen -> overall most frequent (2)
    assert past_token_table(past, fut, 4).tolist() == [3, 2, 2, 2]


def test_the_windows_count_table_learns_a_copy_and_is_scored_on_output_frames_only():
    from models.commavq import windows_count_table_ce

    rng = np.random.default_rng(0)
    v = 16

    def windows(n):  # each frame copies the one before it; the first frame is random
        first = rng.integers(0, v, (n, 1, 8))
        return np.repeat(first, 6, axis=1)

    r = windows_count_table_ce(windows(50), windows(10), windows(10), n_in=3, vocab=v)
    assert r["ce"] < 0.1 < np.log(v) and r["alpha"] == 1 and r["n_tokens"] == 10 * 3 * 8
    # a random test set is far worse: the table scored what it was given
    noise = rng.integers(0, v, (10, 6, 8))
    assert windows_count_table_ce(windows(50), windows(10), noise, n_in=3, vocab=v)["ce"] > 2.0


def test_expected_path_decodings():
    """The past-token table's mean path per past template is exact on its own training pairs;
    the model's probabilities have its greedy template as their argmax."""
    from models.gpt_eval import past_table_mean_paths

    fut = np.arange(5 * 8 * 2, dtype=np.float64).reshape(5, 8, 2)
    past = np.array([0, 0, 1, 2, 2])
    got = past_table_mean_paths(past, fut, np.array([0, 1, 2, 7]))
    assert np.allclose(got[0], fut[:2].mean(0)) and np.allclose(got[1], fut[2]) and np.allclose(got[2], fut[3:].mean(0))
    assert np.allclose(got[3], fut.mean(0))  # an unseen past template: the overall mean


def test_template_probabilities_agree_with_the_greedy_template(tmp_path):
    from models.gpt_checkpoint import load_model
    from models.gpt_eval import predict_template_probabilities, predict_trajectories

    ds = tmp_path / "ds"
    write_dataset(ds, {"te": ("test", [1, 2, 3] * 10)}, t=8, grid=(2, 4))
    w = load_windows(ds, "test", 3, 3, 0.1)
    model = load_model(save_gpt(tmp_path / "g.pt", gpt_cfg(t=8, grid=(2, 4))))
    pred, _ = predict_trajectories(model, w)
    probs = predict_template_probabilities(model, w)
    assert probs.shape == (len(w), model.cfg.traj_vocab) and np.allclose(probs.sum(1), 1.0, atol=1e-5)
    assert (probs.argmax(1) == pred).all()
