"""The dataset stages: trajectory templates, trajectory tokens, the sharded dataset.

``trajectory_quantizer`` (global, train split) — input ``trajectories``; output
``trajectory_quantizer/``:

``templates.npy``      float32 (K, 2N) template paths (ego frame, metres); its sha256 is
                       the templates' identity (``sha256sum templates.npy``)
``templates.parquet``  the table of :func:`templates_table` (also ``meta/trajectory_templates.parquet``)
``info.json``          sha256, K, k_fitted, N waypoints, horizon, fit counts, fit report, metrics
``templates.png``      all templates from above, coloured by mean speed

K-means (:mod:`models.trajectory_quantizer`) on the train recordings' valid future paths
and mirrored valid past paths, seeded by the stage seed; or pinned templates
(``trajectory_quantizer.templates: PATH`` + ``.sha256: HEX``; PATH relative to the
config's folder), which are loaded, checked and measured on the train paths, never
refitted. Metrics (ADE/FDE/DTW, by speed bin) are in-sample on the train paths; the
held-out ones are in the dataset's ``meta/stats.json`` (validation/test splits).

``trajectory_tokens`` (per recording) — inputs ``trajectories``, ``trajectory_quantizer``;
output ``trajectory_tokens/tokens.parquet`` (``frame_index`` int32, ``traj_future_token``,
``traj_past_token`` int16, template id or -1 where the path is invalid) + ``info.json``
(templates sha256, K, counts, ADE/FDE of this recording).

``shards`` (global, all splits) — inputs ``frames``, ``pose_graph``, ``trajectories``,
``trajectory_tokens``, ``trajectory_quantizer``, ``image_tokens``, ``tokenizer`` and, when
the stage is constructed with ``Shards(labels=("depth", "segmentation", "importance"))``,
those label outputs; output ``dataset/``, the published layout of DESIGN.md (the tree is
in :mod:`pipelines.dataset`). This stage reads and checks its inputs, one recording at a
time; :func:`pipelines.dataset.assemble.write_dataset` writes the shards, ``meta/`` and the
minimal card (sharding, statistics, windows and bad input are described there and in
:mod:`pipelines.dataset.writer` / :mod:`pipelines.dataset.windows`).

:func:`pipelines.dataset.export.export_dataset` copies a built ``dataset/`` folder to
``build.output`` atomically and refuses to replace another dataset unless ``overwrite=True``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import ConfigError, DatasetError, PipelineError
from pipelines.contracts.schema import SPLITS, TRAJ_HORIZON_S
from pipelines.dataset.assemble import write_dataset
from pipelines.dataset.export import dataset_id, export_dataset
from pipelines.dataset.labels import LABEL_FILES, LABEL_INPUTS
from pipelines.dataset.layout import DATASET_FOLDER, INFO_FILE
from pipelines.dataset.writer import fixed_list, write_json
from pipelines.engine import Stage, StageResult
from pipelines.stages.pose_graph import POSES_FILE, TRAJ_FILE, fixed_list_column, read_trajectories

log = logging.getLogger(__name__)

RUN_INFO = "info.json"  # what the trajectory_quantizer / trajectory_tokens runs write beside their outputs
TEMPLATES_TABLE = "templates.parquet"
TOKENS_FILE = "tokens.parquet"


# ================================================================ helpers


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: missing ({what})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def upstream_result(folder: Path) -> dict:
    """The StageResult an upstream output was committed with (``{}`` when unavailable)."""
    from pipelines.cache import RESULT_FILE

    p = Path(folder).parent / RESULT_FILE
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


# ================================================================ trajectory_quantizer


@dataclass(frozen=True)
class TrajectoryQuantizerConfig:
    # Codebook size K (the vocabulary keeps it even when fewer distinct paths exist).
    k: int = 256
    # Pinned templates: a templates.npy (or a folder holding one) and its sha256.
    templates: str | None = None
    sha256: str | None = None
    # K-means: seeded restarts, iterations; MiniBatchKMeans above this many paths.
    n_init: int = 4
    max_iter: int = 300
    minibatch_above: int = 50_000


def templates_table(quantizer, train_counts: np.ndarray | None, horizon_s: float):
    """The templates as a table: template int16, path (2N float32), final_x/final_y/length_m/
    mean_speed_mps float32, fitted bool (False for repeated slots), train_count int64."""
    import pyarrow as pa

    from models.trajectory_quantizer import path_length

    t = quantizer.templates
    k = len(t)
    length = path_length(t).astype(np.float32)
    counts = np.zeros(k, np.int64) if train_counts is None else np.asarray(train_counts, np.int64)
    typ = pa.list_(pa.float32(), t.shape[1])
    return pa.table({
        "template": pa.array(np.arange(k, dtype=np.int16)),
        "path": fixed_list(t, typ),
        "final_x": pa.array(t[:, -2].astype(np.float32)),
        "final_y": pa.array(t[:, -1].astype(np.float32)),
        "length_m": pa.array(length),
        "mean_speed_mps": pa.array((length / np.float32(horizon_s)).astype(np.float32)),
        "fitted": pa.array(np.arange(k) < quantizer.k_fitted),
        "train_count": pa.array(counts),
    })


def _horizon_s(ctx) -> float:
    cfg = ctx.full_config.stages.get("trajectories")
    return float(getattr(cfg, "horizon_s", TRAJ_HORIZON_S))


def _resolve(path: str, ctx) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(ctx.base_dir) / p


class TrajectoryQuantizerStage(Stage):
    name = "trajectory_quantizer"
    version = "1"
    scope = "global"
    inputs = ("trajectories",)
    outputs = ("trajectory_quantizer",)
    splits = ("train",)
    Config = TrajectoryQuantizerConfig
    description = "K-means trajectory templates on the train split's future and mirrored past paths"

    def run(self, ctx) -> StageResult:
        import pyarrow.parquet as pq

        from models.trajectory_quantizer import (
            FitConfig,
            TemplateError,
            TrajectoryQuantizer,
            mirror,
            plot_templates,
            quantization_report,
        )

        cfg: TrajectoryQuantizerConfig = ctx.config
        if (cfg.templates is None) != (cfg.sha256 is None):
            raise ConfigError("trajectory_quantizer.templates",
                              "pinning needs both templates (PATH) and sha256 (HEX), or neither")
        horizon = _horizon_s(ctx)
        dirs = ctx.inputs("trajectories")
        fut, past, n_rec = [], [], 0
        for rid in sorted(dirs):
            tr = read_trajectories(dirs[rid])
            ok_f = tr["future_valid"] & np.isfinite(tr["future"]).all(1)
            ok_p = tr["past_valid"] & np.isfinite(tr["past"]).all(1)
            fut.append(tr["future"][ok_f])
            past.append(mirror(tr["past"][ok_p]))
            n_rec += 1
        width = next((a.shape[1] for a in fut), None)
        fut_a = np.concatenate(fut) if fut else np.zeros((0, width or 0), np.float32)
        past_a = np.concatenate(past) if past else np.zeros((0, width or 0), np.float32)
        paths = np.concatenate([fut_a, past_a]) if n_rec else np.zeros((0, 0), np.float32)
        warnings: list[str] = []
        try:
            if cfg.templates is not None:
                q = TrajectoryQuantizer.load(_resolve(cfg.templates, ctx), cfg.sha256, k=cfg.k,
                                             waypoints=(width // 2) if width else None)
                fit = {"method": "pinned", "path": str(cfg.templates), "K": q.K, "k_fitted": q.k_fitted,
                       "n_paths": int(len(paths))}
            else:
                if not n_rec:
                    raise DatasetError(
                        "trajectory_quantizer: the train split has no recordings, so there is nothing to fit "
                        "the templates on; add train recordings or pin templates with "
                        "trajectory_quantizer.templates=PATH and trajectory_quantizer.sha256=HEX")
                if not len(paths):
                    raise DatasetError(
                        f"trajectory_quantizer: the {n_rec} train recording(s) have no valid trajectory "
                        "(odometry failed or they are shorter than the past + future horizon); pin templates "
                        "with trajectory_quantizer.templates=PATH and .sha256=HEX or add recordings")
                q, rep = TrajectoryQuantizer.fit(paths, FitConfig(k=cfg.k, seed=ctx.seed, n_init=cfg.n_init,
                                                                  max_iter=cfg.max_iter,
                                                                  minibatch_above=cfg.minibatch_above))
                fit = rep.to_dict()
                warnings += rep.warnings
        except TemplateError as e:
            raise DatasetError(f"trajectory_quantizer: {e}") from e

        out = ctx.output("trajectory_quantizer")
        sha = q.save(out)
        tok_f, tok_p = q.encode(fut_a), q.encode(past_a)
        counts = np.bincount(np.concatenate([tok_f, tok_p]).astype(np.int64), minlength=q.K)[: q.K]
        pq.write_table(templates_table(q, counts, horizon), out / TEMPLATES_TABLE, compression="zstd")
        metrics = {}
        for name, p, t in (("future", fut_a, tok_f), ("past_mirrored", past_a, tok_p), ("all", paths,
                                                                                       np.r_[tok_f, tok_p])):
            if len(p):
                metrics[name] = quantization_report(p, t, q, horizon)
        info = {
            "sha256": sha, "K": q.K, "k_fitted": q.k_fitted, "waypoints": q.waypoints, "horizon_s": horizon,
            "fit_counts": {"recordings": n_rec, "future_paths": int(len(fut_a)),
                           "mirrored_past_paths": int(len(past_a)), "total": int(len(paths))},
            "fit": fit, "metrics": metrics, "metrics_scope": "in-sample: the train paths",
            "pinned": cfg.templates is not None, "warnings": warnings,
        }
        write_json(out / RUN_INFO, info)
        plot_templates(q.templates, out / "templates.png", counts=counts, horizon_s=horizon)
        flat = {}
        if "all" in metrics:
            m = metrics["all"]
            flat = {k: m[k] for k in ("ade_mean_m", "ade_p95_m", "fde_mean_m", "fde_p95_m", "dtw_mean_m",
                                      "ade_pct_of_length", "perplexity", "templates_used")}
        return StageResult(counts={"K": q.K, "k_fitted": q.k_fitted, **info["fit_counts"]}, metrics=flat,
                           models={"trajectory_templates": sha}, warnings=warnings)


# ================================================================ trajectory_tokens


class TrajectoryTokens(Stage):
    name = "trajectory_tokens"
    version = "1"
    scope = "recording"
    inputs = ("trajectories", "trajectory_quantizer")
    outputs = ("trajectory_tokens",)
    description = "nearest template of every valid future and mirrored past path"

    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from models.trajectory_quantizer import TrajectoryQuantizer, path_errors

        qdir = ctx.input("trajectory_quantizer")
        qinfo = _read_json(qdir / RUN_INFO, "trajectory_quantizer info")
        q = TrajectoryQuantizer.load(qdir, qinfo["sha256"])
        tr = read_trajectories(ctx.input("trajectories"))
        if tr["future"].shape[1] != 2 * q.waypoints:
            raise DatasetError(f"{ctx.input('trajectories') / TRAJ_FILE}: paths of "
                               f"{tr['future'].shape[1] // 2} waypoints, the templates have {q.waypoints}")
        tf = q.encode(tr["future"], tr["future_valid"])
        tp = q.encode_past(tr["past"], tr["past_valid"])
        pq.write_table(pa.table({
            "frame_index": pa.array(tr["frame_index"].astype(np.int32)),
            "traj_future_token": pa.array(tf), "traj_past_token": pa.array(tp),
        }), ctx.output("trajectory_tokens") / TOKENS_FILE)
        metrics = {}
        for name, p, t, dec in (("future", tr["future"], tf, q.decode), ("past", tr["past"], tp, q.decode_past)):
            ok = t >= 0
            if ok.any():
                e = path_errors(p[ok], dec(t[ok]))
                metrics[f"{name}_ade_mean_m"] = float(e["ade"].mean())
                metrics[f"{name}_fde_mean_m"] = float(e["fde"].mean())
        counts = {"frames": int(len(tf)), "future_tokens": int((tf >= 0).sum()), "past_tokens": int((tp >= 0).sum())}
        write_json(ctx.output("trajectory_tokens") / RUN_INFO,
                    {"templates_sha256": q.sha256, "K": q.K, "counts": counts, "metrics": metrics})
        warnings = []
        if counts["frames"] and not counts["future_tokens"] and not counts["past_tokens"]:
            warnings.append(f"recording '{ctx.recording_id}' has no valid trajectory: all its tokens are -1 "
                            "(odometry failed, or the recording is shorter than the horizons)")
        return StageResult(counts=counts, metrics=metrics, models={"trajectory_templates": q.sha256},
                           warnings=warnings)


# ================================================================ shards


@dataclass(frozen=True)
class ShardsConfig:
    # Largest shard file, bytes (recordings are never split; one larger than this gets its own shard).
    shard_max_bytes: int = 256 << 20
    # Parquet codec of the shards. snappy (Parquet's default, read by every tool) decodes the
    # token lists ~2x faster than zstd at about the same size for VQ tokens (zstd, lz4, none also work).
    compression: str = "snappy"
    # Runs of meta/windows.parquet: at least this many frames (12 = 6 + 6 frames one frame apart).
    window_frames: int = 12
    # Consecutive frames are contiguous when their timestamps differ by one period ± this fraction.
    gap_tolerance: float = 0.25
    # Splits that must hold rows (an empty one is an error); other empty splits are warned about.
    require_splits: tuple[str, ...] = ("train",)
    # zlib level of the label PNGs (0-9).
    png_compression: int = 6

def _tokenizer_sha(info: dict) -> str | None:
    for key in ("tokenizer_sha256", "sha256"):
        if info.get(key):
            return str(info[key])
    tok = info.get("tokenizer")
    if isinstance(tok, dict) and tok.get("sha256"):
        return str(tok["sha256"])
    return None


def config_hash(config) -> str:
    """Hash of the resolved config parts that decide the dataset's content (not paths or worker counts)."""
    from pipelines.config import stable_hash

    d = config.to_dict(redact=False)
    d["build"] = {k: v for k, v in d["build"].items() if k in ("name", "seed")}
    return stable_hash(d, 16)


