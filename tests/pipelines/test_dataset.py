"""The dataset: trajectory templates and tokens, shards + meta, validation, the reader, export.

Most tests build through the real engine with small stand-in stages upstream of ours:

- ``fake_drive`` (per recording) writes ``frames`` (index.parquet, camera.json),
  ``pose_graph`` (poses.parquet) and ``trajectories`` (traj.parquet, made by
  :func:`autolabel.trajectory.trajectories` from an exact kinematic-bicycle drive), in
  the formats of ingest / pose_graph / trajectories; it can drop grid frames (a
  timestamp gap) or fail the odometry of a recording entirely (every pose invalid);
- ``fake_tokenizer`` (global, train) and ``fake_image_tokens`` (per recording) write
  ``tokenizer/info.json`` and ``image_tokens/tokens.npy`` + ``info.json`` exactly as
  the tokenizer issue specifies them;
- ``fake_labels`` writes depth / segmentation / importance arrays at 128x256.

One slow test runs the real ingest → tracks → vo → pose_graph → trajectories stages.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from models.trajectory_quantizer import (
    FitConfig,
    TemplateError,
    TrajectoryQuantizer,
    mirror,
    path_errors,
    path_length,
    quantization_report,
)
from pipelines.contracts.errors import DatasetError, StageFailed
from pipelines.contracts.schema import Vocab, build_sequence, frame_schema, labels_schema
from pipelines.dataset.export import export_dataset
from pipelines.engine import RAW, Pipeline, Stage, StageResult
from pipelines.stages.shards import Shards
from pipelines.stages.trajectory_quantizer import TrajectoryQuantizerStage
from pipelines.stages.trajectory_tokens import TrajectoryTokens

T_TEST, V_TEST, K_TEST = 16, 64, 16
FPS = 10.0


# ================================================================ kinematic paths


def kinematic_drive(seed: int, n: int, fps: float = FPS, dt: float = 0.02) -> dict[str, np.ndarray]:
    """An exact kinematic-bicycle drive sampled at ``fps``: body poses (n, 4, 4), speed, yaw rate.

    Speed changes smoothly in 0-15 m/s with a stop when the seed says so; the yaw rate
    follows a sum of sinusoids bounded by 2.5 m/s² lateral acceleration.
    """
    rng = np.random.default_rng(seed)
    dur = (n - 1) / fps
    t = np.arange(0.0, dur + dt, dt)
    v = np.clip(rng.uniform(4, 12) + rng.uniform(1, 4) * np.sin(2 * np.pi * t / rng.uniform(6, 15) + rng.uniform(0, 6)),
                0, 15)
    if seed % 3 == 0:  # a stop in the middle
        v *= np.clip(np.abs(t - dur / 2) / 3.0, 0, 1)
    w = 0.25 * np.sin(2 * np.pi * t / rng.uniform(5, 12) + rng.uniform(0, 6)) + \
        0.1 * np.sin(2 * np.pi * t / rng.uniform(2, 4))
    w = np.clip(w, -2.5 / np.maximum(v, 1.0), 2.5 / np.maximum(v, 1.0))
    psi = np.r_[0, np.cumsum(w[:-1] * dt)]
    x = np.r_[0, np.cumsum(v[:-1] * np.cos(psi[:-1]) * dt)]
    y = np.r_[0, np.cumsum(v[:-1] * np.sin(psi[:-1]) * dt)]
    tf = np.arange(n) / fps
    xs, ys, ps = (np.interp(tf, t, a) for a in (x, y, psi))
    body = np.tile(np.eye(4), (n, 1, 1))
    body[:, 0, 3], body[:, 1, 3] = xs, ys
    body[:, 0, 0], body[:, 0, 1], body[:, 1, 0], body[:, 1, 1] = np.cos(ps), -np.sin(ps), np.sin(ps), np.cos(ps)
    return {"body": body, "speed": np.interp(tf, t, v), "yaw_rate": np.interp(tf, t, w)}


def kinematic_paths(seed: int, m: int, horizon: float = 4.0, n_wp: int = 8) -> np.ndarray:
    """``m`` independent future paths (m, 2·n_wp): speeds 0-15 m/s, accelerations, turns, stops."""
    rng = np.random.default_rng(seed)
    dt = 0.05
    t = np.arange(0, horizon + 1e-9, dt)
    v0 = rng.uniform(0, 15, m)
    acc = rng.uniform(-3, 2, m)
    v = np.clip(v0[:, None] + acc[:, None] * t[None], 0, 15)
    w0, w1 = rng.normal(0, 0.15, m), rng.normal(0, 0.05, m)
    w = w0[:, None] + w1[:, None] * t[None]
    w = np.clip(w, -3.0 / np.maximum(v, 1.0), 3.0 / np.maximum(v, 1.0))
    psi = np.concatenate([np.zeros((m, 1)), np.cumsum(w[:, :-1] * dt, 1)], 1)
    x = np.concatenate([np.zeros((m, 1)), np.cumsum(v[:, :-1] * np.cos(psi[:, :-1]) * dt, 1)], 1)
    y = np.concatenate([np.zeros((m, 1)), np.cumsum(v[:, :-1] * np.sin(psi[:, :-1]) * dt, 1)], 1)
    k = np.round(np.arange(1, n_wp + 1) * horizon / n_wp / dt).astype(int)
    return np.stack([x[:, k], y[:, k]], 2).reshape(m, -1).astype(np.float32)


# ================================================================ stand-in stages


def _spec_params(spec: str) -> dict:
    from pipelines.sources.spec import parse_spec

    return dict(parse_spec(spec).params)


@dataclass(frozen=True)
class FakeDriveConfig:
    failed_ids: tuple[str, ...] = ()  # odometry failed entirely: no valid pose
    # grid frames 60-61 have no source frame: a 0.3 s step, which paths bridge (max_gap_s 0.35) but windows never span
    gap_ids: tuple[str, ...] = ()


class FakeDrive(Stage):
    name = "fake_drive"
    inputs = (RAW,)
    outputs = ("frames", "pose_graph", "trajectories")
    Config = FakeDriveConfig

    def run(self, ctx):
        import pyarrow as pa
        import pyarrow.parquet as pq

        from autolabel.trajectory import trajectories

        p = _spec_params(ctx.entry.spec)
        seed, n_grid = int(p["seed"]), int(p["frames"])
        d = kinematic_drive(seed, n_grid)
        keep = np.ones(n_grid, bool)
        if ctx.recording_id in ctx.config.gap_ids:
            keep[60:62] = False
        idx = np.flatnonzero(keep)
        n = len(idx)
        t_ns = (1_700_000_000_000_000_000 + idx * int(1e9 / FPS)).astype(np.int64)
        body, speed, yaw = d["body"][idx], d["speed"][idx], d["yaw_rate"][idx]
        valid = np.ones(n, bool)
        if ctx.recording_id in ctx.config.failed_ids:
            valid[:] = False
        fut, fv, past, pv = trajectories(body, body, t_ns, valid)
        frames = ctx.output("frames")
        pq.write_table(pa.table({"frame_index": pa.array(np.arange(n, dtype=np.int32)),
                                 "timestamp_ns": pa.array(t_ns),
                                 "source_index": pa.array(idx.astype(np.int32)),
                                 "time_error_ns": pa.array(np.zeros(n, np.int64))}), frames / "index.parquet")
        cam = {"fx": 128.0, "fy": 128.0, "cx": 127.5, "cy": 63.5, "width": 256, "height": 128, "dist": [0.0] * 5}
        (frames / "camera.json").write_text(json.dumps({"camera_128x256": cam, "source_camera": cam, "fps": FPS,
                                                        "camera_height_m": 1.5, "camera_pitch_rad": 0.03}))
        flat = pa.list_(pa.float64(), 12)
        poses = [list(b[:3, :].reshape(12)) for b in body]
        lat = np.where(np.arange(n) % 10 == 0, 12.97 + body[:, 1, 3] * 9e-6, np.nan)
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)), "timestamp_ns": pa.array(t_ns),
            "pose": pa.array(poses, type=flat), "pose_causal": pa.array(poses, type=flat),
            "body": pa.array(poses, type=flat), "body_causal": pa.array(poses, type=flat),
            "speed_mps": pa.array(speed), "yaw_rate": pa.array(yaw), "flag": pa.array(np.zeros(n, np.int8)),
            "valid": pa.array(valid), "vo_scale": pa.array(np.ones(n)), "gps_lat": pa.array(lat),
            "gps_lon": pa.array(np.where(np.isfinite(lat), 77.59, np.nan)),
        }), ctx.output("pose_graph") / "poses.parquet")
        w = pa.list_(pa.float32(), 16)
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "traj_future": pa.array(list(fut), type=w), "traj_past": pa.array(list(past), type=w),
            "traj_future_valid": pa.array(fv), "traj_past_valid": pa.array(pv),
        }), ctx.output("trajectories") / "traj.parquet")
        return StageResult(counts={"frames": n}, provenance={"pose": "exact kinematic drive (test stand-in)"})


@dataclass(frozen=True)
class FakeTokenizerConfig:
    T: int = T_TEST
    V_img: int = V_TEST


class FakeTokenizer(Stage):
    name = "fake_tokenizer"
    scope = "global"
    inputs = ("frames",)
    outputs = ("tokenizer",)
    splits = ("train",)
    Config = FakeTokenizerConfig

    def run(self, ctx):
        c = ctx.config
        sha = hashlib.sha256(f"fake tokenizer {c.T} {c.V_img}".encode()).hexdigest()
        (ctx.output("tokenizer") / "info.json").write_text(json.dumps({
            "sha256": sha, "variant": "test", "T": c.T, "V_img": c.V_img, "grid": [2, c.T // 2],
            "config": {"fake": True}}))
        return StageResult(models={"tokenizer": sha})


class FakeImageTokens(Stage):
    name = "fake_image_tokens"
    inputs = ("frames", "tokenizer")
    outputs = ("image_tokens",)

    def run(self, ctx):
        import pyarrow.parquet as pq

        info = json.loads((ctx.input("tokenizer") / "info.json").read_text())
        n = pq.read_metadata(ctx.input("frames") / "index.parquet").num_rows
        tok = ctx.rng.integers(0, info["V_img"], size=(n, info["T"])).astype(np.uint16)
        out = ctx.output("image_tokens")
        np.save(out / "tokens.npy", tok)
        (out / "info.json").write_text(json.dumps({"T": info["T"], "V_img": info["V_img"],
                                                   "tokenizer_sha256": info["sha256"]}))
        return StageResult(provenance={"image_tokens": "fake tokenizer"})


class FakeLabels(Stage):
    name = "fake_labels"
    inputs = ("frames",)
    outputs = ("depth", "segmentation", "importance")

    def run(self, ctx):
        import pyarrow.parquet as pq

        n = pq.read_metadata(ctx.input("frames") / "index.parquet").num_rows
        yy, xx = np.mgrid[0:128, 0:256]
        k = np.arange(n)[:, None, None]
        depth = (1.0 + (yy + xx + k) % 60).astype(np.float16)
        depth[:, :4] = 0  # invalid rows
        sem = ((xx // 32 + yy // 32 + k) % 10).astype(np.uint8)
        imp = (((xx + k) % 256) / 255.0).astype(np.float16)
        np.save(ctx.output("depth") / "depth_128x256.npy", depth)
        np.save(ctx.output("segmentation") / "semantic_128x256.npy", sem)
        np.save(ctx.output("importance") / "importance.npy", imp)
        return StageResult(provenance={"depth_png": "test pattern", "semantic_png": "test pattern",
                                       "importance_png": "test pattern"})


def dataset_pipeline(labels: bool = False) -> Pipeline:
    stages = [FakeDrive(), FakeTokenizer(), FakeImageTokens(), TrajectoryQuantizerStage(), TrajectoryTokens()]
    if labels:
        stages.append(FakeLabels())
    stages.append(Shards(labels=("depth", "segmentation", "importance") if labels else ()))
    return Pipeline(stages)


TRAIN = ["synth-s0001", "synth-s0002", "synth-s0003", "synth-s0004"]
VAL, TEST = ["synth-s0005"], ["synth-s0006"]


def dataset_config(workdir: Path, overrides=(), pipeline=None, frames: int = 120, seeds=range(1, 7),
                   train=TRAIN, val=VAL, test=TEST):
    from pipelines.config import load_config

    recs = [f"synthetic:seed={i},frames={frames}" for i in seeds]
    base = [f"build.workdir={workdir}", "build.workers=1", f"recordings={json.dumps(recs)}",
            f"splits.train={json.dumps(list(train))}", f"splits.validation={json.dumps(list(val))}",
            f"splits.test={json.dumps(list(test))}", f"trajectory_quantizer.k={K_TEST}",
            "fake_drive.gap_ids=[synth-s0002]"]
    pipeline = pipeline or dataset_pipeline()
    return load_config(None, base + list(overrides), pipeline.config_classes())


def run_build(workdir: Path, overrides=(), labels=False, **kw):
    from pipelines.runner import build

    p = dataset_pipeline(labels)
    report = build(p, dataset_config(workdir, overrides, p, **kw))
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    return report, report.output_dir("shards") / "dataset"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return run_build(tmp_path_factory.mktemp("ds") / "w")


def tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ================================================================ quantizer (models/)


def test_quantizer_encode_decode_and_identity(tmp_path):
    paths = kinematic_paths(0, 3000)
    q, rep = TrajectoryQuantizer.fit(paths, FitConfig(k=32, seed=1))
    assert q.K == 32 and q.k_fitted == 32 and rep.method == "kmeans" and not rep.warnings
    # templates sorted by the last waypoint's x
    assert np.all(np.diff(q.templates[:, -2]) >= 0)
    tok = q.encode(paths)
    brute = np.argmin(((paths[:, None, :].astype(np.float64) - q.templates[None].astype(np.float64)) ** 2).sum(2), 1)
    assert np.array_equal(tok, brute) and tok.dtype == np.int16
    valid = np.ones(len(paths), bool)
    valid[::7] = False
    bad = paths.copy()
    bad[3, 0] = np.nan
    t2 = q.encode(bad, valid)
    assert np.all(t2[::7] == -1) and t2[3] == -1 and np.array_equal(t2[1:3], tok[1:3])
    dec = q.decode(t2)
    assert np.isnan(dec[0]).all() and np.array_equal(dec[1], q.templates[tok[1]])
    # past paths share the codebook through the mirror
    past = mirror(paths[:50])
    assert np.array_equal(q.encode_past(past), tok[:50])
    assert np.allclose(q.decode_past(tok[:50]), mirror(q.templates[tok[:50]]))
    # identity: sha256 of the saved file, verified on load
    sha = q.save(tmp_path)
    assert sha == hashlib.sha256((tmp_path / "templates.npy").read_bytes()).hexdigest() == q.sha256
    assert np.array_equal(TrajectoryQuantizer.load(tmp_path, sha).templates, q.templates)
    with pytest.raises(TemplateError, match="sha256"):
        TrajectoryQuantizer.load(tmp_path, "0" * 64)
    with pytest.raises(TemplateError, match="K=64"):
        TrajectoryQuantizer.load(tmp_path, sha, k=64)
    with pytest.raises(TemplateError, match="outside"):
        q.decode(np.array([32]))
    # same data, same seed: same templates
    q2, _ = TrajectoryQuantizer.fit(paths, FitConfig(k=32, seed=1))
    assert q2.sha256 == q.sha256


def test_quantizer_with_fewer_distinct_paths_than_k():
    base = kinematic_paths(1, 5)
    paths = np.concatenate([base] * 4)
    q, rep = TrajectoryQuantizer.fit(paths, FitConfig(k=16))
    assert q.K == 16 and q.k_fitted == 5 and rep.method == "unique-paths"
    assert any("only 5 distinct" in w for w in rep.warnings)
    assert any("fewer than 20" in w for w in rep.warnings)
    tok = q.encode(paths)
    assert tok.max() < 5  # the repeated slots are never assigned
    assert np.allclose(q.decode(tok), paths)  # zero quantization error
    with pytest.raises(TemplateError, match="no valid paths"):
        TrajectoryQuantizer.fit(np.zeros((0, 16), np.float32))


def test_templates_fitted_on_20k_paths_generalise_to_held_out_paths():
    k = 128
    train = kinematic_paths(10, 20 * k)
    held = kinematic_paths(11, 2000)
    q, rep = TrajectoryQuantizer.fit(train, FitConfig(k=k, seed=0))
    assert not rep.warnings
    r = quantization_report(held, q.encode(held), q, 4.0)
    assert r["ade_pct_of_length"] <= 5.0, r
    # K-means beats K random train paths as the codebook
    rnd = TrajectoryQuantizer(train[np.random.default_rng(0).choice(len(train), k, replace=False)])
    r0 = quantization_report(held, rnd.encode(held), rnd, 4.0)
    assert r["ade_mean_m"] < r0["ade_mean_m"] and r["fde_p95_m"] < r0["fde_p95_m"]
    assert set(r["by_speed"]) == {"0-2 m/s", "2-5 m/s", "5-10 m/s", "10-15 m/s", ">=15 m/s"}
    # metric definitions on an exact case: a path shifted sideways by 1 m
    p = held[:3].astype(np.float64)
    s = p.copy()
    s[:, 1::2] += 1.0
    e = path_errors(p, s)
    assert np.allclose(e["ade"], 1.0) and np.allclose(e["fde"], 1.0) and np.all(e["dtw"] <= 8.0 + 1e-9)
    straight = np.stack([np.arange(1, 9) * 5.0, np.zeros(8)], 1).reshape(1, -1)
    assert path_length(straight)[0] == pytest.approx(40.0)
    # on a straight path (waypoints 5 m apart) no warping beats the diagonal: DTW = 8 x 1 m
    side = straight.copy()
    side[:, 1::2] += 1.0
    assert path_errors(straight, side)["dtw"] == pytest.approx([8.0])


# ================================================================ shards through the engine


def test_build_writes_the_published_layout(built):
    report, ds = built
    info = json.loads((ds / "meta" / "info.json").read_text())
    for f in ("README.md", "meta/stats.json", "meta/recordings.parquet", "meta/trajectory_templates.parquet",
              "meta/windows.parquet", "data/train-00000-of-00001.parquet", "data/validation-00000-of-00001.parquet",
              "data/test-00000-of-00001.parquet"):
        assert (ds / f).is_file(), f
    assert info["T"] == T_TEST and info["V_img"] == V_TEST and info["K"] == K_TEST and info["fps"] == FPS
    assert info["token_ids"] == Vocab(V_TEST, K_TEST).to_dict()
    assert info["features"]["image_tokens"] == {"dtype": "uint16", "shape": [T_TEST], "nullable": False}
    assert info["features"]["traj_future"]["shape"] == [16] and info["features"]["traj_future"]["unit"] == "m"
    assert info["splits"]["train"]["recordings"] == 4 and info["splits"]["test"]["recordings"] == 1
    assert info["splits"]["train"]["rows"] == 4 * 120 - 2  # 2 grid frames of synth-s0002 missing
    assert len(info["config_hash"]) == 16 and info["code_version"]["d3nav"]
    from pipelines.dataset.validate import validate_dataset

    assert validate_dataset(ds) == []

    import pyarrow.parquet as pq

    # one row group per recording, schema of pipelines.contracts.schema
    pf = pq.ParquetFile(ds / "data/train-00000-of-00001.parquet")
    assert pf.num_row_groups == 4 and pf.schema_arrow.equals(frame_schema(T_TEST, 8), check_metadata=False)
    rows = pq.read_table(ds / "data/train-00000-of-00001.parquet")
    assert rows.column("recording_id").to_pylist() == sorted(rows.column("recording_id").to_pylist())
    # GPS null where absent, tokens -1 exactly where paths are invalid
    lat = rows.column("gps_lat")
    assert 0 < lat.null_count < rows.num_rows
    fv = rows.column("traj_future_valid").to_numpy(zero_copy_only=False)
    assert np.array_equal(rows.column("traj_future_token").to_numpy() >= 0, fv)

    # trajectory tokens: nearest template of the exact paths; mirrored pasts too
    q_dir = report.output_dir("trajectory_quantizer") / "trajectory_quantizer"
    qinfo = json.loads((q_dir / "info.json").read_text())
    assert qinfo["sha256"] == info["trajectory_templates"]["sha256"]
    assert qinfo["fit_counts"]["future_paths"] > 0 and qinfo["fit_counts"]["mirrored_past_paths"] > 0
    assert (q_dir / "templates.png").stat().st_size > 1000
    m = qinfo["metrics"]["all"]
    assert m["ade_mean_m"] < 3.0 and "by_speed" in m and m["fde_p95_m"] >= m["fde_mean_m"]

    # windows: runs of contiguous valid frames; the gap of synth-s0002 splits its run
    win = pq.read_table(ds / "meta/windows.parquet").to_pylist()
    s2 = [w for w in win if w["recording_id"] == "synth-s0002"]
    s1 = [w for w in win if w["recording_id"] == "synth-s0001"]
    assert len(s1) == 1 and s1[0]["start_frame"] == 40 and s1[0]["n_frames"] == 120 - 80
    assert [(w["start_frame"], w["n_frames"]) for w in s2] == [(40, 20), (60, 18)]
    assert info["splits"]["train"]["windows"] == sum(1 for w in win if w["split"] == "train")

    # recordings meta: intrinsics, duration, provenance
    recs = {r["recording_id"]: r for r in pq.read_table(ds / "meta/recordings.parquet").to_pylist()}
    assert recs["synth-s0005"]["split"] == "validation" and recs["synth-s0001"]["fx"] == 128.0
    assert recs["synth-s0001"]["duration_s"] == pytest.approx(11.9) and recs["synth-s0002"]["gaps"] == 1
    assert "exact kinematic drive" in recs["synth-s0001"]["label_provenance"]
    stats = json.loads((ds / "meta/stats.json").read_text())
    assert stats["validation"]["trajectory_quantization"]["future"]["n"] > 0
    assert stats["train"]["columns"]["speed_mps"]["max"] <= 15.0
    assert stats["all"]["rows"] == info["total_rows"]


def test_hub_style_loading_gives_splits_features_and_counts(built, tmp_path):
    import datasets

    _, ds = built
    info = json.loads((ds / "meta" / "info.json").read_text())
    files = {s: str(ds / "data" / f"{s}-*.parquet") for s in ("train", "validation", "test")}
    a = datasets.load_dataset("parquet", data_files=files, cache_dir=str(tmp_path / "hf1"))
    b = datasets.load_dataset(str(ds), cache_dir=str(tmp_path / "hf2"))
    for d in (a, b):
        assert set(d) == {"train", "validation", "test"}
        for s in d:
            assert d[s].num_rows == info["splits"][s]["rows"]
        f = d["train"].features
        assert f["image_tokens"] == datasets.List(datasets.Value("uint16"), length=T_TEST)
        assert f["traj_past"] == datasets.List(datasets.Value("float32"), length=16)
        assert f["traj_future_token"] == datasets.Value("int16") and f["gps_lat"] == datasets.Value("float64")


def test_two_builds_give_byte_identical_datasets(built, tmp_path):
    _, ds1 = built
    _, ds2 = run_build(tmp_path / "again", ["build.workers=2"])  # per-recording stages in worker processes
    t1, t2 = tree(ds1), tree(ds2)
    assert t1 == t2 and any(k.startswith("data/") for k in t1)


def test_reader_windows_equal_build_sequence(built):
    import pyarrow.parquet as pq

    from pipelines.dataset.reader import DatasetReader

    _, ds = built
    rows = pq.read_table(ds / "data/train-00000-of-00001.parquet").to_pylist()
    by = {(r["recording_id"], r["frame_index"]): r for r in rows}
    vocab = Vocab(V_TEST, K_TEST)
    for n_in, n_out, stride_s, hop in ((2, 2, 0.2, 1), (3, 1, 0.1, 3)):
        rd = DatasetReader(ds, "train", n_in=n_in, n_out=n_out, stride_s=stride_s, hop=hop, block_size=200)
        got = list(rd)
        assert len(got) == len(rd) > 0
        for seq, meta in got:
            assert seq.dtype == np.int64 and seq.shape == (200,)
            fr = [by[(meta.recording_id, int(k))] for k in meta.frame_index]
            assert np.all(np.diff(meta.frame_index) == round(stride_s * FPS))
            want = build_sequence(vocab, np.array([r["image_tokens"] for r in fr]),
                                  np.array([r["traj_past_token"] for r in fr]),
                                  fr[n_in - 1]["traj_future_token"], n_in, 200)
            assert np.array_equal(seq, want)
        # batches give the same windows
        stacked = np.concatenate([b for b, _ in rd.batches(7)])
        assert np.array_equal(stacked, np.stack([s for s, _ in got]))
    # no window crosses the timestamp gap of synth-s0002 (frames 59 | 60 in frame_index)
    ts = {k: r["timestamp_ns"] for k, r in by.items()}
    for _, meta in DatasetReader(ds, "train", n_in=6, n_out=6):
        assert np.all(np.diff([ts[(meta.recording_id, int(k))] for k in meta.frame_index]) == 100_000_000)
    with pytest.raises(DatasetError, match="whole number"):
        DatasetReader(ds, "train", stride_s=0.15)
    with pytest.raises(DatasetError, match="block_size"):
        DatasetReader(ds, "train", n_in=6, n_out=6, block_size=100)


def _copy(ds: Path, dst: Path) -> Path:
    shutil.copytree(ds, dst)
    return dst


def _rewrite_info(ds: Path, fname: str) -> None:
    """Update meta/info.json's size and sha256 of a deliberately edited shard."""
    info = json.loads((ds / "meta/info.json").read_text())
    p = ds / fname
    info["files"][fname].update(bytes=p.stat().st_size, sha256=hashlib.sha256(p.read_bytes()).hexdigest())
    (ds / "meta/info.json").write_text(json.dumps(info))


