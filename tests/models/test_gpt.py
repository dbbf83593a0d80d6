"""The GPT world model: shapes, causality, KV cache, loss, data round trips, training
checkpoints and resume, bad input, NaN handling, baselines and metrics."""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models.commavq import CountTable, choose_alpha, per_position_unigram_ce
from models.gpt import (
    GPT,
    ConfigMismatchError,
    ContextTooLongError,
    GPTConfig,
    KVCache,
    WorldModelError,
    layout_positions,
    normalise_weights,
    template_soft_targets,
    weighted_loss,
)
from models.gpt_checkpoint import load_checkpoint
from models.gpt_data import (
    IMAGE,
    NONE,
    TRAJ,
    VIDEO,
    DatasetError,
    ShardSchemaError,
    ShardWindows,
    TokenArrayWindows,
    VocabMismatchError,
    WindowSampler,
    frames_sequence,
    parse_frames_sequence,
)
from models.gpt_eval import throughput
from models.gpt_loop import TrainConfig, corrupt_image_inputs, evaluate, train
from models.gpt_sample import sample_frames, sample_trajectory
from models.gpt_train import GPTTrainConfig, main, train_gpt
from models.next_frame import predicted_frame_psnr, psnr
from models.traj_baselines import constant_velocity_paths, most_frequent_paths
from models.traj_metrics import dtw, mean_dtw, template_paths, traj_prf
from pipelines.contracts.schema import Vocab, build_sequence, frame_schema, parse_sequence

REPO = Path(__file__).resolve().parents[2]
V_IMG, K, T, GRID = 16, 4, 8, (2, 4)  # a small vocabulary and a 2 x 4 token grid



def tiny_cfg(**kw) -> GPTConfig:
    base = dict(image_vocab=V_IMG, traj_vocab=K, tokens_per_frame=T, grid_h=GRID[0], grid_w=GRID[1], block_size=128,
                max_frames=8, n_layer=2, n_head=2, n_embd=32, history_frames=2)
    return GPTConfig(**{**base, **kw})


def full_window(rng, vocab: Vocab, n_in=3, n_out=3, block=None) -> np.ndarray:
    img = rng.integers(0, vocab.image_vocab, (n_in + n_out, T))
    past = rng.integers(0, vocab.traj_vocab, n_in + n_out)
    return build_sequence(vocab, img, past, int(rng.integers(vocab.traj_vocab)), n_in, block)


def tcfg(**kw) -> TrainConfig:
    base = dict(max_steps=6, batch_size=4, lr=3e-3, warmup_steps=2, eval_interval=3, checkpoint_interval=1,
                progress=False, loss_weights=(0.3, 0.7, 0.0), eval_batch_size=8)
    return TrainConfig(**{**base, **kw})


# ---------------------------------------------------------------- a small dataset folder


