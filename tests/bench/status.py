"""Which stored benchmark groups are stale or missing (``make bench-status``).

    python -m tests.bench.status [--results tests/bench/results.json] [--strict] [--write-md]

For every registered group: its stored records' commit, and whether they still describe
the code (:mod:`tests.bench.provenance`): **current**, **stale** (a module it measures
changed since its commit; the reason names the files), **missing** (no records), or
**incomplete** (a declared figure has no record). Each stale / missing / incomplete group
is listed with the command that refreshes it.

A results file that cannot be trusted is an error (exit 2), each problem naming the
record: not a JSON list, a record that is not an object, missing fields or fields of the
wrong type, an unknown group, a value that is not a finite number, a commit that is not
40 hex, a duplicated figure name, a verdict (``met``, ``beats_best``, ``target_met``, the
best competitor) that the record's own value, competitors and target do not give. Stale or missing groups exit 0 (it is a report) unless ``--strict`` (exit 1).
``--write-md`` rewrites ``RESULTS.md`` beside the results file with today's stale marks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tests.bench import provenance
from tests.bench.harness import GROUPS
from tests.bench.records import ResultsError, load_records
from tests.bench.run import HERE, discover, group_staleness, render_markdown

__all__ = ["ResultsError", "load_records", "main", "report"]


def report(records: list[dict], repo: Path = provenance.REPO,
           why: dict[str, str | None] | None = None) -> tuple[list[str], dict[str, str]]:
    """(lines to print, group -> state) for ``records``; states: current, stale, missing, incomplete, dirty.
    ``why``: :func:`tests.bench.run.group_staleness` of ``records`` when already computed."""
    if why is None:
        why = group_staleness(records, repo)
    lines, states = [], {}
    by_group: dict[str, list[dict]] = {}
    for r in records:
        by_group.setdefault(r["group"], []).append(r)
    for g in sorted(GROUPS):
        recs = by_group.get(g, [])
        cmd = f"make bench BENCH={g}"
        if not recs:
            states[g] = "missing"
            lines.append(f"{g:<14} missing     no records; refresh: {cmd}")
            continue
        commit = sorted({(r.get("commit") or "?")[:10] for r in recs})
        have = {r["name"] for r in recs}
        absent = [f for f in GROUPS[g].figures if f not in have]
        if why.get(g):
            states[g] = "stale"
            lines.append(f"{g:<14} stale       {','.join(commit)}: {why[g]}; refresh: {cmd}")
        elif absent:
            states[g] = "incomplete"
            lines.append(f"{g:<14} incomplete  {','.join(commit)}: no record of {', '.join(absent)}; refresh: {cmd}")
        elif any(r.get("dirty") for r in recs):
            states[g] = "dirty"
            lines.append(f"{g:<14} dirty       {','.join(commit)}: ran on a tree with uncommitted changes; "
                         f"refresh: {cmd}")
        else:
            states[g] = "current"
            lines.append(f"{g:<14} current     {','.join(commit)}")
    return lines, states


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, default=HERE / "results.json")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a group is not current")
    ap.add_argument("--write-md", action="store_true", help="rewrite RESULTS.md beside the results file")
    args = ap.parse_args(argv)
    discover()
    try:
        records = load_records(args.results)
    except ResultsError as e:
        print(f"bench-status: {e}", file=sys.stderr)
        return 2
    try:
        why = group_staleness(records)  # one git diff per group, for the report and RESULTS.md alike
        lines, states = report(records, why=why)
        if args.write_md:
            md = args.results.with_name("RESULTS.md")
            md.write_text(render_markdown(records, why))
            lines.append(f"wrote {md}")
    except provenance.ProvenanceError as e:
        print(f"bench-status: cannot tell which records are stale: {e}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    bad = {s: sum(1 for v in states.values() if v == s) for s in ("stale", "missing", "incomplete", "dirty")}
    print(f"{len(states)} groups: " + ", ".join(f"{n} {s}" for s, n in bad.items())
          + f", {sum(1 for v in states.values() if v == 'current')} current")
    return 1 if args.strict and any(bad.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
