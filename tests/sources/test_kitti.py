"""The ``kitti`` source: the shared sequence 06 sample and small sequences written here."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.contracts.errors import (
    CalibrationError,
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
    SourceError,
    TimestampError,
)
from pipelines.sources.base import CAP_POSES, CAP_STEREO
from pipelines.sources.kitti import KittiRecording

W, H = 20, 10
FX, CX, CY, BASE = 100.0, 9.5, 4.5, 0.5
P0 = [FX, 0, CX, 0, 0, FX, CY, 0, 0, 0, 1, 0]
P1 = [FX, 0, CX, -FX * BASE, 0, FX, CY, 0, 0, 0, 1, 0]
P2 = [FX, 0, CX, FX * 0.06, 0, FX, CY, 0, 0, 0, 1, 0]
P3 = [FX, 0, CX, -FX * 0.48, 0, FX, CY, 0, 0, 0, 1, 0]


def _row(v) -> str:
    return " ".join(f"{x:.12e}" for x in v)


def make_kitti(
    root: Path,
    n: int = 5,
    *,
    left: str = "image_0",
    right: str | None = "image_1",
    labels: bool = True,
    times: list[float] | None = None,
    poses: int | None = None,
) -> Path:
    """A tiny KITTI sequence: grey frames of value 10*i, calib, times, poses."""
    for folder, offset in ((left, 0), (right, 1)):
        if folder is None:
            continue
        (root / folder).mkdir(parents=True)
        for i in range(n):
            img = np.full((H, W), 10 * i + offset, np.uint8)
            if folder == "image_2":
                img = np.dstack([img, img + 1, img + 2])  # BGR on disk
            cv2.imwrite(str(root / folder / f"{i:06d}.png"), img)
    rows = [P0, P1, P2, P3]
    text = "\n".join((f"P{k}: " if labels else "") + _row(r) for k, r in enumerate(rows))
    (root / "calib.txt").write_text(text + "\n")
    ts = [0.1 * i for i in range(n)] if times is None else times
    (root / "times.txt").write_text("\n".join(f"{t:.6e}" for t in ts) + "\n")
    m = n if poses is None else poses
    pose_rows = []
    for i in range(m):
        T = np.eye(4)[:3]
        T[2, 3] = 0.8 * i
        pose_rows.append(_row(T.ravel()))
    (root / "poses.txt").write_text("\n".join(pose_rows))
    return root


def test_kitti06_shared_sample(kitti06):
    rec = KittiRecording(kitti06)
    assert len(rec) == 51 and rec.source == "kitti" and rec.id == "kitti06"
    assert rec.camera_folder == "image_l"
    cam = rec.camera
    assert (cam.width, cam.height) == (1226, 370)
    assert cam.fx == pytest.approx(707.0912) and cam.cx == pytest.approx(601.8873)
    assert cam.bf == pytest.approx(379.8145)  # -P1[0, 3]
    poses = rec.poses()
    assert poses.shape == (51, 3, 4) and poses.dtype == np.float64
    np.testing.assert_allclose(poses[0], np.eye(4)[:3], atol=1e-9)
    t = rec.timestamps_ns
    assert t.dtype == np.int64 and t[0] == 0 and t[1] == 104_498_900 and np.all(np.diff(t) > 0)
    img = rec.frame(50)
    assert img.shape == (370, 1226, 3) and img.dtype == np.uint8
    assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])
    assert rec.capabilities == frozenset({CAP_POSES}) and rec.right_frame(0) is None
    assert len(rec.files()) == 51 + 3 and rec.camera_height_m == 1.65


@pytest.mark.parametrize(
    "labels, left, right", [(True, "image_0", "image_1"), (False, "image_l", "image_r")]
)
def test_kitti_round_trip_stereo(tmp_path, labels, left, right):
    rec = KittiRecording(make_kitti(tmp_path / "seq", labels=labels, left=left, right=right))
    assert rec.camera_folder == left
    assert len(rec) == 5 and rec.capabilities == frozenset({CAP_POSES, CAP_STEREO})
    for i, img in rec.frames():
        assert img.shape == (H, W, 3) and (img == 10 * i).all()
        assert (rec.right_frame(i) == 10 * i + 1).all()
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(5) * 100_000_000)
    assert rec.camera.bf == pytest.approx(FX * BASE)
    assert rec.poses()[3, 2, 3] == pytest.approx(2.4)


def test_kitti_calibration_withheld_assumes_a_camera(tmp_path, caplog):
    import logging

    from pipelines.sources.camera_prior import prior_camera
    from pipelines.sources.spec import open_recording

    root = make_kitti(tmp_path / "seq")
    with caplog.at_level(logging.WARNING):
        rec = open_recording(f"kitti:{root}?calib=auto", cache_dir=tmp_path / "c")
    assert rec.camera == prior_camera(W, H) and rec.camera.bf is None
    assert rec.calibration["intrinsics"]["source"] == "prior" and "calib=auto" in caplog.text
    assert rec.capabilities == frozenset({CAP_POSES}) and rec.right_frame(0) is None  # no stereo without calib
    assert rec.poses()[3, 2, 3] == pytest.approx(2.4)  # poses and timing as before
    assert KittiRecording(root).calibration["intrinsics"]["source"] == "file"
    with pytest.raises(SourceError, match="calib='maybe': expected 'file'"):
        KittiRecording(root, calib="maybe")


def test_kitti_colour_camera_moves_poses(tmp_path):
    root = make_kitti(tmp_path / "seq", left="image_2", right="image_3")
    rec = KittiRecording(root, rec_id="colour")
    assert rec.id == "colour" and rec.camera_folder == "image_2"
    img = rec.frame(1)
    assert img[0, 0].tolist() == [12, 11, 10]  # RGB from BGR on disk
    assert rec.camera.bf == pytest.approx(FX * (0.06 + 0.48))
    # P2 puts camera 2 at x = -0.06 m in camera-0 coordinates
    assert rec.poses()[0, 0, 3] == pytest.approx(-0.06)
    with pytest.raises(SourceError, match="camera 'image_9' unknown"):
        KittiRecording(root, camera="image_9")


def test_kitti_without_times_assumes_10hz(tmp_path, caplog):
    root = make_kitti(tmp_path / "seq", right=None)
    (root / "times.txt").unlink()
    with caplog.at_level(logging.WARNING):
        rec = KittiRecording(root)
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(5) * 100_000_000)
    assert "assuming 10 Hz" in caplog.text and rec.report.notes
    assert CAP_STEREO not in rec.capabilities


def test_kitti_duplicate_and_backward_times(tmp_path):
    root = make_kitti(tmp_path / "dup", times=[0.0, 0.1, 0.1, 0.3, 0.4])
    rec = KittiRecording(root)
    assert len(rec) == 4 and rec.report.dropped_duplicate_timestamps == 1
    assert (rec.frame(2) == 30).all() and rec.poses().shape == (4, 3, 4)
    assert (rec.right_frame(2) == 31).all()
    root = make_kitti(tmp_path / "back", times=[0.0, 0.2, 0.1, 0.3, 0.4])
    with pytest.raises(TimestampError, match="times.txt.*go backwards"):
        KittiRecording(root)


def test_kitti_count_mismatches_name_files_and_counts(tmp_path):
    root = make_kitti(tmp_path / "t", times=[0.0, 0.1, 0.2])
    with pytest.raises(TimestampError, match=r"times.txt: 3 timestamps but 5 images"):
        KittiRecording(root)
    root = make_kitti(tmp_path / "p", poses=4)
    with pytest.raises(CorruptFileError, match=r"poses.txt: 4 poses but 5 images"):
        KittiRecording(root)
    root = make_kitti(tmp_path / "r")
    (root / "image_1" / "000004.png").unlink()
    with pytest.raises(CorruptFileError, match="image_1"):
        KittiRecording(root)


def test_kitti_missing_and_empty(tmp_path):
    with pytest.raises(MissingFileError, match="not found"):
        KittiRecording(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingFileError, match="image_0/"):
        KittiRecording(tmp_path / "empty")
    (tmp_path / "empty" / "image_0").mkdir()
    with pytest.raises(MissingFileError, match="image_0"):
        KittiRecording(tmp_path / "empty", camera="image_0")
    root = make_kitti(tmp_path / "nocalib")
    (root / "calib.txt").unlink()
    with pytest.raises(MissingFileError, match="calib.txt"):
        KittiRecording(root)


def test_kitti_bad_calibration(tmp_path):
    root = make_kitti(tmp_path / "seq")
    (root / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(CalibrationError, match="calib.txt: line 1: expected 12 numbers"):
        KittiRecording(root)
    (root / "calib.txt").write_text("P1: " + _row(P1) + "\n")
    with pytest.raises(CalibrationError, match="no P0 row"):
        KittiRecording(root)


def test_kitti_corrupt_png(tmp_path):
    root = make_kitti(tmp_path / "garbage")
    (root / "image_0" / "000002.png").write_bytes(b"not a png at all, just text")
    with pytest.raises(CorruptFileError, match="000002.png"):
        KittiRecording(root)  # bad header: found at open without decoding
    root = make_kitti(tmp_path / "truncated")
    p = root / "image_0" / "000003.png"
    p.write_bytes(p.read_bytes()[:40])  # header intact, data cut
    rec = KittiRecording(root)
    with pytest.raises(CorruptFileError, match="000003.png.*cannot decode"):
        rec.frame(3)


def test_kitti_inconsistent_frame_size(tmp_path):
    root = make_kitti(tmp_path / "seq")
    cv2.imwrite(str(root / "image_0" / "000001.png"), np.zeros((H + 2, W), np.uint8))
    with pytest.raises(FrameSizeError, match=r"000001.png: frame is 20x12; expected 20x10"):
        KittiRecording(root)


def test_kitti_refuses_symlink_escaping_the_folder(tmp_path):
    root = make_kitti(tmp_path / "seq", right=None)
    outside = tmp_path / "elsewhere.png"
    cv2.imwrite(str(outside), np.zeros((H, W), np.uint8))
    (root / "image_0" / "000005.png").symlink_to(outside)
    (root / "times.txt").unlink()
    (root / "poses.txt").unlink()
    with pytest.raises(SourceError, match="outside the recording folder"):
        KittiRecording(root)