def write_dataset(root: Path, recordings: dict[str, tuple[str, int]], k: int = K, seed: int = 0,
                  windows: list[tuple] | None = None, drop_column: str | None = None,
                  row_group: int = 5, edit=None) -> dict[str, dict[str, np.ndarray]]:
    """DIR/meta/info.json + DIR/data/<split>-*.parquet (pipelines.contracts.schema.frame_schema rows);
    ``recordings``: id -> (split, frames); ``edit(rid, columns)`` may change a recording's
    columns (in place) before they are written. Returns the columns written per recording."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    vocab = Vocab(V_IMG, k)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "data").mkdir(parents=True, exist_ok=True)
    info = {"fps": 10.0, "T": T, "V_img": V_IMG, "K": k, "token_ids": vocab.to_dict(), "grid": list(GRID)}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    schema = frame_schema(tokens_per_frame=T)
    written: dict[str, dict[str, np.ndarray]] = {}
    by_split: dict[str, list[str]] = {}
    for rid, (split, n) in recordings.items():
        by_split.setdefault(split, []).append(rid)
        written[rid] = {
            "frame_index": np.arange(n, dtype=np.int32),
            "image_tokens": rng.integers(0, V_IMG, (n, T)).astype(np.uint16),
            "traj_past_token": rng.integers(0, k, n).astype(np.int16),
            "traj_future_token": rng.integers(0, k, n).astype(np.int16),
        }
        if edit is not None:
            edit(rid, written[rid])
    for split, rids in by_split.items():
        for i, rid in enumerate(rids):  # one shard per recording, row groups of `row_group` rows
            w = written[rid]
            n = len(w["frame_index"])
            cols = {
                "recording_id": pa.array([rid] * n, pa.string()),
                "frame_index": pa.array(w["frame_index"], pa.int32()),
                "timestamp_ns": pa.array(w["frame_index"].astype(np.int64) * 100_000_000, pa.int64()),
                "image_tokens": pa.FixedSizeListArray.from_arrays(pa.array(w["image_tokens"].ravel(), pa.uint16()), T),
                "traj_future": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(n * 16), pa.float32()), 16),
                "traj_past": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(n * 16), pa.float32()), 16),
                "traj_future_valid": pa.array(w["traj_future_token"] >= 0),
                "traj_past_valid": pa.array(w["traj_past_token"] >= 0),
                "traj_future_token": pa.array(w["traj_future_token"], pa.int16()),
                "traj_past_token": pa.array(w["traj_past_token"], pa.int16()),
                "pose": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(n * 12), pa.float32()), 12),
                "speed_mps": pa.array(np.zeros(n), pa.float32()),
                "yaw_rate": pa.array(np.zeros(n), pa.float32()),
                "gps_lat": pa.array([None] * n, pa.float64()),
                "gps_lon": pa.array([None] * n, pa.float64()),
                "cause": pa.array([None] * n, pa.string()),
            }
            table = pa.Table.from_pydict(cols, schema=schema)
            if drop_column:
                table = table.drop_columns([drop_column])
            pq.write_table(table, root / "data" / f"{split}-{i:05d}-of-{len(rids):05d}.parquet", row_group_size=row_group)
    if windows is not None:
        sp, rid, s, n = zip(*windows, strict=True)
        pq.write_table(pa.table({"split": list(sp), "recording_id": list(rid), "start_frame": list(s),
                                 "n_frames": list(n)}), root / "meta" / "windows.parquet")
    return written


# ---------------------------------------------------------------- model


def test_shapes_and_sizes():
    cfg = tiny_cfg()
    model = GPT(cfg)
    x = torch.from_numpy(np.stack([full_window(np.random.default_rng(i), cfg.vocab) for i in range(2)]))
    assert model(x).shape == (2, x.shape[1], cfg.vocab_size)
    assert GPTConfig.from_size("XS").n_layer == 6 and GPTConfig.from_size("XL").n_layer == 48
    assert [GPTConfig.from_size(s).n_layer for s in ("XS", "S", "M", "L", "XL")] == [6, 12, 24, 36, 48]
    assert GPTConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(WorldModelError, match="unknown model size"):
        GPTConfig.from_size("XXL")


def test_layout_positions_follow_design_layout():
    cfg = tiny_cfg()
    v = cfg.vocab
    seq = torch.from_numpy(full_window(np.random.default_rng(0), v, 3, 3, block=80))[None]
    pos = layout_positions(seq, cfg)
    b = cfg.frame_block  # BOS_FRAME, past traj, 8 image tokens
    assert pos["kind"][0, 0] == 1 and pos["kind"][0, 1] == 2 and pos["kind"][0, 2] == 0
    bt = 3 * b
    assert int(seq[0, bt]) == v.bos_traj and pos["kind"][0, bt] == 3 and pos["kind"][0, bt + 1] == 4
    assert pos["frame"][0, bt + 2] == 3 and pos["frame"][0, b] == 1
    assert (pos["row"][0, 2:2 + T].tolist(), pos["col"][0, 2:2 + T].tolist()) == ([0] * 4 + [1] * 4, [0, 1, 2, 3] * 2)
    # the position predicting image cell 3 of frame 2 sees cell 3 of frames 1 and 0
    i = 2 * b + 2 + 2
    assert pos["prev"][0, i].tolist() == [int(seq[0, b + 2 + 3]), int(seq[0, 2 + 3])]
    assert pos["prev_ok"][0, i].tolist() == [True, True] and not pos["prev_ok"][0, 5].any()
    # first output frame: its lag-1 block is the last input frame, across BOS_TRAJ + future
    j = bt + 2 + 2
    assert pos["prev"][0, j, 0] == seq[0, 2 * b + 2 + 1]


def test_future_trajectory_slot_sees_the_input_frames_past_tokens():
    """With traj_history the position that predicts the future trajectory (BOS_TRAJ) gets the
    past-trajectory tokens of the last, second-last, ... input frame as its history; no other
    position changes, and a checkpoint of the other setting is not resumed."""
    cfg = tiny_cfg(traj_history=True)
    v = cfg.vocab
    seq = torch.from_numpy(full_window(np.random.default_rng(0), v, 3, 3, block=80))[None]
    with_h, without = layout_positions(seq, cfg), layout_positions(seq, tiny_cfg())
    b, bt = cfg.frame_block, 3 * cfg.frame_block
    assert with_h["prev"][0, bt].tolist() == [int(seq[0, 2 * b + 1]), int(seq[0, b + 1])]  # frames 2 and 1
    assert with_h["prev_ok"][0, bt].all() and not without["prev_ok"][0, bt].any()
    changed = ((with_h["prev"] != without["prev"]) | (with_h["prev_ok"] != without["prev_ok"])).any(-1)
    assert changed[0].nonzero().flatten().tolist() == [bt]
    # the history reaches the logits of the future slot only
    torch.manual_seed(0)
    model = GPT(cfg).eval()
    plain = GPT(tiny_cfg()).eval()
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, p = model(seq), plain(seq)
    assert not torch.allclose(a[0, bt], p[0, bt]) and torch.allclose(a[0, :bt], p[0, :bt])
    assert "traj_history" in GPTConfig.__dataclass_fields__ and cfg.arch_diff(tiny_cfg()) == {"traj_history": (True, False)}


def test_traj_prior_adds_the_last_input_frames_row_to_the_future_slot_only():
    """The trajectory prior reaches the logits of the future-trajectory slot (predicted at
    BOS_TRAJ) alone, as the row of the last input frame's past template; with the cache the
    same; a prior that dominates makes the greedy template the table's; bad priors refused."""
    cfg = tiny_cfg(traj_prior=True)
    v = cfg.vocab
    seqs = [full_window(np.random.default_rng(i), v, 3, 3) for i in range(2)]
    x = torch.from_numpy(np.stack(seqs))
    torch.manual_seed(0)
    model = GPT(cfg).eval()
    plain = GPT(tiny_cfg()).eval()
    plain.load_state_dict({k: t for k, t in model.state_dict().items() if k != "traj_prior_logp"})
    table = torch.randn(K, K, generator=torch.Generator().manual_seed(1))
    model.set_traj_prior(table)
    bt = 3 * cfg.frame_block
    with torch.no_grad():
        a, p = model(x), plain(x)
    past = (x[:, 2 * cfg.frame_block + 1] - v.traj_offset).tolist()  # the third input frame's past template
    lo = v.traj_offset
    diff = a - p
    assert torch.allclose(diff[:, bt, lo:lo + K], table[past], atol=1e-5)
    diff[:, bt, lo:lo + K] = 0
    assert diff.abs().max() < 1e-6  # nothing else moved
    with torch.no_grad():
        cache = KVCache(cfg.n_layer)
        parts = [model(x[:, :bt], cache)] + [model(x[:, i:i + 1], cache) for i in range(bt, x.shape[1])]
    assert torch.allclose(torch.cat(parts, 1), a, atol=1e-5)
    # a prior far stronger than the untrained network: greedy decoding reads the table
    strong = torch.full((K, K), -50.0)
    strong[torch.arange(K), (torch.arange(K) + 1) % K] = 0.0  # past p -> future p + 1
    model.set_traj_prior(strong)
    got = sample_trajectory(model, x[:, :bt])
    assert got.tolist() == [(q + 1) % K for q in past]
    assert torch.equal(load_state_roundtrip(model)["traj_prior_logp"], strong)
    with pytest.raises(WorldModelError, match=r"shape \(3, 3\).*\(4, 4\)"):
        model.set_traj_prior(torch.zeros(3, 3))
    with pytest.raises(WorldModelError, match="no trajectory prior"):
        plain.set_traj_prior(table)
    assert cfg.arch_diff(tiny_cfg()) == {"traj_prior": (True, False)}


def test_cross_fitted_prior_rows_replace_the_table_where_a_fold_is_given():
    """Training's cross-fitted priors: with ``prior_fold`` the future slot gets the row of
    that window's fold table, without it the full table's (evaluation, inference); the
    folds are not part of the saved state; a fold without tables and bad shapes refused."""
    cfg = tiny_cfg(traj_prior=True)
    v = cfg.vocab
    x = torch.from_numpy(np.stack([full_window(np.random.default_rng(i), v, 3, 3) for i in range(2)]))
    torch.manual_seed(0)
    model = GPT(cfg).eval()
    g = torch.Generator().manual_seed(2)
    table, folds = torch.randn(K, K, generator=g), torch.randn(3, K, K, generator=g)
    model.set_traj_prior(table)
    bt, lo = 3 * cfg.frame_block, v.traj_offset
    past = (x[:, 2 * cfg.frame_block + 1] - v.traj_offset).tolist()
    fold = torch.tensor([2, 0])
    with pytest.raises(WorldModelError, match="no cross-fitted priors"):
        model(x, prior_fold=fold)
    model.set_traj_prior_folds(folds)
    with torch.no_grad():
        full, crossed = model(x), model(x, prior_fold=fold)
    diff = crossed - full
    assert torch.allclose(diff[:, bt, lo:lo + K], folds[fold, past] - table[past], atol=1e-5)
    diff[:, bt, lo:lo + K] = 0
    assert diff.abs().max() < 1e-6
    assert "traj_prior_folds" not in model.state_dict()
    with pytest.raises(WorldModelError, match=r"shape \(3, 3, 3\).*\(folds, 4, 4\)"):
        model.set_traj_prior_folds(torch.zeros(3, 3, 3))
    with pytest.raises(WorldModelError, match="no trajectory prior"):
        GPT(tiny_cfg()).set_traj_prior_folds(folds)


