"""A recording without a calibration file: what its ``camera.json`` / ``graph.json`` say about
the assumed camera, and how the card shows it (the source side is in tests/sources/test_video.py)."""

from __future__ import annotations

import json

import pytest

from pipelines.contracts.licence import Licence
from pipelines.dataset.card_sections import sources_section
from pipelines.sources.camera_prior import prior_record, prior_words
from pipelines.stages.pose_graph import geometry_words, read_camera_geometry, source_geometry
from tests.conftest import SHARED_DATA


def test_camera_json_of_an_assumed_camera_becomes_its_geometry(tmp_path):
    calib = prior_record(960, 70.0, False, 1.3, False)
    cam = {"camera_height_m": 1.3, "camera_pitch_rad": None, "calibration": calib}
    geo = source_geometry(cam)
    assert geo["height"]["source"] == "prior" and geo["height"]["value"] == 1.3
    assert geo["intrinsics"]["source"] == "prior" and geo["intrinsics"]["hfov_deg"] == 70.0
    assert geo["pitch"]["source"] == "unknown"
    assert geometry_words(geo) == "height: prior, pitch: unknown, intrinsics: prior"
    # before the pose graph ran (no graph.json) the same comes from camera.json
    assert read_camera_geometry(tmp_path, cam)["camera_geometry"] == geo
    # a recording with its own calibration: the words stay as they were
    own = source_geometry({"camera_height_m": 1.65, "camera_pitch_rad": None,
                           "calibration": {"intrinsics": {"source": "file"}}})
    assert geometry_words(own) == "height: source, pitch: unknown"
    assert geometry_words(source_geometry({"camera_height_m": None})) == "height: unknown, pitch: unknown"
    words = prior_words(calib)
    assert "70 deg horizontal field of view" in words and "assumed" in words and "1.3 m" in words
    stated = prior_words(prior_record(960, 100.0, True, 1.6, True))
    assert "given in the spec" in stated and "assumed" not in stated
    # a focal length estimated from the video (pipelines.sources.camera_prior.self_calibrated)
    est = {**calib, "intrinsics": {"source": "self-calibrated", "fx": 693.0, "fx_sigma_px": 21.4, "hfov_deg": 83.0}}
    geo = source_geometry({"camera_height_m": 1.3, "camera_pitch_rad": None, "calibration": est})
    assert geometry_words(geo) == "height: prior, pitch: unknown, intrinsics: self-calibrated"
    assert "focal length estimated from the video, fx = 693.0 +- 21.4 px" in prior_words(est)
    assert "pixel noise only" in prior_words(est)  # the +- is not a confidence interval (module comment)


def test_the_card_says_which_recordings_have_an_assumed_camera():
    def rec(rid, geometry):
        return {"recording_id": rid, "source": "video", "spec": f"video:{rid}.mp4", "split": "train", "frames": 90,
                "duration_s": 8.9, "windows": 1, "traj_future_valid": 40, "fx": 91.4, "fy": 91.4, "cx": 127.5,
                "cy": 63.5, "camera_height_m": 1.3, "camera_pitch_rad": 0.02, "camera_geometry": geometry,
                "fingerprint": "abc"}

    recs = [rec("phone", "height: prior, pitch: road_plane, intrinsics: prior"),
            rec("calibrated", "height: source, pitch: source")]
    text = sources_section(recs, {"video": Licence("unknown")}, 10.0)
    assert "**No calibration** for `phone`: their camera is assumed" in text and "`calibrated`" not in \
        text.split("**No calibration**")[1].split(".")[0]
    row = next(line for line in text.splitlines() if line.startswith("| `phone`"))
    assert "(assumed: no calibration)" in row and "(estimated from the road plane)" in row
    other = next(line for line in text.splitlines() if line.startswith("| `calibrated`"))
    assert "assumed" not in other and "estimated" not in other
    assert "Focal length estimated" not in text
    recs.append(rec("dashcam", "height: prior, pitch: road_plane, intrinsics: self-calibrated"))
    text = sources_section(recs, {"video": Licence("unknown")}, 10.0)
    assert "**Focal length estimated from the video** for `dashcam`:" in text
    assert "`dashcam`" not in text.split("**No calibration**")[1].split(".")[0]
    row = next(line for line in text.splitlines() if line.startswith("| `dashcam`"))
    assert "(estimated from the video)" in row


@pytest.mark.skipif(not (SHARED_DATA / "kitti06").exists(), reason="needs ../shared/data/kitti06")
def test_a_build_of_an_uncalibrated_video_estimates_its_focal_length_for_every_stage(tmp_path):
    """KITTI 06 written as a video with no calibration, built by the DAG (ingest, tracks): the
    ingest stage estimates the focal length (within twice its standard deviation and 5 % of
    KITTI's 707.1 px, from the 70 deg prior's 875.5 px), the frames' camera.json and the tracks
    stage's camera carry it, the 128x256 intrinsics follow it, and the geometry words say so; ``ingest.self_calibration=false``
    keeps the prior."""
    import cv2

    from pipelines.cli import _planned
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.sources.kitti import KittiRecording
    from pipelines.stages.ingest import CAMERA_FILE, Ingest
    from pipelines.stages.tracks import Tracks

    kitti = KittiRecording(SHARED_DATA / "kitti06")
    video = tmp_path / "kitti06.avi"
    first = kitti.frame(0)
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (first.shape[1], first.shape[0]))
    for _, img in kitti.frames():
        vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    vw.release()

    def built(*overrides):
        p = Pipeline([Ingest(), Tracks()])
        cfg = load_config(None, [f"build.workdir={tmp_path / 'w'}", "build.workers=1", *overrides],
                          p.config_classes())
        cfg = _planned([str(video)], cfg, tmp_path)
        report = build(p, cfg, base_dir=tmp_path)
        assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
        rid = report.registry.entries[0].id
        said = next(o.result for o in report.outcomes if o.task.stage == "ingest").warnings
        frames = json.loads((report.output_dir("ingest", rid) / "frames" / CAMERA_FILE).read_text())
        tracks = json.loads((report.output_dir("tracks", rid) / "tracks" / CAMERA_FILE).read_text())
        return frames, tracks, said

    frames, tracks, said = built()
    assert any(w.startswith("focal length estimated from the video: fx = ") for w in said)  # the manifest's
    intr = frames["calibration"]["intrinsics"]
    fx = frames["source_camera"]["fx"]
    assert intr["source"] == "self-calibrated" and intr["fx"] == fx == tracks["fx"] == tracks["fy"]
    # the truth within the estimate's stated uncertainty (51 frames: sigma ~3 %; the bench holds the 3 % target)
    assert 0 < intr["fx_sigma_px"] < 0.08 * fx
    assert abs(fx - kitti.camera.fx) < min(2 * intr["fx_sigma_px"], 0.05 * kitti.camera.fx), intr
    assert intr["self_calibration"]["accepted"] and intr["prior_hfov_deg"] == 70.0
    small = frames["camera_128x256"]
    plan = frames["crop_plan"]
    assert small["fx"] == pytest.approx(fx * plan["resized_w"] / plan["src_w"], rel=1e-9)
    assert "intrinsics: self-calibrated" in geometry_words(source_geometry(frames))
    assert "focal length estimated from the video" in prior_words(frames["calibration"])

    frames, tracks, said = built("ingest.self_calibration=false")
    assert frames["calibration"]["intrinsics"]["source"] == "prior" and tracks["fx"] == pytest.approx(875.45, abs=0.1)
