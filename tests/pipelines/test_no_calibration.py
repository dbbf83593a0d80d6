"""A recording without a calibration file: what its ``camera.json`` / ``graph.json`` say about
the assumed camera, and how the card shows it (the source side is in tests/sources/test_video.py)."""

from __future__ import annotations

from pipelines.contracts.licence import Licence
from pipelines.dataset.card_sections import sources_section
from pipelines.sources.camera_prior import prior_record, prior_words
from pipelines.stages.pose_graph import geometry_words, read_camera_geometry, source_geometry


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