def load_state_roundtrip(model: GPT) -> dict:
    import io

    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    return torch.load(buf)


def test_causal_masking():
    cfg = tiny_cfg()
    torch.manual_seed(0)
    model = GPT(cfg).eval()
    x = torch.from_numpy(full_window(np.random.default_rng(1), cfg.vocab))[None]
    with torch.no_grad():
        a = model(x)
        for cut in (5, 30, x.shape[1] - 2):
            y = x.clone()
            y[0, cut + 1:] = torch.randint(0, V_IMG, (x.shape[1] - cut - 1,))
            b = model(y)
            assert torch.allclose(a[0, : cut + 1], b[0, : cut + 1], atol=1e-6)
            assert not torch.allclose(a[0, cut + 1:], b[0, cut + 1:])


@pytest.mark.parametrize("traj_history", [False, True])
def test_kv_cache_matches_full_forward(traj_history):
    cfg = tiny_cfg(traj_history=traj_history)
    torch.manual_seed(0)
    model = GPT(cfg).eval()
    x = torch.from_numpy(np.stack([full_window(np.random.default_rng(i), cfg.vocab) for i in range(2)]))
    with torch.no_grad():
        full = model(x)
        cache = KVCache(cfg.n_layer)
        parts = [model(x[:, :7], cache)]  # a prefix, then a chunk of several tokens, then one at a time
        parts.append(model(x[:, 7:20], cache))
        parts += [model(x[:, i:i + 1], cache) for i in range(20, x.shape[1])]
    assert len(cache) == x.shape[1]
    assert torch.allclose(torch.cat(parts, 1), full, atol=1e-5)
    # sampling with and without the cache draws the same tokens
    prefix = x[:, : 3 * cfg.frame_block]
    a = sample_frames(model, prefix, 2, generator=torch.Generator().manual_seed(3))
    b = sample_frames(model, prefix, 2, use_cache=False, generator=torch.Generator().manual_seed(3))
    assert a.shape == (2, 2, T) and torch.equal(a, b) and int(a.max()) < V_IMG
    tr = sample_trajectory(model, prefix)
    assert tr.shape == (2,) and torch.equal(tr, sample_trajectory(model, prefix, use_cache=False))
    assert 0 <= int(tr.min()) and int(tr.max()) < K
    assert throughput(model, prefix, "frame") > 0 and throughput(model, prefix, "traj") > 0


def test_context_longer_than_block_size():
    cfg = tiny_cfg(block_size=40)
    model = GPT(cfg)
    with pytest.raises(ContextTooLongError, match="exceeds the model's block size 40"):
        model(torch.zeros(1, 41, dtype=torch.long))
    assert isinstance(ContextTooLongError("x"), ValueError)


# ---------------------------------------------------------------- loss


def test_loss_weights_convex_and_pad_ignored():
    w = normalise_weights((1, 2, 5))
    assert torch.allclose(w.sum(), torch.tensor(1.0)) and torch.allclose(w, torch.tensor([1, 2, 5]) / 8)
    with pytest.raises(WorldModelError):
        normalise_weights((0.5, -0.1, 0.6))
    with pytest.raises(WorldModelError):
        normalise_weights((0, 0, 0))
    torch.manual_seed(0)
    logits = torch.randn(1, 6, 10)
    tgt = torch.tensor([[1, 2, 3, 4, 9, 9]])
    comp = torch.tensor([[IMAGE, IMAGE, VIDEO, TRAJ, NONE, NONE]])
    w = normalise_weights((0.2, 0.3, 0.5))
    loss, parts = weighted_loss(logits, tgt, comp, w)
    ce = torch.nn.functional.cross_entropy(logits[0], tgt[0], reduction="none")
    want = 0.2 * ce[:2].mean() + 0.3 * ce[2] + 0.5 * ce[3]
    assert torch.allclose(loss, want) and parts["image"][1] == 2
    logits2 = logits.clone()
    logits2[0, 4:] = 100 * torch.randn(2, 10)  # PAD / structural positions: no effect
    assert torch.allclose(weighted_loss(logits2, tgt, comp, w)[0], loss)
    # an absent component drops out; the others are renormalised (still convex)
    comp3 = torch.tensor([[IMAGE, IMAGE, VIDEO, NONE, NONE, NONE]])
    want3 = (0.2 * ce[:2].mean() + 0.3 * ce[2]) / 0.5
    assert torch.allclose(weighted_loss(logits, tgt, comp3, w)[0], want3)


def test_template_soft_targets_follow_the_template_geometry():
    # four templates on a line, 0, 1, 2 and 10 m from the first (every waypoint shifted alike)
    base = np.zeros((3, 2))
    templates = np.stack([base + [0.0, y] for y in (0.0, 1.0, 2.0, 10.0)])
    q = template_soft_targets(templates, share=0.5, sigma_m=1.0)
    assert q.shape == (4, 4) and torch.allclose(q.sum(1), torch.ones(4))
    assert (q.diagonal() >= 0.5).all()  # the true template keeps at least 1 - share
    assert q[0, 1] > q[0, 2] > q[0, 3] and q[0, 3] < 1e-6  # nearer templates get more of the share
    assert torch.allclose(q[1, 0], q[1, 2])  # symmetric neighbours get the same
    assert torch.equal(template_soft_targets(templates, 0.0, 1.0), torch.eye(4))  # share 0: one-hot
    for share, sigma in ((1.5, 1.0), (0.5, 0.0)):
        with pytest.raises(WorldModelError, match="smoothing"):
            template_soft_targets(templates, share, sigma)


def test_soft_trajectory_targets_change_only_the_trajectory_loss():
    torch.manual_seed(0)
    vocab = Vocab(V_IMG, K)
    v = vocab.size
    logits = torch.randn(2, 5, v)
    off = vocab.traj_offset
    tgt = torch.tensor([[1, 2, off + 1, off + 3, 0], [3, off + 0, 4, 5, 0]])
    comp = torch.tensor([[IMAGE, VIDEO, TRAJ, TRAJ, NONE], [IMAGE, TRAJ, VIDEO, IMAGE, NONE]])
    w = normalise_weights((0.2, 0.3, 0.5))
    templates = np.stack([np.full((3, 2), float(i)) for i in range(K)])
    q = template_soft_targets(templates, 0.4, 1.0)
    hard, hard_parts = weighted_loss(logits, tgt, comp, w)
    soft, soft_parts = weighted_loss(logits, tgt, comp, w, q, off)
    # by hand: the traj component is the cross-entropy against row k of q over the K trajectory ids
    logp = torch.log_softmax(logits, -1)
    ce = torch.nn.functional.cross_entropy(logits.flatten(0, 1), tgt.flatten(), reduction="none").view(2, 5)
    traj = [-(q[int(tgt[b, i]) - off] * logp[b, i, off:off + K]).sum() for b, i in ((0, 2), (0, 3), (1, 1))]
    img = (ce[0, 0] + ce[1, 0] + ce[1, 3]) / 3
    vid = (ce[0, 1] + ce[1, 2]) / 2
    want = 0.2 * img + 0.3 * vid + 0.5 * torch.stack(traj).mean()
    assert torch.allclose(soft, want, atol=1e-6) and not torch.allclose(soft, hard)
    # the reported sums stay the one-hot cross-entropy (comparable with any other run)
    for name in hard_parts:
        assert torch.equal(hard_parts[name], soft_parts[name])
    # share 0 gives the one-hot loss exactly
    assert torch.allclose(weighted_loss(logits, tgt, comp, w, torch.eye(K), off)[0], hard)


