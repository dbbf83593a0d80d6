"""The ``bdd`` reader: a hand-made sample read back exactly, a synthetic recording read
back against the in-memory render, and every kind of bad input with its typed error."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import (
    CalibrationError,
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
    SourceError,
    TimestampError,
)
from pipelines.sources.bdd import BddRecording, png_size

W, H = 40, 24
T0 = 1_650_000_000_000
CALIB = """%YAML:1.0
---
Camera.fx: 30.5
Camera.fy: 31.0
Camera.cx: 19.5
Camera.cy: 11.5
Camera.k1: -0.1
Camera.k2: 0.01
Camera.p1: 0.001
Camera.p2: -0.002
Camera.k3: 0.0
Camera.width: 40
Camera.height: 24
Camera.bf: 12.0
Camera.mount_height: 1.4
Camera.mount_pitch: 0.05
"""


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def make_bdd(root: Path, n: int = 5, csv_text: str | None = None, calib: str | None = CALIB,
             traj_every: int = 1) -> dict:
    """Write a small bdd recording by hand; returns what was written."""
    rng = np.random.default_rng(0)
    for sub in ("rgb_img", "depth_img", "seg_img"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    ms = [T0 + 100 * i for i in range(n)]
    frames, disp, seg = [], [], []
    for t in ms:
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        d = rng.integers(0, 5000, (H, W)).astype(np.uint16)
        s = np.zeros((H, W, 3), np.uint8)
        s[2:8, 3:12] = (0, 0, 142)
        s[10:20, 20:25] = (220, 20, 60)
        s[0, 0] = (1, 2, 141)  # near the vehicle colour: snapped to it
        cv2.imwrite(str(root / "rgb_img" / f"{t}.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth_img" / f"{t}.png"), d)
        cv2.imwrite(str(root / "seg_img" / f"{t}.png"), s[:, :, ::-1])
        frames.append(rgb)
        disp.append(d)
        seg.append(s)
    if csv_text is None:
        lines = ["timestamp,latitude,longitude,altitude,gps_accuracy,speed,gyro_x,gyro_y,gyro_z,"
                 "accel_x,accel_y,accel_z"]
        for i, t in enumerate(ms):
            lat = 12.97 + 1e-5 * (i // 2)  # each fix held for two rows, as a phone logs it
            lines.append(f"{t},{lat},77.59,920.0,3.0,{i * 0.5},0.0,0.0,0.01,0.1,0.0,9.81")
        csv_text = "\n".join(lines) + "\n"
    (root / f"{root.name}.csv").write_text(csv_text)
    poses = np.zeros((n, 3, 4))
    traj = ["Timestamp,x,y,z,rot"]
    for i, t in enumerate(ms):
        poses[i, :, :3] = rot_z(0.1 * i)
        poses[i, :, 3] = [i * 1.0, 0.5 * i, 1.4]
        if i % traj_every == 0 or i == n - 1:
            r = " ".join(repr(float(v)) for v in poses[i, :, :3].ravel())
            x, y, z = (repr(float(v)) for v in poses[i, :, 3])
            traj.append(f"{t},{x},{y},{z},{r}")
    (root / f"{root.name}_traj.csv").write_text("\n".join(traj) + "\n")
    if calib is not None:
        (root / "calib.yaml").write_text(calib)
    return {"ms": ms, "frames": frames, "disp": disp, "seg": seg, "poses": poses}


@pytest.fixture
def sample(tmp_path) -> tuple[Path, dict]:
    root = tmp_path / "blr_0001"
    return root, make_bdd(root)


def test_reads_a_sample_exactly(sample):
    root, w = sample
    rec = BddRecording(root)
    assert rec.source == "bdd" and rec.id == "blr_0001" and len(rec) == 5
    assert np.array_equal(rec.timestamps_ns, np.array(w["ms"], np.int64) * 1_000_000)
    for i in range(len(rec)):
        assert np.array_equal(rec.frame(i), w["frames"][i])
        assert np.array_equal(rec.disparity(i), w["disp"][i].astype(np.float32) / 256)
    d = w["disp"][0].astype(np.float64) / 256
    with np.errstate(divide="ignore"):
        expect = np.where(d > 0, 12.0 / np.where(d > 0, d, 1), 0)
    assert np.allclose(rec.depth(0), expect, rtol=1e-6)
    sem = rec.semantic(0)
    assert sem[3, 4] == CLASS_ID["vehicle"] and sem[12, 22] == CLASS_ID["pedestrian"]
    assert sem[0, 0] == CLASS_ID["vehicle"] and sem[23, 39] == CLASS_ID["background"]
    cam = rec.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.bf) == (30.5, 31.0, 19.5, 11.5, W, H, 12.0)
    assert cam.dist == (-0.1, 0.01, 0.001, -0.002, 0.0)
    assert rec.camera_height_m == 1.4 and rec.camera_pitch_rad == 0.05
    assert np.array_equal(rec.poses(), w["poses"])
    gps, imu, speed = rec.gps(), rec.imu(), rec.speed()
    assert len(gps) == 3  # holds of the same fix collapsed to the first row
    assert np.array_equal(gps.t_ns, np.array(w["ms"][::2], np.int64) * 1_000_000)
    assert len(imu) == 5 and np.allclose(imu.accel[:, 2], 9.81) and np.allclose(speed.speed, [0, .5, 1, 1.5, 2])
    assert rec.capabilities == {"gps", "imu", "speed", "disparity", "depth", "semantic", "poses"}
    files = rec.files()
    assert files == sorted(files) and len(files) == 3 * 5 + 3
    assert rec.describe()["frames"] == 5


def test_frames_sort_numerically_and_duplicates_are_dropped(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=2)
    f = sorted((root / "rgb_img").iterdir())
    img = cv2.imread(str(f[0]))
    cv2.imwrite(str(root / "rgb_img" / "999.png"), img)
    cv2.imwrite(str(root / "rgb_img" / f"0{T0}.png"), img)  # same timestamp as T0.png
    rec = BddRecording(root)
    assert rec.timestamps_ns[0] == 999 * 1_000_000
    assert list(rec.timestamps_ns[1:] // 1_000_000) == [T0, T0 + 100]
    assert rec.report.dropped_duplicate_timestamps == 1


def test_missing_folder_and_empty_frames(tmp_path):
    with pytest.raises(MissingFileError, match=r"nope: recording folder not found \(expected a bdd folder"):
        BddRecording(tmp_path / "nope")
    (tmp_path / "e" / "rgb_img").mkdir(parents=True)
    with pytest.raises(MissingFileError, match="no frames"):
        BddRecording(tmp_path / "e")
    (tmp_path / "f").mkdir()
    with pytest.raises(MissingFileError, match="rgb_img"):
        BddRecording(tmp_path / "f")


def test_calibration_errors_and_fallbacks(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=2, calib=CALIB.replace("Camera.fx: 30.5\n", ""))
    with pytest.raises(CalibrationError, match="Camera.fx") as e:
        BddRecording(root)
    assert "calib.yaml" in str(e.value)
    # width/height inferred from the frames; OpenCV matrices tolerated; other file name
    text = "\n".join(x for x in CALIB.splitlines() if "width" not in x and "height" not in x)
    text += "\nTbc: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [1.0, 0.0, 0.0, 1.0]\n"
    (root / "calib.yaml").unlink()
    (root / "camera.yaml").write_text(text)
    rec = BddRecording(root)
    assert (rec.camera.width, rec.camera.height) == (W, H)
    (root / "camera.yaml").write_text(CALIB.replace("Camera.width: 40", "Camera.width: 80"))
    with pytest.raises(CalibrationError, match="80x24"):
        BddRecording(root)
    (root / "camera.yaml").unlink()
    with pytest.raises(MissingFileError, match="calib"):
        BddRecording(root)
    ext = tmp_path / "shared_calib.yaml"  # an explicit calibration may live elsewhere
    ext.write_text(CALIB)
    assert BddRecording(root, calib=ext).camera.fx == 30.5
    assert BddRecording(root, calib=ext).calibration["intrinsics"]["source"] == "file"
    # no calibration at all: calib=auto assumes the stated camera instead of refusing
    from pipelines.sources.camera_prior import PRIOR_HEIGHT_M, prior_camera
    from pipelines.sources.spec import open_recording

    rec = open_recording(f"bdd:{root}?calib=auto", cache_dir=tmp_path / "c")
    assert rec.camera == prior_camera(W, H) and rec.camera_height_m == PRIOR_HEIGHT_M
    assert rec.calibration["intrinsics"]["source"] == "prior" and any("calib=auto" in n for n in rec.report.notes)


def test_corrupt_and_foreign_frames(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=3)
    victim = root / "rgb_img" / f"{T0 + 100}.png"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])  # truncated: header fine, data cut
    rec = BddRecording(root)
    rec.frame(0)
    with pytest.raises(CorruptFileError, match=victim.name):
        rec.frame(1)
    victim.write_bytes(b"this is not a png at all, just text")
    with pytest.raises(CorruptFileError, match=victim.name):
        BddRecording(root)


def test_inconsistent_frame_size(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=3)
    odd = root / "rgb_img" / f"{T0 + 200}.png"
    cv2.imwrite(str(odd), np.zeros((H + 2, W, 3), np.uint8))
    assert png_size(odd) == (W, H + 2)
    with pytest.raises(FrameSizeError, match=odd.name):
        BddRecording(root)


def test_non_numeric_names_are_skipped_with_a_note(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=2)
    cv2.imwrite(str(root / "rgb_img" / "frame_a.png"), np.zeros((H, W, 3), np.uint8))
    (root / "rgb_img" / "Thumbs.db").write_bytes(b"x")
    rec = BddRecording(root)
    assert len(rec) == 2
    assert any("skipped 2" in n for n in rec.report.notes)


def test_sensor_csv_errors(tmp_path):
    head = "timestamp,latitude,longitude,speed\n"
    # a CSV on another clock (here: 10^12 ms = 31 years off) is refused, not silently unused
    root = tmp_path / "clock"
    far = T0 + 10**12
    make_bdd(root, n=3, csv_text=head + f"{far},12.9,77.5,1.0\n{far + 100},12.9,77.5,1.0\n")
    with pytest.raises(TimestampError, match=r"clock\.csv: sensor rows span .* no overlap"):
        BddRecording(root)
    # a sensor starting a second after the first frame is fine
    root = tmp_path / "late"
    make_bdd(root, n=3, csv_text=head + f"{T0 + 150},12.9,77.5,1.0\n{T0 + 250},12.9,77.5,1.0\n")
    assert BddRecording(root).speed() is not None
    root = tmp_path / "a"
    make_bdd(root, n=2, csv_text=head + f"{T0 + 100},12.9,77.5,1.0\n{T0},12.9,77.5,1.0\n")
    with pytest.raises(TimestampError, match=r"a\.csv: sensor CSV timestamps go backwards at entry 1.*expected monotonically"):
        BddRecording(root)
    root = tmp_path / "b"
    make_bdd(root, n=2, csv_text=head + f"{T0},12.9,77.5,1.0\n{T0},12.9,77.5,1.0\n{T0 + 100},12.91,77.5,2\n")
    rec = BddRecording(root)
    assert rec.report.dropped_duplicate_timestamps == 1 and len(rec.speed()) == 2
    root = tmp_path / "c"
    make_bdd(root, n=2, csv_text=f"time,speed\n{T0},2\n")
    with pytest.raises(CorruptFileError, match="timestamp") as e:
        BddRecording(root)
    assert "c.csv" in str(e.value)
    rec = BddRecording(root, columns={"timestamp": "time"})  # the mapping fixes it
    assert rec.gps() is None and rec.imu() is None and len(rec.speed()) == 1
    assert {"gps", "imu"}.isdisjoint(rec.capabilities) and "speed" in rec.capabilities


def test_paths_outside_the_recording_are_refused(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=2)
    outside = tmp_path / "elsewhere.png"
    cv2.imwrite(str(outside), np.zeros((H, W, 3), np.uint8))
    link = root / "rgb_img" / f"{T0 + 500}.png"
    os.symlink(outside, link)
    with pytest.raises(SourceError, match="outside"):
        BddRecording(root)
    link.unlink()
    os.symlink(root / "rgb_img" / f"{T0}.png", link)  # a link inside the folder is fine
    assert len(BddRecording(root)) == 3
    link.unlink()
    real_csv = root / "r.csv"
    moved = tmp_path / "sensors.csv"
    real_csv.rename(moved)
    os.symlink(moved, real_csv)
    with pytest.raises(SourceError, match="outside"):
        BddRecording(root)


def test_unknown_palette_colours_are_background_and_counted(tmp_path):
    root = tmp_path / "r"
    make_bdd(root, n=1)
    p = next((root / "seg_img").iterdir())
    img = cv2.imread(str(p))
    img[20:22, 0:5] = (0, 255, 0)
    cv2.imwrite(str(p), img)
    rec = BddRecording(root)
    sem = rec.semantic(0)
    assert np.all(sem[20:22, 0:5] == CLASS_ID["background"])
    assert rec.unknown_palette_pixels == 10
    assert any("10 pixels" in n for n in rec.report.notes)


def test_trajectory_is_interpolated_to_the_frames(tmp_path):
    root = tmp_path / "r"
    w = make_bdd(root, n=5, traj_every=2)
    poses = BddRecording(root).poses()
    assert np.array_equal(poses[[0, 2, 4]], w["poses"][[0, 2, 4]])
    assert np.allclose(poses[1], w["poses"][1], atol=1e-12)  # linear x, slerp about z
    assert np.allclose(poses[3], w["poses"][3], atol=1e-12)
    lines = (root / "r_traj.csv").read_text().splitlines()
    (root / "r_traj.csv").write_text("\n".join(lines[:-1]) + "\n")  # last frame now outside
    rec = BddRecording(root)
    assert np.isnan(rec.poses()[4]).all() and any("NaN" in n for n in rec.report.notes)
    (root / "r_traj.csv").write_text("Timestamp,x,y,z,rot\n" + f"{T0},0,0,0,1 0 0\n")
    with pytest.raises(CorruptFileError, match="9"):
        BddRecording(root)


def test_round_trip_of_a_synthetic_recording(tmp_path):
    """Written by the synthetic writer, read back by the bdd reader: frames, timestamps,
    poses and calibration equal the in-memory world exactly."""
    from pipelines.sources.synthetic import WorldConfig, generate
    from pipelines.sources.synthetic.render import Renderer
    from pipelines.sources.synthetic.world import build_world

    cfg = WorldConfig.from_params({"seed": 2, "frames": 4, "width": 64, "height": 48})
    root = generate(cfg, tmp_path)
    rec = BddRecording(root)
    assert rec.source == "bdd" and rec.id == "synth-s0002"
    world = build_world(cfg)
    renderer = Renderer(cfg, world.static, world.traffic, world.ego)
    t_ns = np.array(cfg.frame_times_ms(), np.int64) * 1_000_000
    assert np.array_equal(rec.timestamps_ns, t_ns)
    for i in range(len(rec)):
        fr = renderer.render(i, int(t_ns[i]))
        assert np.array_equal(rec.frame(i), fr.rgb)
        sem = rec.semantic(i)
        assert np.array_equal(sem == CLASS_ID["pedestrian"], fr.semantic == CLASS_ID["pedestrian"])
    assert np.array_equal(rec.poses(), world.ego.camera_poses(t_ns))
    cam = rec.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (cfg.focal_x, cfg.focal_y, cfg.principal_x, cfg.principal_y)
    assert (cam.width, cam.height, cam.bf, cam.dist) == (64, 48, cfg.bf, (0.0,) * 5)
    assert rec.camera_height_m == cfg.camera_height_m and rec.camera_pitch_rad == cfg.camera_pitch_rad
    assert {"gps", "imu", "speed", "disparity", "depth", "semantic", "poses"} <= rec.capabilities
