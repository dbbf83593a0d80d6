"""The ``trajectory_tokens`` stage (per recording): each path's nearest template.

Inputs ``trajectories``, ``trajectory_quantizer``;
output ``trajectory_tokens/tokens.parquet`` (``frame_index`` int32, ``traj_future_token``,
``traj_past_token`` int16, template id or -1 where the path is invalid) + ``info.json``
(templates sha256, K, counts, ADE/FDE of this recording).
"""

from __future__ import annotations

import numpy as np

from pipelines.cache import read_run_json
from pipelines.contracts.errors import DatasetError
from pipelines.dataset.writer import write_json
from pipelines.engine import Stage, StageResult
from pipelines.stages.trajectories import TRAJ_FILE, read_trajectories
from pipelines.stages.trajectory_quantizer import RUN_INFO as TEMPLATES_INFO

RUN_INFO = "info.json"  # templates sha256, K, counts, ADE/FDE of the recording
TOKENS_FILE = "tokens.parquet"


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
        qinfo = read_run_json(qdir / TEMPLATES_INFO, "trajectory_quantizer info")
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
