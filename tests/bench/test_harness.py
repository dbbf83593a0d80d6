"""The benchmark harness: judging against the best competitor, provenance of records,
``make bench-status`` on good, stale and corrupt result files."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from tests.bench import provenance, run, status
from tests.bench.harness import GROUPS, Figure


def test_judged_against_the_best_competitor_not_the_weakest():
    # gpt.traj_dtw as it stood: better than the most frequent template, worse than physics
    f = Figure("gpt.traj_dtw", 48.7, "m", better="lower",
               baselines={"most frequent template": 64.7, "constant velocity": 35.7, "constant turn rate": 28.9})
    assert f.baseline_name == "constant turn rate" and f.baseline == 28.9
    assert f.ratio == pytest.approx(48.7 / 28.9)
    assert f.beats_best is False and f.met is False
    rec = f.to_record()
    assert rec["baselines"]["most frequent template"] == 64.7  # the weaker ones stay as context
    assert rec["met"] is False and rec["beats_best"] is False

    assert Figure("x", 20.0, "m", better="lower", baselines={"a": 28.9, "b": 35.7}).met is True
    # higher is better: the strongest competitor is the largest
    psnr = Figure("gpt.next_frame_psnr", 15.98, "dB", better="higher", baselines={"copy last input frame": 19.56})
    assert psnr.met is False
    assert Figure("y", 0.03, "F1", better="higher", baselines={"a": 0.01, "b": 0.02}).met is True


def test_a_met_target_does_not_hide_a_lost_comparison():
    f = Figure("odometry.kitti06_ate_sim3_m", 0.045, "m", target=0.05, target_op="<=", better="lower",
               baselines={"textbook": 0.040})
    assert f.target_met is True and f.beats_best is False and f.met is False
    g = Figure("odometry.kitti06_ate_sim3_m", 0.056, "m", target=0.05, target_op="<=", better="lower",
               baselines={"textbook": 0.064})
    assert g.target_met is False and g.beats_best is True and g.met is False


def test_margin_and_equal_values():
    assert Figure("x", 1.0, "m", better="lower", baselines={"a": 1.0}).met is False  # a tie does not beat
    assert Figure("x", 0.85, "m", better="lower", baselines={"a": 1.0}, margin=0.2).met is False
    assert Figure("x", 0.79, "m", better="lower", baselines={"a": 1.0}, margin=0.2).met is True
    assert Figure("x", 1.25, "m", better="higher", baselines={"a": 1.0}, margin=0.2).met is True


def test_reference_baselines_are_not_judged():
    f = Figure("depth.multiview_absrel", 0.069, "", baseline=0.060, baseline_name="exact poses")
    assert f.ratio == pytest.approx(0.069 / 0.060) and f.met is None
    with pytest.raises(ValueError, match="better="):
        Figure("x", 1.0, "m", baselines={"a": 2.0})
    with pytest.raises(ValueError, match="not both"):
        Figure("x", 1.0, "m", baselines={"a": 2.0}, better="lower", baseline=3.0)


def test_every_group_declares_names_and_existing_sources():
    run.discover()
    assert GROUPS, "no benchmark group registered"
    for name, g in GROUPS.items():
        assert g.figures, f"group {name} declares no figures"
        assert all(f.startswith(tuple({f.split('.')[0] for f in g.figures})) for f in g.optional)
        files = provenance.dependency_files(g.sources)  # raises for a source that does not exist
        assert f"tests/bench/{g.benches[0].fn.__module__.rsplit('.', 1)[-1]}.py" in files


def test_dependencies_follow_imports_into_autolabel_and_models():
    files = provenance.dependency_files(["pipelines/stages/vo.py"])
    assert "autolabel/vo.py" in files and "autolabel/geometry.py" in files  # imported by the stage / by vo
    assert "pipelines/engine.py" not in files  # the engine is counted only where a group lists it


# ---------------------------------------------------------------- records and bench-status


def _repo(tmp_path):
    """A git repository with one tracked module and a commit."""
    repo = tmp_path / "repo"
    (repo / "models").mkdir(parents=True)
    (repo / "models" / "m.py").write_text("X = 1\n")
    for args in (["init", "-q"], ["add", "-A"],
                 ["-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "one"]):
        subprocess.run(["git", *args], cwd=repo, check=True)
    return repo


def test_provenance_commit_dirty_and_staleness(tmp_path):
    repo = _repo(tmp_path)
    c = provenance.head_commit(repo)
    assert len(c) == 40 and not provenance.is_dirty(repo)
    assert provenance.staleness(c, ["models/m.py"], repo) is None
    (repo / "models" / "m.py").write_text("X = 2\n")
    assert provenance.is_dirty(repo)
    assert "models/m.py" in provenance.staleness(c, ["models/m.py"], repo)
    assert "not in this repository" in provenance.staleness("0" * 40, ["models/m.py"], repo)
    assert provenance.staleness(None, ["models/m.py"], repo) == "no commit recorded"


def _selftest(quick: bool) -> list[Figure]:
    return [Figure("selftest.ate_m", 0.5, "m", better="lower", baselines={"textbook": 0.7}),
            Figure("selftest.fps", 10.0, "frames/s")]


@pytest.fixture
def selftest_group(monkeypatch):
    """A cheap registered group (measuring models/mpc.py) so the runner's own paths are tested fast."""
    from tests.bench import harness

    run.discover()
    g = harness.Group("selftest", [harness.Bench(_selftest, ("selftest.ate_m", "selftest.fps"), (), ())],
                      ["models/mpc.py", "tests/bench/test_harness.py"])
    monkeypatch.setitem(harness.GROUPS, "selftest", g)
    monkeypatch.setitem(harness.REGISTRY, "selftest", [_selftest])
    return g


