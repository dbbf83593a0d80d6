"""The dataset writer: the shards, ``meta/`` tables and minimal card of a dataset folder,
from the per-recording rows the ``shards`` stage reads.

:func:`write_dataset` writes, split by split, the frame shards (and the ``labels``
shards), the statistics, the windows, the recordings and the templates tables,
``meta/info.json`` and the minimal card; the stage passes how to read a recording's
rows and labels and how to describe it, so this module knows no engine.

Bad input: a recording without a single valid trajectory (odometry failed) is written
(its image tokens serve frames-only training) with ``traj_*_valid = false`` and tokens
-1, counted in ``meta/info.json`` and warned; frames whose pose / speed / yaw rate is not
finite are written with the last finite pose (identity before any) and zero speed, their
paths invalid, counted and warned. A split with no recordings gets no shards and is
left out of the card (warned); a split in ``require_splits`` without rows is an error.

Sharding: recordings of a split in id order, one Parquet row group per recording
(whole recordings, frames by ``frame_index``), a new shard when the next recording
would take the current one past ``shard_max_bytes`` (estimated from the compression
ratio so far; a recording larger than the limit gets a shard of its own). snappy, page
checksums on, so the same inputs and config give byte-identical files; meta tables zstd.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.fsutil import sha256_file
from pipelines.contracts.schema import SPLITS, Vocab, frame_schema, labels_schema, shard_name
from pipelines.dataset.card_render import render_minimal_card
from pipelines.dataset.labels import labels_table
from pipelines.dataset.layout import (
    CARD_FILE,
    DATA_FOLDER,
    FORMAT_VERSION,
    INFO_FILE,
    LABELS_FOLDER,
    META_FOLDER,
    RECORDINGS_FILE,
    STATS_FILE,
    TEMPLATES_FILE,
    WINDOWS_FILE,
)
from pipelines.dataset.stats import SplitStats
from pipelines.dataset.windows import DEFINITION as WINDOWS_DEFINITION
from pipelines.dataset.windows import runs as window_runs
from pipelines.dataset.windows import shortfall as window_shortfall
from pipelines.dataset.windows import windows_table

UNITS = {
    "timestamp_ns": "ns", "traj_future": "m", "traj_past": "m", "pose": "m", "speed_mps": "m/s",
    "yaw_rate": "rad/s", "gps_lat": "deg", "gps_lon": "deg",
}


def write_json(path: Path, obj) -> None:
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


def fixed_list(values: np.ndarray, typ):
    import pyarrow as pa

    flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=typ.value_type)
    return pa.FixedSizeListArray.from_arrays(flat, type=typ)


class ShardWriter:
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


def frame_table(r: dict, schema):
    import pyarrow as pa

    n = len(r["frame_index"])
    f = {fld.name: fld.type for fld in schema}
    lat, lon = r["gps_lat"], r["gps_lon"]
    arrays = [
        pa.array([r["recording_id"]] * n, type=pa.string()),
        pa.array(r["frame_index"].astype(np.int32)),
        pa.array(r["timestamp_ns"].astype(np.int64)),
        fixed_list(r["image_tokens"].astype(np.uint16), f["image_tokens"]),
        fixed_list(r["traj_future"].astype(np.float32), f["traj_future"]),
        fixed_list(r["traj_past"].astype(np.float32), f["traj_past"]),
        pa.array(r["traj_future_valid"]),
        pa.array(r["traj_past_valid"]),
        pa.array(r["traj_future_token"].astype(np.int16)),
        pa.array(r["traj_past_token"].astype(np.int16)),
        fixed_list(r["pose"].astype(np.float32), f["pose"]),
        pa.array(r["speed_mps"].astype(np.float32)),
        pa.array(r["yaw_rate"].astype(np.float32)),
        pa.array(lat, mask=~np.isfinite(lat), type=pa.float64()),
        pa.array(lon, mask=~np.isfinite(lon), type=pa.float64()),
        pa.array(r.get("cause", [None] * n), type=pa.string()),
    ]
    return pa.Table.from_arrays(arrays, schema=schema)


def recordings_table(rows: list[dict]):
    import pyarrow as pa

    types = {
        "recording_id": pa.string(), "source": pa.string(), "spec": pa.string(), "split": pa.string(),
        "fingerprint": pa.string(), "frames": pa.int32(), "duration_s": pa.float64(), "fps": pa.float64(),
        "gaps": pa.int32(), "windows": pa.int32(), "traj_future_valid": pa.int32(),
        "traj_past_valid": pa.int32(), "width": pa.int32(), "height": pa.int32(), "fx": pa.float64(),
        "fy": pa.float64(), "cx": pa.float64(), "cy": pa.float64(), "dist": pa.list_(pa.float64()),
        "camera_height_m": pa.float64(), "camera_pitch_rad": pa.float64(), "camera_geometry": pa.string(),
        "label_provenance": pa.string(),
    }
    return pa.table({k: pa.array([r.get(k) for r in rows], type=t) for k, t in types.items()})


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


def write_dataset(root: Path, ctx, cfg, labels: tuple[str, ...], *, t_info: dict, q, q_info: dict, horizon: float,
                  templates_parquet: Path, read_rows: Callable[[str], dict],
                  read_labels: Callable[[str, int], dict[str, np.ndarray]],
                  recording_meta: Callable[..., dict], label_provenance: list[tuple[str, str]],
                  versions: dict) -> tuple[dict, dict, list[str], dict[str, str]]:
    """Write the dataset into ``root``; ``(info, stats, warnings, provenance)``.

    ``ctx``: the stage's context (its registry's splits, the ``frames`` inputs, the
    progress bar, the build's name and the task key); ``read_rows(rid)``: one recording's
    columns (and ``camera``, ``bad_pose``); ``read_labels(rid, n)``: {kind: (n, 128, 256)};
    ``recording_meta(rid, split, rows, camera, gaps, n_runs)``: its meta/recordings row;
    ``versions``: ``code_version`` and ``config_hash`` for meta/info.json.
    """
    import pyarrow.parquet as pq

    vocab = Vocab(image_vocab=t_info["V_img"], traj_vocab=q.K)
    schema = frame_schema(t_info["T"], q.waypoints)
    lschema = labels_schema()

    (root / META_FOLDER).mkdir(parents=True, exist_ok=True)
    available = set(ctx.inputs("frames"))
    warnings: list[str] = []
    fps = None
    rec_rows, win_rows, files, label_files = [], [], [], []
    split_info: dict = {}
    stats: dict = {}
    all_stats = SplitStats(vocab.image_vocab, q.K)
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
        writer = ShardWriter(root / DATA_FOLDER, split, schema, cfg.shard_max_bytes, cfg.compression)
        lwriter = (ShardWriter(root / LABELS_FOLDER, split, lschema, cfg.shard_max_bytes, cfg.compression)
                   if labels else None)
        st = SplitStats(vocab.image_vocab, q.K)
        no_traj, bad_pose_frames, n_windows, n_window_frames = [], 0, 0, 0
        n_good, longest_run, longest_rec = 0, 0, 0
        for rid in ctx.bar(ids, total=len(ids), desc=split, unit="recordings"):
            r = read_rows(rid)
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
            writer.write(frame_table(r, schema), rid)
            if lwriter is not None:
                lwriter.write(labels_table(rid, r["frame_index"], read_labels(rid, n), lschema,
                                           cfg.png_compression), rid)
            st.add(r)
            bad_pose_frames += r["bad_pose"]
            if not r["traj_future_valid"].any() and not r["traj_past_valid"].any():
                no_traj.append(rid)
            good = r["traj_future_valid"] & r["traj_past_valid"] & (r["traj_future_token"] >= 0) & \
                (r["traj_past_token"] >= 0)
            period = 1e9 / rec_fps
            runs = window_runs(r["timestamp_ns"], good, period, cfg.gap_tolerance, cfg.window_frames)
            n_good += int(good.sum())
            longest_rec = max(longest_rec, n)
            longest_run = max([longest_run] + [length for _, length in window_runs(r["timestamp_ns"], good, period,
                                                                                     cfg.gap_tolerance, 1)])
            for a, length in runs:
                win_rows.append((split, rid, int(r["frame_index"][a]), int(length)))
                n_windows += 1
                n_window_frames += length
            gaps = int((np.abs(np.diff(r["timestamp_ns"]) - period) > cfg.gap_tolerance * period).sum())
            rec_rows.append(recording_meta(rid, split, r, cam, gaps, len(runs)))
        files += writer.close()
        if lwriter is not None:
            label_files += lwriter.close()
        if no_traj:
            warnings.append(f"split '{split}': recording(s) {no_traj} have no valid trajectory (odometry "
                            "failed or too short); their rows are written with traj_*_valid=false and tokens -1")
        if bad_pose_frames:
            warnings.append(f"split '{split}': {bad_pose_frames} frames had a non-finite pose/speed/yaw rate; "
                            "written with the last finite pose and zero speed, their paths invalid")
        short = window_shortfall(split, rows=st.rows, recordings=len(ids), longest_recording=longest_rec,
                                 good=n_good, longest_run=longest_run, n_runs=n_windows,
                                 window_frames=cfg.window_frames, horizon_s=horizon, fps=fps or 0.0)
        if short:
            warnings.append(short)
        split_info[split] = {
            "rows": st.rows, "recordings": sum(1 for x in rec_rows if x["split"] == split),
            "shards": sum(1 for f in files if f["file"].startswith(f"{DATA_FOLDER}/{split}-")),
            "windows": n_windows, "frames_in_windows": n_window_frames, "longest_window_run": longest_run,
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
    pq.write_table(windows_table(win_rows), root / WINDOWS_FILE, compression="zstd")
    shutil.copyfile(templates_parquet, root / TEMPLATES_FILE)
    pq.write_table(recordings_table(rec_rows), root / RECORDINGS_FILE, compression="zstd")
    write_json(root / STATS_FILE, stats)
    for col, src in label_provenance:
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
        "configs": {"default": {"path": DATA_FOLDER, "features": feature_spec(schema)},
                    **({"labels": {"path": LABELS_FOLDER, "features": feature_spec(lschema),
                                   "labels": list(labels)}} if labels else {})},
        "tokenizer": {"sha256": t_info["sha256"], "variant": t_info.get("variant"),
                      "grid": t_info.get("grid")},
        "trajectory_templates": {"sha256": q.sha256, "K": q.K, "k_fitted": q.k_fitted,
                                 "file": TEMPLATES_FILE,
                                 "fit_counts": q_info.get("fit_counts"), "pinned": q_info.get("pinned"),
                                 "k_choice": q_info.get("k_choice")},
        "windows": {"file": WINDOWS_FILE, "rows_are": "runs",
                    "min_frames": cfg.window_frames, "gap_tolerance": cfg.gap_tolerance,
                    "definition": WINDOWS_DEFINITION},
        "code_version": versions["code_version"],
        "config_hash": versions["config_hash"],
        "splits": split_info,
        "total_rows": sum(v["rows"] for v in split_info.values()),
        "total_recordings": sum(v["recordings"] for v in split_info.values()),
        "files": {f["file"]: {k: f[k] for k in ("rows", "bytes", "sha256", "recordings")}
                  for f in files + label_files},
        "provenance": provenance,
        "warnings": warnings,
    }
    write_json(root / INFO_FILE, info)
    (root / CARD_FILE).write_text(render_minimal_card(ctx.build.name, with_rows, bool(labels), info))
    return info, stats, warnings, provenance
