"""The ``cityscapes`` source (Cityscapes / IDD layout): the shared sample and trees written here."""

from __future__ import annotations

import json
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
)
from pipelines.sources import cityscapes
from pipelines.sources.base import CAP_INSTANCE, CAP_SEMANTIC
from pipelines.sources.cityscapes import CityscapesRecording

W, H = 32, 16
# Every Cityscapes id the brief maps, and a few that must fall to background.
EXPECTED = {
    7: "road",
    8: "footpath",
    11: "building",
    12: "building",
    13: "building",
    17: "pole",
    19: "pole",
    20: "pole",
    21: "vegetation",
    22: "vegetation",
    23: "sky",
    24: "pedestrian",
    25: "pedestrian",
    26: "vehicle",
    27: "vehicle",
    28: "vehicle",
    29: "vehicle",
    30: "vehicle",
    31: "vehicle",
    32: "two_wheeler",
    33: "two_wheeler",
    0: "background",
    1: "background",
    6: "background",
    9: "background",
    14: "background",
    15: "background",
    18: "background",
}
LABEL_IDS = np.array(sorted(EXPECTED), dtype=np.uint8)


def make_tree(
    root: Path,
    frames: dict[str, list[str]],
    split: str = "val",
    *,
    labels: str = "cityscapes",
    camera: bool = False,
) -> Path:
    """Cityscapes-layout tree; frame k of the whole tree has colour value 20*k."""
    sem_suffix, inst_suffix = cityscapes.LABEL_FILES[labels]
    k = 0
    for city, names in frames.items():
        for sub in ("leftImg8bit", "gtFine", "camera"):
            (root / sub / split / city).mkdir(parents=True, exist_ok=True)
        for name in names:
            img = np.full((H, W, 3), 20 * k, np.uint8)
            img[..., 2] = 250
            cv2.imwrite(str(root / "leftImg8bit" / split / city / f"{name}_leftImg8bit.png"), img)
            sem = np.resize(LABEL_IDS, H * W).reshape(H, W)
            cv2.imwrite(str(root / "gtFine" / split / city / f"{name}{sem_suffix}"), sem)
            inst = np.full((H, W), 7, np.uint16)  # road (stuff)
            inst[0:4, 0:4] = 26001
            inst[4:8, 0:4] = 26002
            inst[8:12, 0:4] = 24000
            inst[12:16, 0:4] = 26  # a crowd region: class id only, no instance
            cv2.imwrite(str(root / "gtFine" / split / city / f"{name}{inst_suffix}"), inst)
            if camera:
                doc = {
                    "extrinsic": {
                        "baseline": 0.2,
                        "pitch": 0.04,
                        "roll": 0.0,
                        "x": 1.7,
                        "y": 0.1,
                        "yaw": 0.0,
                        "z": 1.25,
                    },
                    "intrinsic": {"fx": 2000.0, "fy": 2004.0, "u0": 1023.5, "v0": 511.5},
                }
                (root / "camera" / split / city / f"{name}_camera.json").write_text(json.dumps(doc))
            k += 1
    return root


TWO_CITIES = {
    "bonn": ["bonn_000000_000019", "bonn_000001_000019"],
    "aachen": ["aachen_000000_000019"],
}


def test_cityscapes_shared_sample(cityscapes_sample):
    rec = CityscapesRecording(cityscapes_sample)
    assert len(rec) == 1 and rec.source == "cityscapes" and rec.split == "val"
    img = rec.frame(0)
    assert img.shape == (128, 256, 3) and img.dtype == np.uint8
    assert rec.capabilities == frozenset({CAP_SEMANTIC, CAP_INSTANCE})
    sem = rec.semantic(0)
    assert sem.shape == (128, 256) and sem.dtype == np.uint8
    present = set(np.unique(sem).tolist())
    assert {
        CLASS_ID["road"],
        CLASS_ID["vehicle"],
        CLASS_ID["pedestrian"],
        CLASS_ID["sky"],
    } <= present
    ids = rec.instances(0)
    assert ids.dtype == np.uint16 and ids.shape == (128, 256)
    classes = rec.instance_classes(0)
    assert sorted(classes) == sorted(set(np.unique(ids).tolist()) - {0})
    n_ped = sum(c == CLASS_ID["pedestrian"] for c in classes.values())
    n_car = sum(c == CLASS_ID["vehicle"] for c in classes.values())
    assert n_ped == 4 and n_car == 3  # raw 24000-24003 and 26000-26002
    # every instance pixel lies on its class in the semantic map
    for k, c in classes.items():
        assert np.mean(sem[ids == k] == c) > 0.99
    # no camera json in the sample: Cityscapes default scaled by 1/8, with a note
    assert rec.camera.fx == pytest.approx(2262.52 / 8) and (
        rec.camera.width,
        rec.camera.height,
    ) == (256, 128)
    assert any("default intrinsics" in n for n in rec.report.notes)


