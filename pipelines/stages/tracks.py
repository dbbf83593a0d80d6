"""Stage ``tracks`` (per recording): Shi-Tomasi corners tracked by pyramidal KLT.

Inputs: the raw recording (full-resolution frames) and ``frames`` (ingest's frame
index: which source frame each dataset frame is). Output ``tracks/``:

``tracks.parquet``  one row per (track, frame): ``track_id`` int64, ``frame`` int32
                    (dataset frame index), ``u``, ``v`` float32 source pixels
``camera.json``     the source camera the pixels refer to

About 2000 rows per frame (300 frames → 600k rows, ~7 MB).
"""

from __future__ import annotations

import json

import numpy as np

from autolabel.tracking import KLTTracker, TrackerConfig
from pipelines.engine import RAW, Stage, StageResult
from pipelines.stages.ingest import CAMERA_FILE, INDEX_FILE

# Files this stage writes.
TRACKS_FILE = "tracks.parquet"  # track_id, frame, u, v



def track_recording(rec, source_indices, cfg: TrackerConfig, bar=lambda it, **kw: it) -> dict[str, np.ndarray]:
    """Track the given source frames of ``rec`` in order; columns as in the module docstring."""
    tr = KLTTracker(cfg)
    cols: dict[str, list] = {"track_id": [], "frame": [], "u": [], "v": []}
    for k, (_i, img) in enumerate(bar(rec.frames([int(i) for i in source_indices]),
                                      total=len(source_indices), desc="tracks")):
        ids, pts = tr.step(img)
        cols["track_id"].append(ids)
        cols["frame"].append(np.full(len(ids), k, np.int32))
        cols["u"].append(pts[:, 0].astype(np.float32))
        cols["v"].append(pts[:, 1].astype(np.float32))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}


def per_frame(table: dict[str, np.ndarray], n_frames: int):
    """Yield ``(ids, pts)`` per frame 0..n_frames-1 from a tracks table sorted by frame."""
    f = np.asarray(table["frame"])
    bounds = np.searchsorted(f, np.arange(n_frames + 1))
    uv = np.stack([np.asarray(table["u"], np.float64), np.asarray(table["v"], np.float64)], 1)
    ids = np.asarray(table["track_id"], np.int64)
    for k in range(n_frames):
        a, b = bounds[k], bounds[k + 1]
        yield ids[a:b], uv[a:b]


class Tracks(Stage):
    name = "tracks"
    version = "2"
    inputs = (RAW, "frames")
    outputs = ("tracks",)
    Config = TrackerConfig
    description = "Shi-Tomasi corners tracked by pyramidal KLT with a forward-backward check"

    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        rec = ctx.open_recording()
        index = pq.read_table(ctx.input("frames") / INDEX_FILE)
        src = index.column("source_index").to_numpy()
        table = track_recording(rec, src, ctx.config, bar=ctx.bar)
        out = ctx.output("tracks")
        pq.write_table(pa.table({"track_id": table["track_id"].astype(np.int64),
                                 "frame": table["frame"].astype(np.int32),
                                 "u": table["u"].astype(np.float32), "v": table["v"].astype(np.float32)}),
                       out / TRACKS_FILE)
        # the camera of the ingest stage: the source's, or its self-calibrated focal length
        camera = json.loads((ctx.input("frames") / CAMERA_FILE).read_text())["source_camera"]
        (out / CAMERA_FILE).write_text(json.dumps(camera, indent=1, sort_keys=True))
        n = len(src)
        per = np.bincount(table["frame"].astype(np.int64), minlength=n) if n else np.zeros(0)
        return StageResult(counts={"frames": int(n), "tracks": int(len(np.unique(table["track_id"]))),
                                   "observations": int(len(table["frame"]))},
                           metrics={"mean_tracks_per_frame": float(per.mean()) if n else 0.0,
                                    "min_tracks_per_frame": int(per.min()) if n else 0})
