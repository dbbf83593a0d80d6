"""The focal length estimated from a video's own tracks (autolabel/self_calibration.py), on
KITTI 06 with its published calibration as the ground truth, and on clips that cannot give it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autolabel.self_calibration import self_calibrate
from autolabel.tracking import KLTTracker
from autolabel.vo_config import VOConfig, vo_settings
from pipelines.sources.camera_prior import focal_from_hfov
from tests.conftest import SHARED_DATA


def _tracks(frames):
    import cv2

    cv2.setRNGSeed(0)
    tr = KLTTracker()
    return [tr.step(img) for img in frames]


def _prior_K(camera, hfov_deg):
    K = camera.K.copy()
    K[0, 0] = K[1, 1] = focal_from_hfov(camera.width, hfov_deg)
    return K


def _fake_tracks(steps_px):
    """Tracks of 50 points moving ``steps_px[k]`` pixels right at frame k."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 200, (50, 2))
    ids = np.arange(50)
    out = []
    for step in steps_px:
        pts = pts + [step, 0.0]
        out.append((ids, pts.copy()))
    return out


def test_the_window_is_the_first_in_which_the_camera_moves_and_no_more_is_read():
    """A drive that starts parked (at a light): the first window where half the frames move
    is used, and the tracks after it are never read (they may be tracked lazily)."""
    from autolabel.self_calibration import SelfCalibConfig, frame_motion_px, moving_window

    cfg = SelfCalibConfig(max_frames=10, max_windows=4, min_moving_frames=3)
    steps = [0.0] * 14 + [2.0] * 30  # parked for 14 frames, then moving 2 px a frame
    assert frame_motion_px(_fake_tracks(steps))[13:16] == pytest.approx([0.0, 2.0, 2.0])
    read = []

    def lazily():
        for k, t in enumerate(_fake_tracks(steps)):
            read.append(k)
            yield t

    start, win, moving, seen = moving_window(lazily(), cfg)
    # window 0 (frames 0-9) is parked, window 1 (10-19) moves in 6 of 10: taken
    assert (start, len(win), moving, seen) == (10, 10, 6, 20) and max(read) == 19
    # no window with half its frames moving: the one that moved most, if it moved enough
    start, win, moving, seen = moving_window(_fake_tracks([0.0] * 37 + [2.0] * 3), cfg)
    assert (start, moving, seen) == (30, 3, 40)
    # a creeping car (0.3 px a frame) does not count as moving
    assert moving_window(_fake_tracks([0.3] * 40), cfg)[2] == 0


@pytest.mark.skipif(not (SHARED_DATA / "kitti06").exists(), reason="needs ../shared/data/kitti06")
def test_kitti06_focal_length_from_the_video_within_its_uncertainty_after_a_parked_start():
    """KITTI 06's 51 frames (59 m, 1.3 deg of yaw in all) behind 51 copies of its first frame (a
    car waiting at a light), in windows of 51 frames, from the 70 deg prior (fx 875 px, 24 % too
    long): the parked window is skipped, and the estimate from the frames after it lands within
    twice its standard deviation (about 3 % over 51 frames) and 5 % of the published 707.1 px
    (the bench holds the 3 % target; which OpenCV build tracks moves it by ~2 %), it is far nearer than the
    prior it started from, and the record says which frames it used. (Over only KITTI 06's
    first 40 frames the estimate was 838 +- 56 px, 18 % long: a short window is not enough.)"""
    from autolabel.self_calibration import SelfCalibConfig
    from pipelines.sources.kitti import KittiRecording

    rec = KittiRecording(SHARED_DATA / "kitti06")
    imgs = [img for _, img in rec.frames()]
    n = len(imgs)
    seq = _tracks([imgs[0]] * n + imgs)
    cfg, pitch = vo_settings(VOConfig(), rec.camera_pitch_rad)
    est = self_calibrate(iter(seq), _prior_K(rec.camera, 70.0), rec.camera.width, cfg, pitch,
                         SelfCalibConfig(max_frames=n))
    true = rec.camera.fx
    assert est.accepted, est.reason
    assert est.window == [n, 2 * n - 1] and f"over frames {n}-{2 * n - 1}" in est.reason
    assert 0 < est.sigma_px < 0.08 * est.fx
    assert abs(est.fx - true) < min(2 * est.sigma_px, 0.05 * true), (est.fx, est.sigma_px, true, est.rounds)
    assert abs(est.prior_fx - true) / true > 0.2 and len(est.rounds) >= 2
    assert "bundle adjustment with the focal length free" in est.reason