def test_cityscapes_round_trip(tmp_path):
    rec = CityscapesRecording(make_tree(tmp_path / "cs", TWO_CITIES, camera=True), rec_id="cs_val")
    assert rec.id == "cs_val" and len(rec) == 3
    np.testing.assert_array_equal(rec.timestamps_ns, [0, 1_000_000_000, 2_000_000_000])
    # sorted by name: aachen first, although it was written last (value 40)
    assert rec.frame(0)[0, 0].tolist() == [250, 40, 40] and rec.frame(1)[0, 0].tolist() == [
        250,
        0,
        0,
    ]
    sem = rec.semantic(0)
    raw = np.resize(LABEL_IDS, H * W).reshape(H, W)
    for label_id, name in EXPECTED.items():
        assert (sem[raw == label_id] == CLASS_ID[name]).all(), label_id
    ids = rec.instances(2)
    assert (
        ids[0, 0] == 2 and ids[4, 0] == 3 and ids[8, 0] == 1 and ids[12, 0] == 0 and ids[0, 10] == 0
    )
    assert rec.instance_classes(2) == {
        1: CLASS_ID["pedestrian"],
        2: CLASS_ID["vehicle"],
        3: CLASS_ID["vehicle"],
    }
    cam = rec.camera  # from the json, scaled from 2048x1024 to 32x16
    assert cam.fx == pytest.approx(2000.0 / 64) and cam.fy == pytest.approx(2004.0 / 64)
    assert cam.cx == pytest.approx((1023.5 + 0.5) / 64 - 0.5) and cam.bf == pytest.approx(
        0.2 * 2000.0 / 64
    )
    assert rec.camera_height_m == 1.25 and rec.camera_pitch_rad == 0.04
    assert len(rec.files()) == 3 * 4
    only_bonn = CityscapesRecording(tmp_path / "cs", city="bonn")
    assert len(only_bonn) == 2 and only_bonn.id == "cs_val_bonn"


def test_cityscapes_label_map_override(tmp_path, monkeypatch):
    root = make_tree(tmp_path / "cs", {"bonn": ["bonn_000000_000019"]})
    raw = np.resize(LABEL_IDS, H * W).reshape(H, W)
    rec = CityscapesRecording(root, label_map={7: CLASS_ID["footpath"]})
    sem = rec.semantic(0)
    assert (sem[raw == 7] == CLASS_ID["footpath"]).all() and (sem[raw == 26] == 0).all()
    monkeypatch.setitem(cityscapes.CITYSCAPES_TO_D3NAV, 22, CLASS_ID["road"])  # terrain as road
    sem = CityscapesRecording(root).semantic(0)
    assert (sem[raw == 22] == CLASS_ID["road"]).all()


def test_idd_level3_labels(tmp_path):
    root = make_tree(tmp_path / "idd", {"201": ["frame0001"]}, split="train", labels="idd")
    rec = CityscapesRecording(root)
    assert rec.label_set == "idd" and CAP_SEMANTIC in rec.capabilities
    sem = rec.semantic(0)
    raw = np.resize(LABEL_IDS, H * W).reshape(H, W)
    assert (sem[raw == 8] == CLASS_ID["vehicle"]).all()  # autorickshaw
    assert (sem[raw == 13] == CLASS_ID["footpath"]).all()  # curb
    assert (sem[raw == 0] == CLASS_ID["road"]).all()