@pytest.fixture
def mpc_results(selftest_group, tmp_path):
    out = tmp_path / "results"
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 0
    return out / "results.json"


def test_records_carry_provenance(mpc_results):
    records = json.loads(mpc_results.read_text())
    head = provenance.head_commit()
    for r in records:
        assert set(run.REQUIRED_FIELDS) <= set(r)
        assert r["commit"] == head and r["group"] == "selftest"
        assert r["dirty"] == provenance.is_dirty()  # a run on a dirty tree still writes, marked dirty
        assert r["wall_s"] >= 0 and math.isfinite(r["value"])
    md = (mpc_results.parent / "RESULTS.md").read_text()
    assert "`selftest.ate_m`" in md and head[:10] in md and "make bench-quick" in md
    assert "textbook 0.7" in md  # the competitors are listed


def test_a_dirty_tree_marks_the_records_dirty(selftest_group, tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "dirty_files", lambda repo=provenance.REPO: ["models/mpc.py"])
    monkeypatch.setattr(provenance, "is_dirty", lambda repo=provenance.REPO: True)
    out = tmp_path / "out"
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 0
    records = json.loads((out / "results.json").read_text())
    assert records and all(r["dirty"] is True for r in records)
    monkeypatch.setattr(provenance, "changed_since", lambda commit, files, repo=None: [])
    lines, states = status.report(records)
    assert states["selftest"] == "dirty"  # stale wins when the measured code itself changed


def test_quick_runs_never_write_the_stored_results(selftest_group):
    before = (run.HERE / "results.json").read_bytes()
    assert run.main(["--quick", "--only", "selftest"]) == 2
    assert (run.HERE / "results.json").read_bytes() == before


def test_unknown_group_is_an_error(tmp_path):
    assert run.main(["--only", "nope", "--out", str(tmp_path)]) == 2


def test_one_function_of_a_group_runs_and_the_others_keep_their_records(selftest_group, tmp_path, monkeypatch,
                                                                         capsys):
    from tests.bench import harness

    def bench_fps(quick):
        return [Figure("selftest.fps", 20.0, "frames/s")]

    def bench_ate(quick):
        return [Figure("selftest.ate_m", 0.4, "m", better="lower", baselines={"textbook": 0.7})]

    out = tmp_path / "out"
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 0
    first = {r["name"]: r for r in json.loads((out / "results.json").read_text())}
    monkeypatch.setitem(harness.REGISTRY, "selftest", [bench_fps, bench_ate])
    assert run.main(["--quick", "--only", "selftest:fps", "--out", str(out)]) == 0
    recs = {r["name"]: r for r in json.loads((out / "results.json").read_text())}
    assert recs["selftest.fps"]["value"] == 20.0  # ran
    assert recs["selftest.ate_m"] == first["selftest.ate_m"]  # did not run: its old record stays
    assert run.main(["--quick", "--only", "selftest:bench_ate", "--out", str(out)]) == 0
    assert {r["name"]: r["value"] for r in json.loads((out / "results.json").read_text())} == {
        "selftest.fps": 20.0, "selftest.ate_m": 0.4}
    capsys.readouterr()
    assert run.main(["--quick", "--only", "selftest:nope", "--out", str(out)]) == 2
    assert "group 'selftest' has no benchmark 'nope'; its functions: ['ate', 'fps']" in capsys.readouterr().err