def test_smoothed_trajectory_targets_need_the_templates(tmp_path):
    write_dataset(tmp_path / "ds", {"a": ("train", 10), "b": ("validation", 8)})
    cfg = _dataset_cfg()
    cfg.finetune.traj_smoothing = 0.5
    src = ShardWindows(tmp_path / "ds", "train", 3, 3, stride_s=0.1, block_size=64)
    with pytest.raises(WorldModelError, match="needs the dataset's trajectory templates"):
        train(tiny_cfg(block_size=64), cfg.finetune, src, None, tmp_path / "run")


def test_image_noise_corrupts_only_input_image_tokens():
    rng = np.random.default_rng(0)
    vocab = Vocab(V_IMG, K)
    from models.gpt_data import full_sequence

    seqs = [full_sequence(vocab, rng.integers(0, V_IMG, (6, T)), rng.integers(0, K, 6), 1, 3, None) for _ in range(64)]
    x = torch.from_numpy(np.stack([q for q, _ in seqs]).astype(np.int64))
    c = torch.from_numpy(np.stack([k for _, k in seqs]).astype(np.int64))
    assert torch.equal(corrupt_image_inputs(x, c, 0.0, V_IMG), x)
    y = corrupt_image_inputs(x, c, 0.4, V_IMG, torch.Generator().manual_seed(1))
    img = (c == IMAGE) | (c == VIDEO)
    assert torch.equal(y[~img], x[~img])  # trajectory, BOS and EOS tokens are kept
    assert int(y[img].max()) < V_IMG and int(y[img].min()) >= 0
    changed = (y != x)[img].float().mean().item()
    assert abs(changed - 0.4 * (1 - 1 / V_IMG)) < 0.03  # a random code can equal the true one
    assert torch.equal(y, corrupt_image_inputs(x, c, 0.4, V_IMG, torch.Generator().manual_seed(1)))
    with pytest.raises(WorldModelError, match="image_noise"):
        corrupt_image_inputs(x, c, 1.0, V_IMG)


# ---------------------------------------------------------------- data


def test_shard_rows_to_sequences_and_back(tmp_path):
    rows = write_dataset(tmp_path, {"rec_a": ("train", 9), "rec_b": ("train", 13)}, row_group=4)
    ds = ShardWindows(tmp_path, "train", 3, 3, stride_s=0.1, block_size=80)
    items = list(ds)
    assert len(items) == (9 - 5) + (13 - 5)
    vocab = Vocab(V_IMG, K)
    starts = [("rec_a", s) for s in range(4)] + [("rec_b", s) for s in range(8)]
    for (seq, comp), (rid, s) in zip(items, starts, strict=True):
        assert seq.shape == (80,) and comp[1] == TRAJ and comp[2] == IMAGE
        img, past, fut = parse_sequence(vocab, seq, 3, 3, T)
        r = rows[rid]
        assert np.array_equal(img, r["image_tokens"][s:s + 6])
        assert np.array_equal(past, r["traj_past_token"][s:s + 6])
        assert fut == r["traj_future_token"][s + 2]
    # frames-only layout (pre-training) and a stride of two frames
    ds2 = ShardWindows(tmp_path, "train", 3, 3, stride_s=0.2, layout="frames")
    seq, comp = next(iter(ds2))
    assert np.array_equal(parse_frames_sequence(vocab, seq, T), rows["rec_b"]["image_tokens"][0:11:2])  # rec_a is too short
    assert comp[T + 2] == IMAGE and comp[-1] == VIDEO and comp[0] == NONE
    with pytest.raises(WorldModelError, match="whole positive number of frames"):
        ShardWindows(tmp_path, "train", 3, 3, stride_s=0.15)


def test_windows_parquet_and_invalid_tokens(tmp_path):
    rows = write_dataset(tmp_path, {"r": ("train", 12)}, windows=[("train", "r", 2, 7), ("validation", "r", 0, 9)])
    items = list(ShardWindows(tmp_path, "train", 3, 3, stride_s=0.1))
    assert len(items) == 2  # the run 2..8 holds windows starting at 2 and 3
    img, _, _ = parse_sequence(Vocab(V_IMG, K), items[1][0], 3, 3, T)
    assert np.array_equal(img, rows["r"]["image_tokens"][3:9])


def _invalid(frame: int, column: str, value: int):
    def edit(rid, cols):
        cols[column][frame] = value
    return edit


def test_windows_with_invalid_trajectory_tokens_are_skipped_or_refused(tmp_path):
    # no meta/windows.parquet: a window holding a -1 (no trajectory) token is skipped
    a = tmp_path / "a"
    rows = write_dataset(a, {"r": ("train", 12)}, edit=_invalid(5, "traj_past_token", -1))
    clean = tmp_path / "clean"
    write_dataset(clean, {"r": ("train", 12)})
    # 12 frames hold windows at 0..6; the -1 at frame 5 is in windows 0..5 (the past tokens of
    # all six frames of a window are used), so only the window at 6 is left
    assert len(list(ShardWindows(clean, "train", 3, 3, stride_s=0.1))) == 7
    items = list(ShardWindows(a, "train", 3, 3, stride_s=0.1))
    assert len(items) == 1
    assert [len(x) for x in ShardWindows(a, "train", 3, 3, stride_s=0.1).trajectory_pairs()] == [1, 1]  # the same rule
    img, _, _ = parse_sequence(Vocab(V_IMG, K), items[0][0], 3, 3, T)
    assert np.array_equal(img, rows["r"]["image_tokens"][6:12])
    # listed as valid by meta/windows.parquet: refused, naming the recording and the frame
    b = tmp_path / "b"
    write_dataset(b, {"r": ("train", 12)}, windows=[("train", "r", 0, 12)], edit=_invalid(5, "traj_past_token", -1))
    with pytest.raises(DatasetError, match=r"frame 0 of recording 'r' as valid, but a trajectory token"):
        list(ShardWindows(b, "train", 3, 3, stride_s=0.1))
    with pytest.raises(DatasetError, match=r"frame 0 of recording 'r' as valid, but a trajectory token"):
        ShardWindows(b, "train", 3, 3, stride_s=0.1).trajectory_pairs()


def test_image_tokens_outside_the_vocabulary_are_refused(tmp_path):
    write_dataset(tmp_path, {"r": ("train", 12)}, edit=_invalid(7, "image_tokens", V_IMG))
    # caught while the shard is read, naming the file and its row group (frames 5..9)
    with pytest.raises(DatasetError, match=rf"train-00000-of-00001.parquet: row group 1 holds image token {V_IMG} >= V_img={V_IMG}"):
        list(ShardWindows(tmp_path, "train", 3, 3, stride_s=0.1))


