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
those label outputs; output ``dataset/``, the published layout of DESIGN.md::

    README.md                          minimal card: YAML front matter with configs/data_files
    data/<split>-NNNNN-of-NNNNN.parquet  frame rows (pipelines.contracts.schema.frame_schema)
    labels/<split>-NNNNN-of-NNNNN.parquet  optional ``labels`` config (labels_schema)
    meta/info.json   meta/stats.json   meta/recordings.parquet
    meta/trajectory_templates.parquet  meta/windows.parquet

Sharding: recordings of a split in id order, one Parquet row group per recording
(whole recordings, frames by ``frame_index``), a new shard when the next recording
would take the current one past ``shard_max_bytes`` (estimated from the compression
ratio so far; a recording larger than the limit gets a shard of its own). snappy, page
checksums on, so the same inputs and config give byte-identical files; meta tables zstd.

``meta/windows.parquet`` (columns ``split``, ``recording_id``, ``start_frame`` int32,
``n_frames`` int32): each row is a **run**, a maximal stretch of frames of one recording
that are contiguous in time (consecutive timestamps one period apart, within
``gap_tolerance`` of a period: ingest leaves out grid times without a source frame,
and a run never spans such a gap) and have valid past *and* future trajectories with
tokens on every frame; only runs of at least ``window_frames`` frames are listed
(default 12 = the world model's default 6 + 6 frames one frame apart). Any window of
frames inside a run is valid, whatever its split into input and output frames, so a
loader of F_in + F_out frames at a stride of s frames takes every start frame with
``start + (F_in + F_out - 1)·s < start_frame + n_frames`` (see
:mod:`pipelines.dataset.reader`).

Bad input: a recording without a single valid trajectory (odometry failed) is written
(its image tokens serve frames-only training) with ``traj_*_valid = false`` and tokens
-1, counted in ``meta/info.json`` and warned; frames whose pose / speed / yaw rate is not
finite are written with the last finite pose (identity before any) and zero speed, their
paths invalid, counted and warned. A split with no recordings gets no shards and is
left out of the card (warned); a split in ``require_splits`` without rows is an error.

:func:`export_dataset` copies a built ``dataset/`` folder to ``build.output``
atomically and refuses to replace another dataset unless ``overwrite=True``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import ConfigError, DatasetError, PipelineError
from pipelines.contracts.fsutil import fsync_tree, replace_dir, sha256_file
from pipelines.contracts.schema import (
    SPLITS,
    TRAJ_HORIZON_S,
    Vocab,
    frame_schema,
    labels_schema,
    shard_name,
)
from pipelines.engine import Stage, StageResult

log = logging.getLogger(__name__)

FORMAT_VERSION = "1"
DATASET_FOLDER = "dataset"
LABEL_INPUTS = ("depth", "segmentation", "importance")
# file each label stage writes (N, 128, 256) and the labels column it fills
LABEL_FILES = {
    "depth": ("depth_128x256.npy", "depth_png"),  # float16 metres, 0 = invalid → uint16 mm PNG
    "segmentation": ("semantic_128x256.npy", "semantic_png"),  # uint8 class ids → uint8 PNG
    "importance": ("importance.npy", "importance_png"),  # float16 in [0, 1] → uint8 PNG (x 255)
}
WINDOW_COLUMNS = ("split", "recording_id", "start_frame", "n_frames")
UNITS = {
    "timestamp_ns": "ns", "traj_future": "m", "traj_past": "m", "pose": "m", "speed_mps": "m/s",
    "yaw_rate": "rad/s", "gps_lat": "deg", "gps_lon": "deg",
}


# ================================================================ helpers


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: missing ({what})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _fixed_list(values: np.ndarray, typ):
    import pyarrow as pa

    flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=typ.value_type)
    return pa.FixedSizeListArray.from_arrays(flat, type=typ)


def _list_column(table, name: str, width: int, dtype) -> np.ndarray:
    """(n, width) array of a fixed-size-list column."""
    col = table.column(name).combine_chunks()
    vals = col.flatten().to_numpy(zero_copy_only=False)
    return np.asarray(vals, dtype=dtype).reshape(len(col), width)


