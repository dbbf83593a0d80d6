"""The ``shards`` stage (global, all splits): the sharded dataset.

Inputs ``frames``, ``pose_graph``, ``trajectories``,
``trajectory_tokens``, ``trajectory_quantizer``, ``image_tokens``, ``tokenizer`` and, when
the stage is constructed with ``Shards(labels=("depth", "segmentation", "importance"))``,
those label outputs; output ``dataset/``, the published layout of DESIGN.md (the tree is
in :mod:`pipelines.dataset`). This stage reads and checks its inputs, one recording at a
time; :func:`pipelines.dataset.writer.write_dataset` writes the shards, ``meta/`` and the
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

from pipelines.cache import read_run_json, upstream_result
from pipelines.contracts.errors import ConfigError, DatasetError, PipelineError
from pipelines.contracts.schema import SPLITS, TRAJ_HORIZON_S
from pipelines.dataset.export import dataset_id, export_dataset
from pipelines.dataset.labels import LABEL_FILES, LABEL_INPUTS
from pipelines.dataset.layout import DATASET_FOLDER, INFO_FILE
from pipelines.dataset.writer import write_dataset
from pipelines.engine import Stage, StageResult
from pipelines.stages.image_tokens import IMAGE_TOKENS_FILE
from pipelines.stages.image_tokens import RUN_INFO as IMAGE_TOKENS_INFO
from pipelines.stages.ingest import CAMERA_FILE, INDEX_FILE
from pipelines.stages.pose_graph import POSES_FILE, geometry_words, read_camera_geometry
from pipelines.stages.tokenizer import RUN_INFO as TOKENIZER_INFO
from pipelines.stages.trajectories import TRAJ_FILE, fixed_list_column, read_trajectories
from pipelines.stages.trajectory_quantizer import RUN_INFO as TEMPLATES_INFO
from pipelines.stages.trajectory_quantizer import TEMPLATES_TABLE
from pipelines.stages.trajectory_tokens import RUN_INFO as TOKENS_INFO
from pipelines.stages.trajectory_tokens import TOKENS_FILE

log = logging.getLogger(__name__)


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
        idx = pq.read_table(fdir / INDEX_FILE)
        fi = idx.column("frame_index").to_numpy().astype(np.int64)
        n = len(fi)
        ts = idx.column("timestamp_ns").to_numpy().astype(np.int64)
        cause = idx.column("cause").to_pylist() if "cause" in idx.column_names else [None] * n
        cam = read_run_json(fdir / CAMERA_FILE, "the ingest stage's camera description")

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
        kinfo = read_run_json(kdir / TOKENS_INFO, "trajectory_tokens info")
        if kinfo.get("templates_sha256") != q.sha256:
            raise DatasetError(f"{kdir / TOKENS_INFO}: tokens of templates {kinfo.get('templates_sha256')}, "
                               f"the quantizer's are {q.sha256}")
        toks = pq.read_table(kdir / TOKENS_FILE)
        same_frames("trajectory_tokens", toks.column("frame_index").to_numpy().astype(np.int64),
                    kdir / TOKENS_FILE)
        ft = toks.column("traj_future_token").to_numpy().astype(np.int16)
        pt = toks.column("traj_past_token").to_numpy().astype(np.int16)

        idir = ctx.inputs("image_tokens")[rid]
        iinfo = read_run_json(idir / IMAGE_TOKENS_INFO, "image_tokens info")
        if int(iinfo.get("T", -1)) != t_info["T"] or int(iinfo.get("V_img", -1)) != t_info["V_img"] or \
                _tokenizer_sha(iinfo) != t_info["sha256"]:
            raise DatasetError(f"{idir / 'info.json'}: T={iinfo.get('T')}, V_img={iinfo.get('V_img')}, tokenizer "
                               f"{_tokenizer_sha(iinfo)}; the tokenizer stage has T={t_info['T']}, "
                               f"V_img={t_info['V_img']}, sha256 {t_info['sha256']}")
        img = np.load(idir / IMAGE_TOKENS_FILE, mmap_mode="r")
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
            "yaw_rate": yaw, "gps_lat": lat, "gps_lon": lon, "cause": cause, "camera": cam, "bad_pose": int(bad_pose.sum()),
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
        t_info = read_run_json(ctx.input("tokenizer") / TOKENIZER_INFO, "the tokenizer stage's info")
        for key in ("T", "V_img"):
            if key not in t_info:
                raise DatasetError(f"{ctx.input('tokenizer') / 'info.json'}: no '{key}'")
        t_info = {**t_info, "T": int(t_info["T"]), "V_img": int(t_info["V_img"]), "sha256": _tokenizer_sha(t_info)}
        qdir = ctx.input("trajectory_quantizer")
        q_info = read_run_json(qdir / TEMPLATES_INFO, "the trajectory_quantizer stage's info")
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
        geo = read_camera_geometry(ctx.inputs("pose_graph")[rid], cam)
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
            "camera_height_m": geo["camera_height_m"], "camera_pitch_rad": geo["camera_pitch_rad"],
            "camera_geometry": geometry_words(geo["camera_geometry"]),
            "label_provenance": json.dumps(prov, sort_keys=True),
        }
