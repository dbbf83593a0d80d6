"""Every benchmark group runs in quick mode (reduced budgets) and writes finite figures
under the names it declares. Smoke runs: the figures are not results, and they go to a
temporary folder, never to ``tests/bench/results.json``."""

from __future__ import annotations

import json
import math

import pytest

from tests.bench import run
from tests.bench.harness import GROUPS
from tests.conftest import SHARED_DATA

run.discover()


@pytest.mark.parametrize("group", sorted(GROUPS))
def test_quick_group_runs_and_writes_its_figures(group, tmp_path):
    g = GROUPS[group]
    absent = sorted({n for b in g.benches for n in b.needs if not (SHARED_DATA / n).exists()})
    if absent and all(set(b.needs) & set(absent) for b in g.benches):
        pytest.skip(f"reference data {', '.join(absent)} absent under {SHARED_DATA}")
    assert run.main(["--quick", "--only", group, "--out", str(tmp_path)]) == 0
    records = json.loads((tmp_path / "results.json").read_text())
    names = {r["name"] for r in records}
    expected = {f for b in g.benches if not set(b.needs) & set(absent) for f in b.figures}
    assert expected <= names, f"missing figures: {sorted(expected - names)}"
    assert names <= set(g.figures) | set(g.optional)
    for r in records:
        assert math.isfinite(r["value"]), r["name"]
        assert r["quick"] is True and r["group"] == group and len(r["commit"]) == 40
        assert isinstance(r["dirty"], bool) and r["wall_s"] >= 0