def test_validate_detects_truncated_and_corrupted_shards(built, tmp_path, capsys):
    from pipelines.dataset.validate import check_dataset, main, validate_dataset

    _, ds = built
    a = _copy(ds, tmp_path / "trunc")
    f = a / "data/train-00000-of-00001.parquet"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    probs = validate_dataset(a)
    assert any("train-00000-of-00001.parquet" in p and "truncated" in p for p in probs), probs
    with pytest.raises(DatasetError, match="truncated"):
        check_dataset(a)
    assert main([str(a)]) == 1 and "truncated" in capsys.readouterr().err

    b = _copy(ds, tmp_path / "corrupt")
    f = b / "data/validation-00000-of-00001.parquet"
    blob = bytearray(f.read_bytes())
    blob[len(blob) // 3: len(blob) // 3 + 64] = bytes(64)
    f.write_bytes(bytes(blob))
    assert any("validation-00000" in p and "corrupted" in p for p in validate_dataset(b))
    # even with the checksum in meta updated, the Parquet page checksums catch it
    _rewrite_info(b, "data/validation-00000-of-00001.parquet")
    probs = validate_dataset(b)
    assert probs and any("validation-00000" in p for p in probs), probs
    assert main([str(tmp_path / "nothing")]) == 2


def test_validate_detects_inconsistent_content(built, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipelines.dataset.validate import validate_dataset

    _, ds = built
    c = _copy(ds, tmp_path / "tok")
    fname = "data/test-00000-of-00001.parquet"
    t = pq.read_table(c / fname)
    ft = t.column("traj_future_token").to_numpy().copy()
    i = int(np.flatnonzero(ft >= 0)[0])
    ft[i] = (ft[i] + 1) % K_TEST  # a valid path now carries a token that is not its nearest template
    pt = t.column("traj_past_token").to_numpy().copy()
    j = int(np.flatnonzero(pt < 0)[0])
    pt[j] = 3  # a token where the path is invalid
    img = t.column("image_tokens").combine_chunks().flatten().to_numpy().copy()
    img[5] = V_TEST + 1  # outside the vocabulary

    def put(t, name, arr):
        return t.set_column(t.schema.get_field_index(name), t.schema.field(name), arr)

    t = put(put(t, "traj_future_token", pa.array(ft)), "traj_past_token", pa.array(pt))
    t = put(t, "image_tokens", pa.FixedSizeListArray.from_arrays(pa.array(img), type=t.schema.field("image_tokens").type))
    pq.write_table(t, c / fname)
    _rewrite_info(c, fname)
    probs = "\n".join(validate_dataset(c))
    assert "not the nearest template" in probs and "synth-s0006" in probs
    assert "traj_past_token is -1 exactly where the path is invalid" in probs
    assert "image tokens outside [0, V_img=64)" in probs

    d = _copy(ds, tmp_path / "win")
    w = pq.read_table(d / "meta/windows.parquet")
    pq.write_table(w.slice(1), d / "meta/windows.parquet")
    info = json.loads((d / "meta/info.json").read_text())
    info["splits"]["train"]["rows"] += 1
    (d / "meta/info.json").write_text(json.dumps(info))
    probs = "\n".join(validate_dataset(d))
    assert "missing the run" in probs and "split 'train'" in probs and "meta/info.json says" in probs

    e = _copy(ds, tmp_path / "split")  # a recording in two splits
    src = pq.read_table(e / "data/test-00000-of-00001.parquet")
    fname = "data/validation-00000-of-00001.parquet"
    v = pq.read_table(e / fname)
    pq.write_table(pa.concat_tables([v, src]), e / fname)
    _rewrite_info(e, fname)
    assert any("is in split" in p and "synth-s0006" in p for p in validate_dataset(e))


def test_recording_with_failed_odometry_is_kept_with_invalid_trajectories(tmp_path):
    import pyarrow.parquet as pq

    from pipelines.dataset.validate import validate_dataset

    report, ds = run_build(tmp_path / "w", ["fake_drive.failed_ids=[synth-s0003, synth-s0006]"])
    info = json.loads((ds / "meta/info.json").read_text())
    assert info["splits"]["train"]["recordings_without_valid_trajectories"] == 1
    assert info["splits"]["test"]["recordings_without_valid_trajectories"] == 1
    assert info["splits"]["test"]["windows"] == 0 and info["splits"]["test"]["rows"] == 120
    assert any("synth-s0003" in w and "no valid trajectory" in w for w in info["warnings"])
    shards = next(o for o in report.outcomes if o.task.stage == "shards")
    assert any("synth-s0006" in w for w in shards.result.warnings)
    tok = next(o for o in report.outcomes if o.task.label == "trajectory_tokens[synth-s0003]")
    assert tok.result.warnings and "synth-s0003" in tok.result.warnings[0]
    t = pq.read_table(ds / "data/test-00000-of-00001.parquet")
    assert not any(t.column("traj_future_valid").to_pylist()) and set(t.column("traj_past_token").to_pylist()) == {-1}
    assert validate_dataset(ds) == []


def test_split_without_recordings(tmp_path):
    import datasets

    from pipelines.dataset.validate import validate_dataset

    seeds = range(1, 6)
    kw = dict(seeds=seeds, test=[])
    _, ds = run_build(tmp_path / "w", ["splits.required=[train, validation]"], **kw)
    info = json.loads((ds / "meta/info.json").read_text())
    assert info["splits"]["test"] == {**info["splits"]["test"], "rows": 0, "recordings": 0, "shards": 0}
    assert any("split 'test' has no recordings" in w for w in info["warnings"])
    assert not list((ds / "data").glob("test-*")) and "data/test-" not in (ds / "README.md").read_text()
    assert validate_dataset(ds) == []
    d = datasets.load_dataset(str(ds), cache_dir=str(tmp_path / "hf"))
    assert set(d) == {"train", "validation"}
    # a split the config requires to hold rows: a clear error
    from pipelines.runner import build

    p = dataset_pipeline()
    cfg = dataset_config(tmp_path / "w2", ["splits.required=[train, validation]", "shards.require_splits=[train, test]"],
                         p, **kw)
    with pytest.raises(StageFailed, match=r"split 'test' has no rows.*require_splits"):
        build(p, cfg)
    # no train recordings: the templates cannot be fitted (unless pinned)
    cfg = dataset_config(tmp_path / "w3", ["splits.required=[validation]", "shards.require_splits=[validation]"], p,
                         seeds=range(5, 7), train=[], val=["synth-s0005"], test=["synth-s0006"])
    with pytest.raises(StageFailed, match="train split has no recordings.*trajectory_quantizer.templates"):
        build(p, cfg)


def test_pinned_templates_are_used_and_checked(built, tmp_path):
    report, ds = built
    qdir = report.output_dir("trajectory_quantizer") / "trajectory_quantizer"
    sha = json.loads((qdir / "info.json").read_text())["sha256"]
    pinned = tmp_path / "pinned.npy"
    shutil.copyfile(qdir / "templates.npy", pinned)
    # a different train split, the same pinned templates
    r2, ds2 = run_build(tmp_path / "w", [f"trajectory_quantizer.templates={pinned}",
                                          f"trajectory_quantizer.sha256={sha}"],
                        train=TRAIN[:2], val=TRAIN[2:] + VAL, seeds=range(1, 7))
    info2 = json.loads((ds2 / "meta/info.json").read_text())
    assert info2["trajectory_templates"]["sha256"] == sha and info2["trajectory_templates"]["pinned"]
    from pipelines.runner import build

    p = dataset_pipeline()
    cfg = dataset_config(tmp_path / "w2", [f"trajectory_quantizer.templates={pinned}",
                                           f"trajectory_quantizer.sha256={'ab' * 32}"], p)
    with pytest.raises(StageFailed, match="sha256 is .* the config pins abab"):
        build(p, cfg)
    cfg = dataset_config(tmp_path / "w3", [f"trajectory_quantizer.templates={pinned}"], p)
    with pytest.raises(StageFailed, match="both templates"):
        build(p, cfg)


def test_export_is_atomic_and_never_overwrites_another_dataset(built, tmp_path, monkeypatch):
    from pipelines.dataset.validate import validate_dataset

    _, ds = built
    dest = tmp_path / "out" / "dataset"
    export_dataset(ds.parent, dest)  # the stage output folder above dataset/ works too
    assert tree(dest) == tree(ds) and validate_dataset(dest) == []
    export_dataset(ds, dest)  # the same dataset again: fine
    # another dataset (other config) is refused, dest untouched
    _, other = run_build(tmp_path / "w", ["shards.window_frames=20"])
    before = tree(dest)
    with pytest.raises(DatasetError, match="holds another dataset"):
        export_dataset(other, dest)
    assert tree(dest) == before
    # a copy failing half-way leaves dest as it was and no temporary folder behind
    real = shutil.copytree

    def broken(src, dst, *a, **k):
        real(Path(src) / "meta", Path(dst) / "meta")
        raise OSError("disk full")

    monkeypatch.setattr(shutil, "copytree", broken)
    with pytest.raises(OSError, match="disk full"):
        export_dataset(other, dest, overwrite=True)
    monkeypatch.setattr(shutil, "copytree", real)
    assert tree(dest) == before and sorted(p.name for p in dest.parent.iterdir()) == ["dataset"]
    export_dataset(other, dest, overwrite=True)
    assert tree(dest) == tree(other)
    # a folder with other files is refused
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="holds no d3nav dataset"):
        export_dataset(ds, junk)
    # ... even with overwrite (which replaces another dataset, not someone's files), and a file
    with pytest.raises(DatasetError, match="holds no d3nav dataset; refusing to replace it, even with overwrite"):
        export_dataset(ds, junk, overwrite=True)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DatasetError, match="is not a folder; refusing"):
        export_dataset(ds, tmp_path / "afile", overwrite=True)
    assert (junk / "notes.txt").read_text() == "mine" and (tmp_path / "afile").read_text() == "x"
    with pytest.raises(DatasetError, match="not a built dataset"):
        export_dataset(junk, tmp_path / "x")


