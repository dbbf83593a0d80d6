"""The benchmark harness runs (quick budgets) and writes both result files."""

from __future__ import annotations

import json

from tests.bench import run  # noqa: I001


def test_quick_bench_writes_results(tmp_path):
    assert run.main(["--quick", "--only", "mpc", "--out", str(tmp_path)]) == 0
    records = json.loads((tmp_path / "results.json").read_text())
    names = {r["name"] for r in records}
    assert {"mpc.lateral_rms_m", "mpc.solve_ms_p50", "mpc.solve_ms_p95"} <= names
    for r in records:
        assert {"name", "value", "unit", "baseline", "ratio", "target", "met", "command", "date", "machine"} <= set(r)
    md = (tmp_path / "RESULTS.md").read_text()
    assert "`mpc.lateral_rms_m`" in md and "make bench-quick" in md


def test_unknown_group_is_an_error(tmp_path):
    assert run.main(["--only", "nope", "--out", str(tmp_path)]) == 2