def test_status_lists_missing_groups_with_their_command(mpc_results, capsys):
    assert status.main(["--results", str(mpc_results)]) == 0
    out = capsys.readouterr().out
    assert "make bench BENCH=odometry" in out and "missing" in out
    assert status.main(["--results", str(mpc_results), "--strict"]) == 1


def test_status_marks_a_record_stale_when_its_sources_changed(mpc_results, monkeypatch):
    records = json.loads(mpc_results.read_text())
    monkeypatch.setattr(provenance, "changed_since", lambda commit, files, repo=None: ["models/mpc.py"])
    lines, states = status.report(records)
    assert states["selftest"] == "stale" and any("models/mpc.py" in ln for ln in lines)
    monkeypatch.setattr(provenance, "changed_since", lambda commit, files, repo=None: [])
    _, states = status.report(records)
    assert states["selftest"] == ("dirty" if records[0]["dirty"] else "current")


@pytest.mark.parametrize("edit, message", [
    (lambda rs: rs[0].pop("commit"), "missing field(s) commit"),
    (lambda rs: rs[0].update(group="nope"), "unknown group 'nope'"),
    (lambda rs: rs[0].update(value=float("nan")), "is not a finite number"),
    (lambda rs: rs[0].update(value="fast"), "is not a finite number"),
    (lambda rs: rs[0].update(commit="abc"), "is not 40 hex digits"),
    (lambda rs: rs[0].update(dirty="no"), "is not true or false"),
    (lambda rs: rs.append(dict(rs[0])), "figure name also in record 0"),
    (lambda rs: rs[0].update(name="selftest.made_up"), "declares no figure 'selftest.made_up'"),
])
def test_status_rejects_a_corrupt_results_file(mpc_results, tmp_path, capsys, edit, message):
    records = json.loads(mpc_results.read_text())
    edit(records)
    bad = tmp_path / "results.json"
    bad.write_text(json.dumps(records))  # NaN written the way Python's json does
    assert status.main(["--results", str(bad)]) == 2
    err = capsys.readouterr().err
    assert message in err and "record " in err


def test_status_rejects_files_that_are_not_records(tmp_path, capsys):
    bad = tmp_path / "results.json"
    bad.write_text("{not json")
    assert status.main(["--results", str(bad)]) == 2
    assert "not JSON" in capsys.readouterr().err
    bad.write_text(json.dumps({"name": "x"}))
    assert status.main(["--results", str(bad)]) == 2
    assert "expected a JSON list" in capsys.readouterr().err
    bad.write_text(json.dumps([3]))
    assert status.main(["--results", str(bad)]) == 2
    assert "record 0: expected an object" in capsys.readouterr().err


def test_a_group_writing_undeclared_or_non_finite_figures_fails(selftest_group, tmp_path, monkeypatch):
    from tests.bench import harness

    bad = [Figure("selftest.ate_m", float("inf"), "m"), Figure("selftest.not_declared", 1.0, "m")]
    monkeypatch.setitem(harness.REGISTRY, "selftest", [lambda quick: bad])
    out = tmp_path / "out"
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 1
    assert json.loads((out / "results.json").read_text()) == []  # nothing of the broken group written


