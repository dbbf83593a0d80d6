"""Writing the shards and meta tables: JSON files, fixed-size-list columns, the shard writer
(whole recordings per row group, rolled by size), the frame and recordings tables and the
feature spec of ``meta/info.json``.

Sharding: recordings of a split in id order, one Parquet row group per recording
(whole recordings, frames by ``frame_index``), a new shard when the next recording
would take the current one past ``shard_max_bytes`` (estimated from the compression
ratio so far; a recording larger than the limit gets a shard of its own). snappy, page
checksums on, so the same inputs and config give byte-identical files; meta tables zstd.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from pipelines.contracts.fsutil import sha256_file
from pipelines.contracts.schema import shard_name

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
        "camera_height_m": pa.float64(), "camera_pitch_rad": pa.float64(), "label_provenance": pa.string(),
    }
    return pa.table({k: pa.array([r[k] for r in rows], type=t) for k, t in types.items()})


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