class Shards(Stage):
    """The global ``shards`` stage (see the module docstring)."""

    name = "shards"
    version = "1"
    scope = "global"
    inputs = ("frames", "pose_graph", "trajectories", "trajectory_tokens", "trajectory_quantizer",
              "image_tokens", "tokenizer")
    outputs = (DATASET_FOLDER,)
    splits = None
    Config = ShardsConfig
    description = "frame rows written as sharded Parquet with meta/ (this dataset)"

    def __init__(self, labels: tuple[str, ...] = ()):
        bad = [x for x in labels if x not in LABEL_INPUTS]
        if bad:
            raise PipelineError(f"Shards(labels=...): unknown label input(s) {bad}; known: {list(LABEL_INPUTS)}")
        self.labels = tuple(x for x in LABEL_INPUTS if x in labels)
        self.inputs = type(self).inputs + self.labels

    def export(self, stage_dir: Path, dest: Path, overwrite: bool) -> Path:
        """Place the finished dataset at ``dest`` (the build's ``build.output``); skipped when up to date."""
        src = Path(stage_dir) / DATASET_FOLDER
        if Path(dest).is_dir() and dataset_id(Path(dest)) == dataset_id(src):
            return Path(dest)
        return export_dataset(src, dest, overwrite=overwrite)

    def export_conflict(self, dest: Path, key: str, overwrite: bool = False) -> tuple[str, bool] | None:
        """Why exporting this build's dataset (``dataset_id`` = the task ``key``) to ``dest``
        would be refused: ``(reason, replaceable)``, replaceable meaning ``--overwrite`` lifts it
        (another d3nav dataset); None when it would not be refused. The runner asks before
        running anything, so a build is not refused at its end."""
        dest = Path(dest)
        if not dest.exists():
            return None
        if dest.is_symlink() or not dest.is_dir():
            return f"build.output {dest} exists and is not a folder", False
        if not any(dest.iterdir()):
            return None
        if not (dest / INFO_FILE).is_file():
            return f"build.output {dest} is not empty and holds no d3nav dataset", False
        theirs = dataset_id(dest)
        if theirs == key or overwrite:
            return None
        return (f"build.output {dest} holds the dataset of another build (dataset_id {theirs}; this build's "
                f"will be {key})"), True

    # ------------------------------------------------------------ reading one recording
    def _recording_rows(self, ctx, rid: str, t_info: dict, q) -> dict:
        import pyarrow.parquet as pq

        fdir = ctx.inputs("frames")[rid]
        idx = pq.read_table(fdir / "index.parquet", columns=["frame_index", "timestamp_ns"])
        fi = idx.column("frame_index").to_numpy().astype(np.int64)
        n = len(fi)
        ts = idx.column("timestamp_ns").to_numpy().astype(np.int64)
        cam = _read_json(fdir / "camera.json", "the ingest stage's camera description")

        def same_frames(name: str, other: np.ndarray, path: Path):
            if len(other) != n or not np.array_equal(other, fi):
                raise DatasetError(f"{path}: {len(other)} rows with frame_index "
                                   f"{other[:3].tolist()}..., but {fdir / 'index.parquet'} has {n} frames "
                                   f"{fi[:3].tolist()}... (recording '{rid}', input {name})")

        ppath = ctx.inputs("pose_graph")[rid] / POSES_FILE
        if not ppath.is_file():
            raise DatasetError(f"{ppath}: missing (the pose_graph stage writes {POSES_FILE})")
        poses = pq.read_table(ppath, columns=["frame_index", "pose", "speed_mps", "yaw_rate", "gps_lat",
                                              "gps_lon"])
        same_frames("pose_graph", poses.column("frame_index").to_numpy().astype(np.int64), ppath)
        pose = fixed_list_column(poses, "pose", 12, np.float64) if n else np.zeros((0, 12))
        speed = poses.column("speed_mps").to_numpy(zero_copy_only=False).astype(np.float64)
        yaw = poses.column("yaw_rate").to_numpy(zero_copy_only=False).astype(np.float64)
        lat = np.asarray(poses.column("gps_lat").to_numpy(zero_copy_only=False), dtype=np.float64)
        lon = np.asarray(poses.column("gps_lon").to_numpy(zero_copy_only=False), dtype=np.float64)

        tdir = ctx.inputs("trajectories")[rid]
        tr = read_trajectories(tdir)
        same_frames("trajectories", tr["frame_index"], tdir / TRAJ_FILE)
        if tr["future"].shape[1] != 2 * q.waypoints:
            raise DatasetError(f"{tdir / TRAJ_FILE}: {tr['future'].shape[1] // 2} waypoints, the "
                               f"templates have {q.waypoints}")
        kdir = ctx.inputs("trajectory_tokens")[rid]
        kinfo = _read_json(kdir / RUN_INFO, "trajectory_tokens info")
        if kinfo.get("templates_sha256") != q.sha256:
            raise DatasetError(f"{kdir / RUN_INFO}: tokens of templates {kinfo.get('templates_sha256')}, "
                               f"the quantizer's are {q.sha256}")
        toks = pq.read_table(kdir / TOKENS_FILE)
        same_frames("trajectory_tokens", toks.column("frame_index").to_numpy().astype(np.int64),
                    kdir / TOKENS_FILE)
        ft = toks.column("traj_future_token").to_numpy().astype(np.int16)
        pt = toks.column("traj_past_token").to_numpy().astype(np.int16)

        idir = ctx.inputs("image_tokens")[rid]
        iinfo = _read_json(idir / "info.json", "image_tokens info")
        if int(iinfo.get("T", -1)) != t_info["T"] or int(iinfo.get("V_img", -1)) != t_info["V_img"] or \
                _tokenizer_sha(iinfo) != t_info["sha256"]:
            raise DatasetError(f"{idir / 'info.json'}: T={iinfo.get('T')}, V_img={iinfo.get('V_img')}, tokenizer "
                               f"{_tokenizer_sha(iinfo)}; the tokenizer stage has T={t_info['T']}, "
                               f"V_img={t_info['V_img']}, sha256 {t_info['sha256']}")
        img = np.load(idir / "tokens.npy", mmap_mode="r")
        if img.dtype != np.uint16 or img.shape != (n, t_info["T"]):
            raise DatasetError(f"{idir / 'tokens.npy'}: {img.dtype} {img.shape}, expected uint16 "
                               f"({n}, {t_info['T']}) for recording '{rid}'")
        img = np.asarray(img)
        if n and int(img.max()) >= t_info["V_img"]:
            raise DatasetError(f"{idir / 'tokens.npy'}: token {int(img.max())} >= V_img={t_info['V_img']}")

        # non-finite poses / kinematics: hold the last finite pose, zero speed, invalidate the paths
        bad_pose = ~(np.isfinite(pose).all(1) & np.isfinite(speed) & np.isfinite(yaw))
        if bad_pose.any():
            last = np.r_[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0].astype(np.float64)
            for i in range(n):
                if np.isfinite(pose[i]).all():
                    last = pose[i]
                else:
                    pose[i] = last
            speed = np.where(np.isfinite(speed), speed, 0.0)
            yaw = np.where(np.isfinite(yaw), yaw, 0.0)
        fut, past = tr["future"].copy(), tr["past"].copy()
        fv = tr["future_valid"] & np.isfinite(fut).all(1) & ~bad_pose
        pv = tr["past_valid"] & np.isfinite(past).all(1) & ~bad_pose
        fut[~np.isfinite(fut)] = 0.0
        past[~np.isfinite(past)] = 0.0
        ft = np.where(fv, ft, -1).astype(np.int16)
        pt = np.where(pv, pt, -1).astype(np.int16)
        if ((ft >= 0) != fv).any() or ((pt >= 0) != pv).any():
            raise DatasetError(f"{kdir / TOKENS_FILE}: trajectory tokens disagree with the validity flags of "
                               f"{tdir / TRAJ_FILE} (recording '{rid}')")
        return {
            "recording_id": rid, "frame_index": fi, "timestamp_ns": ts, "image_tokens": img,
            "traj_future": fut, "traj_past": past, "traj_future_valid": fv, "traj_past_valid": pv,
            "traj_future_token": ft, "traj_past_token": pt, "pose": pose, "speed_mps": speed,
            "yaw_rate": yaw, "gps_lat": lat, "gps_lon": lon, "camera": cam, "bad_pose": int(bad_pose.sum()),
        }

    def _read_labels(self, ctx, rid: str, n: int) -> dict[str, np.ndarray]:
        """{kind: (n, 128, 256) array} of the label stages this stage was constructed with."""
        out = {}
        for kind in self.labels:
            fname, _col = LABEL_FILES[kind]
            path = ctx.inputs(kind)[rid] / fname
            if not path.is_file():
                raise DatasetError(f"{path}: missing (the {kind} stage writes {fname}, (N, 128, 256))")
            arr = np.load(path, mmap_mode="r")
            if arr.shape != (n, 128, 256):
                raise DatasetError(f"{path}: shape {arr.shape}, expected ({n}, 128, 256) for recording '{rid}'")
            out[kind] = arr
        return out

    def run(self, ctx) -> StageResult:
        from models.trajectory_quantizer import TrajectoryQuantizer
        from pipelines.manifest import code_version
        from pipelines.sources.spec import parse_spec

        cfg: ShardsConfig = ctx.config
        for s in cfg.require_splits:
            if s not in SPLITS:
                raise ConfigError("shards.require_splits", f"unknown split {s!r}; known: {list(SPLITS)}")
        t_info = _read_json(ctx.input("tokenizer") / "info.json", "the tokenizer stage's info")
        for key in ("T", "V_img"):
            if key not in t_info:
                raise DatasetError(f"{ctx.input('tokenizer') / 'info.json'}: no '{key}'")
        t_info = {**t_info, "T": int(t_info["T"]), "V_img": int(t_info["V_img"]), "sha256": _tokenizer_sha(t_info)}
        qdir = ctx.input("trajectory_quantizer")
        q_info = _read_json(qdir / RUN_INFO, "the trajectory_quantizer stage's info")
        q = TrajectoryQuantizer.load(qdir, q_info["sha256"])
        horizon = float(q_info.get("horizon_s", TRAJ_HORIZON_S))

        label_provenance = [(col, src) for kind in self.labels for _rid, d in sorted(ctx.inputs(kind).items())
                            for col, src in upstream_result(d).get("provenance", {}).items()]
        _info, stats, warnings, provenance = write_dataset(
            ctx.output(DATASET_FOLDER), ctx, cfg, self.labels, t_info=t_info, q=q, q_info=q_info, horizon=horizon,
            templates_parquet=qdir / TEMPLATES_TABLE,
            read_rows=lambda rid: self._recording_rows(ctx, rid, t_info, q),
            read_labels=lambda rid, n: self._read_labels(ctx, rid, n),
            recording_meta=lambda *a: self._recording_meta(ctx, *a, parse_spec), label_provenance=label_provenance,
            versions={"code_version": code_version(), "config_hash": config_hash(ctx.full_config)})
        split_info = _info["splits"]
        for w in warnings:
            log.warning("shards: %s", w)
        counts = {f"{s}_{k}": split_info[s][k] for s in SPLITS for k in ("rows", "recordings", "shards", "windows")}
        metrics = {}
        for s in ("validation", "test"):
            fq = stats[s].get("trajectory_quantization", {}).get("future")
            if fq:
                metrics[f"{s}_future_ade_mean_m"] = fq["ade_mean_m"]
                metrics[f"{s}_future_fde_p95_m"] = fq["fde_p95_m"]
        return StageResult(counts=counts, metrics=metrics, provenance=provenance, warnings=warnings,
                           models={"tokenizer": t_info["sha256"] or "", "trajectory_templates": q.sha256})

    @staticmethod
    def _recording_meta(ctx, rid, split, r, cam, gaps, n_runs, parse_spec) -> dict:
        entry = ctx.registry.get(rid)
        c = cam.get("camera_128x256", {})
        prov = {}
        for name in ("frames", "pose_graph", "trajectories", "image_tokens"):
            prov.update(upstream_result(ctx.inputs(name)[rid]).get("provenance", {}))
        ts = r["timestamp_ns"]
        try:
            source = parse_spec(entry.spec).kind
        except Exception:  # noqa: BLE001 - a spec the registry accepted; kind is informative only
            source = entry.spec.split(":", 1)[0]
        return {
            "recording_id": rid, "source": source, "spec": entry.spec, "split": split,
            "fingerprint": entry.fingerprint, "frames": int(len(ts)),
            "duration_s": float((ts[-1] - ts[0]) / 1e9) if len(ts) else 0.0,
            "fps": float(cam.get("fps", 0.0)), "gaps": gaps, "windows": n_runs,
            "traj_future_valid": int(r["traj_future_valid"].sum()), "traj_past_valid": int(r["traj_past_valid"].sum()),
            "width": int(c.get("width", 256)), "height": int(c.get("height", 128)),
            "fx": float(c.get("fx", np.nan)), "fy": float(c.get("fy", np.nan)),
            "cx": float(c.get("cx", np.nan)), "cy": float(c.get("cy", np.nan)),
            "dist": [float(v) for v in c.get("dist", [0.0] * 5)],
            "camera_height_m": cam.get("camera_height_m"), "camera_pitch_rad": cam.get("camera_pitch_rad"),
            "label_provenance": json.dumps(prov, sort_keys=True),
        }