def test_listed_windows_missing_from_the_shards_are_refused(tmp_path):
    # windows.parquet lists frames 0..14, the shard holds 0..11
    write_dataset(tmp_path, {"r": ("train", 12)}, windows=[("train", "r", 0, 15)])
    with pytest.raises(DatasetError, match=r"lists frames 0\.\.14 of recording 'r', but the train shards lack frame 12"):
        list(ShardWindows(tmp_path, "train", 3, 3, stride_s=0.1))


def test_token_array_windows_and_sampler_resume():
    tokens = np.random.default_rng(0).integers(0, V_IMG, (30, T))
    vocab = Vocab(V_IMG, 0)
    tr = TokenArrayWindows(tokens, vocab, 3, 0, 20)
    assert len(tr) == 18 and tr[0][0].shape == (3 * (T + 1),)
    ev = TokenArrayWindows(tokens, vocab, 3, 20, 30, last_only=True)
    assert len(ev) == 10 and int(ev.starts[0]) == 18
    seq, comp = ev[0]
    assert (comp[: 2 * (T + 1)] == NONE).all() and (comp[2 * (T + 1) + 1:] == VIDEO).all()
    assert np.array_equal(parse_frames_sequence(vocab, seq, T)[2], tokens[20])
    a = WindowSampler(tr, 4, seed=1)
    batches = [a.next_batch()[0] for _ in range(7)]  # crosses an epoch boundary
    b = WindowSampler(tr, 4, seed=1)
    [b.next_batch() for _ in range(3)]
    c = WindowSampler(tr, 4, seed=1)
    c.load_state_dict(b.state_dict())
    assert all(torch.equal(c.next_batch()[0], x) for x in batches[3:])
    with pytest.raises(VocabMismatchError):
        TokenArrayWindows(tokens + 100, vocab, 3)
    s, _ = frames_sequence(vocab, tokens[:2], 1)
    assert s[0] == vocab.bos_frame == V_IMG


def test_missing_column_is_named(tmp_path):
    write_dataset(tmp_path, {"r": ("train", 8)}, drop_column="traj_past_token")
    with pytest.raises(ShardSchemaError, match=r"missing column\(s\) \['traj_past_token'\]") as e:
        ShardWindows(tmp_path, "train", 3, 3, 0.1)
    assert "train-00000-of-00001.parquet" in str(e.value) and isinstance(e.value, ValueError)


def test_window_longer_than_block_size(tmp_path):
    write_dataset(tmp_path, {"r": ("train", 8)})
    with pytest.raises(ContextTooLongError, match="longer than the block size 50"):
        ShardWindows(tmp_path, "train", 3, 3, 0.1, block_size=50)


# ---------------------------------------------------------------- training


def _array_sources(seed=0):
    tokens = np.random.default_rng(seed).integers(0, V_IMG, (40, T))
    tokens[1::2] = tokens[::2]  # some frame-to-frame persistence to learn
    vocab = Vocab(V_IMG, 0)
    return (TokenArrayWindows(tokens, vocab, 3, 0, 30), TokenArrayWindows(tokens, vocab, 3, 30, 40, last_only=True))


def _frames_cfg(**kw):
    return tiny_cfg(traj_vocab=0, traj_slots=False, **kw)


def test_resume_gives_identical_training(tmp_path):
    tr, va = _array_sources()
    cfg = _frames_cfg(dropout_emb=0.1, dropout_resid=0.1, dropout_attn=0.1)
    noisy = functools.partial(tcfg, image_noise=0.2)  # input noise too is a function of (seed, step)
    ref = train(cfg, noisy(), tr, va, tmp_path / "ref")
    assert ref.status == "done" and ref.step == 6 and ref.best_val is not None

    def crash(step, model, metrics):
        if step == 4:
            raise KeyboardInterrupt  # the machine goes down after step 4 was written

    with pytest.raises(KeyboardInterrupt):
        train(cfg, noisy(), tr, va, tmp_path / "run", callback=crash)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 4
    res = train(cfg, noisy(), tr, va, tmp_path / "run")
    assert res.step == 6
    a, b = load_checkpoint(tmp_path / "ref" / "last.pt"), load_checkpoint(tmp_path / "run" / "last.pt")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert a["model_config"] == cfg.to_dict() and "optimizer" in a and a["finished"]
    assert [h["loss"] for h in ref.history] == [h["loss"] for h in res.history]
    again = train(cfg, noisy(), tr, va, tmp_path / "run")  # finished: nothing more to do
    assert again.step == 6 and again.message == "already finished"


def test_resume_on_another_dataset_is_refused(tmp_path):
    tr, va = _array_sources()
    train(_frames_cfg(), tcfg(max_steps=1), tr, None, tmp_path, data_id="dataset-a")
    with pytest.raises(WorldModelError, match=r"trained on dataset dataset-a, not on this one \(dataset-b\)"):
        train(_frames_cfg(), tcfg(max_steps=2), tr, None, tmp_path, data_id="dataset-b")
    same = train(_frames_cfg(), tcfg(max_steps=2), tr, None, tmp_path, data_id="dataset-a")
    assert same.step == 1 and same.message == "already finished"  # the same data resumes


def test_resume_from_another_size_is_refused(tmp_path):
    tr, va = _array_sources()
    train(_frames_cfg(), tcfg(max_steps=1), tr, None, tmp_path)
    with pytest.raises(ConfigMismatchError, match=r"n_embd: requested 64 vs checkpoint 32"):
        train(_frames_cfg(n_embd=64), tcfg(max_steps=2), tr, None, tmp_path)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, caplog):
    tr, va = _array_sources()

    def poison(step, model, metrics):
        if step == 3:
            with torch.no_grad():
                model.h[0].mlp.c_fc.weight.fill_(float("nan"))

    res = train(_frames_cfg(), tcfg(max_steps=10, eval_interval=100), tr, None, tmp_path, callback=poison)
    assert res.status == "nan" and res.step == 3
    assert "step 4" in res.message and "keeps the last good state (step 3)" in res.message
    ck = load_checkpoint(tmp_path / "last.pt")
    assert ck["step"] == 3 and all(torch.isfinite(v).all() for v in ck["model"].values())
    assert any("non-finite loss" in r.message for r in caplog.records)


def _dataset_cfg(steps=2) -> GPTTrainConfig:
    t = dict(max_steps=steps, batch_size=2, eval_interval=steps, checkpoint_interval=steps, progress=False,
             eval_batch_size=4, warmup_steps=1)
    return GPTTrainConfig(size="tiny", n_in=3, n_out=3, stride_s=0.1, block_size=64,
                          pretrain=TrainConfig(**t, loss_weights=(0.3, 0.7, 0.0)), finetune=TrainConfig(**t))