def test_cityscapes_missing_empty_and_splits(tmp_path):
    with pytest.raises(MissingFileError, match="leftImg8bit"):
        CityscapesRecording(tmp_path / "nothing")
    (tmp_path / "empty" / "leftImg8bit").mkdir(parents=True)
    with pytest.raises(MissingFileError, match="empty"):
        CityscapesRecording(tmp_path / "empty")
    (tmp_path / "empty" / "leftImg8bit" / "val" / "bonn").mkdir(parents=True)
    with pytest.raises(MissingFileError, match="no \\*_leftImg8bit.png"):
        CityscapesRecording(tmp_path / "empty")
    root = make_tree(tmp_path / "two", {"bonn": ["bonn_1"]})
    make_tree(root, {"bonn": ["bonn_2"]}, split="train")
    with pytest.raises(SourceError, match="several splits"):
        CityscapesRecording(root)
    assert len(CityscapesRecording(root, split="train")) == 1
    with pytest.raises(MissingFileError, match="split not found"):
        CityscapesRecording(root, split="test")
    with pytest.raises(MissingFileError, match="city not found"):
        CityscapesRecording(root, split="val", city="paris")


def test_cityscapes_corrupt_and_inconsistent(tmp_path):
    root = make_tree(tmp_path / "a", TWO_CITIES)
    (root / "leftImg8bit" / "val" / "bonn" / "bonn_000001_000019_leftImg8bit.png").write_bytes(
        b"junk"
    )
    with pytest.raises(CorruptFileError, match="bonn_000001_000019_leftImg8bit.png"):
        CityscapesRecording(root)
    root = make_tree(tmp_path / "b", TWO_CITIES)
    cv2.imwrite(
        str(root / "leftImg8bit" / "val" / "bonn" / "bonn_000000_000019_leftImg8bit.png"),
        np.zeros((H, W + 1, 3), np.uint8),
    )
    with pytest.raises(FrameSizeError, match="33x16; expected 32x16"):
        CityscapesRecording(root)
    root = make_tree(tmp_path / "c", TWO_CITIES)
    cv2.imwrite(
        str(root / "gtFine" / "val" / "bonn" / "bonn_000000_000019_gtFine_labelIds.png"),
        np.zeros((H // 2, W), np.uint8),
    )
    with pytest.raises(FrameSizeError, match="labelIds.png"):
        CityscapesRecording(root)
    root = make_tree(tmp_path / "d", TWO_CITIES)
    p = root / "gtFine" / "val" / "aachen" / "aachen_000000_000019_gtFine_instanceIds.png"
    p.write_bytes(p.read_bytes()[:60])
    rec = CityscapesRecording(root)
    with pytest.raises(CorruptFileError, match="instanceIds.png"):
        rec.instances(0)
    root = make_tree(tmp_path / "e", TWO_CITIES, camera=True)
    (root / "camera" / "val" / "bonn" / "bonn_000000_000019_camera.json").write_text(
        '{"intrinsic": {"fx": 1}}'
    )
    with pytest.raises(CalibrationError, match="intrinsic.fy"):
        CityscapesRecording(root)


def test_cityscapes_partial_labels(tmp_path):
    root = make_tree(tmp_path / "cs", TWO_CITIES)
    (root / "gtFine" / "val" / "bonn" / "bonn_000001_000019_gtFine_labelIds.png").unlink()
    rec = CityscapesRecording(root)
    assert CAP_SEMANTIC not in rec.capabilities and CAP_INSTANCE in rec.capabilities
    assert rec.semantic(2) is None and rec.semantic(0) is not None
    assert any("1 of 3 frames" in n for n in rec.report.notes)
    # no labelIds at all, instanceIds kept: the instances are still read (the label set was
    # told by the semantic files alone, and none meant "no labels")
    for p in root.rglob("*_gtFine_labelIds.png"):
        p.unlink()
    rec = CityscapesRecording(root)
    assert rec.label_set == "cityscapes" and rec.capabilities == {CAP_INSTANCE}
    assert rec.semantic(0) is None and rec.instances(0) is not None and rec.instances(0).max() > 0
