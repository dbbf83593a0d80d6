"""The shared contracts: token ids, the sequence layout, the frame format, the crop rule."""

from __future__ import annotations

import numpy as np
import pytest

from autolabel.frames import apply_crop, crop_plan
from pipelines.contracts.camera import CameraModel
from pipelines.contracts.schema import (
    Vocab,
    build_sequence,
    frame_schema,
    frame_to_model,
    model_to_frame,
    parse_sequence,
    sequence_len,
)


def test_vocab_ids_follow_sizes():
    v = Vocab(1024, 256)
    assert (v.traj_offset, v.bos_frame, v.bos_traj, v.eos, v.pad, v.size) == (1024, 1280, 1281, 1282, 1283, 1284)
    assert Vocab.from_info({"V_img": 1024, "K": 256, "token_ids": {"BOS_FRAME": 1280, "PAD": 1283}}) == v
    with pytest.raises(ValueError, match="disagree"):
        Vocab.from_info({"V_img": 1024, "K": 128, "token_ids": {"BOS_FRAME": 1280, "PAD": 1283}})
    with pytest.raises(ValueError):
        v.traj_token(256)


def test_sequence_round_trip_and_layout():
    rng = np.random.default_rng(0)
    v = Vocab(1024, 256)
    n_in, n_out, t = 3, 2, 128
    img = rng.integers(0, 1024, (n_in + n_out, t))
    past = rng.integers(0, 256, n_in + n_out)
    seq = build_sequence(v, img, past, 17, n_in, block_size=1000)
    assert seq.shape == (1000,)
    assert seq[0] == v.bos_frame and seq[1] == v.traj_token(past[0])
    pos = n_in * (t + 2)
    assert seq[pos] == v.bos_traj and seq[pos + 1] == v.traj_token(17)
    L = sequence_len(n_in, n_out, t)
    assert seq[L - 1] == v.eos and np.all(seq[L:] == v.pad)
    img2, past2, fut = parse_sequence(v, seq, n_in, n_out, t)
    assert np.array_equal(img2, img) and np.array_equal(past2, past) and fut == 17
    with pytest.raises(ValueError, match="exceeds the block size"):
        build_sequence(v, img, past, 17, n_in, block_size=100)


def test_frame_format_round_trip():
    rng = np.random.default_rng(1)
    f = rng.integers(0, 256, (128, 256, 3), dtype=np.uint8)
    x = frame_to_model(f)
    assert x.shape == (3, 128, 256) and x.min() >= -1 and x.max() <= 1
    assert np.array_equal(model_to_frame(x), f)


def test_frame_schema_columns():
    s = frame_schema()
    assert s.field("image_tokens").type.list_size == 128
    assert str(s.field("image_tokens").type.value_type) == "uint16"
    assert s.field("traj_future").type.list_size == 16 and s.field("pose").type.list_size == 12
    assert s.field("gps_lat").nullable and not s.field("speed_mps").nullable
    assert s.field("cause").nullable and str(s.field("cause").type) == "string"


@pytest.mark.parametrize("w,h", [(512, 256), (1226, 370), (640, 480), (2048, 1024), (100, 50)])
def test_crop_keeps_aspect_and_intrinsics(w, h):
    cam = CameraModel(fx=0.8 * w, fy=0.8 * w, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h)
    plan = crop_plan(w, h, cam.fy, cam.cy, 0.05)
    assert abs(plan.sx - plan.sy) < 0.02  # uniform scale: no squashing
    img = np.zeros((h, w, 3), np.uint8)
    out = apply_crop(img, plan)
    assert out.shape == (128, 256, 3)
    c = cam.scaled(plan.sx, plan.sy, plan.resized_w, plan.resized_h).cropped(plan.x0, plan.y0, 256, 128)
    # a 3-D point projects to the same place as in the resized+cropped source
    X = np.array([1.0, 0.5, 10.0])
    u0 = cam.fx * X[0] / X[2] + cam.cx
    v0 = cam.fy * X[1] / X[2] + cam.cy
    u1 = c.fx * X[0] / X[2] + c.cx
    v1 = c.fy * X[1] / X[2] + c.cy
    assert u1 == pytest.approx((u0 + 0.5) * plan.sx - 0.5 - plan.x0)
    assert v1 == pytest.approx((v0 + 0.5) * plan.sy - 0.5 - plan.y0)
    # the horizon stays inside the frame
    v_h = c.cy - c.fy * np.tan(0.05)
    assert 0 <= v_h < 128


def test_resample_indices():
    from autolabel.frames import resample_indices

    t = (np.arange(0, 61) * 50_000_000).astype(np.int64)  # 20 Hz, 3 s
    grid, idx, gaps = resample_indices(t, 10.0)
    assert len(grid) == 31 and np.array_equal(idx, np.arange(0, 61, 2)) and gaps == 0
    t30 = np.round(np.arange(0, 91) * 1e9 / 30).astype(np.int64)
    grid, idx, gaps = resample_indices(t30, 10.0)
    assert np.all(np.abs(t30[idx] - grid) <= 1) and gaps == 0
    t5 = (np.arange(0, 11) * 200_000_000).astype(np.int64)  # 5 Hz source: every other grid slot is a gap
    grid, idx, gaps = resample_indices(t5, 10.0)
    assert len(idx) == 11 and gaps == 10
    # 1 Hz stills (CamVid's train drives): every still is kept on the grid time it falls on
    t1 = (np.arange(0, 6) * 1_000_000_000).astype(np.int64)
    grid, idx, gaps = resample_indices(t1, 10.0)
    assert idx.tolist() == list(range(6)) and np.array_equal(grid, t1) and gaps == 51 - 6
