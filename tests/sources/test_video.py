"""The ``video`` source, the calibration YAML parser and the sensor CSV reader."""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.contracts.errors import (
    CalibrationError,
    CorruptFileError,
    MissingFileError,
    SourceError,
    TimestampError,
)
from pipelines.sources.base import CAP_GPS, CAP_IMU, CAP_SPEED
from pipelines.sources.calib import load_calibration
from pipelines.sources.sensors_csv import read_sensor_csv
from pipelines.sources.video import VideoRecording

W, H = 64, 48


def frame_value(i: int) -> int:
    """Grey level of synthetic frame ``i`` (MJPG keeps flat colours within a few levels)."""
    return (i * 8) % 250


def write_video(path: Path, n: int = 30, fps: float = 10.0, size: tuple[int, int] = (W, H)) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert vw.isOpened(), "OpenCV cannot write MJPG .avi here"
    for i in range(n):
        img = np.full((size[1], size[0], 3), frame_value(i), np.uint8)
        img[:, :, 2] = 200  # red channel constant: checks the BGR -> RGB order
        vw.write(img)
    vw.release()
    return path


CALIB = """%YAML:1.0
---
Camera.fx: 50.0
Camera.fy: 51.0
Camera.cx: 31.5
Camera.cy: 23.5
Camera.k1: 0.1
Camera.k2: -0.01
Camera.p1: 0.0
Camera.p2: 0.0
Camera.width: {w}
Camera.height: {h}
Camera.mount_height: 1.4
Camera.mount_pitch: 0.05
Tbc: !!opencv-matrix
   rows: 2
   cols: 2
   dt: f
   data: [1, 0, 0, 1]
"""


def write_calib(path: Path, w: int = W, h: int = H, text: str | None = None) -> Path:
    path.write_text(CALIB.format(w=w, h=h) if text is None else text)
    return path


