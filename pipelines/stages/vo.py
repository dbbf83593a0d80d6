"""Stage ``vo`` (per recording): monocular visual odometry with a gtsam sliding window.

Inputs: ``tracks`` (KLT tracks in source pixels) and ``frames`` (timestamps). Output
``vo/``:

``vo.parquet``   per dataset frame: ``frame_index`` int32, ``timestamp_ns`` int64,
                 ``pose`` (12 float64, final 3x4 camera-to-world, row-major, up to scale),
                 ``causal_pose`` (12 float64, data up to that frame only), ``flag`` int8
                 (autolabel.vo flags), ``flag_name``, ``valid`` bool, ``keyframe`` bool,
                 ``n_tracked``, ``n_inliers`` int32
``poses.txt``    the final poses in KITTI format (one line per frame)
``causal_poses.txt``
``landmarks.parquet``  ``id`` int64 (= track id), ``x``, ``y``, ``z`` float64 world units

``vo.parquet`` also has ``road_height_causal`` (float64, map units): the camera height
over the road plane fitted to the map known at that frame (NaN if none).

Scale is arbitrary (first baseline = 1); the pose graph makes it metric.
"""

from __future__ import annotations

import json

import numpy as np

from autolabel.geometry import write_kitti_poses
from autolabel.vo import FLAG_NAMES, MonoVO, VOResult
from autolabel.vo_config import VOConfig, vo_settings
from pipelines.contracts.camera import CameraModel
from pipelines.engine import Stage, StageResult
from pipelines.stages.ingest import CAMERA_FILE, INDEX_FILE
from pipelines.stages.tracks import TRACKS_FILE, per_frame

# Files this stage writes.
VO_FILE = "vo.parquet"  # per-frame poses and quality flags
LANDMARKS_FILE = "landmarks.parquet"  # triangulated landmarks



def vo_from_tracks(table: dict, n_frames: int, camera: CameraModel, cfg: VOConfig, bar=lambda it, **kw: it,
                   pitch_rad: float | None = None) -> VOResult:
    """VO over a track table; ``pitch_rad`` the camera pitch (rad, positive down) or None when unknown."""
    cfg, pitch = vo_settings(cfg, pitch_rad)
    vo = MonoVO(camera.K, np.asarray(camera.dist), cfg, pitch_rad=pitch)
    for k, (ids, pts) in enumerate(bar(per_frame(table, n_frames), total=n_frames, desc="vo")):
        vo.process(k, ids, pts)
    return vo.finish()


def write_vo(out, res: VOResult, timestamps_ns: np.ndarray) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(res.flags)
    pq.write_table(pa.table({
        "frame_index": pa.array(np.arange(n, dtype=np.int32)),
        "timestamp_ns": pa.array(np.asarray(timestamps_ns, np.int64)),
        "pose": pa.array(list(res.poses[:, :3, :].reshape(n, 12)), type=pa.list_(pa.float64(), 12)),
        "causal_pose": pa.array(list(res.causal[:, :3, :].reshape(n, 12)), type=pa.list_(pa.float64(), 12)),
        "flag": pa.array(res.flags.astype(np.int8)),
        "flag_name": pa.array([FLAG_NAMES[int(f)] for f in res.flags]),
        "valid": pa.array(res.valid),
        "keyframe": pa.array(res.keyframe),
        "n_tracked": pa.array(res.n_tracked.astype(np.int32)),
        "n_inliers": pa.array(res.n_inliers.astype(np.int32)),
        "road_height_causal": pa.array(res.road_height_causal if res.road_height_causal is not None
                                       else np.full(n, np.nan)),
    }), out / VO_FILE)
    write_kitti_poses(out / "poses.txt", res.poses)
    write_kitti_poses(out / "causal_poses.txt", res.causal)
    pq.write_table(pa.table({"id": res.landmark_ids, "x": res.landmarks[:, 0], "y": res.landmarks[:, 1],
                             "z": res.landmarks[:, 2]}), out / LANDMARKS_FILE)


class VisualOdometry(Stage):
    name = "vo"
    version = "1"
    inputs = ("tracks", "frames")
    outputs = ("vo",)
    Config = VOConfig
    description = "monocular visual odometry: 5-point RANSAC, PnP, gtsam sliding-window and final bundle adjustment"

    def run(self, ctx) -> StageResult:
        import pyarrow.parquet as pq

        t = pq.read_table(ctx.input("tracks") / TRACKS_FILE)
        table = {c: t.column(c).to_numpy() for c in ("track_id", "frame", "u", "v")}
        camera = CameraModel.from_dict(json.loads((ctx.input("tracks") / CAMERA_FILE).read_text()))
        ts = pq.read_table(ctx.input("frames") / INDEX_FILE).column("timestamp_ns").to_numpy()
        cam_info = json.loads((ctx.input("frames") / CAMERA_FILE).read_text())
        pitch = cam_info.get("camera_pitch_rad")
        res = vo_from_tracks(table, len(ts), camera, ctx.config, bar=ctx.bar, pitch_rad=pitch)
        write_vo(ctx.output("vo"), res, ts)
        warnings = []
        bad = int((~res.valid).sum())
        if bad:
            warnings.append(f"{bad} of {len(ts)} frames without a valid VO pose "
                            f"({', '.join(f'{k}={v}' for k, v in res.counts.items() if k.startswith('frames_') and v)})")
        return StageResult(counts={k: int(v) for k, v in res.counts.items()},
                           metrics={"valid_fraction": float(res.valid.mean()) if len(ts) else 0.0},
                           warnings=warnings)