def test_labels_config(tmp_path):
    import cv2
    import datasets
    import pyarrow.parquet as pq

    from pipelines.dataset.validate import validate_dataset

    _, ds = run_build(tmp_path / "w", labels=True, seeds=range(1, 7))
    info = json.loads((ds / "meta/info.json").read_text())
    assert "labels" in info["configs"] and info["provenance"]["depth_png"] == "test pattern"
    t = pq.read_table(ds / "labels/validation-00000-of-00001.parquet")
    assert t.schema.equals(labels_schema(), check_metadata=False) and t.num_rows == 120
    row = t.slice(7, 1).to_pylist()[0]
    yy, xx = np.mgrid[0:128, 0:256]
    depth = cv2.imdecode(np.frombuffer(row["depth_png"], np.uint8), cv2.IMREAD_UNCHANGED)
    want = (1.0 + (yy + xx + 7) % 60) * 1000
    want[:4] = 0
    assert depth.dtype == np.uint16 and np.array_equal(depth, want.astype(np.uint16))
    sem = cv2.imdecode(np.frombuffer(row["semantic_png"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(sem, ((xx // 32 + yy // 32 + 7) % 10).astype(np.uint8))
    imp = cv2.imdecode(np.frombuffer(row["importance_png"], np.uint8), cv2.IMREAD_UNCHANGED)
    want_imp = np.round(np.float16(((xx + 7) % 256) / 255.0).astype(np.float64) * 255)
    assert np.abs(imp.astype(int) - want_imp).max() == 0
    assert validate_dataset(ds) == []
    d = datasets.load_dataset(str(ds), "labels", cache_dir=str(tmp_path / "hf"))
    assert d["train"].num_rows == info["splits"]["train"]["rows"]
    assert d["train"].features["depth_png"] == datasets.Value("binary")
    # the default config still loads the frame rows
    d0 = datasets.load_dataset(str(ds), cache_dir=str(tmp_path / "hf"))
    assert "image_tokens" in d0["train"].features
    # a label row written twice in place of the next frame's (by a faulty writer: meta/info.json
    # lists the file as written): both said, in words
    import hashlib

    import pyarrow as pa

    bad = tmp_path / "bad"
    shutil.copytree(ds, bad)
    f = bad / "labels/validation-00000-of-00001.parquet"
    pq.write_table(pa.concat_tables([t.slice(0, 1), t.slice(0, 1), t.slice(2)]), f)
    info["files"]["labels/validation-00000-of-00001.parquet"].update(
        bytes=f.stat().st_size, sha256=hashlib.sha256(f.read_bytes()).hexdigest())
    (bad / "meta/info.json").write_text(json.dumps(info))
    rid, f0, f1 = t.column("recording_id")[0].as_py(), t.column("frame_index")[0].as_py(), t.column("frame_index")[1].as_py()
    probs = "\n".join(validate_dataset(bad))
    assert f"recording {rid!r} has 120 label rows for its 120 frames: 1 duplicated; 1 frame(s) without labels " \
           f"(first [{f1}])" in probs and f0 != f1, probs


def test_shard_size_limit_rolls_whole_recordings(tmp_path):
    import pyarrow.parquet as pq

    from pipelines.dataset.validate import validate_dataset

    _, ds = run_build(tmp_path / "w", ["shards.shard_max_bytes=20000"])
    train = sorted((ds / "data").glob("train-*.parquet"))
    assert len(train) > 1 and train[0].name == f"train-00000-of-{len(train):05d}.parquet"
    seen = []
    for f in train:
        ids = pq.read_table(f, columns=["recording_id"]).column("recording_id").to_pylist()
        seen += sorted(set(ids))
        assert pq.ParquetFile(f).num_row_groups == len(set(ids))
    assert seen == TRAIN  # each recording whole, in one shard, in order
    assert validate_dataset(ds) == []


@pytest.mark.slow
def test_real_stages_end_to_end(tmp_path):
    """ingest → tracks → vo → pose_graph → trajectories (real) + our stages on short synthetic drives."""
    from pipelines.config import load_config
    from pipelines.dataset.validate import validate_dataset
    from pipelines.runner import build
    from pipelines.stages.ingest import Ingest
    from pipelines.stages.pose_graph import PoseGraph
    from pipelines.stages.tracks import Tracks
    from pipelines.stages.trajectories import Trajectories
    from pipelines.stages.vo import VisualOdometry

    p = Pipeline([Ingest(), Tracks(), VisualOdometry(), PoseGraph(), Trajectories(), FakeTokenizer(),
                  FakeImageTokens(), TrajectoryQuantizerStage(), TrajectoryTokens(), Shards()])
    recs = [f"synthetic:seed={i},frames=100,width=256,height=128" for i in (1, 2)]
    cfg = load_config(None, [f"build.workdir={tmp_path / 'w'}", "build.workers=1", f"recordings={json.dumps(recs)}",
                             'splits.train=["synth-s0001"]', 'splits.validation=["synth-s0002"]',
                             "splits.required=[train, validation]", "trajectory_quantizer.k=8"],
                      p.config_classes())
    report = build(p, cfg)
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    ds = report.output_dir("shards") / "dataset"
    assert validate_dataset(ds) == []
    info = json.loads((ds / "meta/info.json").read_text())
    assert info["splits"]["train"]["rows"] == 100 and info["splits"]["validation"]["rows"] == 100
    assert info["splits"]["train"]["windows"] >= 1
    # the cause column: the synthetic ground truth's per-frame cause, through ingest to the shards
    import pyarrow.parquet as pq

    from pipelines.sources.synthetic import open_synthetic

    rows = pq.read_table(next((ds / "data").glob("train-*.parquet")), columns=["frame_index", "cause"])
    rec = open_synthetic({"seed": 1, "frames": 100, "width": 256, "height": 128}, tmp_path / "w" / "cache")
    truth = rec.ego_causes()
    assert rows.column("cause").to_pylist() == [truth[i] for i in rows.column("frame_index").to_pylist()]
    assert "stop_pedestrian" in truth



def test_build_into_another_builds_dataset_is_refused_before_anything_runs(tmp_path):
    """A changed config building into the same build.output fails at once (not after the whole
    build) and leaves the existing dataset as it was; --overwrite replaces it."""
    from pipelines.contracts.errors import PipelineError
    from pipelines.runner import build

    p = dataset_pipeline(False)
    dest = tmp_path / "out"
    _, first = run_build(tmp_path / "w", [f"build.output={dest}"])
    before = tree(dest)
    cfg = dataset_config(tmp_path / "w", [f"build.output={dest}", "shards.window_frames=20"], p)
    shards_before = sorted(p_.name for p_ in (tmp_path / "w" / "cache" / "shards").iterdir())
    with pytest.raises(PipelineError, match="holds the dataset of another build.*nothing was run"):
        build(p, cfg)
    assert tree(dest) == before
    assert sorted(p_.name for p_ in (tmp_path / "w" / "cache" / "shards").iterdir()) == shards_before
    report = build(p, cfg, overwrite=True)
    assert report.ok and tree(dest) == tree(report.output_dir("shards") / "dataset")
    assert build(p, cfg).ok  # the same build again: no conflict
    # a build.output holding other things is refused, --overwrite or not, before anything runs
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "calib.txt").write_text("P0: 1 0 0")
    cfg2 = dataset_config(tmp_path / "w", [f"build.output={mine}", "shards.window_frames=30"], p)
    with pytest.raises(PipelineError, match="holds no d3nav dataset: --overwrite only replaces a d3nav dataset"):
        build(p, cfg2, overwrite=True)
    assert [x.name for x in mine.iterdir()] == ["calib.txt"]


@pytest.mark.parametrize("override, message", [
    ("ingest.fps=0", r"config key 'ingest': fps=0.0: the dataset frame rate must be positive"),
    ("ingest.max_frames=0", r"config key 'ingest': max_frames=0: at least 1"),
    ("vo.window=-3", r"config key 'vo': window=-3: the sliding window needs at least 3 keyframes"),
    ("vo.ransac_px=0", r"config key 'vo': ransac_px=0.0: must be positive"),
    ("tracks.max_corners=0", r"config key 'tracks': max_corners=0: must be at least 1"),
    ("depth.multiview.window=4", r"config key 'depth.multiview': plane-sweep window must be odd and >= 3, got 4"),
    ("depth.sgbm.block_size=2", r"config key 'depth.sgbm': sgbm block_size must be odd and >= 3, got 2"),
    ("tracks.mask_top=1.2", r"config key 'tracks': mask_top=1.2, mask_bottom=0.0: fractions of the height"),
])
def test_out_of_range_settings_are_refused_when_the_config_loads(tmp_path, override, message):
    from pipelines.cli import default_config_path
    from pipelines.config import load_config
    from pipelines.contracts.errors import ConfigError
    from pipelines.stages import default_pipeline

    with pytest.raises(ConfigError, match=message):
        load_config(default_config_path(), [f"build.workdir={tmp_path}", override], default_pipeline().config_classes())
