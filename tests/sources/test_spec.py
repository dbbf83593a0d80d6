"""Recording specs: parsing, round trips, dispatch and containment."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipelines.contracts.errors import SpecError
from pipelines.sources import bdd
from pipelines.sources.cityscapes import CityscapesRecording
from pipelines.sources.kinds import SOURCES
from pipelines.sources.kitti import KittiRecording
from pipelines.sources.spec import RecordingSpec, open_recording, parse_spec
from pipelines.sources.synthetic import recording as synthetic
from pipelines.sources.video import VideoRecording
from tests.sources.test_cityscapes import TWO_CITIES, make_tree
from tests.sources.test_kitti import make_kitti
from tests.sources.test_video import write_calib, write_csv, write_video


@pytest.mark.parametrize(
    "text, kind, path, params, rec_id",
    [
        ("bdd:recs/blr_01", "bdd", "recs/blr_01", {}, None),
        (
            "bdd:recs/blr_01?calib=cam.yaml&col.timestamp=Time",
            "bdd",
            "recs/blr_01",
            {"calib": "cam.yaml", "col.timestamp": "Time"},
            None,
        ),
        (
            "video:drive.mp4?calib=cam.yaml&csv=s.csv&fps=10",
            "video",
            "drive.mp4",
            {"calib": "cam.yaml", "csv": "s.csv", "fps": "10"},
            None,
        ),
        ("kitti:/data/kitti/06", "kitti", "/data/kitti/06", {}, None),
        ("kitti:seq?camera=image_2&id=k06", "kitti", "seq", {"camera": "image_2"}, "k06"),
        ("kitti:my seq?id=my drive 06", "kitti", "my seq", {}, "my drive 06"),
        ("cityscapes:cs?split=val", "cityscapes", "cs", {"split": "val"}, None),
        ("synthetic:seed=3,frames=300", "synthetic", None, {"seed": "3", "frames": "300"}, None),
        (
            "synthetic:?seed=3&frames=300&id=syn3",
            "synthetic",
            None,
            {"seed": "3", "frames": "300"},
            "syn3",
        ),
        ("synthetic:", "synthetic", None, {}, None),
        ("  Video:a%3Fb.mp4?calib=c%26d.yaml  ", "video", "a?b.mp4", {"calib": "c&d.yaml"}, None),
    ],
)
def test_parse_and_round_trip(text, kind, path, params, rec_id):
    spec = parse_spec(text)
    assert (spec.kind, spec.path, spec.params_dict, spec.id) == (kind, path, params, rec_id)
    assert spec.params == tuple(sorted(params.items()))
    assert parse_spec(spec.to_text()) == spec
    assert hash(spec) == hash(parse_spec(spec.to_text()))  # frozen: usable as a key


def test_spec_forms_agree_and_accessors():
    a, b = parse_spec("synthetic:seed=3,frames=300"), parse_spec("synthetic:?frames=300&seed=3")
    assert a == b and a.to_text() == "synthetic:frames=300,seed=3"
    assert a.get("seed") == "3" and a.get("nope", "x") == "x"
    spec = RecordingSpec("kitti", "seq", {"camera": "image_0"}, id="k")
    assert (
        spec.params == (("camera", "image_0"),)
        and spec.to_text() == "kitti:seq?camera=image_0&id=k"
    )


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty recording spec"),
        ("just/a/path.mp4", "expected 'kind:'"),
        ("video:", "needs a path"),
        ("video:x.mp4?hfov=wide", "'hfov=wide' must be a number"),
        ("video:x.mp4?calib=c.yaml&fps=fast", "'fps=fast' must be a number"),
        ("video:x.mp4?calib=c.yaml&fps=-2", "must be a positive number"),
        ("kitti:seq?camera", "is not key=value"),
        ("kitti:seq?camera=", "empty value"),
        ("kitti:seq?camera=a&camera=b", "given twice"),
        ("kitti:seq?lens=x", "unknown parameter 'lens' for kitti"),
        ("kitti:seq?col.timestamp=T", "apply to bdd and video only"),
        ("bdd:d?col.lattitude=Lat", "unknown logical column 'lattitude'"),
        ("kitti:seq?id=../x", "id '../x' must be a file name"),
        ("kitti:seq?id=..", "id '..' must be a file name"),
        ("synthetic:path?seed=3", "takes no path"),
    ],
)
def test_malformed_specs(text, match):
    with pytest.raises(SpecError, match=match) as e:
        parse_spec(text)
    assert "accepted forms" in str(e.value)


def test_unknown_kind_lists_known_kinds():
    with pytest.raises(SpecError, match="unknown recording kind 'lidar'") as e:
        parse_spec("lidar:/data/x")
    for kind in SOURCES:
        assert kind in str(e.value)
    assert set(SOURCES) == {"bdd", "video", "kitti", "cityscapes", "camvid", "synthetic"}
    with pytest.raises(SpecError, match="unknown recording kind"):
        open_recording(RecordingSpec("lidar", "x"))
    with pytest.raises(SpecError, match="inconsistent RecordingSpec"):
        open_recording(RecordingSpec("synthetic", "some/path"))


def test_open_readers_relative_to_base_dir(tmp_path):
    make_kitti(tmp_path / "seq")
    rec = open_recording("kitti:seq?id=k", base_dir=tmp_path)
    assert isinstance(rec, KittiRecording) and rec.id == "k" and len(rec) == 5
    make_tree(tmp_path / "cs", TWO_CITIES)
    rec = open_recording(parse_spec("cityscapes:cs?split=val&city=bonn"), base_dir=tmp_path)
    assert isinstance(rec, CityscapesRecording) and len(rec) == 2
    vdir = tmp_path / "drive"
    vdir.mkdir()
    write_video(vdir / "v.avi", n=10)
    write_calib(vdir / "cam.yaml")
    (vdir / "sensors").mkdir()
    write_csv(vdir / "sensors" / "s.csv", [[0, 1.0], [100, 2.0]], ["Time", "speed"])
    rec = open_recording(
        "video:drive/v.avi?calib=cam.yaml&csv=sensors/s.csv&fps=5&col.timestamp=Time",
        base_dir=tmp_path,
    )
    assert isinstance(rec, VideoRecording) and len(rec) == 5 and rec.id == "v"
    assert rec.speed().speed.tolist() == [1.0, 2.0]
    rec = open_recording(
        f"video:{vdir / 'v.avi'}?calib={vdir / 'cam.yaml'}"
    )  # absolute: used as given
    assert len(rec) == 10


def test_param_escaping_its_folder_is_refused(tmp_path):
    vdir = tmp_path / "drive"
    vdir.mkdir()
    write_video(vdir / "v.avi", n=3)
    write_calib(tmp_path / "outside.yaml")
    with pytest.raises(
        SpecError, match="parameter 'calib=../outside.yaml'.*outside the recording folder"
    ):
        open_recording("video:drive/v.avi?calib=../outside.yaml", base_dir=tmp_path)
    (vdir / "link.yaml").symlink_to(tmp_path / "outside.yaml")
    with pytest.raises(SpecError, match="parameter 'calib=link.yaml'"):
        open_recording("video:drive/v.avi?calib=link.yaml", base_dir=tmp_path)
    write_csv(tmp_path / "s.csv", [[0]], ["timestamp"])
    (vdir / "sub").mkdir()
    write_calib(vdir / "sub" / "cam.yaml")
    with pytest.raises(SpecError, match="parameter 'csv=sub/../../s.csv'"):
        open_recording(
            "video:drive/v.avi?calib=sub/cam.yaml&csv=sub/../../s.csv", base_dir=tmp_path
        )
    # a link that stays inside the folder is fine
    (vdir / "inner.yaml").symlink_to(vdir / "sub" / "cam.yaml")
    assert len(open_recording("video:drive/v.avi?calib=inner.yaml", base_dir=tmp_path)) == 3


def test_bdd_and_synthetic_dispatch(tmp_path, monkeypatch):
    calls = {}

    class FakeBdd:
        def __init__(self, root, calib=None, columns=None, rec_id=None):
            calls["bdd"] = (root, calib, columns, rec_id)

    def fake_open_synthetic(params, cache_dir, rec_id=None):
        calls["synthetic"] = (params, cache_dir, rec_id)
        return "synthetic-recording"

    monkeypatch.setattr(bdd, "BddRecording", FakeBdd)
    monkeypatch.setattr(synthetic, "open_synthetic", fake_open_synthetic)
    (tmp_path / "blr").mkdir()
    (tmp_path / "blr" / "cam.yaml").write_text("x")
    open_recording("bdd:blr?calib=cam.yaml&col.latitude=Lat&id=b1", base_dir=tmp_path)
    root, calib, columns, rec_id = calls["bdd"]
    assert root == tmp_path / "blr" and calib == (tmp_path / "blr" / "cam.yaml").resolve()
    assert columns == {"latitude": "Lat"} and rec_id == "b1"
    with pytest.raises(SpecError, match="calib=../x.yaml"):
        open_recording("bdd:blr?calib=../x.yaml", base_dir=tmp_path)
    out = open_recording("synthetic:seed=3,frames=300,noise=0.5,name=town,id=s3", base_dir=tmp_path)
    assert out == "synthetic-recording"
    params, cache, rec_id = calls["synthetic"]
    assert (
        params == {"seed": "3", "frames": "300", "noise": "0.5", "name": "town"} and rec_id == "s3"
    )
    assert cache == tmp_path / ".d3nav_cache"
    open_recording("synthetic:seed=1", cache_dir=tmp_path / "c")
    assert calls["synthetic"][1] == Path(tmp_path / "c")
