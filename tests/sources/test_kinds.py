"""The table of source kinds: each reader's declaration is all the spec parser needs."""

from __future__ import annotations

import pytest

from pipelines.contracts.errors import SpecError
from pipelines.sources import kinds
from pipelines.sources.base import SourceKind
from pipelines.sources.kinds import SOURCES, source_kind, source_kinds
from pipelines.sources.spec import open_recording, parse_spec


def test_every_reader_declares_its_kind():
    table = source_kinds()
    assert list(table) == ["bdd", "video", "kitti", "cityscapes", "camvid", "synthetic"]
    assert [m.KIND for m in kinds.READERS] == list(table.values())
    assert SOURCES == {name: k.help for name, k in table.items()}
    for name, kind in table.items():
        assert source_kind(name) is kind and kind.name == name and kind.form.startswith(name + ":")
        assert kind.words and kind.help
    assert [n for n, k in table.items() if k.licence is None] == ["bdd", "video"]  # the user's own
    assert [n for n, k in table.items() if k.citation] == ["kitti", "cityscapes", "camvid"]
    with pytest.raises(SpecError, match="unknown recording kind 'lidar'; known kinds: bdd, "):
        source_kind("lidar")


def test_a_new_kind_is_parsed_and_opened_from_its_declaration(tmp_path, monkeypatch):
    opened = {}

    def open_toy(spec, path, cache_dir):
        opened.update(spec=spec, path=path, cache_dir=cache_dir)
        return "toy-recording"

    toy = SourceKind(
        name="toy", help="a toy", form="toy:DIR[?n=2]", words="toy recordings",
        params={"n": "positive", "mode": "str"}, required=("n",), open=open_toy,
    )
    monkeypatch.setitem(kinds.KINDS, "toy", toy)
    spec = parse_spec("toy:recs/a?n=2&id=t1")
    assert (spec.kind, spec.path, spec.params_dict, spec.id) == ("toy", "recs/a", {"n": "2"}, "t1")
    assert open_recording(spec, base_dir=tmp_path) == "toy-recording"
    assert opened["path"] == tmp_path / "recs" / "a" and opened["cache_dir"] == tmp_path / ".d3nav_cache"
    with pytest.raises(SpecError, match="'n=0' must be a positive number"):
        parse_spec("toy:a?n=0")
    with pytest.raises(SpecError, match=r"unknown parameter 'x' for toy \(accepted: mode, n, id\)"):
        parse_spec("toy:a?n=1&x=1")
    with pytest.raises(SpecError, match="toy needs the parameter 'n='"):
        parse_spec("toy:a")
    with pytest.raises(SpecError, match="apply to bdd and video only"):
        parse_spec("toy:a?n=1&col.speed=v")


def test_a_declaration_with_an_unknown_parameter_type_is_refused():
    with pytest.raises(ValueError, match="parameter types"):
        SourceKind(name="bad", help="", form="bad:DIR", words="", params={"n": "int"},
                   open=lambda spec, path, cache_dir: None)
    with pytest.raises(ValueError, match="required parameters declared"):
        SourceKind(name="bad", help="", form="bad:DIR", words="", params={}, required=("n",),
                   open=lambda spec, path, cache_dir: None)
