"""The stage DAG engine, proven on toy stages: keys, cache, resume, workers, failures."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.config import load_config
from pipelines.contracts.errors import ConfigError, PipelineError, StageFailed
from pipelines.engine import RAW, Pipeline, Stage
from pipelines.runner import build, plan
from tests.conftest import REPO
from tests.engine.toy import Apply, Double, Fit, Gen, toy_config, toy_pipeline


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file of the finished cache (scratch and tmp folders excluded)."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and not any(part.startswith((".tmp-", ".work-", ".old-")) for part in rel.parts):
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def statuses(report) -> dict[str, str]:
    return {o.task.label: o.status for o in report.outcomes}


def test_cache_hit_and_selective_rerun(tmp_path):
    cfg = toy_config(tmp_path / "w")
    r1 = build(toy_pipeline(), cfg)
    assert set(statuses(r1).values()) == {"ran"}
    assert len(r1.outcomes) == 4 + 4 + 1 + 4
    r2 = build(toy_pipeline(), cfg)
    assert set(statuses(r2).values()) == {"cached"}
    # one config key of 'double' changes: double, fit, apply re-run; gen stays cached
    cfg3 = toy_config(tmp_path / "w", ["double.factor=3.0"])
    r3 = statuses(build(toy_pipeline(), cfg3))
    assert {k: v for k, v in r3.items() if k.startswith("gen")} == {f"gen[synth-s000{i}]": "cached" for i in range(1, 5)}
    assert all(v == "ran" for k, v in r3.items() if not k.startswith("gen"))


def test_truncated_cache_file_is_not_a_hit(tmp_path, caplog):
    """A cached output damaged after its run (truncated, deleted) is run again, not served;
    its dependants keep their keys, and the rebuilt bytes equal the first ones."""
    import logging

    cfg = toy_config(tmp_path / "w")
    r1 = build(toy_pipeline(), cfg)
    part = r1.output_dir("gen", "synth-s0002") / "gen" / "part2.npy"
    good = part.read_bytes()
    part.write_bytes(good[: len(good) // 2])
    with caplog.at_level(logging.WARNING):
        st = statuses(build(toy_pipeline(), cfg))
    assert "part2.npy has" in caplog.text and "truncated or overwritten" in caplog.text
    assert st["gen[synth-s0002]"] == "ran" and part.read_bytes() == good
    assert all(v == "cached" for k, v in st.items() if k != "gen[synth-s0002]")
    part.unlink()
    assert statuses(build(toy_pipeline(), cfg))["gen[synth-s0002]"] == "ran" and part.read_bytes() == good


def test_global_stage_sees_train_split_only(tmp_path):
    cfg = toy_config(tmp_path / "w")
    report = build(toy_pipeline(), cfg)
    model = json.loads((report.output_dir("fit") / "model" / "model.json").read_text())
    assert model["trained_on"] == ["synth-s0001", "synth-s0002"]
    # adding a test recording changes neither the global stage's key nor its output
    recs = json.dumps([f"synthetic:seed={i},frames=5" for i in range(1, 6)])
    cfg5 = toy_config(tmp_path / "w", ["splits.test=[synth-s0004, synth-s0005]", f"recordings={recs}"])
    st = statuses(build(toy_pipeline(), cfg5))
    assert st["fit"] == "cached"
    assert st["gen[synth-s0005]"] == "ran" and st["apply[synth-s0005]"] == "ran"
    assert st["apply[synth-s0001]"] == "cached"


def test_one_and_two_workers_identical_bytes(tmp_path):
    r1 = build(toy_pipeline(), toy_config(tmp_path / "a", ["build.workers=1"]))
    r2 = build(toy_pipeline(), toy_config(tmp_path / "b", ["build.workers=2"]))
    assert r1.ok and r2.ok
    d1, d2 = tree_digest(tmp_path / "a" / "cache"), tree_digest(tmp_path / "b" / "cache")
    assert d1 == d2 and len(d1) > 10


def test_resume_after_sigkill_is_identical_and_redoes_only_unfinished(tmp_path):
    markers = tmp_path / "m"
    work = tmp_path / "w"
    args = [f"gen.marker_dir={markers}"]
    env = dict(os.environ, PYTHONPATH=str(REPO), TOY_SLEEP_S="1.0")
    proc = subprocess.Popen([sys.executable, "-m", "tests.engine.toy", str(work), *args],
                            cwd=REPO, env=env, start_new_session=True)
    try:
        deadline = time.time() + 90
        # SIGKILL in the middle of the third recording's gen (two are complete)
        while time.time() < deadline and not (markers / "started-synth-s0003").exists():
            time.sleep(0.02)
        assert (markers / "started-synth-s0003").exists(), "toy build did not start"
        time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert list((work / "cache" / "gen").glob(".tmp-*")), "the kill should leave a half-written output"
    resumed = build(toy_pipeline(), toy_config(work, args))
    st = statuses(resumed)
    assert st["gen[synth-s0001]"] == "cached" and st["gen[synth-s0002]"] == "cached"
    assert st["gen[synth-s0003]"] == "ran" and st["gen[synth-s0004]"] == "ran"
    assert not list((work / "cache" / "gen").glob(".tmp-*"))
    ref = tmp_path / "ref"
    build(toy_pipeline(), toy_config(ref, args))
    assert tree_digest(work / "cache") == tree_digest(ref / "cache")


def test_failing_recording_keeps_others(tmp_path):
    cfg = toy_config(tmp_path / "w", ["gen.fail_ids=[synth-s0002]"])
    with pytest.raises(StageFailed, match="synth-s0002"):
        build(toy_pipeline(), cfg)
    # the other recordings' gen outputs are finished and cached
    rerun = plan(toy_pipeline(), cfg, only=["gen"])
    cached = {t.recording for t, s in rerun if s == "cached"}
    assert cached == {"synth-s0001", "synth-s0003", "synth-s0004"}
    manifest = json.loads((tmp_path / "w" / "manifest.json").read_text())
    runs = {r["recording"]: r for s in manifest["stages"] if s["name"] == "gen" for r in s["runs"]}
    assert runs["synth-s0002"]["status"] == "failed" and "toy failure" in runs["synth-s0002"]["error"]


def test_keep_going_finishes_the_rest(tmp_path):
    cfg = toy_config(tmp_path / "w", ["gen.fail_ids=[synth-s0004]"])
    report = build(toy_pipeline(), cfg, keep_going=True)
    st = statuses(report)
    assert st["gen[synth-s0004]"] == "failed"
    assert "apply[synth-s0004]" not in st
    assert st["apply[synth-s0001]"] == "ran" and st["fit"] == "ran"
    assert report.failed_recordings.keys() == {"synth-s0004"}
    assert not report.ok


def test_a_global_stage_without_inputs_names_the_recordings_that_failed_upstream(tmp_path):
    cfg = toy_config(tmp_path / "w", ["gen.fail_ids=[synth-s0001, synth-s0002, synth-s0003]"])
    with pytest.raises(StageFailed) as e:
        build(toy_pipeline(), cfg, keep_going=True)
    msg = str(e.value)
    assert msg.startswith("stage 'fit' failed for global scope")
    assert "3 recording(s) were left out because they failed upstream (--keep-going)" in msg
    lines = [ln for ln in msg.splitlines() if ln.startswith("  - ")]
    assert len(lines) == 3 and all("failed in stage 'gen'" in ln and "toy failure" in ln for ln in lines)
    assert lines[0].startswith("  - 'synth-s0001'")


def test_slicing_only_from_force(tmp_path):
    cfg = toy_config(tmp_path / "w")
    with pytest.raises(PipelineError, match="not built"):
        build(toy_pipeline(), cfg, only=["double"])
    build(toy_pipeline(), cfg, only=["gen"])
    r = statuses(build(toy_pipeline(), cfg, only=["double"]))
    assert set(r) == {f"double[synth-s000{i}]" for i in range(1, 5)}
    r = statuses(build(toy_pipeline(), cfg, from_=["fit"]))
    assert set(r) == {"fit"} | {f"apply[synth-s000{i}]" for i in range(1, 5)}
    r = statuses(build(toy_pipeline(), cfg, force=["fit"]))
    assert r["fit"] == "ran" and r["apply[synth-s0001]"] == "ran" and r["gen[synth-s0001]"] == "cached"
    with pytest.raises(PipelineError, match="no such stage"):
        build(toy_pipeline(), cfg, only=["nope"])


def test_plan_lists_cached_and_pending(tmp_path):
    cfg = toy_config(tmp_path / "w")
    before = plan(toy_pipeline(), cfg)
    assert all(s == "run" for _, s in before)
    build(toy_pipeline(), cfg, only=["gen"])
    after = dict(((t.stage, t.recording), s) for t, s in plan(toy_pipeline(), cfg))
    assert after[("gen", "synth-s0001")] == "cached" and after[("fit", None)] == "run"


def test_manifest_contents(tmp_path):
    cfg = toy_config(tmp_path / "w")
    report = build(toy_pipeline(), cfg, command="pytest")
    m = json.loads(report.manifest_path.read_text())
    assert m["config"]["build"]["workdir"] == str(tmp_path / "w")
    assert m["splits"] == {"train": 2, "validation": 1, "test": 1}
    fit = next(s for s in m["stages"] if s["name"] == "fit")
    assert fit["runs"][0]["status"] == "ran" and fit["runs"][0]["models"] == {"toy": "0" * 64}
    assert "mean" in fit["runs"][0]["metrics"] and len(fit["runs"][0]["key"]) == 24
    assert m["tools"]["numpy"] and m["code"]["d3nav"]
    assert m["summary"]["ran"] == 13


# ------------------------------------------------------------------- validation


class _S(Stage):
    def __init__(self, name, inputs, outputs, scope="recording"):
        self.name, self.inputs, self.outputs, self.scope = name, tuple(inputs), tuple(outputs), scope

    def run(self, ctx):
        return None


def test_pipeline_rejects_cycles_duplicates_missing():
    with pytest.raises(PipelineError, match="cycle between stages: .*a.*b"):
        Pipeline([_S("a", ["y"], ["x"]), _S("b", ["x"], ["y"])])
    with pytest.raises(PipelineError, match="'x' is produced by both 'a' and 'b'"):
        Pipeline([_S("a", [RAW], ["x"]), _S("b", [RAW], ["x"])])
    with pytest.raises(PipelineError, match="stage 'b' needs input 'zz'"):
        Pipeline([_S("a", [RAW], ["x"]), _S("b", ["zz"], ["y"])])
    with pytest.raises(PipelineError, match="duplicate stage names: a"):
        Pipeline([_S("a", [RAW], ["x"]), _S("a", [RAW], ["y"])])
    with pytest.raises(PipelineError, match="global stage 'g' cannot read"):
        Pipeline([_S("g", [RAW], ["x"], scope="global")])


def test_config_errors_name_the_key(tmp_path):
    classes = toy_pipeline().config_classes()
    with pytest.raises(ConfigError, match="'double.factr': unknown key"):
        load_config(None, ["double.factr=2"], classes)
    with pytest.raises(ConfigError, match="'gen.n': expected an integer"):
        load_config(None, ["gen.n=abc"], classes)
    with pytest.raises(ConfigError, match="'build.workers': expected an integer"):
        load_config(None, ["build.workers=1.5"], classes)
    with pytest.raises(ConfigError, match="'build.executor': expected one of"):
        load_config(None, ["build.executor=spark"], classes)
    with pytest.raises(ConfigError, match="'nosuchstage': unknown section"):
        load_config(None, ["nosuchstage.x=1"], classes)
    bad = tmp_path / "bad.yaml"
    bad.write_text("build:\n  workers: [1, 2]\n")
    with pytest.raises(ConfigError, match="build.workers"):
        load_config(bad, [], classes)
    cfg = load_config(None, ["double.factor=3", "gen.fail_ids=[a, b]"], classes)
    assert cfg.stage("double").factor == 3.0 and cfg.stage("gen").fail_ids == ("a", "b")


def test_empty_split_is_an_error(tmp_path):
    cfg = toy_config(tmp_path / "w", ["splits.validation=[]", "splits.test=[synth-s0003, synth-s0004]"])
    with pytest.raises(ConfigError, match="split 'validation' has no recordings"):
        build(toy_pipeline(), cfg)
    cfg = toy_config(tmp_path / "w", ["splits.train=[synth-s0001, nosuch]"])
    with pytest.raises(ConfigError, match="not configured: nosuch"):
        build(toy_pipeline(), cfg)


def test_bad_workers_and_executor_are_errors(tmp_path):
    from pipelines.contracts.errors import PipelineError

    cfg = toy_config(tmp_path / "w")
    with pytest.raises(PipelineError, match="--executor 'bogus': expected 'local' or 'ray'"):
        build(toy_pipeline(), cfg, executor="bogus")
    for bad in (-2, 0):
        with pytest.raises(PipelineError, match="--workers must be >= 1"):
            build(toy_pipeline(), cfg, workers=bad)
    with pytest.raises(PipelineError, match="--only gen with --from double: .* nothing would run"):
        build(toy_pipeline(), cfg, only=["gen"], from_=["double"])
    assert not (tmp_path / "w" / "cache").exists() or not any((tmp_path / "w" / "cache").rglob("*.json"))


def test_hash_split_rule_is_deterministic():
    from pipelines.registry import hash_split

    ids = [f"drive-{i}" for i in range(400)]
    a = [hash_split(i, 0.15, 0.15) for i in ids]
    assert a == [hash_split(i, 0.15, 0.15) for i in ids]
    # the same in another interpreter with another str hash salt (Python's hash() would differ)
    code = ("import sys; from pipelines.registry import hash_split; "
            "print(','.join(hash_split(f'drive-{i}', 0.15, 0.15) for i in range(400)))")
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().split(",") == a
    frac_test = a.count("test") / len(a)
    assert 0.08 < frac_test < 0.22 and a.count("train") > 200


def test_secrets_are_redacted():
    from pipelines.config import redact_secrets

    d = redact_secrets({"hub": {"token": "hf_abc", "repo": "x"}, "list": [{"api_key": "k"}],
                        "tokenizer": {"steps": 3}, "image_tokens": 1, "hf_token": "s"})
    assert d == {"hub": {"token": "***", "repo": "x"}, "list": [{"api_key": "***"}],
                 "tokenizer": {"steps": 3}, "image_tokens": 1, "hf_token": "***"}


def test_changed_raw_file_invalidates_its_recording(tmp_path):
    """A file-backed source: touching one recording's raw file re-runs only its stages."""
    import cv2
    import numpy as np

    roots = []
    for name in ("seqa", "seqb"):
        root = tmp_path / "data" / name
        (root / "image_0").mkdir(parents=True)
        rng = np.random.default_rng(len(roots))
        for i in range(3):
            cv2.imwrite(str(root / "image_0" / f"{i:06d}.png"), rng.integers(0, 255, (40, 60), dtype=np.uint8))
        (root / "calib.txt").write_text("P0: 50 0 30 0 0 50 20 0 0 0 1 0\nP1: 50 0 30 -25 0 50 20 0 0 0 1 0\n")
        (root / "times.txt").write_text("0.0\n0.1\n0.2\n")
        roots.append(root)
    classes = toy_pipeline().config_classes()
    cfg = load_config(None, [f"build.workdir={tmp_path / 'w'}", "build.workers=1",
                             f"recordings=[kitti:{roots[0]}, kitti:{roots[1]}]",
                             "splits.required=[train]", "splits.train=[seqa, seqb]"], classes)
    pipe = Pipeline([Gen(), Double()])
    build(pipe, cfg)
    img = roots[1] / "image_0" / "000001.png"
    cv2.imwrite(str(img), np.zeros((40, 60), np.uint8))
    st = statuses(build(pipe, cfg))
    assert st == {"gen[seqa]": "cached", "double[seqa]": "cached", "gen[seqb]": "ran", "double[seqb]": "ran"}


