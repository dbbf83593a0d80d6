"""The driving agent (models/agent.py): causal odometry, the GPT → template → MPC loop,
the files `drive` writes, causality, and bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.agent import AgentConfig, AgentError, CausalOdometry, DrivingAgent, drive, load_models
from models.gpt import GPT, GPTConfig
from models.sim import arc_templates
from models.trajectory_quantizer import TrajectoryQuantizer
from models.vqvae import VQVAE
from models.vqvae_config import preset

SPEC = "synthetic:seed=31,frames=60,width=256,height=128"
HORIZON = 2.0  # a short past horizon keeps the recording short: 20 frames + the window
CFG = AgentConfig(n_in=2, stride_s=0.2)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from pipelines.sources.spec import open_recording

    return open_recording(SPEC, cache_dir=tmp_path_factory.mktemp("sources"))


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    tok = VQVAE(preset("tiny", codebook_size=64)).eval()
    q = TrajectoryQuantizer(arc_templates(speeds=(3.0, 6.0), lat_accels=(-1.0, 0.0, 1.0), accels=(0.0,),
                                          n=8, horizon_s=HORIZON).reshape(-1, 16))
    g = GPT(GPTConfig.from_size("tiny", image_vocab=64, traj_vocab=q.K, tokens_per_frame=tok.cfg.tokens,
                                grid_h=tok.cfg.grid[0], grid_w=tok.cfg.grid[1], block_size=1024)).eval()
    return g, tok, q


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_drive_writes_controls_video_and_never_looks_ahead(recording, models, tmp_path):
    import cv2

    g, tok, q = models
    s = drive(recording, g, tok, q, 10.0, HORIZON, tmp_path / "a", CFG)
    r = rows(tmp_path / "a" / "controls.csv")
    assert len(r) == s["frames"] == 60
    need = int(HORIZON * 10) + (CFG.n_in - 1) * 2 + 1
    assert s["min_frames"] == need
    pred = [x for x in r if x["traj_token"] != "-1"]
    assert s["predictions"] == len(pred) > 20 and s["first_prediction_frame"] >= need - 1
    assert all(x["status"].startswith("warmup") for x in r[:need - 1])
    for x in pred:
        assert x["status"] == "ok" and x["mpc_status"] == "solved"
        thr, brk = float(x["throttle"]), float(x["brake"])
        assert 0 <= thr <= 1 and 0 <= brk <= 1 and not (thr > 0 and brk > 0)
        path = np.array([[float(x[f"path_x{i}"]), float(x[f"path_y{i}"])] for i in range(1, 9)])
        np.testing.assert_allclose(path, q.decode(np.array([int(x["traj_token"])]))[0].reshape(8, 2), atol=1e-5)
        assert int(x["past_token"]) >= 0
    steer_lim = np.degrees(0.61) * 13.3 + 1e-6  # ActuatorLimits.steer_max_rad x the steering ratio
    assert max(abs(float(x["steering_wheel_deg"])) for x in pred) <= steer_lim
    assert s["agent_fps"] > 0 and abs(sum(s["part_share"].values()) - 1) < 1e-6
    cap = cv2.VideoCapture(str(tmp_path / "a" / "drive.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 60 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 256
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["predictions"] == len(pred)

    # causal: a run stopped at frame 45 decides frames 0-44 exactly as the full run did
    drive(recording, g, tok, q, 10.0, HORIZON, tmp_path / "b", CFG, max_frames=45, video=False)
    short = rows(tmp_path / "b" / "controls.csv")
    assert len(short) == 45
    keep = [k for k in r[0] if not k.startswith("t_") and k != "solve_ms"]
    assert [{k: x[k] for k in keep} for x in short] == [{k: x[k] for k in keep} for x in r[:45]]


def test_future_frames_make_figure4_grids(recording, models, tmp_path):
    g, tok, q = models
    cfg = AgentConfig(n_in=2, stride_s=0.2, future_frames=2, future_every_s=1.0)
    s = drive(recording, g, tok, q, 10.0, HORIZON, tmp_path, cfg, max_frames=40, video=False)
    grids = sorted(tmp_path.glob("future-*.png"))
    assert grids and s["part_ms_total"]["frames"] > 0
    import cv2

    img = cv2.imread(str(grids[0]))
    assert img.shape == (3 * 128 + 4, 2 * 256 + 2, 3)  # inputs / predicted / real rows, 2 columns


def test_causal_odometry_past_path_matches_ground_truth(recording):
    """The agent's own past path (causal VO, wheel-speed scale) against the recording's exact motion."""
    from autolabel.scale import body_from_camera
    from autolabel.trajectory import ego_path

    height, pitch = recording.camera_height_m, recording.camera_pitch_rad
    odo = CausalOdometry(recording.camera, height, pitch, AgentConfig(), horizon_s=HORIZON, n_waypoints=8)
    t_ns = recording.timestamps_ns
    speed = recording.speed()
    gt_cam = recording.poses()
    T_bc = body_from_camera(height, pitch)
    gt = np.array([np.vstack([P, [0, 0, 0, 1]]) @ np.linalg.inv(T_bc) for P in gt_cam])
    t = t_ns / 1e9
    errs, lengths = [], []
    for k, (_i, img) in enumerate(recording.frames()):
        v = float(np.interp(t_ns[k], speed.t_ns, speed.speed))
        odo.step(img, int(t_ns[k]), v)
        p = odo.past_path()
        if p is None:
            continue
        offs = -HORIZON + HORIZON / 8 * np.arange(8)
        ref = ego_path(gt[:, :3, 3], t, gt[k], t[k] + offs)
        errs.append(np.linalg.norm(p.reshape(8, 2) - ref, axis=1).mean())
        lengths.append(np.linalg.norm(np.diff(np.vstack([ref, [0, 0]]), axis=0), axis=1).sum())
    assert len(errs) > 25
    # mean waypoint error within 5 % of the path length (the dataset's template ADE is ~3 %)
    assert np.mean(errs) <= 0.05 * np.mean(lengths), (np.mean(errs), np.mean(lengths))


def test_bad_input_is_refused(recording, models, tmp_path):
    g, tok, q = models
    with pytest.raises(AgentError, match="needs at least"):
        drive(recording, g, tok, q, 10.0, HORIZON, tmp_path, CFG, max_frames=10)
    pre = GPT(GPTConfig(**{**g.cfg.to_dict(), "traj_slots": False}))
    with pytest.raises(AgentError, match="no trajectory slots"):
        drive(recording, pre, tok, q, 10.0, HORIZON, tmp_path, CFG)
    other_k = TrajectoryQuantizer(q.templates[:5])
    with pytest.raises(AgentError, match="K="):
        drive(recording, g, tok, other_k, 10.0, HORIZON, tmp_path, CFG)
    with pytest.raises(AgentError, match="whole number of frames"):
        DrivingAgent(g, tok, q, 10.0, HORIZON, recording.camera, None, 1.5, 0.0, AgentConfig(stride_s=0.25))
    with pytest.raises(AgentError, match="not found"):
        load_models(tmp_path / "missing.pt", _tiny_dataset_meta(tmp_path))


def _tiny_dataset_meta(root: Path) -> Path:
    from pipelines.contracts.schema import Vocab

    v = Vocab(image_vocab=64, traj_vocab=15)
    (root / "ds" / "meta").mkdir(parents=True)
    (root / "ds" / "meta" / "info.json").write_text(json.dumps({
        "fps": 10.0, "T": 128, "V_img": 64, "K": 15, "horizon_s": HORIZON,
        "token_ids": {"BOS_FRAME": v.bos_frame, "BOS_TRAJ": v.bos_traj, "EOS": v.eos, "PAD": v.pad}}))
    return root / "ds"


def test_cli_reports_bad_checkpoint(tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    res = CliRunner().invoke(app, ["drive", SPEC, "--gpt", str(tmp_path / "none.pt"),
                                   "--data", str(_tiny_dataset_meta(tmp_path)), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "none.pt" in res.output