def test_a_parked_car_keeps_the_prior_and_says_why():
    """No motion, nothing to adjust: the prior is returned, not accepted, with the reason."""
    from pipelines.sources.spec import open_recording

    rec = open_recording("synthetic:seed=3,frames=2,width=256,height=128", cache_dir=None)
    img = next(iter(rec.frames()))[1]
    seq = _tracks([img] * 20)
    K = _prior_K(rec.camera, 70.0)
    est = self_calibrate(seq, K, rec.camera.width, VOConfig(), 0.0)
    assert not est.accepted and est.fx == K[0, 0] and math.isnan(est.sigma_px)
    assert "too little motion: 0 of the first 20 frames move more than 0.5 px" in est.reason
    assert est.rounds == []  # not tried: no VO run over frames that hold no parallax
    d = est.to_dict()
    assert np.isfinite(d["prior_fx"]) and d["sigma_px"] is None and d["estimate_fx"] is None  # JSON, no NaN


def test_a_one_hertz_image_sequence_is_not_self_calibrated(caplog):
    """Frames a second apart (CamVid's labelled drives): not tried, the prior stays, and the
    calibration record and the log say why; a calibration from a file is never touched."""
    import logging

    from pipelines.sources.camera_prior import (
        prior_camera,
        prior_record,
        prior_words,
        self_calibrated,
    )

    cam, calib = prior_camera(480, 360), prior_record(480, 70.0, False, 1.3, False)
    with caplog.at_level(logging.WARNING):
        out_cam, out = self_calibrated("seq", [], cam, calib, timestamps_ns=np.arange(5) * 10**9)
    sc = out["intrinsics"]["self_calibration"]
    assert out_cam == cam and out["intrinsics"]["source"] == "prior" and not sc["accepted"]
    assert "frames 1.00 s apart" in sc["reason"] and "frames 1.00 s apart" in caplog.text
    assert "not estimated from the video: frames 1.00 s apart" in prior_words(out)
    own = {"intrinsics": {"source": "file"}}
    assert self_calibrated("kitti", [], cam, own) == (cam, own)


def test_gtsam_console_lines_become_one_log_record(capfd, caplog):
    """gtsam's GeneralSFMFactor prints a line to the C++ standard output for each point behind
    a camera: inside the adjustment those lines are caught and counted in the log; anything else
    written meanwhile still reaches standard output."""
    import logging

    import gtsam

    from autolabel.self_calibration import _console_to_log

    f = gtsam.GeneralSFMFactor2Cal3f(np.array([1.0, 2.0]), gtsam.noiseModel.Isotropic.Sigma(2, 1.0),
                                     gtsam.symbol("x", 0), gtsam.symbol("l", 0), gtsam.symbol("k", 0))
    v = gtsam.Values()
    v.insert(gtsam.symbol("x", 0), gtsam.Pose3())
    v.insert(gtsam.symbol("l", 0), np.array([0.0, 0.0, -5.0]))  # behind the camera
    v.insert(gtsam.symbol("k", 0), gtsam.Cal3f(500.0, 100.0, 100.0))
    capfd.readouterr()
    f.error(v)
    assert "CheiralityException" in capfd.readouterr().out  # what gtsam does on its own
    with caplog.at_level(logging.DEBUG, logger="autolabel.self_calibration"):
        with _console_to_log("test"):
            f.error(v)
            f.error(v)
            print("kept")
    out = capfd.readouterr().out
    assert "CheiralityException" not in out and "kept" in out
    assert "test: 2 observations fell behind their camera" in caplog.text
