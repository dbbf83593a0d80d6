"""The ``camvid`` source (SegNet's 11-class CamVid layout): drives, timing, the class map,
instances from connected components, the ignored unlabelled pixels, and bad folders."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import (
    CorruptFileError,
    FrameSizeError,
    MissingFileError,
    SourceError,
)
from pipelines.sources.base import CAP_INSTANCE, CAP_SEMANTIC
from pipelines.sources.camvid import CamVidRecording
from pipelines.sources.spec import open_recording
from tests.conftest import SHARED_DATA

W, H = 64, 48


def label_image() -> np.ndarray:
    """Road below, sky above, two separate cars, a pedestrian, a bicyclist and unlabelled pixels."""
    ids = np.full((H, W), 3, np.uint8)  # road
    ids[:12] = 0  # sky
    ids[20:30, 5:15] = 8  # car 1
    ids[20:30, 40:50] = 8  # car 2 (not touching car 1)
    ids[25:40, 25:28] = 9  # pedestrian
    ids[35:45, 55:60] = 10  # bicyclist
    ids[12:16, :] = 11  # unlabelled
    return ids


def write_tree(root: Path, drives=(("0001TP", (6720, 6690, 6750)), ("0006R0", (930, 960))), split="train") -> Path:
    (root / split).mkdir(parents=True, exist_ok=True)
    (root / f"{split}annot").mkdir(exist_ok=True)
    for prefix, numbers in drives:
        for n in numbers:
            img = np.full((H, W, 3), (n // 30) % 200, np.uint8)
            cv2.imwrite(str(root / split / f"{prefix}_{n:06d}.png"), img)
            cv2.imwrite(str(root / f"{split}annot" / f"{prefix}_{n:06d}.png"), label_image())
    return root


def test_one_drive_per_recording_ordered_and_timed_by_frame_number(tmp_path):
    root = write_tree(tmp_path / "camvid")
    rec = CamVidRecording(root, "train", seq="0001TP")
    assert rec.id == "camvid_train_0001TP" and len(rec) == 3
    assert [p.name for p in rec.files() if p.parent.name == "train"] == [
        "0001TP_006690.png", "0001TP_006720.png", "0001TP_006750.png"]
    assert rec.timestamps_ns.tolist() == [0, 1_000_000_000, 2_000_000_000]  # 30 video frames apart: 1 Hz
    assert rec.frame(0).shape == (H, W, 3) and rec.capabilities == {CAP_SEMANTIC, CAP_INSTANCE}
    assert rec.calibration["intrinsics"]["source"] == "prior" and rec.camera.cx == pytest.approx((W - 1) / 2)
    with pytest.raises(SourceError, match="holds 2 drives \\(0001TP, 0006R0\\); choose one with seq=PREFIX"):
        CamVidRecording(root, "train")
    with pytest.raises(MissingFileError, match="no frames of drive 'nope'; drives present: 0001TP, 0006R0"):
        CamVidRecording(root, "train", seq="nope")
    spec = open_recording(f"camvid:{root}?split=train&seq=0006R0&id=r0", cache_dir=tmp_path / "c")
    assert spec.id == "r0" and len(spec) == 2
    with pytest.raises(SourceError, match="camvid needs split=NAME"):
        open_recording(f"camvid:{root}?seq=0006R0", cache_dir=tmp_path / "c")


def test_labels_map_to_d3nav_classes_and_unlabelled_is_ignored(tmp_path):
    from autolabel.segmentation.metrics import SegmentationMeter
    from autolabel.segmentation.truth import read_truth

    rec = CamVidRecording(write_tree(tmp_path / "camvid"), "train", seq="0001TP")
    sem, ids = rec.semantic(0), label_image()
    assert (sem[ids == 8] == CLASS_ID["vehicle"]).all() and (sem[ids == 10] == CLASS_ID["two_wheeler"]).all()
    assert (sem[ids == 9] == CLASS_ID["pedestrian"]).all() and (sem[ids == 3] == CLASS_ID["road"]).all()
    assert (sem[ids == 11] == CLASS_ID["background"]).all() and (~rec.semantic_valid(0) == (ids == 11)).all()
    inst, classes = rec.instances(0), rec.instance_classes(0)
    assert sorted(classes.values()) == sorted([CLASS_ID["vehicle"]] * 2 + [CLASS_ID["two_wheeler"],
                                                                          CLASS_ID["pedestrian"]])
    assert set(np.unique(inst)) == {0, *classes} and len(np.unique(inst[ids == 8])) == 2
    # the pixel metric skips unlabelled pixels: a "vehicle" painted over them costs nothing
    t = read_truth(rec, [0])[0]
    pred = t.semantic.copy()
    pred[ids == 11] = CLASS_ID["vehicle"]
    m = SegmentationMeter()
    m.update_semantic(pred, t.semantic, t.valid)
    assert m.pixel_iou()["vehicle"] == 1.0
    plain = SegmentationMeter()
    plain.update_semantic(pred, t.semantic)
    assert plain.pixel_iou()["vehicle"] < 0.5


def test_bad_camvid_folders_are_named(tmp_path):
    root = write_tree(tmp_path / "a")
    (root / "trainannot" / "0001TP_006720.png").unlink()
    with pytest.raises(MissingFileError, match="0001TP_006720.png.*label file of frame 0001TP_006720.png not found"):
        CamVidRecording(root, "train", seq="0001TP")
    root = write_tree(tmp_path / "b")
    (root / "train" / "0001TP_006750.png").unlink()
    with pytest.raises(MissingFileError, match="frame of label 0001TP_006750.png not found"):
        CamVidRecording(root, "train", seq="0001TP")
    root = write_tree(tmp_path / "c")
    cv2.imwrite(str(root / "trainannot" / "0001TP_006720.png"), np.zeros((H // 2, W), np.uint8))
    rec = CamVidRecording(root, "train", seq="0001TP")
    with pytest.raises(FrameSizeError, match="0001TP_006720.png.*is 64x24; expected 64x48"):
        rec.semantic(1)
    root = write_tree(tmp_path / "d")
    bad = label_image()
    bad[0, 0] = 12
    cv2.imwrite(str(root / "trainannot" / "0001TP_006690.png"), bad)
    with pytest.raises(CorruptFileError, match="0001TP_006690.png.*class ids \\[12\\] outside 0-11"):
        CamVidRecording(root, "train", seq="0001TP").semantic(0)
    (tmp_path / "e" / "val").mkdir(parents=True)
    (tmp_path / "e" / "valannot").mkdir()
    with pytest.raises(MissingFileError, match="no frames .*the split is empty"):
        CamVidRecording(tmp_path / "e", "val")
    with pytest.raises(MissingFileError, match="split folder for the frames not found; splits present: val"):
        CamVidRecording(tmp_path / "e", "test")
    with pytest.raises(MissingFileError, match="expected a CamVid folder"):
        CamVidRecording(tmp_path / "nowhere", "train")
    (tmp_path / "f" / "train").mkdir(parents=True)
    (tmp_path / "f" / "trainannot").mkdir()
    (tmp_path / "f" / "train" / "frame.png").write_bytes(b"x")
    with pytest.raises(SourceError, match="frame.png: file name is not <prefix>_<frame number>"):
        CamVidRecording(tmp_path / "f", "train")


@pytest.mark.skipif(not (SHARED_DATA / "camvid").exists(), reason=f"{SHARED_DATA / 'camvid'} absent")
def test_the_shared_camvid_sample(tmp_path):
    val = open_recording(f"camvid:{SHARED_DATA / 'camvid'}?split=val", cache_dir=tmp_path)
    assert val.id == "camvid_val_0016E5" and len(val) == 101 and val.frame(0).shape == (360, 480, 3)
    # val's frame numbers step by 2 of the 30 Hz video: 15 Hz
    assert np.allclose(np.diff(val.timestamps_ns), 1e9 / 15, atol=1)
    sem = val.semantic(0)
    assert (sem == CLASS_ID["vehicle"]).any() and (sem == CLASS_ID["road"]).mean() > 0.2
    assert val.semantic_valid(0).mean() > 0.9 and len(val.instance_classes(0)) > 0
    train = open_recording(f"camvid:{SHARED_DATA / 'camvid'}?split=train&seq=0016E5", cache_dir=tmp_path)
    assert len(train) == 204 and not set(train.files()) & set(val.files())
