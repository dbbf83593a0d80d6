"""``d3nav odometry`` / ``d3nav eval-odometry``: outputs, failed runs, bad pose files."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from autolabel.geometry import evaluate, read_kitti_poses, to44, write_kitti_poses
from pipelines.contracts.errors import CorruptFileError, D3navError, MissingFileError, PoseError
from tests.conftest import SHARED_DATA

SPEC = "synthetic:seed=3,frames=40,width=256,height=128"


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    from pipelines.sources.spec import open_recording

    return open_recording(SPEC, cache_dir=tmp_path_factory.mktemp("sources"))


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_odometry_outputs_and_a_failed_rerun_leaves_them(rec, tmp_path, monkeypatch):
    import pipelines.odometry as od

    out = tmp_path / "vo"
    s = od.run_odometry(rec, out)
    names = {"poses.txt", "causal_poses.txt", "metric_poses.txt", "metric.json", "camera.json", "vo.parquet",
             "landmarks.parquet", "tracks.png", "birdseye.png", "metrics.json"}
    assert set(_files(out)) == names
    assert len(read_kitti_poses(out / "poses.txt")) == len(rec) == s["frames"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == len(rec) and m["ate_sim3_m"] < 0.05 * m["path_length_m"]
    # the pose graph's metric poses: same frames, metres from the camera-height / speed / GPS scale
    metric = read_kitti_poses(out / "metric_poses.txt")
    assert len(metric) == len(rec) and np.isfinite(metric).all()
    gt = to44(rec.ground_truth.poses())
    assert m["metric"]["ate_se3_m"] == pytest.approx(evaluate(metric, gt).ate_se3_m)
    assert m["metric"]["ate_se3_pct"] < 5.0, m["metric"]  # metric without any scale fitted
    cam = json.loads((out / "camera.json").read_text())
    assert {k: cam[k] for k in ("fx", "fy", "cx", "cy", "width", "height")} == pytest.approx(
        {k: getattr(rec.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")})
    assert cam["source"] == "file" and s["camera_source"] == "file"
    before = _files(out)

    # a run failing after its poses were written (here: in the plot) changes nothing in out
    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr("autolabel.plots.birdseye", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        od.run_odometry(rec, out)
    assert _files(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vo"]  # no temporary folder left
    monkeypatch.undo()

    # a run without ground truth replaces every file and removes the stale metrics and plot
    monkeypatch.setattr(od, "ground_truth_poses", lambda r: None)
    od.run_odometry(rec, out)
    assert set(_files(out)) == names - {"metrics.json", "birdseye.png"}
    # --out naming a file is refused
    (tmp_path / "afile").write_text("x")
    with pytest.raises(D3navError, match="afile exists and is not a folder"):
        od.run_odometry(rec, tmp_path / "afile")


def test_ground_truth_with_gaps_is_evaluated_on_its_finite_frames(rec, tmp_path, monkeypatch, caplog):
    import pipelines.odometry as od

    gt = od.ground_truth_poses(rec)
    holed = gt.copy()
    holed[10:25] = np.nan  # a reference that lost its fix for 15 frames
    monkeypatch.setattr(od, "ground_truth_poses", lambda r: holed)
    with caplog.at_level(logging.WARNING):
        s = od.run_odometry(rec, tmp_path / "vo")
    assert "15 of 40 frames have non-finite poses" in caplog.text
    assert s["metrics"]["frames"] == 25 and np.isfinite(s["metrics"]["ate_sim3_m"])
    assert (tmp_path / "vo" / "birdseye.png").is_file()
    # the same numbers as evaluating the finite frames by hand
    est = read_kitti_poses(tmp_path / "vo" / "poses.txt")
    keep = np.r_[0:10, 25:40]
    assert s["metrics"]["ate_sim3_m"] == pytest.approx(evaluate(est[keep], gt[keep]).ate_sim3_m, rel=1e-6)
    # a reference that is NaN nearly everywhere: no metrics, the poses still written
    holed[2:] = np.nan
    s = od.run_odometry(rec, tmp_path / "vo2")
    assert "metrics" not in s and (tmp_path / "vo2" / "poses.txt").is_file()
    assert not (tmp_path / "vo2" / "metrics.json").exists()


def test_eval_odometry_rejects_bad_pose_files(rec, tmp_path):
    from pipelines.odometry import eval_odometry, ground_truth_poses

    gt = ground_truth_poses(rec)
    good = tmp_path / "gt.txt"
    write_kitti_poses(good, gt)
    # a file against itself: every error exactly 0 (rotations written to 9 digits included)
    m = eval_odometry(good, good, fps=10)
    assert m["ate_sim3_m"] < 1e-6 and m["rpe_rot_deg"] < 1e-6 and m["rpe_trans_pct"] < 1e-6
    with pytest.raises(MissingFileError, match="nope.txt: not found; expected a KITTI pose file"):
        eval_odometry(tmp_path / "nope.txt", good)
    with pytest.raises(MissingFileError, match="is a folder"):
        eval_odometry(tmp_path, good)
    (tmp_path / "words.txt").write_text("these are not poses\n")
    with pytest.raises(CorruptFileError, match="words.txt: not a KITTI pose file"):
        eval_odometry(tmp_path / "words.txt", good)
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(CorruptFileError, match="empty.txt: no poses"):
        eval_odometry(tmp_path / "empty.txt", good)
    (tmp_path / "six.txt").write_text("1 0 0 0 1 0\n")
    with pytest.raises(CorruptFileError, match="expected 12 numbers per line, got 6"):
        eval_odometry(tmp_path / "six.txt", good)
    write_kitti_poses(tmp_path / "short.txt", gt[:5])
    with pytest.raises(PoseError, match="has 5 poses but .* has 40"):
        eval_odometry(tmp_path / "short.txt", good)
    write_kitti_poses(tmp_path / "one.txt", gt[:1])
    with pytest.raises(PoseError, match="only 1 of 1 frames"):
        eval_odometry(tmp_path / "one.txt", tmp_path / "one.txt")
    with pytest.raises(PoseError, match="--fps -5.0: expected a positive frame rate"):
        eval_odometry(good, good, fps=-5.0)


def test_eval_odometry_cli_prints_json_or_one_line_error(rec, tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app
    from pipelines.odometry import ground_truth_poses

    good = tmp_path / "gt.txt"
    write_kitti_poses(good, to44(ground_truth_poses(rec)))
    r = CliRunner().invoke(app, ["eval-odometry", str(good), str(good), "--fps", "10"])
    assert r.exit_code == 0 and json.loads(r.stdout)["frames"] == 40
    r = CliRunner().invoke(app, ["eval-odometry", str(tmp_path / "missing.txt"), str(good)])
    assert r.exit_code != 0 and "missing.txt: not found" in r.output and "Traceback" not in r.output


def _video(path, frames):
    import cv2

    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
    return path


def test_uncalibrated_videos_that_cannot_give_a_trajectory_say_why(rec, tmp_path, caplog):
    """A dash-cam video with no calibration: the camera is assumed (camera.json says so); a
    parked car, a clip too short for a road plane and a black first second each go through
    with a message, not a crash."""
    from pipelines.odometry import run_odometry
    from pipelines.sources.video import VideoRecording

    imgs = [img for _, img in rec.frames()]
    with caplog.at_level(logging.WARNING):
        s = run_odometry(VideoRecording(_video(tmp_path / "drive.avi", imgs)), tmp_path / "drive")
    cam = json.loads((tmp_path / "drive" / "camera.json").read_text())
    assert cam["source"] == "prior" and cam["calibration"]["intrinsics"]["hfov_deg"] == 70.0
    # 40 frames of a 256x128 render: the focal length is tried and not determined; the prior stays, saying why
    sc = cam["calibration"]["intrinsics"]["self_calibration"]
    assert not sc["accepted"] and sc["reason"] and sc["rounds"] and cam["fx"] == sc["prior_fx"]
    assert "the focal length could not be estimated from the video" in caplog.text
    assert cam["camera_height_m"] == 1.3 and cam["camera_geometry"]["height"]["source"] == "prior"
    assert s["camera_source"] == "prior"
    assert json.loads((tmp_path / "drive" / "metric.json").read_text())["scale_source"] == s["scale_source"]
    assert len(read_kitti_poses(tmp_path / "drive" / "metric_poses.txt")) == len(imgs)
    # 40 frames at 256x128: too few road landmarks for a plane, so no metric scale, and it says so
    assert s["scale_source"] == "none"
    assert "the VO scale is unknown: the camera height (1.3 m) is known but the road plane was found in none" \
        in caplog.text

    caplog.clear()
    with caplog.at_level(logging.WARNING):
        run_odometry(VideoRecording(_video(tmp_path / "parked.avi", [imgs[0]] * 30)), tmp_path / "parked")
    assert "the VO found no camera motion in 30 frames (a parked car" in caplog.text
    assert len(read_kitti_poses(tmp_path / "parked" / "metric_poses.txt")) == 30

    caplog.clear()
    with caplog.at_level(logging.WARNING):
        run_odometry(VideoRecording(_video(tmp_path / "short.avi", imgs[:4])), tmp_path / "short")
    assert "no camera motion in 4 frames" in caplog.text and "a clip too short to start from" in caplog.text

    black = [np.zeros_like(imgs[0])] * 10 + imgs[10:]
    s = run_odometry(VideoRecording(_video(tmp_path / "black.avi", black)), tmp_path / "black")
    assert s["counts"]["frames_no_features"] == 10 and s["counts"]["frames_ok"] > 0


def _rolling_shutter(frames, readout: float, exposure: float, steps: int = 4):
    """``frames`` (RGB uint8) as a rolling-shutter camera with motion blur would see them: row y
    of frame k is exposed from ``readout * y / H`` to that plus ``exposure`` frame intervals later
    (the shutter sweeps top to bottom), i.e. frame k warped by that fraction of the dense
    optical flow to frame k + 1 and averaged over ``steps`` instants of its exposure."""
    import cv2

    h, w = frames[0].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = []
    for k, a in enumerate(frames):
        b = frames[min(k + 1, len(frames) - 1)]
        flow = cv2.calcOpticalFlowFarneback(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY),
                                            None, 0.5, 4, 21, 3, 5, 1.1, 0)
        acc = np.zeros(a.shape, np.float32)
        for s in range(steps):
            t = readout * yy / h + exposure * s / (steps - 1)
            acc += cv2.remap(a, xx - t * flow[..., 0], yy - t * flow[..., 1], cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
        out.append(np.clip(acc / steps, 0, 255).astype(np.uint8))
    return out


@pytest.mark.skipif(not (SHARED_DATA / "kitti06").exists(), reason="needs ../shared/data/kitti06")
def test_a_rolling_shutter_smear_still_self_calibrates_and_goes_through(tmp_path):
    """KITTI 06 as a dash-cam with a rolling shutter would film it (the readout takes 0.3 of a
    10 Hz frame interval, 30 ms, with 15 ms of motion blur) and no calibration: the focal length
    is still estimated, within twice its stated standard deviation and 5 % (measured -1.6 % in an
    earlier environment, -3.7 % with OpenCV 5.1, sigma 2.9 %: 51 frames tell f no better), and the run gives a
    pose for every frame.
    The VO itself models a global shutter, so its ATE grows (0.18 m against 0.03 m on the clean
    video, about 0.3 % of the 59 m path). Not covered: at a readout of 0.6 of the interval the
    estimate was 23 % short and still accepted (README: rolling shutter is not modelled)."""
    import cv2

    from pipelines.odometry import run_odometry
    from pipelines.sources.kitti import KittiRecording
    from pipelines.sources.video import VideoRecording

    kitti = KittiRecording(SHARED_DATA / "kitti06")
    imgs = _rolling_shutter([img for _, img in kitti.frames()], readout=0.3, exposure=0.15)
    cv2.setRNGSeed(0)
    run_odometry(VideoRecording(_video(tmp_path / "rolling.avi", imgs), rec_id="kitti06"), tmp_path / "out")
    cam = json.loads((tmp_path / "out" / "camera.json").read_text())
    assert cam["source"] == "self-calibrated", cam["calibration"]["intrinsics"]
    sigma = cam["calibration"]["intrinsics"]["fx_sigma_px"]
    err = abs(cam["fx"] - kitti.camera.fx)
    assert err < 2 * sigma and err < 0.05 * kitti.camera.fx, (cam["fx"], sigma)
    poses = read_kitti_poses(tmp_path / "out" / "poses.txt")
    assert len(poses) == len(imgs) and np.isfinite(poses).all()
    m = evaluate(poses, to44(kitti.poses()))
    assert m.ate_sim3_m < 0.01 * m.path_length_m, m