@pytest.mark.parametrize("edit, message", [
    (lambda rs: rs[0].update(value=0.9), "met is True but its value, competitors and target give False"),
    (lambda rs: rs[0].update(met=False), "met is False but its value, competitors and target give True"),
    (lambda rs: rs[0].update(baseline_name="weakest"), "baseline_name is 'weakest'"),
    (lambda rs: rs[0].update(baselines=[0.7]), "is not an object of competitor -> value"),
    (lambda rs: rs[0].update(name=["selftest.ate_m"]), "is not a string"),
    (lambda rs: rs[0].update(group={"g": 1}), "is not a string"),
    (lambda rs: rs[0].update(value="0.5"), "is not a finite number"),
    (lambda rs: rs[0].update(wall_s=None), "wall_s None is not a finite number"),
])
def test_status_rejects_hand_edited_verdicts_and_wrong_types(mpc_results, tmp_path, capsys, edit, message):
    records = json.loads(mpc_results.read_text())
    records.sort(key=lambda r: r["name"])  # record 0 = selftest.ate_m (0.5 m vs textbook 0.7 m: met)
    edit(records)
    bad = tmp_path / "results.json"
    bad.write_text(json.dumps(records))
    assert status.main(["--results", str(bad)]) == 2  # a message, not a traceback
    err = capsys.readouterr().err
    assert message in err and "record 0" in err


def test_a_corrupt_results_file_stops_a_run_before_any_benchmark(selftest_group, tmp_path, monkeypatch):
    from tests.bench import harness

    calls = []
    monkeypatch.setitem(harness.REGISTRY, "selftest", [lambda quick: calls.append(1) or _selftest(quick)])
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text(json.dumps([{"name": "selftest.ate_m", "value": float("nan")}]))
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 2
    assert calls == []  # nothing measured, and the file is left as it was for the user to mend
    assert "NaN" in (out / "results.json").read_text()


def test_a_figure_not_written_this_time_keeps_its_old_record(selftest_group, tmp_path, monkeypatch):
    from tests.bench import harness

    out = tmp_path / "out"
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 0
    first = {r["name"]: r for r in json.loads((out / "results.json").read_text())}
    # the second run's data for selftest.fps is absent: that figure keeps its record
    monkeypatch.setitem(harness.REGISTRY, "selftest", [lambda quick: _selftest(quick)[:1]])
    assert run.main(["--quick", "--only", "selftest", "--out", str(out)]) == 0
    second = {r["name"]: r for r in json.loads((out / "results.json").read_text())}
    assert set(second) == {"selftest.ate_m", "selftest.fps"}
    assert second["selftest.fps"] == first["selftest.fps"]
    assert second["selftest.ate_m"]["date"] == first["selftest.ate_m"]["date"]


def test_results_md_marks_stale_rows_and_shows_each_rows_commit(mpc_results):
    records = json.loads(mpc_results.read_text())
    md = run.render_markdown(records, {"selftest": "changed since abc: models/mpc.py"})
    rows = [ln for ln in md.splitlines() if ln.startswith("| `selftest.")]
    assert len(rows) == 2
    assert all(records[0]["commit"][:10] in ln and "**stale**" in ln for ln in rows)
    fresh = [ln for ln in run.render_markdown(records, {}).splitlines() if ln.startswith("| `selftest.")]
    assert len(fresh) == 2 and not any("**stale**" in ln for ln in fresh)


def test_result_files_are_outputs_not_code(tmp_path):
    repo = _repo(tmp_path)
    out = repo / "tests" / "bench"
    out.mkdir(parents=True)
    (out / "results.json").write_text("[]")
    for args in (["add", "-A"], ["-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "two"]):
        subprocess.run(["git", *args], cwd=repo, check=True)
    (out / "results.json").write_text("[1]")
    assert not provenance.is_dirty(repo)  # refreshing the results does not dirty the tree
    (repo / "models" / "m.py").write_text("X = 3\n")
    assert provenance.dirty_files(repo) == ["models/m.py"]


def test_code_fingerprint_follows_the_groups_files(selftest_group):
    a = provenance.code_fingerprint("selftest")
    assert len(a) == 16 and a == provenance.code_fingerprint("selftest")
    selftest_group.sources.append("models/vqvae.py")
    provenance._closure.cache_clear()
    assert provenance.code_fingerprint("selftest") != a


def test_the_stored_results_are_well_formed_and_rendered():
    # the landed results.json passes the same checks as make bench-status (no staleness
    # judgement here: a code change may make a group stale without breaking the file)
    run.discover()
    records = status.load_records(run.HERE / "results.json")
    md = (run.HERE / "RESULTS.md").read_text()
    for r in records:
        assert f"| `{r['name']}` | {run.fmt(r['value'])} |" in md, f"RESULTS.md lacks the row of {r['name']}"
        assert r["quick"] is False, f"{r['name']}: a quick (smoke) record in the stored results"
