"""The driving agent end to end on CPU (models/agent.py).

- ``agent.fps``: frames/s of :func:`models.agent.drive` over a held-out synthetic drive
  (the default dataset's test recording ``synthetic:seed=9,frames=200``, 512x256 source
  frames, 10 Hz), every part included (causal tracking + VO, tokenizer, GPT trajectory
  token, template decoding, MPC); reading the source and drawing are excluded and
  reported in the note with each part's share. Models: the dataset's tokenizer and
  templates and the GPT at ``work/gpt-synth/finetune/best.pt`` (``make train-gpt``-style
  run on the default dataset); without that checkpoint, a randomly initialised GPT of
  the architecture the CPU recipe trains (the rate does not depend on the weights; the
  note says which).
- ``agent.past_path_ade_m``: mean waypoint error (m) of the agent's own causal past path
  (what it feeds the world model) against the recording's exact motion; baseline, same
  frames: the dataset's ``traj_past`` (the pose graph's causal estimate with GPS / IMU).
Quick mode: 60 frames at 256x128 with a tiny random GPT and tokenizer.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)

GPT_CKPT = Path("work/gpt-synth/finetune/best.pt")
DATASET = Path("work/dataset")


def _gt_past(recording, fps_t_ns: np.ndarray, horizon_s: float, n: int = 8):
    from autolabel.scale import body_from_camera
    from autolabel.trajectory import ego_path

    T_bc = body_from_camera(recording.camera_height_m, recording.camera_pitch_rad or 0.0)
    gt = np.array([np.vstack([P, [0, 0, 0, 1]]) @ np.linalg.inv(T_bc) for P in recording.poses()])
    t = recording.timestamps_ns / 1e9
    tq = fps_t_ns / 1e9
    offs = -horizon_s + horizon_s / n * np.arange(n)
    out = np.full((len(tq), n, 2), np.nan)
    for k, tk in enumerate(tq):
        if tk + offs[0] >= t[0] - 1e-6:
            i = int(np.argmin(np.abs(t - tk)))
            out[k] = ego_path(gt[:, :3, 3], t, gt[i], tk + offs)
    return out


@register("agent", figures=["agent.fps", "agent.past_path_ade_m"],
          sources=["models/agent.py", "models/gpt.py", "models/gpt_checkpoint.py", "models/vqvae.py",
                   "models/vqvae_config.py", "models/mpc.py",
                   "models/trajectory_quantizer.py", "autolabel/tracking.py", "autolabel/vo.py",
                   "autolabel/vo_config.py", "autolabel/two_view.py",
                   "pipelines/sources/synthetic"])
def bench_agent(quick: bool) -> list[Figure]:
    import pyarrow.parquet as pq
    import torch

    from models.agent import AgentConfig, drive, load_models
    from models.gpt import GPT, GPTConfig
    from pipelines.sources.spec import open_recording
    from tests.conftest import REPO

    work = REPO / "work"
    if quick:
        from models.sim import arc_templates
        from models.trajectory_quantizer import TrajectoryQuantizer
        from models.vqvae import VQVAE
        from models.vqvae_config import preset

        spec, horizon, fps = "synthetic:seed=31,frames=60,width=256,height=128", 2.0, 10.0
        torch.manual_seed(0)
        tok = VQVAE(preset("tiny", codebook_size=64)).eval()
        q = TrajectoryQuantizer(arc_templates(n=8, horizon_s=horizon).reshape(-1, 16))
        g = GPT(GPTConfig.from_size("tiny", image_vocab=64, traj_vocab=q.K, block_size=1024)).eval()
        cfg, which, data_rows = AgentConfig(n_in=2, stride_s=0.2), "tiny random GPT and tokenizer", None
    else:
        spec = "synthetic:seed=9,frames=200"
        ckpt = REPO / GPT_CKPT
        data = REPO / DATASET
        from pipelines.manifest import dataset_tokenizer

        tok_ckpt = dataset_tokenizer(data)
        if ckpt.is_file():
            g, tok, q, fps, horizon = load_models(ckpt, data, tok_ckpt)
            which = f"trained GPT {GPT_CKPT} ({g.num_params() / 1e6:.2f} M parameters)"
        else:
            from models.gpt_checkpoint import save_checkpoint
            from models.gpt_train import PhaseInputs, cpu_recipe

            # the architecture `d3nav train-gpt` gives on a CPU (the CPU recipe's size and slots),
            # so the rate is the one a trained checkpoint would have
            recipe = cpu_recipe()
            with tempfile.TemporaryDirectory() as d:
                gc = PhaseInputs(data, d, recipe).model_config("finetune")
                torch.manual_seed(0)
                save_checkpoint(Path(d) / "random.pt", {"model_config": gc.to_dict(), "model": GPT(gc).state_dict()})
                g, tok, q, fps, horizon = load_models(Path(d) / "random.pt", data, tok_ckpt)
            which = (f"randomly initialised GPT of the CPU recipe's size {recipe.size!r} "
                     f"({g.num_params() / 1e6:.2f} M parameters; no {GPT_CKPT})")
        cfg = AgentConfig()
        rows = pq.read_table(sorted((data / "data").glob("test-*.parquet"))[0],
                             columns=["recording_id", "frame_index", "traj_past", "traj_past_valid"]).to_pandas()
        data_rows = rows[rows.recording_id == "synth-s0009"].sort_values("frame_index")
    with tempfile.TemporaryDirectory() as d:
        rec = open_recording(spec, cache_dir=work / "sources")
        s = drive(rec, g, tok, q, fps, horizon, Path(d) / "drive", cfg, video=False)
    share = ", ".join(f"{k} {100 * v:.1f} %" for k, v in s["part_share"].items())
    ms = ", ".join(f"{k} {v / max(s['frames'], 1):.1f}" for k, v in s["part_ms_total"].items())
    note = (f"{spec}, {s['frames']} frames, {s['predictions']} with controls; {which}; shares: {share}; "
            f"ms/frame: {ms}; while predicting {s['agent_fps_predicting'] or 0:.2f} frames/s; "
            f"not counted: source read {s['read_s']:.1f} s")
    figs = [Figure("agent.fps", s["agent_fps"], "frames/s", note=note)]

    # the agent's causal past path (re-run of its odometry is the CSV's token only: recompute it here)
    from models.agent import CausalOdometry, _speed_before

    odo = CausalOdometry(rec.camera, rec.camera_height_m, rec.camera_pitch_rad, cfg, horizon, q.waypoints)
    t_ns = rec.timestamps_ns
    gt = _gt_past(rec, t_ns, horizon, q.waypoints)
    sp = rec.speed()
    err, err_ds = [], []
    for k, (_i, img) in enumerate(rec.frames()):
        odo.step(img, int(t_ns[k]), _speed_before(sp, int(t_ns[k])))
        p = odo.past_path()
        if p is None or not np.isfinite(gt[k]).all():
            continue
        e = float(np.linalg.norm(p.reshape(-1, 2) - gt[k], axis=1).mean())
        if data_rows is not None:
            row = data_rows[data_rows.frame_index == k]
            if not len(row) or not bool(row.traj_past_valid.iloc[0]):
                continue
            err_ds.append(float(np.linalg.norm(np.asarray(row.traj_past.iloc[0]).reshape(-1, 2) - gt[k], axis=1).mean()))
        err.append(e)
    base = float(np.mean(err_ds)) if err_ds else None
    figs.append(Figure("agent.past_path_ade_m", float(np.mean(err)), "m", baseline=base,
                       baseline_name="dataset traj_past (pose-graph causal estimate), same frames" if base else None,
                       note=f"{len(err)} frames with a past path; {horizon:g} s, {q.waypoints} waypoints; "
                            f"agent: causal VO, wheel-speed step lengths, gyro check on VO rotations; no GPS"))
    return figs
