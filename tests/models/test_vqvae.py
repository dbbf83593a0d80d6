"""The VQ-VAE tokenizer: shapes, quantizer mechanics, checkpoints, training, export, bad input."""

from __future__ import annotations

import hashlib
import json
import warnings

import numpy as np
import pytest
import torch

from models.tokenizer_train import (
    STATE_NAME,
    FrameSet,
    TrainConfig,
    batch_positions,
    train_tokenizer,
)
from models.vqvae import (
    VQVAE,
    EMAVectorQuantizer,
    ReconMetrics,
    export_torchscript,
    load_checkpoint,
    prepare_frames,
    save_checkpoint,
    to_frames,
    to_model,
)
from models.vqvae_config import (
    CheckpointHashError,
    CheckpointMismatchError,
    TokenizerError,
    TrainingDivergedError,
    VQVAEConfig,
    preset,
)
from pipelines.contracts.fsutil import sha256_file


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: on a shared 2-core machine two threads wait on each other (10x slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny(**kw) -> VQVAEConfig:
    return preset("tiny", **kw)


def scenes(n: int, seed: int = 0) -> np.ndarray:
    """uint8 (n, 128, 256, 3) structured frames: sky/road gradient plus moving boxes."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, 128)[:, None, None]
    base = np.where(y < 0.45, [150, 190, 235], [90, 90, 95]) * (0.8 + 0.2 * y)
    out = np.empty((n, 128, 256, 3), np.uint8)
    for i in range(n):
        f = base * np.ones((1, 256, 1))
        for _ in range(3):
            x0, y0 = rng.integers(0, 220), rng.integers(40, 100)
            f[y0:y0 + 24, x0:x0 + 32] = rng.integers(0, 255, 3)
        out[i] = np.clip(f + rng.normal(0, 2, f.shape), 0, 255).astype(np.uint8)
    return out


@pytest.fixture
def recordings(tmp_path):
    """Two 'recordings' as the ingest / importance stages write them."""
    dirs = []
    for k in range(2):
        fd, idir = tmp_path / f"rec{k}" / "frames", tmp_path / f"rec{k}" / "importance"
        fd.mkdir(parents=True)
        idir.mkdir(parents=True)
        f = scenes(12, seed=k)
        np.save(fd / "frames.npy", f)
        w = np.full((12, 128, 256), 0.1, np.float16)
        w[:, 40:] = 1.0
        np.save(idir / "importance.npy", w)
        dirs.append((fd, idir))
    return dirs


def quick_cfg(**kw) -> TrainConfig:
    base = dict(steps=6, batch_size=2, lr=2e-3, warmup_steps=2, ckpt_every=3, log_every=3,
                eval_frames=4, grid_frames=2)
    return TrainConfig(**{**base, **kw})


# ---------------------------------------------------------------- shapes and ranges


@pytest.mark.parametrize("variant,tokens,grid", [("8x16", 128, (8, 16)), ("16x32", 512, (16, 32))])
def test_encoder_decoder_shapes_and_ranges(variant, tokens, grid):
    torch.manual_seed(0)
    cfg = tiny(variant=variant)
    assert cfg.tokens == tokens and cfg.grid == grid and cfg.compression == 128 * 256 // tokens
    m = VQVAE(cfg).train()
    x = to_model(scenes(3))
    assert x.shape == (3, 3, 128, 256) and float(x.min()) >= -1 and float(x.max()) <= 1
    x_hat, loss, info = m(x)
    assert x_hat.shape == x.shape and loss.ndim == 0 and float(loss.detach()) >= 0
    assert info.indices.shape == (3, *grid) and 1 <= float(info.perplexity) <= cfg.codebook_size
    m.eval()
    t = m.encode_indices(x)
    assert t.shape == (3, tokens) and t.dtype == torch.int64
    assert int(t.min()) >= 0 and int(t.max()) < cfg.codebook_size
    # row-major flattening of the grid ('b h w -> b (h w)')
    _, _, info = m.encode(x)
    assert torch.equal(info.indices.reshape(3, -1), t)
    y = to_frames(m.decode_indices(t))
    assert y.shape == (3, 128, 256, 3) and y.dtype == np.uint8


def test_presets_downsample_and_levels():
    assert preset("cpu").downsample == 16 and preset("cpu").levels == 3
    assert preset("cpu", variant="16x32").levels == 2 and preset("gpu").levels == 5
    assert VQVAEConfig() == preset("cpu")  # the stage default is the cpu preset
    with pytest.raises(TokenizerError, match="levels"):
        VQVAEConfig(stem_stride=1, widths=(8, 8))
    with pytest.raises(TokenizerError, match="variant"):
        VQVAEConfig(variant="4x8")


# ---------------------------------------------------------------- the quantizer


def test_straight_through_gradient_and_codebook_values():
    torch.manual_seed(1)
    q = EMAVectorQuantizer(16, 4)
    q.train()
    z = torch.randn(2, 4, 3, 5, requires_grad=True)
    q(z)  # initialises the codebook from z
    codebook = q.embedding.clone()  # the codebook the next forward quantizes with (then updates)
    z_q, loss, info = q(z)
    # forward value: the chosen codebook vectors, which are the nearest ones
    e = codebook[info.indices.reshape(-1)].reshape(2, 3, 5, 4).permute(0, 3, 1, 2)
    flat = z.detach().permute(0, 2, 3, 1).reshape(-1, 4)
    assert torch.equal(info.indices.reshape(-1), torch.cdist(flat, codebook).argmin(1))
    assert torch.allclose(z_q, e, atol=1e-6)
    g = torch.randn_like(z_q)
    (z_q * g).sum().backward()
    assert torch.allclose(z.grad, g)  # identity gradient through the quantizer
    # the commitment loss pulls z towards sg(e): its gradient is 2 beta (z - e) / numel
    z.grad = None
    loss.backward()
    assert torch.allclose(z.grad, 2 * q.beta * (z - e).detach() / z.numel(), atol=1e-6)


def test_ema_update_formula_and_convergence():
    torch.manual_seed(2)
    centres = torch.tensor([[-4.0, 0.0], [4.0, 0.0], [0.0, 4.0], [0.0, -4.0]])
    q = EMAVectorQuantizer(4, 2, decay=0.9, dead_code_threshold=0.0)
    q.train()

    def batch():
        k = torch.randint(4, (256,))
        return (centres[k] + 0.3 * torch.randn(256, 2)).T.reshape(1, 2, 16, 16)

    gen = torch.Generator().manual_seed(0)
    q(batch(), gen)  # initialises from data
    before = q.cluster_size.clone()
    z = batch()
    _, _, info = q(z, gen)
    counts = torch.bincount(info.indices.reshape(-1), minlength=4).float()
    assert torch.allclose(q.cluster_size, 0.9 * before + 0.1 * counts, atol=1e-5)
    for _ in range(150):
        q(batch(), gen)
    # every centre is matched by one code within 0.15
    d = torch.cdist(centres, q.embedding)
    assert d.min(1).values.max() < 0.15
    # eval mode leaves the codebook alone
    q.eval()
    e0 = q.embedding.clone()
    q(batch())
    assert torch.equal(e0, q.embedding)


def test_dead_code_restart_moves_unused_codes_onto_data():
    torch.manual_seed(3)
    q = EMAVectorQuantizer(8, 2, decay=0.8, dead_code_threshold=0.5)
    q.train()
    gen = torch.Generator().manual_seed(0)
    data = lambda: (torch.randn(1, 2, 8, 8) * 0.5 + 1.0)  # noqa: E731
    q(data(), gen)
    with torch.no_grad():  # exile three codes far from the data: never chosen again
        q.embedding[:3] = 100.0
        q.embed_sum[:3] = 100.0 * q.cluster_size[:3, None]
    r0 = int(q.restarts)
    for _ in range(30):
        q(data(), gen)
    assert int(q.restarts) > r0
    assert float(q.embedding.abs().max()) < 10.0  # the exiled codes came back near the data
    # without restarts they stay exiled
    q2 = EMAVectorQuantizer(8, 2, decay=0.8, dead_code_threshold=0.0)
    q2.train()
    q2(data(), gen)
    with torch.no_grad():
        q2.embedding[:3] = 100.0
        q2.embed_sum[:3] = 100.0 * q2.cluster_size[:3, None]
    for _ in range(30):
        q2(data(), gen)
    assert int(q2.restarts) == 0 and float(q2.embedding[:3].min()) > 50


def test_importance_weighted_codebook_spends_codes_on_important_vectors():
    def run(weighted: bool) -> int:
        torch.manual_seed(6)
        q = EMAVectorQuantizer(8, 2, decay=0.9, dead_code_threshold=0.5)
        q.train()
        gen = torch.Generator().manual_seed(1)
        for _ in range(60):
            side = torch.randint(2, (256,))  # half the vectors at x = -5 (important), half at +5
            z = torch.randn(256, 2) + torch.stack([10.0 * side - 5.0, torch.zeros(256)], 1)
            w = torch.where(side == 0, 1.0, 0.005) if weighted else None
            q(z.T.reshape(1, 2, 16, 16), gen, None if w is None else w.reshape(1, 16, 16))
        return int((q.embedding[:, 0] < 0).sum())

    plain, weighted = run(False), run(True)
    assert 2 <= plain <= 6  # unweighted k-means splits the codes between the clusters
    assert weighted >= 7  # weighted: (almost) all codes describe the important cluster


def test_get_codebook_entry_shapes():
    q = EMAVectorQuantizer(10, 3)
    q.embedding.copy_(torch.arange(30.0).reshape(10, 3))
    idx = torch.tensor([[1, 2, 3, 4, 5, 6]])
    a = q.get_codebook_entry(idx, (1, 2, 3))
    b = q.get_codebook_entry(idx, (1, 2, 3, 3))
    c = q.get_codebook_entry(idx.reshape(1, 2, 3))
    assert a.shape == (1, 3, 2, 3) and torch.equal(a, b) and torch.equal(a, c)
    assert torch.equal(a[0, :, 0, 1], q.embedding[2])
    with pytest.raises(TokenizerError):
        q.get_codebook_entry(idx, (1, 2, 3, 4))


# ---------------------------------------------------------------- checkpoints and export


def test_checkpoint_sha256_is_stable_and_pinning_checks_hash_and_config(tmp_path):
    torch.manual_seed(4)
    m = VQVAE(tiny())
    sha_a = save_checkpoint(m, tmp_path / "a.pt", {"steps": 1})
    sha_b = save_checkpoint(m, tmp_path / "other-name.pt", {"steps": 1})
    assert sha_a == sha_b == sha256_file(tmp_path / "a.pt")  # bytes do not depend on the file name
    m2, meta = load_checkpoint(tmp_path / "a.pt", sha_a, expect=tiny())
    assert meta == {"steps": 1}
    x = to_model(scenes(2))
    assert torch.equal(m.eval().encode_indices(x), m2.encode_indices(x))
    with pytest.raises(CheckpointHashError, match="sha256"):
        load_checkpoint(tmp_path / "a.pt", "0" * 64)
    with pytest.raises(CheckpointMismatchError) as e:
        load_checkpoint(tmp_path / "a.pt", sha_a, expect=tiny(variant="16x32"))
    assert "variant 8x16" in str(e.value) and "variant 16x32" in str(e.value)
    with pytest.raises(TokenizerError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TokenizerError, match="cannot be read"):
        load_checkpoint(tmp_path / "junk.pt")


def test_torchscript_export_gives_the_same_tokens(tmp_path):
    torch.manual_seed(5)
    m = VQVAE(tiny()).train()
    m(to_model(scenes(4)))  # initialise the codebook from data
    m.eval()
    paths = export_torchscript(m, tmp_path / "export")
    with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.export, still supported
        warnings.simplefilter("ignore", FutureWarning)
        enc = torch.jit.load(str(paths["encoder"]))
        dec = torch.jit.load(str(paths["decoder"]))
    x = to_model(scenes(3, seed=9))  # another batch size than the trace's
    t = m.encode_indices(x)
    assert torch.equal(enc(x), t)
    assert torch.allclose(dec(t), m.decode_indices(t).clamp(-1, 1), atol=1e-5)


# ---------------------------------------------------------------- bad input


def test_prepare_frames_other_sizes_grey_and_rgba():
    rng = np.random.default_rng(0)
    kitti = rng.integers(0, 255, (370, 1226), dtype=np.uint8)  # grey, wide
    for img in (kitti, kitti[..., None], np.dstack([kitti] * 4), rng.random((480, 640, 3)),
                rng.integers(0, 255, (2, 100, 100, 3), dtype=np.uint8)):
        out = prepare_frames(img)
        assert out.shape[1:] == (128, 256, 3) and out.dtype == np.uint8
    grey = prepare_frames(kitti)[0]
    assert np.array_equal(grey[..., 0], grey[..., 1]) and np.array_equal(grey[..., 0], grey[..., 2])
    same = rng.integers(0, 255, (128, 256, 3), dtype=np.uint8)
    assert np.array_equal(prepare_frames(same)[0], same)  # tokenizer frames pass unchanged
    with pytest.raises(TokenizerError, match="dtype"):
        prepare_frames(np.zeros((128, 256, 3), np.int32))
    with pytest.raises(TokenizerError, match="shape"):
        prepare_frames(np.zeros((5,), np.uint8))
    with pytest.raises(TokenizerError, match=r"\(B, 3, 128, 256\)"):
        VQVAE(tiny()).encode_indices(torch.zeros(1, 3, 64, 64))
    with pytest.raises(TokenizerError, match="outside"):
        VQVAE(tiny()).decode_indices(torch.full((1, 128), 5000))


def test_frameset_reads_odd_frames_and_rejects_misaligned_maps(tmp_path):
    (tmp_path / "f").mkdir()
    np.save(tmp_path / "f" / "frames.npy", np.zeros((3, 370, 1226), np.uint8))  # grey, KITTI-sized
    (tmp_path / "w").mkdir()
    np.save(tmp_path / "w" / "importance.npy", np.ones((2, 128, 256), np.float16))
    fs = FrameSet([tmp_path / "f"])
    frames, maps = fs.get([0, 2])
    assert frames.shape == (2, 128, 256, 3) and maps is None
    with pytest.raises(TokenizerError, match="one map per frame"):
        FrameSet([tmp_path / "f"], [tmp_path / "w"])
    with pytest.raises(TokenizerError, match="does not exist"):
        FrameSet([tmp_path / "nothing"])


def test_recon_metrics_against_hand_computed_values():
    gt = np.full((1, 2, 2, 3), 100, np.uint8)
    pred = gt.copy()
    pred[0, 0, 0] = 120  # one pixel off by 20 grey levels in every channel
    w = np.array([[[1.0, 0.0], [0.0, 0.0]]])
    acc = ReconMetrics(4)
    acc.add(gt, pred, w, np.array([[0, 0, 1, 3]]))
    r = acc.result()
    e = 20 / 255
    assert r["rmse"] == pytest.approx(np.sqrt(e**2 / 4), rel=1e-5)
    assert r["masked_rmse"] == pytest.approx(e, rel=1e-5)  # only the weighted pixel counts
    assert r["psnr"] == pytest.approx(10 * np.log10(4 / e**2), rel=1e-5)
    ratio = (120 / 255 + 0.02) / (100 / 255 + 0.02)  # 1.19 < 1.25
    assert ratio < 1.25 and r["a1"] == 1.0
    assert r["codebook_usage"] == 0.75
    p = np.array([0.5, 0.25, 0.25])
    assert r["perplexity"] == pytest.approx(np.exp(-(p * np.log(p)).sum()))


# ---------------------------------------------------------------- training


def test_batches_are_epoch_permutations():
    seen = np.concatenate([batch_positions(10, 4, 0, s) for s in range(5)])
    assert sorted(seen[:10]) == list(range(10)) and sorted(seen[10:20]) == list(range(10))
    assert np.array_equal(batch_positions(10, 4, 0, 3), batch_positions(10, 4, 0, 3))


def test_train_names_checkpoint_by_sha256_and_learns(recordings, tmp_path):
    fdirs, idirs = [d[0] for d in recordings], [d[1] for d in recordings]
    res = train_tokenizer(fdirs, idirs, tmp_path / "out", quick_cfg(steps=30, lr=3e-3), val=0.25,
                          model_cfg=tiny())
    assert res.checkpoint.name == f"vqvae-{res.sha256[:16]}.pt"
    assert hashlib.sha256(res.checkpoint.read_bytes()).hexdigest() == res.sha256
    info = json.loads((tmp_path / "out" / f"vqvae-{res.sha256[:16]}.json").read_text())
    assert info["sha256"] == res.sha256 and info["T"] == 128 and info["grid"] == [8, 16]
    assert info["training_steps"] == 30 and "psnr" in info["validation_metrics"]
    assert res.recon_png.is_file()
    h = res.history
    assert h[-1]["mse"] < h[0]["mse"]  # it learns
    model, meta = load_checkpoint(res.checkpoint, res.sha256, expect=tiny())
    assert meta["steps"] == 30


def test_resume_after_interruption_gives_identical_checkpoint(recordings, tmp_path):
    fdirs, idirs = [d[0] for d in recordings], [d[1] for d in recordings]
    ref = train_tokenizer(fdirs, idirs, tmp_path / "ref", quick_cfg(), model_cfg=tiny())

    class Interrupt(Exception):
        pass

    def dying_bar(it, total=None, desc=""):
        for k, s in enumerate(it):
            if k == 4:  # killed during step 4; the state file holds step 3
                raise Interrupt()
            yield s

    with pytest.raises(Interrupt):
        train_tokenizer(fdirs, idirs, tmp_path / "run", quick_cfg(), model_cfg=tiny(), bar=dying_bar)
    st = torch.load(tmp_path / "run" / ".train" / STATE_NAME, weights_only=True)
    assert st["step"] == 3
    res = train_tokenizer(fdirs, idirs, tmp_path / "run", quick_cfg(), model_cfg=tiny())
    assert res.sha256 == ref.sha256
    # a state file of another run is refused, not silently mixed in
    with pytest.raises(TokenizerError, match="another training run"):
        train_tokenizer(fdirs, idirs, tmp_path / "run", quick_cfg(lr=1e-3), model_cfg=tiny())


def test_nan_loss_stops_and_keeps_last_good_state(recordings, tmp_path, monkeypatch):
    import models.vqvae as vq

    fdirs, idirs = [d[0] for d in recordings], [d[1] for d in recordings]
    real = vq.reconstruction_loss
    calls = {"n": 0}

    def poisoned(*a, **k):
        calls["n"] += 1
        loss, parts = real(*a, **k)
        return (loss * float("nan"), parts) if calls["n"] == 5 else (loss, parts)

    monkeypatch.setattr(vq, "reconstruction_loss", poisoned)
    with pytest.raises(TrainingDivergedError, match=r"step 4.*step 3"):
        train_tokenizer(fdirs, idirs, tmp_path / "out", quick_cfg(), model_cfg=tiny())
    st = torch.load(tmp_path / "out" / ".train" / STATE_NAME, weights_only=True)
    assert st["step"] == 3
    assert all(torch.isfinite(v).all() for v in st["model"].values() if v.is_floating_point())
    assert not list((tmp_path / "out").glob("vqvae-*.pt"))


def test_finetune_from_checkpoint_and_variant_mismatch(recordings, tmp_path):
    fdirs, idirs = [d[0] for d in recordings], [d[1] for d in recordings]
    # all three measured on the same held-out quarter of the frames (val=0.25), never trained on
    base = train_tokenizer(fdirs, idirs, tmp_path / "base", quick_cfg(steps=30, lr=3e-3), val=0.25, model_cfg=tiny())
    ft = train_tokenizer(fdirs, idirs, tmp_path / "ft", quick_cfg(steps=3, warmup_steps=0, lr=1e-4), val=0.25,
                         model_cfg=tiny(), init_checkpoint=base.checkpoint, init_sha256=base.sha256)
    assert ft.info["init_sha256"] == base.sha256 and ft.sha256 != base.sha256
    # it starts from the base's weights: after 3 small steps it reconstructs far better
    # than a model trained from scratch for the same 3 steps
    fresh = train_tokenizer(fdirs, idirs, tmp_path / "fresh", quick_cfg(steps=3, warmup_steps=0, lr=1e-4), val=0.25,
                            model_cfg=tiny())
    psnr = {k: r.info["validation_metrics"]["psnr"] for k, r in (("base", base), ("ft", ft), ("fresh", fresh))}
    assert psnr["ft"] > psnr["fresh"] + 3.0 and psnr["ft"] > psnr["base"] - 1.0, psnr
    with pytest.raises(CheckpointMismatchError, match="16x32"):
        train_tokenizer(fdirs, idirs, tmp_path / "bad", quick_cfg(), model_cfg=tiny(variant="16x32"),
                        init_checkpoint=base.checkpoint, init_sha256=base.sha256)
    with pytest.raises(CheckpointHashError):
        train_tokenizer(fdirs, idirs, tmp_path / "bad2", quick_cfg(), model_cfg=tiny(),
                        init_checkpoint=base.checkpoint, init_sha256="f" * 64)


def test_command_line_train_eval_export(recordings, tmp_path, capsys):
    from models.tokenizer_train import main

    fdirs, idirs = [str(d[0]) for d in recordings], [str(d[1]) for d in recordings]
    out = tmp_path / "cli"
    assert main(["--frames", *fdirs, "--importance", *idirs, "--out", str(out), "--preset", "tiny",
                 "--steps", "3", "--batch-size", "2", "--val-frac", "0.25", "--threads", "1"]) == 0
    res = json.loads(capsys.readouterr().out)
    ck = res["checkpoint"]
    assert hashlib.sha256(open(ck, "rb").read()).hexdigest() == res["sha256"]
    assert main(["eval", "--checkpoint", ck, "--sha256", res["sha256"], "--frames", fdirs[0],
                 "--importance", idirs[0]]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["frames"] == 12 and "masked_rmse" in m and m["variant"] == "8x16"
    assert main(["export", "--checkpoint", ck, "--out", str(tmp_path / "ts")]) == 0
    assert (tmp_path / "ts" / "encoder.ts").is_file()
    capsys.readouterr()
    assert main(["eval", "--checkpoint", ck, "--sha256", "a" * 64, "--frames", fdirs[0]]) == 2
    assert "sha256" in capsys.readouterr().err