def test_two_phases_on_a_dataset_and_vocab_mismatch(tmp_path):
    write_dataset(tmp_path / "ds", {"a": ("train", 10), "b": ("validation", 8)})
    out = train_gpt(tmp_path / "ds", tmp_path / "run", _dataset_cfg())
    assert out["status"] == "done" and out["pretrain"]["step"] == 2 and out["finetune"]["step"] == 2
    assert out["heldout"]["traj"] is not None and out["heldout"]["n_traj"] == 3 * (6 + 1)
    ck = load_checkpoint(tmp_path / "run" / "finetune" / "best.pt")
    assert ck["model_config"]["traj_slots"] and not load_checkpoint(tmp_path / "run" / "pretrain" / "best.pt")[
        "model_config"]["traj_slots"]
    # a dataset whose vocabulary differs from the checkpoint's
    write_dataset(tmp_path / "ds2", {"a": ("train", 10)}, k=6)
    with pytest.raises(VocabMismatchError, match=r"V_img=16, K=6, T=8 \(vocab 26\).*K=4, T=8 \(vocab 24\)"):
        train_gpt(tmp_path / "ds2", tmp_path / "run", _dataset_cfg())


def test_trajectory_prior_is_the_training_windows_count_table(tmp_path):
    """fit_trajectory_prior by hand (counts, back-off to the future unigram, the back-off
    weight of least validation CE), and train_gpt sets it at the fine-tuning's start: the
    checkpoint holds exactly that table after training (a buffer, never trained), and a run
    without it given is refused."""
    from models.gpt_train import PRIOR_ALPHAS, fit_trajectory_prior

    write_dataset(tmp_path / "ds", {"a": ("train", 12), "b": ("validation", 10)})
    tr = ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1)
    va = ShardWindows(tmp_path / "ds", "validation", 3, 3, 0.1)
    past, fut = tr.trajectory_pairs()
    seqs = [t for t, _ in tr]
    assert len(past) == len(seqs) == 12 - 5
    v = tr.vocab
    b = 2 + T
    assert [int(s[2 * b + 1]) - v.traj_offset for s in seqs] == past.tolist()  # the third frame's past slot
    assert [int(s[3 * b + 1]) - v.traj_offset for s in seqs] == fut.tolist()  # the future slot
    logp, info = fit_trajectory_prior(tr, va, K)
    a = info["alpha"]
    counts = np.zeros((K, K))
    np.add.at(counts, (past, fut), 1)
    u = (np.bincount(fut, minlength=K) + 1.0) / (len(fut) + K)
    want = np.log((counts + a * u) / (counts.sum(1, keepdims=True) + a))
    assert np.allclose(logp.numpy(), want, atol=1e-6) and np.allclose(np.exp(want).sum(1), 1.0)
    vp, vf = va.trajectory_pairs()
    ces = {x: -np.mean(np.log(((counts + x * u) / (counts.sum(1, keepdims=True) + x))[vp, vf])) for x in PRIOR_ALPHAS}
    assert a == min(ces, key=ces.get) and info["val_windows"] == len(vp) == 10 - 5
    assert fit_trajectory_prior(tr, None, K)[1]["alpha"] == max(PRIOR_ALPHAS)  # no validation: the smoothest

    import dataclasses

    cfg = dataclasses.replace(_dataset_cfg(), traj_prior=True)
    out = train_gpt(tmp_path / "ds", tmp_path / "run", cfg)
    assert out["status"] == "done" and out["traj_prior"]["alpha"] == a
    ck = load_checkpoint(tmp_path / "run" / "finetune" / "last.pt")
    assert ck["model_config"]["traj_prior"] and torch.allclose(ck["model"]["traj_prior_logp"], logp)
    assert not load_checkpoint(tmp_path / "run" / "pretrain" / "last.pt")["model"]["traj_prior_logp"].any()
    mcfg = GPTConfig.from_dict(ck["model_config"])
    with pytest.raises(WorldModelError, match="trajectory prior .* none was given"):
        train(mcfg, _dataset_cfg().finetune, tr, None, tmp_path / "fresh")


def test_cross_fitted_prior_leaves_each_windows_recording_out(tmp_path, caplog):
    """crossfit_trajectory_prior by hand: recordings dealt round-robin into min(n, recordings)
    folds, table f = the count table (the full prior's back-off) of the other folds' windows;
    the training windows then carry their fold, batches stack it, and train_gpt trains with
    them while the checkpoint keeps the full table for inference. One recording: no folds."""
    import dataclasses

    from models.gpt_train import crossfit_trajectory_prior, past_template_table

    write_dataset(tmp_path / "ds", {"a": ("train", 12), "b": ("train", 11), "c": ("train", 10),
                                    "v": ("validation", 10)})
    tr = ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1)
    past, fut, rids = tr.trajectory_pairs_by_recording()
    assert sorted(set(rids.tolist())) == ["a", "b", "c"] and len(past) == 7 + 6 + 5
    folds, fold_of = crossfit_trajectory_prior(tr, K, 2, alpha=3.0)
    assert fold_of == {"a": 0, "b": 1, "c": 0} and tuple(folds.shape) == (2, K, K)
    for f, others in ((0, ["b"]), (1, ["a", "c"])):
        keep = np.isin(rids, others)
        counts = np.zeros((K, K))
        np.add.at(counts, (past[keep], fut[keep]), 1)
        u = (np.bincount(fut[keep], minlength=K) + 1.0) / (keep.sum() + K)
        assert np.allclose(folds[f].numpy(), np.log((counts + 3.0 * u) / (counts.sum(1, keepdims=True) + 3.0)), atol=1e-6)
    empty = np.zeros(0, np.int64)
    assert np.allclose(folds[1].numpy(), past_template_table(past[rids != "b"], fut[rids != "b"], empty,
                                                             empty, K, (3.0,))[0], atol=1e-6)
    assert crossfit_trajectory_prior(tr, K, 10, alpha=3.0)[0].shape[0] == 3  # never more folds than recordings
    tr.fold_of = fold_of
    items = list(tr)
    assert [int(it[2]) for it in items] == [fold_of[r] for r in rids]
    sampler = WindowSampler(tr, 4, seed=0)
    xb, cb, fb = sampler.next_batch()
    assert fb.dtype == torch.int64 and fb.shape == (4,) and xb.shape[0] == cb.shape[0] == 4

    cfg = dataclasses.replace(_dataset_cfg(), traj_prior=True, traj_prior_folds=2)
    out = train_gpt(tmp_path / "ds", tmp_path / "run", cfg)
    assert out["status"] == "done" and out["traj_prior"]["folds"] == 2
    full, _ = past_template_table(past, fut, *ShardWindows(tmp_path / "ds", "validation", 3, 3, 0.1).trajectory_pairs(),
                                  K)
    ck = load_checkpoint(tmp_path / "run" / "finetune" / "last.pt")
    assert np.allclose(ck["model"]["traj_prior_logp"].numpy(), full, atol=1e-6)  # inference: the full table

    write_dataset(tmp_path / "one", {"a": ("train", 12)})
    with caplog.at_level("WARNING"):
        assert crossfit_trajectory_prior(ShardWindows(tmp_path / "one", "train", 3, 3, 0.1), K, 2, 3.0) == (None, None)
    assert "1 training recording(s)" in caplog.text