def write_csv(path: Path, rows: list[list], header: list[str]) -> Path:
    lines = [",".join(header)] + [",".join("" if v is None else str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def video(tmp_path: Path) -> tuple[Path, Path]:
    return write_video(tmp_path / "drive.avi"), write_calib(tmp_path / "cam.yaml")


# --- video -------------------------------------------------------------------------------------


def test_video_round_trip(video):
    path, calib = video
    rec = VideoRecording(path, calib)
    assert len(rec) == 30 and rec.id == "drive" and rec.source == "video"
    assert rec.timestamps_ns.dtype == np.int64
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(30, dtype=np.int64) * 100_000_000)
    for i, img in rec.frames():
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        assert abs(int(img[H // 2, W // 2, 2]) - frame_value(i)) <= 4  # blue
        assert abs(int(img[H // 2, W // 2, 0]) - 200) <= 4  # red
    cam = rec.camera
    assert (cam.fx, cam.fy, cam.width, cam.height) == (50.0, 51.0, W, H)
    assert cam.dist == (0.1, -0.01, 0.0, 0.0, 0.0)
    assert rec.camera_height_m == 1.4 and rec.camera_pitch_rad == 0.05
    assert rec.capabilities == frozenset()
    assert rec.files() == sorted([path, calib])
    d = rec.describe()
    assert d["frames"] == 30 and d["source_frames"] == 30 and abs(d["duration_s"] - 2.9) < 1e-9


def test_video_random_access_matches_sequential(video):
    rec = VideoRecording(*video)
    seq = {i: img for i, img in rec.frames()}
    for i in [29, 3, 17, 0, 28, 1, 1, 15]:  # backward jumps seek, small forward steps grab
        np.testing.assert_array_equal(rec.frame(i), seq[i])
    assert [i for i, _ in rec.frames([2, 5, 9])] == [2, 5, 9]
    repeated = list(rec.frames([3, 3, 4]))  # resampling may ask for a frame twice
    np.testing.assert_array_equal(repeated[1][1], seq[3])
    np.testing.assert_array_equal(repeated[2][1], seq[4])
    np.testing.assert_array_equal(rec.frame(-1), seq[29])
    with pytest.raises(IndexError):
        rec.frame(30)
    clone = pickle.loads(pickle.dumps(rec))  # process pools pickle recordings
    np.testing.assert_array_equal(clone.frame(4), seq[4])
    rec.close()


def test_video_sampling_by_timestamp(video, caplog):
    path, calib = video
    rec = VideoRecording(path, calib, fps=5)
    np.testing.assert_array_equal(rec.source_indices, np.arange(0, 30, 2))
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(0, 30, 2) * 100_000_000)
    assert abs(int(rec.frame(3)[0, 0, 2]) - frame_value(6)) <= 4
    # 3 Hz: targets 0, 333.3, 666.7, ... ms -> first frame at or after each
    rec3 = VideoRecording(path, calib, fps=3)
    targets = np.arange(9) * (1e3 / 3)
    expected = np.ceil(targets / 100 - 1e-9).astype(int)
    np.testing.assert_array_equal(rec3.source_indices, expected)
    with caplog.at_level(logging.WARNING):
        rec20 = VideoRecording(path, calib, fps=20)
    assert len(rec20) == 30 and "keeping every frame" in caplog.text


def test_video_source_fps_overrides_container(video):
    rec = VideoRecording(*video, source_fps=30)
    assert rec.timestamps_ns[1] == round(1e9 / 30) and len(rec) == 30


def test_video_truncated_raises_naming_file_and_frame(tmp_path):
    path = write_video(tmp_path / "cut.avi", n=40)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    calib = write_calib(tmp_path / "cam.yaml")
    with pytest.raises(CorruptFileError) as e:
        VideoRecording(path, calib)
    msg = str(e.value)
    assert "cut.avi" in msg and "decoding stopped at frame" in msg and "40" in msg
    rec = VideoRecording(path, calib, strict=False)  # keeps what decodes, and says so
    assert 0 < len(rec) < 40
    assert any("decoding stopped" in n for n in rec.report.notes)
    rec.frame(len(rec) - 1)


def test_video_garbage_and_missing(tmp_path):
    calib = write_calib(tmp_path / "cam.yaml")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x01garbage" * 100)
    with pytest.raises(CorruptFileError, match="bad.mp4"):
        VideoRecording(bad, calib)
    with pytest.raises(MissingFileError, match="nope.avi"):
        VideoRecording(tmp_path / "nope.avi", calib)
    with pytest.raises(MissingFileError, match="missing.yaml"):
        VideoRecording(write_video(tmp_path / "ok.avi", n=3), tmp_path / "missing.yaml")


def test_video_without_calibration_assumes_a_stated_camera(tmp_path, caplog):
    from pipelines.sources.camera_prior import PRIOR_HEIGHT_M, PRIOR_HFOV_DEG, focal_from_hfov
    from pipelines.sources.spec import open_recording

    path = write_video(tmp_path / "drive.avi", n=5)
    with caplog.at_level(logging.WARNING):
        rec = VideoRecording(path)
    f = W / 2 / np.tan(np.radians(PRIOR_HFOV_DEG) / 2)
    assert (rec.camera.fx, rec.camera.fy, rec.camera.cx, rec.camera.cy) == pytest.approx((f, f, 31.5, 23.5))
    assert rec.camera.dist == (0.0,) * 5 and rec.camera_height_m == PRIOR_HEIGHT_M and rec.camera_pitch_rad is None
    assert rec.calibration["intrinsics"]["source"] == "prior" and rec.calibration["height"]["source"] == "prior"
    assert "drive.avi" in caplog.text and "no calibration file" in caplog.text and "hfov=DEG" in caplog.text
    assert any("70 deg horizontal field of view" in n for n in rec.report.notes)
    assert rec.describe()["calibration"] == rec.calibration and rec.files() == [path]
    # the spec's calib=auto is the same; hfov= and height_m= state the camera instead of assuming it
    spec = open_recording(f"video:{path}?calib=auto", cache_dir=tmp_path / "c")
    assert spec.camera == rec.camera
    stated = open_recording(f"video:{path}?hfov=100&height_m=1.6", cache_dir=tmp_path / "c")
    assert stated.camera.fx == pytest.approx(focal_from_hfov(W, 100.0)) and stated.camera_height_m == 1.6
    assert stated.calibration["intrinsics"]["source"] == "spec" and stated.calibration["height"]["source"] == "spec"
    # a calibration file wins for the intrinsics; height_m= still overrides its mount height
    filed = VideoRecording(path, write_calib(tmp_path / "cam.yaml"), height_m=1.2)
    assert filed.calibration["intrinsics"]["source"] == "file" and filed.camera_height_m == 1.2
    with pytest.raises(SourceError, match="both calib= and hfov="):
        VideoRecording(path, write_calib(tmp_path / "cam.yaml"), hfov_deg=90.0)
    for bad in (5.0, 175.0, float("nan")):
        with pytest.raises(SourceError, match="hfov=.*horizontal field of view in"):
            VideoRecording(path, hfov_deg=bad)
    with pytest.raises(SourceError, match="height_m=-1.0"):
        VideoRecording(path, height_m=-1.0)


def test_video_without_calibration_bad_input(tmp_path, caplog):
    # not a video at all: named, with what was expected
    bad = tmp_path / "notes.mp4"
    bad.write_text("these are my notes, not a video\n" * 50)
    with pytest.raises(CorruptFileError, match="notes.mp4.*OpenCV cannot open the video"):
        VideoRecording(bad)
    # portrait frames: usable, with a warning that a rotated video decodes sideways
    with caplog.at_level(logging.WARNING):
        rec = VideoRecording(write_video(tmp_path / "portrait.avi", n=3, size=(H, W)))
    assert (rec.camera.width, rec.camera.height) == (H, W) and "portrait frames" in caplog.text
    assert rec.camera.cx == pytest.approx((H - 1) / 2)


def test_video_frame_size_vs_calibration(tmp_path):
    path = write_video(tmp_path / "v.avi", n=3)
    # same aspect, twice the resolution: intrinsics scaled to the frames
    rec = VideoRecording(path, write_calib(tmp_path / "big.yaml", w=2 * W, h=2 * H))
    assert (rec.camera.width, rec.camera.height) == (W, H)
    assert rec.camera.fx == pytest.approx(25.0) and rec.camera.cx == pytest.approx(15.5)
    assert any("scaled" in n for n in rec.report.notes)
    with pytest.raises(CalibrationError, match="another aspect ratio"):
        VideoRecording(path, write_calib(tmp_path / "wrong.yaml", w=W, h=W))


def test_video_with_sensor_csv(tmp_path):
    path = write_video(tmp_path / "v.avi", n=10)
    calib = write_calib(tmp_path / "cam.yaml")
    t0 = 1_700_000_000_000  # epoch ms
    rows = [
        [t0 + 50 * k, 12.97 + 1e-5 * k, 77.59, 900.0, 5.0, 3.0, 0.0, 0.0, 0.1, 0.0, 0.0, 9.81]
        for k in range(20)
    ]
    header = [
        "timestamp",
        "latitude",
        "longitude",
        "altitude",
        "gps_accuracy",
        "speed",
        "gyro_x",
        "gyro_y",
        "gyro_z",
        "accel_x",
        "accel_y",
        "accel_z",
    ]
    csv = write_csv(tmp_path / "s.csv", rows, header)
    rec = VideoRecording(path, calib, sensors_csv=csv)
    assert rec.capabilities == frozenset({CAP_GPS, CAP_IMU, CAP_SPEED})
    gps = rec.gps()
    assert (
        len(gps) == 20 and gps.t_ns[0] == 0 and gps.t_ns[1] == 50_000_000
    )  # first row = first frame
    assert rec.imu().gyro.shape == (20, 3) and rec.imu().accel[0, 2] == pytest.approx(9.81)
    assert rec.speed().speed[0] == 3.0
    assert csv in rec.files()
    rec2 = VideoRecording(path, calib, sensors_csv=csv, sensor_offset_ms=t0 + 100)
    assert rec2.gps().t_ns[0] == -100_000_000  # the CSV started 100 ms before the video


# --- calibration ----------------------------------------------------------------------------


def test_calibration_parses_orbslam_yaml(tmp_path):
    cam, extras = load_calibration(write_calib(tmp_path / "c.yaml"))
    assert (cam.fx, cam.cy, cam.width) == (50.0, 23.5, W) and cam.bf is None
    assert extras["mount_height"] == 1.4 and extras["mount_pitch"] == 0.05
    text = (
        "%YAML:1.0\nCamera.fx: 1e3\nCamera.fy: '1e3'\nCamera.cx: 320\nCamera.cy: 240\n"
        "Camera.k1: 0\nCamera.k2: 0\nCamera.p1: 0\nCamera.p2: 0\nCamera.k3: 0.5\nCamera.bf: 40.0\n"
    )
    cam, extras = load_calibration(
        write_calib(tmp_path / "d.yaml", text=text), fallback_size=(640, 480)
    )
    assert cam.fx == 1000.0 and cam.fy == 1000.0 and (cam.width, cam.height) == (640, 480)
    assert cam.dist[4] == 0.5 and cam.bf == 40.0 and extras["mount_height"] is None


def test_calibration_orbslam3_spelling_and_camera_type(tmp_path):
    text = (
        'File.version: "1.0"\nCamera.type: "PinHole"\nCamera1.fx: 400.0\nCamera1.fy: 400.0\n'
        "Camera1.cx: 320.0\nCamera1.cy: 240.0\nCamera1.k1: 0.0\nCamera1.k2: 0.0\n"
        "Camera1.p1: 0.0\nCamera1.p2: 0.0\nCamera.width: 640\nCamera.height: 480\n"
        "Stereo.b: 0.12\n"
    )
    cam, _ = load_calibration(write_calib(tmp_path / "o3.yaml", text=text))
    assert cam.fx == 400.0 and cam.bf == pytest.approx(48.0)
    fisheye = text.replace('"PinHole"', '"KannalaBrandt8"')
    with pytest.raises(CalibrationError, match="KannalaBrandt8"):
        load_calibration(write_calib(tmp_path / "kb.yaml", text=fisheye))


@pytest.mark.parametrize(
    "drop, replace, match",
    [
        ("Camera.fx", None, "missing required key 'Camera.fx'"),
        ("Camera.p2", None, "missing required key 'Camera.p2'"),
        ("Camera.width", None, "Camera.width"),
        (None, ("Camera.fx: 50.0", "Camera.fx: -5"), "positive focal length"),
        (None, ("Camera.fx: 50.0", "Camera.fx: abc"), "must be a number"),
        (None, ("Camera.fy: 51.0", "Camera.fy: 0"), "positive focal length"),
        (None, ("Camera.fx: 50.0", "Camera.fx: [50"), "not a valid calibration YAML"),
        (None, ("Camera.mount_height: 1.4", "Camera.mount_height: -1"), "mount_height"),
    ],
)
def test_calibration_errors_name_file_and_key(tmp_path, drop, replace, match):
    text = CALIB.format(w=W, h=H)
    if drop:
        text = "\n".join(line for line in text.splitlines() if not line.startswith(drop))
    if replace:
        text = text.replace(*replace)
    path = write_calib(tmp_path / "bad.yaml", text=text)
    with pytest.raises(CalibrationError, match=match) as e:
        load_calibration(path)
    assert "bad.yaml" in str(e.value)


# --- sensor CSV --------------------------------------------------------------------------------


def test_sensor_csv_mapping_and_partial_gps(tmp_path):
    rows = [
        [0, 12.9, 77.5, 1.0],
        [100, None, None, 1.5],
        [200, 12.91, 77.51, 2.0],
        [300, 0, 0, 2.5],
    ]
    p = write_csv(tmp_path / "log.csv", rows, ["Time", "Lat", "Lon", "Speed"])
    t = read_sensor_csv(
        p, {"timestamp": "Time", "latitude": "Lat", "longitude": "Lon", "speed": "Speed"}
    )
    np.testing.assert_array_equal(t.gps.t_ns, [0, 200_000_000])  # empty and (0, 0) fixes dropped
    assert np.isnan(t.gps.alt).all() and t.imu is None
    np.testing.assert_array_equal(t.speed.speed, [1.0, 1.5, 2.0, 2.5])
    assert t.columns["timestamp"] == "Time" and t.rows == 4


def test_sensor_csv_missing_columns(tmp_path):
    p = write_csv(tmp_path / "a.csv", [[1, 2.0]], ["time", "speed"])
    with pytest.raises(CorruptFileError, match="no timestamp column 'timestamp'") as e:
        read_sensor_csv(p)
    assert "a.csv" in str(e.value)
    only_t = read_sensor_csv(write_csv(tmp_path / "b.csv", [[1], [2]], ["timestamp"]))
    assert only_t.gps is None and only_t.imu is None and only_t.speed is None
    gyro = read_sensor_csv(
        write_csv(
            tmp_path / "c.csv", [[1, 0.1, 0.2, 0.3]], ["timestamp", "gyro_x", "gyro_y", "gyro_z"]
        )
    )
    assert gyro.imu.gyro.tolist() == [[0.1, 0.2, 0.3]] and np.isnan(gyro.imu.accel).all()
    with pytest.raises(SourceError, match="unknown logical column 'lattitude'"):
        read_sensor_csv(p, {"lattitude": "x"})


def test_sensor_csv_timestamps(tmp_path, caplog):
    p = write_csv(tmp_path / "back.csv", [[0, 1.0], [100, 1.0], [50, 1.0]], ["timestamp", "speed"])
    with pytest.raises(TimestampError, match="back.csv.*go backwards"):
        read_sensor_csv(p)
    p = write_csv(
        tmp_path / "dup.csv",
        [[0, 1.0], [100, 2.0], [100, 3.0], [200, 4.0], ["", 5.0]],
        ["timestamp", "speed"],
    )
    with caplog.at_level(logging.WARNING):
        t = read_sensor_csv(p)
    np.testing.assert_array_equal(t.speed.t_ns, [0, 100_000_000, 200_000_000])
    np.testing.assert_array_equal(t.speed.speed, [1.0, 2.0, 4.0])
    assert t.report.dropped_duplicate_timestamps == 1 and t.report.dropped_unreadable_rows == 1
    assert "duplicate" in caplog.text
    t = read_sensor_csv(p.with_name("dup.csv"), time_unit="s")
    assert t.speed.t_ns[1] == 100 * 10**9


def test_sensor_csv_refuses_symlink_outside_root(tmp_path):
    outside = write_csv(tmp_path / "outside.csv", [[0]], ["timestamp"])
    root = tmp_path / "rec"
    root.mkdir()
    (root / "s.csv").symlink_to(outside)
    with pytest.raises(SourceError, match="outside the recording folder"):
        read_sensor_csv(root / "s.csv", root=root)
