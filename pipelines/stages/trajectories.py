"""The ``trajectories`` stage (per recording): the ego path ahead of and behind every frame.

Input ``pose_graph``; output ``trajectories/traj.parquet``:
``frame_index``, ``traj_future``, ``traj_past`` (2N float32, metres, ego frame),
``traj_future_valid``, ``traj_past_valid`` (see autolabel/trajectory.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import DatasetError
from pipelines.engine import Stage, StageResult
from pipelines.stages.pose_graph import read_poses

TRAJ_FILE = "traj.parquet"  # this stage's output; read_trajectories reads it


@dataclass(frozen=True)
class TrajectoryConfig:
    # N waypoints over H seconds (DESIGN.md defaults).
    waypoints: int = 8
    horizon_s: float = 4.0
    # Largest gap between frames a path may bridge, seconds.
    max_gap_s: float = 0.35


class Trajectories(Stage):
    name = "trajectories"
    version = "2"  # 2: past paths from the pose graph's causal windows
    inputs = ("pose_graph",)
    outputs = ("trajectories",)
    Config = TrajectoryConfig
    description = "future (smoothed poses) and past (causal poses) ego paths of every frame"

    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from autolabel.trajectory import trajectories

        c: TrajectoryConfig = ctx.config
        p = read_poses(ctx.input("pose_graph"))
        fut, fv, past, pv = trajectories(p["body"], p["body_causal"], p["t_ns"], p["valid"],
                                         n_waypoints=c.waypoints, horizon_s=c.horizon_s, max_gap_s=c.max_gap_s,
                                         causal_windows=p["causal_windows"])
        n = len(p["t_ns"])
        w = 2 * c.waypoints
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "traj_future": pa.array(list(fut), type=pa.list_(pa.float32(), w)),
            "traj_past": pa.array(list(past), type=pa.list_(pa.float32(), w)),
            "traj_future_valid": pa.array(fv), "traj_past_valid": pa.array(pv),
        }), ctx.output("trajectories") / TRAJ_FILE)
        return StageResult(counts={"frames": n, "future_valid": int(fv.sum()), "past_valid": int(pv.sum())})


def fixed_list_column(table, name: str, width: int, dtype) -> np.ndarray:
    """(n, width) array of a fixed-size-list column."""
    col = table.column(name).combine_chunks()
    vals = col.flatten().to_numpy(zero_copy_only=False)
    return np.asarray(vals, dtype=dtype).reshape(len(col), width)


def read_trajectories(folder: Path) -> dict[str, np.ndarray]:
    """``trajectories/traj.parquet`` → frame_index, future/past (n, 2N) float32, validity (n,) bool."""
    import pyarrow.parquet as pq

    path = Path(folder) / TRAJ_FILE
    if not path.is_file():
        raise DatasetError(f"{path}: missing (the trajectories stage writes {TRAJ_FILE})")
    t = pq.read_table(path)
    n = t.num_rows
    width = t.schema.field("traj_future").type.list_size
    return {
        "frame_index": t.column("frame_index").to_numpy().astype(np.int64),
        "future": fixed_list_column(t, "traj_future", width, np.float32) if n else np.zeros((0, width), np.float32),
        "past": fixed_list_column(t, "traj_past", width, np.float32) if n else np.zeros((0, width), np.float32),
        "future_valid": t.column("traj_future_valid").to_numpy(zero_copy_only=False).astype(bool),
        "past_valid": t.column("traj_past_valid").to_numpy(zero_copy_only=False).astype(bool),
    }