def test_ddp_gloo_two_processes(tmp_path):
    """torchrun with 2 CPU processes (gloo): both phases run, rank 0 writes the checkpoints."""
    write_dataset(tmp_path / "ds", {"a": ("train", 16), "b": ("validation", 8)})
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "models.gpt_train", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--size", "tiny",
           "--n-in", "3", "--n-out", "3", "--stride", "0.1", "--pretrain-steps", "2", "--finetune-steps", "2",
           "--batch-size", "2", "--no-progress", "--device", "cpu"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    ck = load_checkpoint(tmp_path / "run" / "finetune" / "last.pt")
    assert ck["step"] == 2 and len(ck["sampler"]) == 2 and ck["finished"]
    assert ck["sampler"][0]["offset"] == ck["sampler"][1]["offset"] == 4  # each rank drew its own 2 x 2 windows


def test_main_reports_bad_input(tmp_path, capsys):
    write_dataset(tmp_path, {"r": ("train", 8)}, drop_column="image_tokens")
    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--size", "tiny", "--no-progress"]) == 2
    assert "missing column(s) ['image_tokens']" in capsys.readouterr().err
    # recordings too short for one window of 3 + 3 frames 0.5 s apart (26 frames at 10 Hz)
    short = tmp_path / "short"
    write_dataset(short, {"r": ("train", 20), "v": ("validation", 20)})
    assert main(["--data", str(short), "--out", str(tmp_path / "o2"), "--size", "tiny", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "the train split has no full window of 3+3 frames 0.5 s apart (26 consecutive frames" in err
    assert "1 recording(s) have at most 20 frames" in err and not (tmp_path / "o2" / "pretrain").exists()


# ---------------------------------------------------------------- baselines and metrics


def test_count_table_by_hand():
    # 2 positions, 4 frames; same-position pairs: 0->0, 0->1, 1->0 (position 0), 1->2, 2->2, 2->2 (position 1)
    tokens = np.array([[0, 1], [0, 2], [1, 2], [0, 2]])
    table = CountTable(vocab=3, alpha=1.0).fit(tokens)
    u = np.array([4, 3, 4]) / 11.0  # add-one unigram of the 8 tokens, counts (3, 2, 3)
    assert np.allclose(table.uni, u)
    # p(x | c=0) = (n(0, x) + u(x)) / (n(0) + 1) with n(0, .) = (1, 1, 0)
    assert np.allclose(table.prob(np.array([0, 0, 0]), np.arange(3)), (np.array([1, 1, 0]) + u) / 3)
    test = np.array([[0, 2], [1, 2]])  # frame 1 given frame 0: pairs 0->1, 2->2
    p1 = (1 + u[1]) / 3  # n(0, 1) = 1, n(0) = 2
    p2 = (2 + u[2]) / 3  # n(2, 2) = 2, n(2) = 2
    assert math.isclose(table.ce(test, 1, 2), -(math.log(p1) + math.log(p2)) / 2)
    # per-position add-one unigram on the 4 frames, scored on frame 0 = (0, 1):
    # position 0 counts (3, 1, 0) + 1 -> p(0) = 4/7; position 1 counts (0, 1, 3) + 1 -> p(1) = 2/7
    assert math.isclose(per_position_unigram_ce(tokens, slice(0, 4), slice(0, 1), 3, add=1.0),
                        -(math.log(4 / 7) + math.log(2 / 7)) / 2)


def test_commavq_count_table_reference(commavq_tokens):
    tokens = np.load(commavq_tokens)
    alpha, _ = choose_alpha(tokens, 900, 1000, 1024)
    ce = CountTable(1024, alpha).fit(tokens[:1000]).ce(tokens, 1000, 1200)
    assert 3.65 < ce < 3.85  # the README: about 3.75 nats


def test_trajectory_metrics():
    pred, true = np.array([0, 0, 1, 2, 2, 2]), np.array([0, 1, 1, 2, 2, 0])
    m = traj_prf(pred, true, 3)
    # template 0: P 1/2 R 1/2; 1: P 1 R 1/2; 2: P 2/3 R 1
    assert math.isclose(m["precision"], (0.5 + 1 + 2 / 3) / 3) and math.isclose(m["recall"], (0.5 + 0.5 + 1) / 3)
    assert math.isclose(m["f1"], (0.5 + 2 / 3 + 0.8) / 3) and math.isclose(m["accuracy"], 4 / 6)
    a = np.array([[0, 0], [1, 0], [2, 0]], float)
    assert dtw(a, a) == 0 and math.isclose(dtw(a, a + [0, 1]), 3.0)
    assert math.isclose(dtw(a, np.array([[0, 0], [2, 0]], float)), 1.0)  # the middle point warps to either end
    templates = np.stack([a, a * 2, -a])
    paths = template_paths(templates, np.array([1, 2]))
    assert paths.shape == (2, 3, 2) and np.allclose(paths[1], -a)
    assert math.isclose(mean_dtw(paths, np.stack([a * 2, -a])), 0.0)
    assert np.allclose(most_frequent_paths(np.array([2, 2, 0]), templates, 4), np.repeat(-a[None], 4, 0))
    past = np.array([[[-3, 0], [-2, 0], [-1, 0.5]]])  # last step moved +1 m forward, -0.5 m left
    assert np.allclose(constant_velocity_paths(past)[0], [[1, -0.5], [2, -1.0], [3, -1.5]])


def test_psnr_with_a_stand_in_decoder():
    rng = np.random.default_rng(0)
    palette = rng.uniform(-1, 1, (V_IMG, 3))

    def decode(tokens):  # (B, T) -> (B, 3, 16, 32): each token a flat 8 x 8 patch of its palette colour
        img = palette[np.asarray(tokens)].reshape(-1, GRID[0], GRID[1], 3)
        return np.repeat(np.repeat(img, 8, axis=1), 8, axis=2).transpose(0, 3, 1, 2)

    true = rng.integers(0, V_IMG, (3, T))
    assert predicted_frame_psnr(true, true, decode)["psnr"] == float("inf")
    pred = true.copy()
    pred[:, 0] = (pred[:, 0] + 1) % V_IMG  # one wrong token of eight
    out = predicted_frame_psnr(pred, true, decode)
    want = [psnr(decode(pred[i:i + 1]), decode(true[i:i + 1])) for i in range(3)]
    assert np.allclose(out["per_frame"], want) and 5 < out["psnr"] < 40
    assert math.isclose(psnr(np.zeros(4), np.full(4, 0.2)), 10 * math.log10(4 / 0.04))


def test_evaluate_reports_components_and_perplexity():
    tr, va = _array_sources()
    model = GPT(_frames_cfg())
    ev = evaluate(model, va, (0.3, 0.7, 0.0), batch_size=4)
    assert ev["image"] is None and ev["traj"] is None and ev["n_video"] == 10 * T
    assert math.isclose(ev["ppl"], math.exp(ev["ce"])) and math.isclose(ev["ce"], ev["video"])
    assert abs(ev["ce"] - math.log(V_IMG + 4)) < 0.5  # untrained: close to uniform over the vocabulary


def test_evaluate_scores_the_future_trajectory_token_alone(tmp_path):
    """``future_traj`` is the CE of the target after BOS_TRAJ (by hand from the logits, one per
    window), ``future_traj_acc`` its top-1 among the K trajectory ids; a frames-only model has none."""
    write_dataset(tmp_path, {"b": ("validation", 12)})
    va = ShardWindows(tmp_path, "validation", 3, 3, 0.1)
    torch.manual_seed(0)
    model = GPT(tiny_cfg(block_size=64))
    ev = evaluate(model, va, (0.1, 0.3, 0.6), batch_size=3)
    v = va.vocab
    ces, hits = [], []
    with torch.no_grad():
        for x, _ in va:
            x = torch.as_tensor(x)[None]
            logits = model(x[:, :-1])[0]
            (i,) = (x[0, :-1] == v.bos_traj).nonzero(as_tuple=True)
            tgt = int(x[0, i + 1])
            ces.append(float(torch.nn.functional.cross_entropy(logits[i], x[0, i + 1])))
            hits.append(int(logits[i, v.traj_offset:v.traj_offset + K].argmax()) + v.traj_offset == tgt)
    assert ev["n_future_traj"] == len(ces) == 12 - 5 and ev["n_traj"] == 7 * len(ces)
    assert math.isclose(ev["future_traj"], float(np.mean(ces)), rel_tol=1e-5)
    assert ev["future_traj_acc"] == float(np.mean(hits))
    frames = evaluate(GPT(_frames_cfg()), _array_sources()[1], (0.3, 0.7, 0.0), batch_size=4)
    assert frames["future_traj"] is None and frames["future_traj_acc"] is None and frames["n_future_traj"] == 0


def test_best_checkpoint_is_chosen_by_the_named_figure(tmp_path, monkeypatch):
    """``select_by`` names the held-out figure that keeps best.pt: best_step is the argmin of
    that figure over the evaluations; a frames-only phase falls back to the loss; an unknown
    figure, or resuming under another one, is refused."""
    write_dataset(tmp_path / "ds", {"a": ("train", 16), "b": ("validation", 12)})
    tr = ShardWindows(tmp_path / "ds", "train", 3, 3, 0.1)
    va = ShardWindows(tmp_path / "ds", "validation", 3, 3, 0.1)
    mcfg = tiny_cfg(block_size=64)
    common = dict(max_steps=8, eval_interval=1, lr=1e-2, loss_weights=(0.1, 0.3, 0.6))
    for key in ("loss", "future_traj"):
        res = train(mcfg, tcfg(select_by=key, **common), tr, va, tmp_path / key)
        figures = [h[key] for h in res.history]
        assert res.best_val == min(figures) and res.best_step == res.history[int(np.argmin(figures))]["step"]
        assert load_checkpoint(tmp_path / key / "best.pt")["step"] == res.best_step
    # scripted held-out figures that disagree: the loss falls throughout, the future CE is
    # least at the second evaluation
    import models.gpt_loop as loop

    script = iter([(5.0, 3.0), (4.0, 1.0), (3.0, 2.0), (2.0, 4.0)])

    def scripted(*args, **kw):
        loss, fut = next(script)
        return {"loss": loss, "future_traj": fut, "future_traj_acc": 0.5}

    monkeypatch.setattr(loop, "evaluate", scripted)
    res = train(mcfg, tcfg(select_by="future_traj", **{**common, "max_steps": 4}), tr, va, tmp_path / "scripted")
    assert (res.best_step, res.best_val) == (2, 1.0)
    assert load_checkpoint(tmp_path / "scripted" / "best.pt")["step"] == 2
    monkeypatch.undo()
    frames = train(_frames_cfg(), tcfg(select_by="future_traj"), *_array_sources(), tmp_path / "frames")
    assert frames.best_val == min(h["loss"] for h in frames.history)
    with pytest.raises(WorldModelError, match=r"select_by='dtw': best.pt is chosen by one of loss, future_traj"):
        train(mcfg, tcfg(select_by="dtw"), tr, va, tmp_path / "bad")
    with pytest.raises(WorldModelError, match=r"kept best.pt by select_by='loss', this config asks for 'future_traj'"):
        train(mcfg, tcfg(select_by="future_traj", **{**common, "max_steps": 9}), tr, va, tmp_path / "loss")


def test_corrupt_shards_and_checkpoints_are_named(tmp_path):
    import pipelines.report as report_mod

    write_dataset(tmp_path / "ds", {"r": ("train", 12)})
    shard = tmp_path / "ds" / "data" / "train-00000-of-00001.parquet"
    shard.write_bytes(shard.read_bytes()[:200])  # truncated: the footer is gone
    with pytest.raises(DatasetError, match=r"train-00000-of-00001.parquet: not a readable Parquet file.*d3nav validate"):
        ShardWindows(tmp_path / "ds", "train", 3, 3, stride_s=0.1)
    from pipelines.contracts.errors import DatasetError as PipelinesDatasetError

    with pytest.raises(PipelinesDatasetError, match="train-00000-of-00001.parquet: not a readable Parquet file"):
        report_mod.report(tmp_path / "ds", tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()
    (tmp_path / "bad.pt").write_text("garbage")
    with pytest.raises(WorldModelError, match=r"bad.pt: not a readable GPT checkpoint"):
        load_checkpoint(tmp_path / "bad.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(WorldModelError, match=r"list.pt: not a GPT checkpoint \(holds a list"):
        load_checkpoint(tmp_path / "list.pt")


def test_commavq_token_files_are_checked(tmp_path):
    from models.commavq import run_commavq

    with pytest.raises(WorldModelError, match=r"nope.npy: not found; expected commaVQ tokens"):
        run_commavq(tmp_path / "nope.npy", tmp_path / "out")
    (tmp_path / "poses.txt").write_text("1 0 0 0\n")
    with pytest.raises(WorldModelError, match=r"poses.txt: not a readable .npy array"):
        run_commavq(tmp_path / "poses.txt", tmp_path / "out")
    good = np.random.default_rng(0).integers(0, 1024, (1100, 128)).astype(np.int16)
    np.save(tmp_path / "t.npy", good)
    (tmp_path / "cut.npy").write_bytes((tmp_path / "t.npy").read_bytes()[:5000])
    with pytest.raises(WorldModelError, match=r"cut.npy: not a readable .npy array"):
        run_commavq(tmp_path / "cut.npy", tmp_path / "out")
    np.save(tmp_path / "f.npy", good.astype(np.float32))
    with pytest.raises(WorldModelError, match=r"f.npy: tokens are float32; expected integers"):
        run_commavq(tmp_path / "f.npy", tmp_path / "out")
    np.save(tmp_path / "short.npy", good[:50])
    with pytest.raises(WorldModelError, match=r"short.npy: 50 frames; .* needs at least 1004 frames"):
        run_commavq(tmp_path / "short.npy", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_training_config_files_are_checked(tmp_path):
    import dataclasses

    from models.gpt_train import read_train_config

    with pytest.raises(WorldModelError, match=r"nope.json: no such training config"):
        read_train_config(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(WorldModelError, match=r"bad.json: not JSON"):
        read_train_config(tmp_path / "bad.json")
    (tmp_path / "typo.json").write_text('{"sizee": "XS"}')
    with pytest.raises(WorldModelError, match=r"typo.json: .*sizee.*GPTTrainConfig fields: .*size"):
        read_train_config(tmp_path / "typo.json")
    (tmp_path / "ok.json").write_text(json.dumps(dataclasses.asdict(GPTTrainConfig())))
    assert read_train_config(tmp_path / "ok.json") == GPTTrainConfig()