def read_trajectories(folder: Path) -> dict[str, np.ndarray]:
    """``trajectories/traj.parquet`` → frame_index, future/past (n, 2N) float32, validity (n,) bool."""
    import pyarrow.parquet as pq

    path = Path(folder) / "traj.parquet"
    if not path.is_file():
        raise DatasetError(f"{path}: missing (the trajectories stage writes traj.parquet)")
    t = pq.read_table(path)
    n = t.num_rows
    width = t.schema.field("traj_future").type.list_size
    return {
        "frame_index": t.column("frame_index").to_numpy().astype(np.int64),
        "future": _list_column(t, "traj_future", width, np.float32) if n else np.zeros((0, width), np.float32),
        "past": _list_column(t, "traj_past", width, np.float32) if n else np.zeros((0, width), np.float32),
        "future_valid": t.column("traj_future_valid").to_numpy(zero_copy_only=False).astype(bool),
        "past_valid": t.column("traj_past_valid").to_numpy(zero_copy_only=False).astype(bool),
    }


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
        "path": _fixed_list(t, typ),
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
    description = "K-means trajectory templates on the train split (or pinned ones)"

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
        pq.write_table(templates_table(q, counts, horizon), out / "templates.parquet", compression="zstd")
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
        _write_json(out / "info.json", info)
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
    description = "nearest trajectory template of every valid future and (mirrored) past path"

    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from models.trajectory_quantizer import TrajectoryQuantizer, path_errors

        qdir = ctx.input("trajectory_quantizer")
        qinfo = _read_json(qdir / "info.json", "trajectory_quantizer info")
        q = TrajectoryQuantizer.load(qdir, qinfo["sha256"])
        tr = read_trajectories(ctx.input("trajectories"))
        if tr["future"].shape[1] != 2 * q.waypoints:
            raise DatasetError(f"{ctx.input('trajectories') / 'traj.parquet'}: paths of "
                               f"{tr['future'].shape[1] // 2} waypoints, the templates have {q.waypoints}")
        tf = q.encode(tr["future"], tr["future_valid"])
        tp = q.encode_past(tr["past"], tr["past_valid"])
        pq.write_table(pa.table({
            "frame_index": pa.array(tr["frame_index"].astype(np.int32)),
            "traj_future_token": pa.array(tf), "traj_past_token": pa.array(tp),
        }), ctx.output("trajectory_tokens") / "tokens.parquet")
        metrics = {}
        for name, p, t, dec in (("future", tr["future"], tf, q.decode), ("past", tr["past"], tp, q.decode_past)):
            ok = t >= 0
            if ok.any():
                e = path_errors(p[ok], dec(t[ok]))
                metrics[f"{name}_ade_mean_m"] = float(e["ade"].mean())
                metrics[f"{name}_fde_mean_m"] = float(e["fde"].mean())
        counts = {"frames": int(len(tf)), "future_tokens": int((tf >= 0).sum()), "past_tokens": int((tp >= 0).sum())}
        _write_json(ctx.output("trajectory_tokens") / "info.json",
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


class _ShardWriter:
    """Whole recordings into ``<folder>/<split>-NNNNN-of-NNNNN.parquet``, rolled by size."""

    def __init__(self, folder: Path, split: str, schema, max_bytes: int, compression: str):
        self.folder, self.split, self.schema = Path(folder), split, schema
        self.max_bytes, self.compression = int(max_bytes), compression
        self.parts: list[dict] = []  # {tmp, rows, recordings}
        self._writer = self._sink = None
        self._raw = self._written = 0

    def _open(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / f".{self.split}-{len(self.parts):05d}.parquet.part"
        self._sink = pa.OSFile(str(tmp), "wb")
        self._writer = pq.ParquetWriter(self._sink, self.schema, compression=self.compression,
                                        write_page_checksum=True)
        self.parts.append({"tmp": tmp, "rows": 0, "recordings": []})

    def _close_part(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._sink.close()
            self._writer = self._sink = None

    def write(self, table, recording_id: str) -> None:
        ratio = self._written / self._raw if self._raw else 1.0
        estimate = table.nbytes * ratio
        if self._writer is not None and self.parts[-1]["rows"] and \
                self._sink.tell() + estimate > self.max_bytes:
            self._close_part()
        if self._writer is None:
            self._open()
        before = self._sink.tell()
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self._raw += table.nbytes
        self._written += self._sink.tell() - before
        self.parts[-1]["rows"] += table.num_rows
        self.parts[-1]["recordings"].append(recording_id)

    def close(self) -> list[dict]:
        """Rename the parts to their final names; ``[{file, rows, bytes, sha256, recordings}]``."""
        self._close_part()
        out = []
        for i, p in enumerate(self.parts):
            final = self.folder / shard_name(self.split, i, len(self.parts))
            os.replace(p["tmp"], final)
            out.append({"file": f"{self.folder.name}/{final.name}", "rows": p["rows"],
                        "bytes": final.stat().st_size, "sha256": sha256_file(final),
                        "recordings": p["recordings"]})
        return out


class _Moments:
    """Streaming count / sum / sum of squares / min / max of (n, d) float values (float64)."""

    def __init__(self):
        self.n = 0
        self.s = self.ss = self.lo = self.hi = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        if not len(x):
            return
        if self.s is None:
            d = x.shape[1]
            self.s, self.ss = np.zeros(d), np.zeros(d)
            self.lo, self.hi = np.full(d, np.inf), np.full(d, -np.inf)
        self.n += len(x)
        self.s += x.sum(0)
        self.ss += (x * x).sum(0)
        self.lo = np.minimum(self.lo, x.min(0))
        self.hi = np.maximum(self.hi, x.max(0))

    def merge(self, other: _Moments) -> None:
        if other.s is None:
            return
        if self.s is None:
            self.n, self.s, self.ss, self.lo, self.hi = other.n, other.s.copy(), other.ss.copy(), \
                other.lo.copy(), other.hi.copy()
            return
        self.n += other.n
        self.s += other.s
        self.ss += other.ss
        self.lo = np.minimum(self.lo, other.lo)
        self.hi = np.maximum(self.hi, other.hi)

    def to_dict(self, scalar: bool) -> dict:
        if self.s is None:
            return {"count": 0}
        mean = self.s / self.n
        std = np.sqrt(np.maximum(self.ss / self.n - mean ** 2, 0.0))

        def f(a):
            return float(a[0]) if scalar else [float(v) for v in a]

        return {"count": int(self.n), "mean": f(mean), "std": f(std), "min": f(self.lo), "max": f(self.hi)}


class _SplitStats:
    """Per-column statistics of one split (meta/stats.json)."""

    MOMENT_COLUMNS = ("speed_mps", "yaw_rate", "gps_lat", "gps_lon", "traj_future", "traj_past", "pose")

    def __init__(self, v_img: int, k: int):
        self.m = {c: _Moments() for c in self.MOMENT_COLUMNS}
        self.img_hist = np.zeros(v_img, np.int64)
        self.fut_hist = np.zeros(k, np.int64)
        self.past_hist = np.zeros(k, np.int64)
        self.rows = 0
        self.valid = {"traj_future_valid": 0, "traj_past_valid": 0, "gps": 0}
        self.fut_paths: list[np.ndarray] = []
        self.fut_tok: list[np.ndarray] = []
        self.past_paths: list[np.ndarray] = []
        self.past_tok: list[np.ndarray] = []

    def add(self, r: dict) -> None:
        self.rows += len(r["frame_index"])
        for c in ("speed_mps", "yaw_rate", "pose"):
            self.m[c].add(r[c])
        g = np.isfinite(r["gps_lat"]) & np.isfinite(r["gps_lon"])
        self.m["gps_lat"].add(r["gps_lat"][g])
        self.m["gps_lon"].add(r["gps_lon"][g])
        self.valid["gps"] += int(g.sum())
        fv, pv = r["traj_future_valid"], r["traj_past_valid"]
        self.valid["traj_future_valid"] += int(fv.sum())
        self.valid["traj_past_valid"] += int(pv.sum())
        self.m["traj_future"].add(r["traj_future"][fv])
        self.m["traj_past"].add(r["traj_past"][pv])
        self.img_hist += np.bincount(r["image_tokens"].reshape(-1).astype(np.int64),
                                     minlength=len(self.img_hist))[: len(self.img_hist)]
        ft, pt = r["traj_future_token"], r["traj_past_token"]
        self.fut_hist += np.bincount(ft[ft >= 0].astype(np.int64), minlength=len(self.fut_hist))
        self.past_hist += np.bincount(pt[pt >= 0].astype(np.int64), minlength=len(self.past_hist))
        self.fut_paths.append(r["traj_future"][ft >= 0])
        self.fut_tok.append(ft[ft >= 0])
        self.past_paths.append(r["traj_past"][pt >= 0])
        self.past_tok.append(pt[pt >= 0])

    @staticmethod
    def _hist(h: np.ndarray) -> dict:
        tot = int(h.sum())
        p = h[h > 0] / max(tot, 1)
        return {"count": tot, "used": int((h > 0).sum()), "size": int(len(h)),
                "perplexity": float(np.exp(-(p * np.log(p)).sum())) if tot else 0.0,
                "min": int(np.flatnonzero(h)[0]) if tot else None,
                "max": int(np.flatnonzero(h)[-1]) if tot else None}

    def to_dict(self, quantizer, horizon_s: float) -> dict:
        from models.trajectory_quantizer import mirror, quantization_report

        cols: dict = {}
        for c, m in self.m.items():
            cols[c] = m.to_dict(scalar=c in ("speed_mps", "yaw_rate", "gps_lat", "gps_lon"))
        cols["image_tokens"] = self._hist(self.img_hist)
        cols["traj_future_token"] = {**self._hist(self.fut_hist), "invalid": self.rows - int(self.fut_hist.sum())}
        cols["traj_past_token"] = {**self._hist(self.past_hist), "invalid": self.rows - int(self.past_hist.sum())}
        for c in ("traj_future_valid", "traj_past_valid"):
            cols[c] = {"count": self.rows, "true": self.valid[c],
                       "fraction": self.valid[c] / self.rows if self.rows else 0.0}
        cols["gps_lat"]["null_count"] = cols["gps_lon"]["null_count"] = self.rows - self.valid["gps"]
        quant = {}
        for name, paths, toks, mirrored in (("future", self.fut_paths, self.fut_tok, False),
                                            ("past", self.past_paths, self.past_tok, True)):
            p = np.concatenate(paths) if paths else np.zeros((0, 2 * quantizer.waypoints), np.float32)
            t = np.concatenate(toks) if toks else np.zeros(0, np.int16)
            if len(p):
                quant[name] = quantization_report(mirror(p) if mirrored else p, t, quantizer, horizon_s)
        return {"rows": self.rows, "columns": cols, "trajectory_quantization": quant}


def _runs(ts: np.ndarray, good: np.ndarray, period_ns: float, tol: float, min_len: int) -> list[tuple[int, int]]:
    """Maximal stretches (start row, length) of ``good`` rows without timestamp gaps, ≥ ``min_len``."""
    n = len(ts)
    if not n:
        return []
    contiguous = np.abs(np.diff(ts).astype(np.float64) - period_ns) <= tol * period_ns  # (n-1,)
    out, start = [], None
    for i in range(n):
        if good[i] and (start is None or not contiguous[i - 1]):
            if start is not None and i - start >= min_len:
                out.append((start, i - start))
            start = i
        elif not good[i]:
            if start is not None and i - start >= min_len:
                out.append((start, i - start))
            start = None
    if start is not None and n - start >= min_len:
        out.append((start, n - start))
    return out


def _png(arr: np.ndarray, level: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise DatasetError(f"could not encode a {arr.dtype} {arr.shape} label as PNG")
    return buf.tobytes()


def label_png(kind: str, arr: np.ndarray, level: int = 6) -> bytes:
    """One 128x256 label as PNG: depth m → uint16 mm (0 = invalid), semantic uint8, importance x255 uint8."""
    a = np.asarray(arr)
    if kind == "depth":
        d = a.astype(np.float64)
        mm = np.where(np.isfinite(d) & (d > 0), np.clip(np.round(d * 1000.0), 0, 65535), 0).astype(np.uint16)
        return _png(mm, level)
    if kind == "segmentation":
        return _png(a.astype(np.uint8), level)
    if kind == "importance":
        m = np.nan_to_num(a.astype(np.float64), nan=0.0)
        return _png(np.clip(np.round(m * 255.0), 0, 255).astype(np.uint8), level)
    raise DatasetError(f"unknown label kind {kind!r}; known: {', '.join(LABEL_INPUTS)}")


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


def feature_spec(schema) -> dict:
    """``{column: {dtype, shape, nullable, unit?}}`` of an Arrow schema (LeRobot-style)."""
    import pyarrow as pa

    out = {}
    for f in schema:
        t = f.type
        if pa.types.is_fixed_size_list(t):
            spec = {"dtype": str(t.value_type), "shape": [t.list_size]}
        elif pa.types.is_binary(t):
            spec = {"dtype": "binary", "shape": [1]}
        else:
            spec = {"dtype": str(t), "shape": [1]}
        spec["nullable"] = bool(f.nullable)
        if f.name in UNITS:
            spec["unit"] = UNITS[f.name]
        out[f.name] = spec
    return out


def render_card(name: str, splits_with_rows: list[str], labels: bool, info: dict) -> str:
    """The minimal dataset card: YAML front matter with ``configs`` so ``load_dataset(DIR)`` works."""
    import yaml

    configs = [{"config_name": "default", "default": True,
                "data_files": [{"split": s, "path": f"data/{s}-*"} for s in splits_with_rows]}]
    if labels:
        configs.append({"config_name": "labels",
                        "data_files": [{"split": s, "path": f"labels/{s}-*"} for s in splits_with_rows]})
    front = yaml.safe_dump({"configs": configs}, sort_keys=False)
    def n_of(n: int, what: str) -> str:
        return f"{n} {what}" + ("" if n == 1 else "s")

    counts = ", ".join(f"{s}: {n_of(info['splits'][s]['rows'], 'frame')} of "
                       f"{n_of(info['splits'][s]['recordings'], 'recording')}" for s in splits_with_rows)
    return (f"---\n{front}---\n\n# {name}\n\n"
            f"Frame rows at {info['fps']:g} Hz with T = {info['T']} image tokens (V_img = {info['V_img']}) and "
            f"ego trajectories as {info['N_waypoints']} waypoints over {info['horizon_s']:g} s, in metres and as "
            f"one of K = {info['K']} template tokens ({counts}). Schema, token ids and counts: "
            "`meta/info.json`; statistics: `meta/stats.json`; valid training windows: "
            "`meta/windows.parquet`.\n")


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
    description = "frame rows as sharded Parquet + meta/ (the published layout)"

    def __init__(self, labels: tuple[str, ...] = ()):
        bad = [x for x in labels if x not in LABEL_INPUTS]
        if bad:
            raise PipelineError(f"Shards(labels=...): unknown label input(s) {bad}; known: {list(LABEL_INPUTS)}")
        self.labels = tuple(x for x in LABEL_INPUTS if x in labels)
        self.inputs = type(self).inputs + self.labels

    def export(self, stage_dir: Path, dest: Path, overwrite: bool) -> Path:
        """Place the finished dataset at ``dest`` (the build's ``build.output``); skipped when up to date."""
        src = Path(stage_dir) / DATASET_FOLDER
        if Path(dest).is_dir() and _dataset_id(Path(dest)) == _dataset_id(src):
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
        if not (dest / "meta" / "info.json").is_file():
            return f"build.output {dest} is not empty and holds no d3nav dataset", False
        theirs = _dataset_id(dest)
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

        ppath = ctx.inputs("pose_graph")[rid] / "poses.parquet"
        if not ppath.is_file():
            raise DatasetError(f"{ppath}: missing (the pose_graph stage writes poses.parquet)")
        poses = pq.read_table(ppath, columns=["frame_index", "pose", "speed_mps", "yaw_rate", "gps_lat",
                                              "gps_lon"])
        same_frames("pose_graph", poses.column("frame_index").to_numpy().astype(np.int64), ppath)
        pose = _list_column(poses, "pose", 12, np.float64) if n else np.zeros((0, 12))
        speed = poses.column("speed_mps").to_numpy(zero_copy_only=False).astype(np.float64)
        yaw = poses.column("yaw_rate").to_numpy(zero_copy_only=False).astype(np.float64)
        lat = np.asarray(poses.column("gps_lat").to_numpy(zero_copy_only=False), dtype=np.float64)
        lon = np.asarray(poses.column("gps_lon").to_numpy(zero_copy_only=False), dtype=np.float64)

        tdir = ctx.inputs("trajectories")[rid]
        tr = read_trajectories(tdir)
        same_frames("trajectories", tr["frame_index"], tdir / "traj.parquet")
        if tr["future"].shape[1] != 2 * q.waypoints:
            raise DatasetError(f"{tdir / 'traj.parquet'}: {tr['future'].shape[1] // 2} waypoints, the "
                               f"templates have {q.waypoints}")
        kdir = ctx.inputs("trajectory_tokens")[rid]
        kinfo = _read_json(kdir / "info.json", "trajectory_tokens info")
        if kinfo.get("templates_sha256") != q.sha256:
            raise DatasetError(f"{kdir / 'info.json'}: tokens of templates {kinfo.get('templates_sha256')}, "
                               f"the quantizer's are {q.sha256}")
        toks = pq.read_table(kdir / "tokens.parquet")
        same_frames("trajectory_tokens", toks.column("frame_index").to_numpy().astype(np.int64),
                    kdir / "tokens.parquet")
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
            raise DatasetError(f"{kdir / 'tokens.parquet'}: trajectory tokens disagree with the validity flags of "
                               f"{tdir / 'traj.parquet'} (recording '{rid}')")
        return {
            "recording_id": rid, "frame_index": fi, "timestamp_ns": ts, "image_tokens": img,
            "traj_future": fut, "traj_past": past, "traj_future_valid": fv, "traj_past_valid": pv,
            "traj_future_token": ft, "traj_past_token": pt, "pose": pose, "speed_mps": speed,
            "yaw_rate": yaw, "gps_lat": lat, "gps_lon": lon, "camera": cam, "bad_pose": int(bad_pose.sum()),
        }

    @staticmethod
    def _frame_table(r: dict, schema):
        import pyarrow as pa

        n = len(r["frame_index"])
        f = {fld.name: fld.type for fld in schema}
        lat, lon = r["gps_lat"], r["gps_lon"]
        arrays = [
            pa.array([r["recording_id"]] * n, type=pa.string()),
            pa.array(r["frame_index"].astype(np.int32)),
            pa.array(r["timestamp_ns"].astype(np.int64)),
            _fixed_list(r["image_tokens"].astype(np.uint16), f["image_tokens"]),
            _fixed_list(r["traj_future"].astype(np.float32), f["traj_future"]),
            _fixed_list(r["traj_past"].astype(np.float32), f["traj_past"]),
            pa.array(r["traj_future_valid"]),
            pa.array(r["traj_past_valid"]),
            pa.array(r["traj_future_token"].astype(np.int16)),
            pa.array(r["traj_past_token"].astype(np.int16)),
            _fixed_list(r["pose"].astype(np.float32), f["pose"]),
            pa.array(r["speed_mps"].astype(np.float32)),
            pa.array(r["yaw_rate"].astype(np.float32)),
            pa.array(lat, mask=~np.isfinite(lat), type=pa.float64()),
            pa.array(lon, mask=~np.isfinite(lon), type=pa.float64()),
        ]
        return pa.Table.from_arrays(arrays, schema=schema)

    def _labels_table(self, ctx, rid: str, n: int, fi: np.ndarray, schema, level: int):
        import pyarrow as pa

        cols = {"depth_png": None, "semantic_png": None, "importance_png": None}
        for kind in self.labels:
            fname, col = LABEL_FILES[kind]
            path = ctx.inputs(kind)[rid] / fname
            if not path.is_file():
                raise DatasetError(f"{path}: missing (the {kind} stage writes {fname}, (N, 128, 256))")
            arr = np.load(path, mmap_mode="r")
            if arr.shape != (n, 128, 256):
                raise DatasetError(f"{path}: shape {arr.shape}, expected ({n}, 128, 256) for recording '{rid}'")
            cols[col] = [label_png(kind, arr[i], level) for i in range(n)]
        arrays = [pa.array([rid] * n, type=pa.string()), pa.array(fi.astype(np.int32))]
        for c in ("depth_png", "semantic_png", "importance_png"):
            arrays.append(pa.array(cols[c] if cols[c] is not None else [None] * n, type=pa.binary()))
        return pa.Table.from_arrays(arrays, schema=schema)

    # ------------------------------------------------------------ the run
    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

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
        q_info = _read_json(qdir / "info.json", "the trajectory_quantizer stage's info")
        q = TrajectoryQuantizer.load(qdir, q_info["sha256"])
        horizon = float(q_info.get("horizon_s", TRAJ_HORIZON_S))
        vocab = Vocab(image_vocab=t_info["V_img"], traj_vocab=q.K)
        schema = frame_schema(t_info["T"], q.waypoints)
        lschema = labels_schema()

        root = ctx.output(DATASET_FOLDER)
        meta = root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        available = set(ctx.inputs("frames"))
        warnings: list[str] = []
        fps = None
        rec_rows, win_rows, files, label_files = [], [], [], []
        split_info: dict = {}
        stats: dict = {}
        all_stats = _SplitStats(vocab.image_vocab, q.K)
        provenance: dict[str, str] = {
            "image_tokens": f"tokenizer {t_info.get('variant', '?')} sha256 {t_info['sha256']}",
            "traj_future_token": f"nearest of K={q.K} templates sha256 {q.sha256}",
            "traj_past_token": f"nearest of K={q.K} templates sha256 {q.sha256} (mirrored past)",
        }
        for split in SPLITS:
            ids = [r for r in ctx.registry.split_ids(split)]
            missing = [r for r in ids if r not in available]
            if missing:
                warnings.append(f"split '{split}': recordings {missing} have no upstream outputs (failed "
                                "earlier, --keep-going) and are left out")
            ids = sorted(r for r in ids if r in available)
            writer = _ShardWriter(root / "data", split, schema, cfg.shard_max_bytes, cfg.compression)
            lwriter = (_ShardWriter(root / "labels", split, lschema, cfg.shard_max_bytes, cfg.compression)
                       if self.labels else None)
            st = _SplitStats(vocab.image_vocab, q.K)
            no_traj, bad_pose_frames, n_windows, n_window_frames = [], 0, 0, 0
            for rid in ctx.bar(ids, total=len(ids), desc=split, unit="recordings"):
                r = self._recording_rows(ctx, rid, t_info, q)
                cam = r.pop("camera")
                rec_fps = float(cam.get("fps", 0.0))
                if fps is None:
                    fps = rec_fps
                elif abs(rec_fps - fps) > 1e-9:
                    raise DatasetError(f"{ctx.inputs('frames')[rid] / 'camera.json'}: fps {rec_fps}, other "
                                       f"recordings have {fps}; a dataset has one frame rate")
                n = len(r["frame_index"])
                if not n:
                    warnings.append(f"recording '{rid}' has no frames; left out")
                    continue
                writer.write(self._frame_table(r, schema), rid)
                if lwriter is not None:
                    lwriter.write(self._labels_table(ctx, rid, n, r["frame_index"], lschema, cfg.png_compression),
                                  rid)
                st.add(r)
                bad_pose_frames += r["bad_pose"]
                if not r["traj_future_valid"].any() and not r["traj_past_valid"].any():
                    no_traj.append(rid)
                good = r["traj_future_valid"] & r["traj_past_valid"] & (r["traj_future_token"] >= 0) & \
                    (r["traj_past_token"] >= 0)
                period = 1e9 / rec_fps
                runs = _runs(r["timestamp_ns"], good, period, cfg.gap_tolerance, cfg.window_frames)
                for a, length in runs:
                    win_rows.append((split, rid, int(r["frame_index"][a]), int(length)))
                    n_windows += 1
                    n_window_frames += length
                gaps = int((np.abs(np.diff(r["timestamp_ns"]) - period) > cfg.gap_tolerance * period).sum())
                rec_rows.append(self._recording_meta(ctx, rid, split, r, cam, gaps, len(runs), parse_spec))
            files += writer.close()
            if lwriter is not None:
                label_files += lwriter.close()
            if no_traj:
                warnings.append(f"split '{split}': recording(s) {no_traj} have no valid trajectory (odometry "
                                "failed or too short); their rows are written with traj_*_valid=false and tokens -1")
            if bad_pose_frames:
                warnings.append(f"split '{split}': {bad_pose_frames} frames had a non-finite pose/speed/yaw rate; "
                                "written with the last finite pose and zero speed, their paths invalid")
            split_info[split] = {
                "rows": st.rows, "recordings": sum(1 for x in rec_rows if x["split"] == split),
                "shards": sum(1 for f in files if f["file"].startswith(f"data/{split}-")),
                "windows": n_windows, "frames_in_windows": n_window_frames,
                "recordings_without_valid_trajectories": len(no_traj), "frames_with_nonfinite_pose": bad_pose_frames,
            }
            if not st.rows:
                if split in cfg.require_splits:
                    raise DatasetError(f"split '{split}' has no rows (recordings: {ids or 'none'}); it is in "
                                       f"shards.require_splits={list(cfg.require_splits)}")
                warnings.append(f"split '{split}' has no recordings with frames: no data/{split}-* shards, "
                                "and the card lists no such split")
            stats[split] = st.to_dict(q, horizon)
            all_stats.rows += st.rows
            for c in all_stats.m:
                all_stats.m[c].merge(st.m[c])
            for a in ("img_hist", "fut_hist", "past_hist"):
                setattr(all_stats, a, getattr(all_stats, a) + getattr(st, a))
            for c in all_stats.valid:
                all_stats.valid[c] += st.valid[c]
        stats["all"] = all_stats.to_dict(q, horizon)
        stats["all"].pop("trajectory_quantization")

        # ---- meta files
        pq.write_table(pa.table({c: pa.array([w[i] for w in win_rows],
                                              type=pa.string() if i < 2 else pa.int32())
                                 for i, c in enumerate(WINDOW_COLUMNS)}), meta / "windows.parquet",
                       compression="zstd")
        shutil.copyfile(qdir / "templates.parquet", meta / "trajectory_templates.parquet")
        pq.write_table(self._recordings_table(rec_rows), meta / "recordings.parquet", compression="zstd")
        _write_json(meta / "stats.json", stats)
        for kind in self.labels:
            for _rid, d in sorted(ctx.inputs(kind).items()):
                for col, src in upstream_result(d).get("provenance", {}).items():
                    provenance.setdefault(col, src)
        with_rows = [s for s in SPLITS if split_info[s]["rows"]]
        info = {
            "format_version": FORMAT_VERSION,
            "name": ctx.build.name,
            "dataset_id": ctx.task.key,
            "fps": fps if fps is not None else 0.0,
            "T": t_info["T"], "V_img": t_info["V_img"], "K": q.K, "k_fitted": q.k_fitted,
            "N_waypoints": q.waypoints, "horizon_s": horizon,
            "grid": t_info.get("grid"),
            "token_ids": vocab.to_dict(),
            "features": feature_spec(schema),
            "configs": {"default": {"path": "data", "features": feature_spec(schema)},
                        **({"labels": {"path": "labels", "features": feature_spec(lschema),
                                       "labels": list(self.labels)}} if self.labels else {})},
            "tokenizer": {"sha256": t_info["sha256"], "variant": t_info.get("variant"),
                          "grid": t_info.get("grid")},
            "trajectory_templates": {"sha256": q.sha256, "K": q.K, "k_fitted": q.k_fitted,
                                     "file": "meta/trajectory_templates.parquet",
                                     "fit_counts": q_info.get("fit_counts"), "pinned": q_info.get("pinned")},
            "windows": {"file": "meta/windows.parquet", "rows_are": "runs",
                        "min_frames": cfg.window_frames, "gap_tolerance": cfg.gap_tolerance,
                        "definition": "maximal stretches of frames of one recording, contiguous in time and with "
                                      "valid past and future trajectory tokens on every frame, of at least "
                                      "min_frames frames; every window inside a run is valid"},
            "code_version": code_version(),
            "config_hash": config_hash(ctx.full_config),
            "splits": split_info,
            "total_rows": sum(v["rows"] for v in split_info.values()),
            "total_recordings": sum(v["recordings"] for v in split_info.values()),
            "files": {f["file"]: {k: f[k] for k in ("rows", "bytes", "sha256", "recordings")}
                      for f in files + label_files},
            "provenance": provenance,
            "warnings": warnings,
        }
        _write_json(meta / "info.json", info)
        (root / "README.md").write_text(render_card(ctx.build.name, with_rows, bool(self.labels), info))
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

    @staticmethod
    def _recordings_table(rows: list[dict]):
        import pyarrow as pa

        types = {
            "recording_id": pa.string(), "source": pa.string(), "spec": pa.string(), "split": pa.string(),
            "fingerprint": pa.string(), "frames": pa.int32(), "duration_s": pa.float64(), "fps": pa.float64(),
            "gaps": pa.int32(), "windows": pa.int32(), "traj_future_valid": pa.int32(),
            "traj_past_valid": pa.int32(), "width": pa.int32(), "height": pa.int32(), "fx": pa.float64(),
            "fy": pa.float64(), "cx": pa.float64(), "cy": pa.float64(), "dist": pa.list_(pa.float64()),
            "camera_height_m": pa.float64(), "camera_pitch_rad": pa.float64(), "label_provenance": pa.string(),
        }
        return pa.table({k: pa.array([r[k] for r in rows], type=t) for k, t in types.items()})


# ================================================================ export


def _dataset_root(folder: Path) -> Path | None:
    folder = Path(folder)
    if (folder / "meta" / "info.json").is_file():
        return folder
    if (folder / DATASET_FOLDER / "meta" / "info.json").is_file():
        return folder / DATASET_FOLDER
    return None


def _dataset_id(root: Path) -> str | None:
    try:
        return json.loads((root / "meta" / "info.json").read_text()).get("dataset_id")
    except (OSError, json.JSONDecodeError):
        return None


def export_dataset(stage_output_dir: str | Path, dest: str | Path, overwrite: bool = False) -> Path:
    """Copy a built dataset folder to ``dest`` atomically; returns ``dest``.

    ``stage_output_dir``: the shards stage's ``dataset/`` output (or the folder above it).
    The copy goes to a temporary sibling of ``dest`` (``.tmp-<name>-<nonce>``), is
    fsynced, and is renamed into place, so ``dest`` is either the old content or the
    complete new dataset, never a half-copied one. An existing ``dest`` that is empty
    or holds the same dataset (same ``dataset_id``) is replaced; one holding another
    dataset or other files raises :class:`DatasetError` unless ``overwrite=True``.
    """
    src = _dataset_root(Path(stage_output_dir))
    if src is None:
        raise DatasetError(f"{stage_output_dir}: not a built dataset (no meta/info.json; expected the shards "
                           "stage's dataset/ output)")
    dest = Path(dest).absolute()
    src_abs = src.absolute()
    if dest == src_abs or src_abs in dest.parents or dest in src_abs.parents:
        raise DatasetError(f"cannot export {src} to {dest}: one folder contains the other")
    if dest.exists():
        # overwrite replaces another d3nav dataset, never a file or a folder of other things
        # (a mistyped build.output must not delete someone's files)
        if dest.is_file() or dest.is_symlink():
            raise DatasetError(f"{dest} exists and is not a folder; refusing to replace it (choose another "
                               "build.output)")
        if any(dest.iterdir()):
            other = _dataset_root(dest)
            theirs = _dataset_id(other) if other is not None else None
            if other is None or other != dest:
                raise DatasetError(f"{dest} is not empty and holds no d3nav dataset; refusing to replace it, even "
                                   "with overwrite (empty it yourself, or choose another build.output)")
            if theirs != _dataset_id(src) and not overwrite:
                raise DatasetError(f"{dest} holds another dataset (dataset_id {theirs}, this build's is "
                                   f"{_dataset_id(src)}); pass overwrite=True / --overwrite to replace it")
    dest.parent.mkdir(parents=True, exist_ok=True)
    nonce = uuid.uuid4().hex[:8]
    tmp = dest.with_name(f".tmp-{dest.name}-{nonce}")
    try:
        shutil.copytree(src, tmp)
        fsync_tree(tmp)
        replace_dir(tmp, dest, nonce)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("dataset exported to %s", dest)
    return dest