def test_toy_stage_classes_are_importable_by_workers():
    # spawned workers unpickle stages by reference: they must be module-level classes
    for cls in (Gen, Double, Fit, Apply):
        assert cls.__module__ == "tests.engine.toy"


class _WeightsFit(Fit):
    """Fit whose key also covers a weights file outside the config (Stage.key_material)."""

    def key_material(self, config, base_dir):
        p = Path(base_dir) / "weights.bin"
        return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None


def test_key_material_outside_the_config_invalidates_downstream(tmp_path):
    from pipelines.engine import Pipeline

    pipe = Pipeline([Gen(), Double(), _WeightsFit(), Apply()])
    cfg = toy_config(tmp_path / "w")
    (tmp_path / "weights.bin").write_bytes(b"first")
    assert build(pipe, cfg, base_dir=tmp_path).ok
    st = {(t.stage, t.recording): s for t, s in plan(pipe, cfg, base_dir=tmp_path)}
    assert set(st.values()) == {"cached"}
    (tmp_path / "weights.bin").write_bytes(b"retrained")
    st = {(t.stage, t.recording): s for t, s in plan(pipe, cfg, base_dir=tmp_path)}
    assert st[("fit", None)] == "run" and all(s == "run" for (n, _), s in st.items() if n == "apply")
    assert all(s == "cached" for (n, _), s in st.items() if n in ("gen", "double"))


def test_workers_die_with_a_killed_build(tmp_path):
    """SIGKILL of the build process alone (not its group) takes its pool workers with it."""
    markers = tmp_path / "m"
    env = dict(os.environ, PYTHONPATH=str(REPO), TOY_SLEEP_S="20")
    proc = subprocess.Popen([sys.executable, "-m", "tests.engine.toy", str(tmp_path / "w"),
                             f"gen.marker_dir={markers}", "build.workers=2"], cwd=REPO, env=env,
                            start_new_session=True)
    try:
        deadline = time.time() + 90
        while time.time() < deadline and not list(markers.glob("started-*")):
            time.sleep(0.05)
        started = list(markers.glob("started-*"))
        assert started, "toy build did not start"
        worker = int(started[0].read_text())
        assert worker != proc.pid
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 10
        while time.time() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"worker {worker} outlived the killed build")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
