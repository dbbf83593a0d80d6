"""``d3nav paper-tables``: the three tables hold the numbers the evaluations measure in
the same call, every paper size without a run says so, and missing inputs are named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from models.gpt import WorldModelError
from models.gpt_eval import evaluate_dataset
from models.paper_tables import NO_CHECKPOINT, NOT_TRAINED, main, paper_tables
from models.vqvae import RATIO_EPS, ReconMetrics
from tests.models.test_gpt_eval import gpt_cfg, save_gpt, save_tokenizer, write_dataset


def test_abs_rel_and_sq_rel_by_hand():
    g = np.full((1, 2, 2, 3), 100, np.uint8)
    p = g.copy()
    p[0, 0, 0] = 150  # one pixel of four, every channel
    m = ReconMetrics()
    m.add(g, p)
    r = m.result()
    eps = RATIO_EPS
    gi, pi = 100 / 255, 150 / 255
    assert r["abs_rel"] == pytest.approx((pi - gi) / (gi + eps) / 4, rel=1e-5)
    assert r["sq_rel"] == pytest.approx((pi - gi) ** 2 / (gi + eps) / 4, rel=1e-5)
    assert r["a1"] == pytest.approx(0.75)  # 150 / 100 = 1.5 > 1.25


@pytest.fixture()
def dataset(tmp_path):
    tok = tmp_path / "tok.pt"
    sha = save_tokenizer(tok)
    ds = tmp_path / "ds"
    write_dataset(ds, {"tr": ("train", [1] * 30 + [2] * 10), "te": ("test", [1] * 30)}, tokenizer_sha=sha)
    return ds, tok


def test_tables_hold_what_the_evaluations_measure(dataset, tmp_path):
    ds, tok = dataset
    run = save_gpt(tmp_path / "gpt.pt", gpt_cfg())
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    np.save(frames / "frames.npy", rng.integers(0, 255, (6, 128, 256, 3), dtype=np.uint8))
    md = paper_tables(ds, tmp_path / "out", [run], [tok], [frames], tokenizer=tok, window=(3, 3, 0.5))
    text = md.read_text()
    got = json.loads((tmp_path / "out" / "paper_tables.json").read_text())
    ref = evaluate_dataset(run, ds, tok, "test", 3, 3, 0.5, frames=True, speed_repeats=1)
    row = got["table1"][0]
    assert row["F1"] == pytest.approx(ref["traj"]["model"]["f1"]) and row["DTW"] == pytest.approx(
        ref["traj"]["model"]["dtw_m"])
    assert row["Prec"] == pytest.approx(ref["traj"]["model"]["accuracy"]) and row["CE"] == pytest.approx(
        ref["ce"]["traj"])
    assert row["L"] == 1 and row["D_E"] == 0.0
    # every paper size without a run says so
    lines = text.splitlines()
    for size in ("XS", "S", "M", "L", "XL"):
        row_of = [ln for ln in lines if ln.startswith(f"| {size} |")]
        assert len(row_of) == 1 and NOT_TRAINED in row_of[0], size
    # table 2: the tiny 8x16 tokenizer is a plain V16x8 row; the other three variants say so
    t2 = got["table2"][0]
    assert t2["variant"] == "8x16" and t2["compression"] == 256 and 0 < t2["rmse"] < 1
    assert text.count(NO_CHECKPOINT) == 3
    # table 3: the model's decoded next frame and copy-last, on the same windows as eval-gpt
    t3 = row["next_frame"]
    assert t3["copy_last"]["table3"]["rmse"] == pytest.approx(ref["next_frame"]["copy_last"]["table3"]["rmse"])
    assert "| copy last frame |" in text and "| GPT " in text.split("## Table 3")[1]


def test_missing_inputs_are_named(dataset, tmp_path, caplog):
    ds, tok = dataset
    with pytest.raises(WorldModelError, match="nothing to measure"):
        paper_tables(ds, tmp_path / "o")
    with pytest.raises(WorldModelError, match="need --frames"):
        paper_tables(ds, tmp_path / "o", tokenizers=[tok])
    with pytest.raises(WorldModelError, match="no finetune/best.pt"):
        paper_tables(ds, tmp_path / "o", gpt_runs=[tmp_path])
    bare = tmp_path / "bare"
    write_dataset(bare, {"tr": ("train", [1] * 30)})
    assert main(["--data", str(bare), "--out", str(tmp_path / "o"), "--gpt", str(tmp_path / "x.pt")]) == 2
    assert "['test'] are missing or empty" in caplog.text
