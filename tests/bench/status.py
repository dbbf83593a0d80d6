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
import dataclasses
import json
import math
import re
import sys
from pathlib import Path

from tests.bench import provenance
from tests.bench.harness import GROUPS, Figure
from tests.bench.run import HERE, REQUIRED_FIELDS, discover

HEX40 = re.compile(r"^[0-9a-f]{40}$")


class ResultsError(ValueError):
    """The results file is corrupt or hand-edited into something the harness never writes."""


def _finite(v) -> bool:
    """A JSON number (not a bool, not a string) with a finite value."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _verdict_problems(r: dict) -> list[str]:
    """Where the stored verdicts (``met``, ``beats_best``, ``target_met``, best competitor)
    disagree with what the record's own value, competitors and target give."""
    names = {f.name for f in dataclasses.fields(Figure)}
    kw = {k: r[k] for k in names if k in r}
    if kw.get("baselines"):
        kw.pop("baseline", None)  # re-derived from the competitors
        kw.pop("baseline_name", None)
    try:
        fig = Figure(**kw)
    except (TypeError, ValueError) as e:
        return [f"cannot be re-judged ({e})"]
    out = []
    for field in ("met", "beats_best", "target_met", "baseline_name"):
        if field in r and r[field] != getattr(fig, field):
            out.append(f"{field} is {r[field]!r} but its value, competitors and target give {getattr(fig, field)!r}")
    return out


def load_records(path: Path) -> list[dict]:
    """The records of ``path``, checked; :class:`ResultsError` listing every problem."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return []
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ResultsError(f"{path}: not JSON ({e})") from e
    if not isinstance(data, list):
        raise ResultsError(f"{path}: expected a JSON list of records, got {type(data).__name__}")
    problems, seen = [], {}
    for i, r in enumerate(data):
        if not isinstance(r, dict):
            problems.append(f"record {i}: expected an object, got {type(r).__name__}")
            continue
        label = f"record {i} ({r.get('name', '<no name>')!s})"
        missing = [f for f in REQUIRED_FIELDS if f not in r]
        if missing:
            problems.append(f"{label}: missing field(s) {', '.join(missing)}")
        typed = True
        for key in ("name", "group", "unit"):
            if key in r and not isinstance(r[key], str):
                problems.append(f"{label}: {key} {r[key]!r} is not a string")
                typed = False
        g = r.get("group")
        if isinstance(g, str) and g not in GROUPS:
            problems.append(f"{label}: unknown group {g!r} (known: {', '.join(sorted(GROUPS))})")
        if "value" in r and not _finite(r["value"]):
            problems.append(f"{label}: value {r['value']!r} is not a finite number")
            typed = False
        comps = r.get("baselines") or {}
        if not isinstance(comps, dict):
            problems.append(f"{label}: baselines {comps!r} is not an object of competitor -> value")
            comps, typed = {}, False
        for k, v in comps.items():
            if not _finite(v):
                problems.append(f"{label}: competitor {k!r} value {v!r} is not a finite number")
                typed = False
        if "met" in r and r["met"] not in (True, False, None):
            problems.append(f"{label}: met {r['met']!r} is not true, false or null")
            typed = False
        if r.get("baseline") is not None and not _finite(r["baseline"]):
            problems.append(f"{label}: baseline {r['baseline']!r} is not a finite number")
        if "commit" in r and not (isinstance(r["commit"], str) and HEX40.match(r["commit"])):
            problems.append(f"{label}: commit {r['commit']!r} is not 40 hex digits")
        if "dirty" in r and not isinstance(r["dirty"], bool):
            problems.append(f"{label}: dirty {r['dirty']!r} is not true or false")
        if "wall_s" in r and not _finite(r["wall_s"]):
            problems.append(f"{label}: wall_s {r['wall_s']!r} is not a finite number")
        if typed and "value" in r:
            problems += [f"{label}: {p}" for p in _verdict_problems(r)]
        name = r.get("name") if isinstance(r.get("name"), str) else None
        if name is not None and name in seen:
            problems.append(f"{label}: figure name also in record {seen[name]}")
        if name is not None:
            seen.setdefault(name, i)
        if isinstance(g, str) and g in GROUPS and name is not None:
            decl = GROUPS[g]
            if name not in decl.figures and name not in decl.optional:
                problems.append(f"{label}: group {g} declares no figure {name!r}")
    if problems:
        raise ResultsError(f"{path}: " + "; ".join(problems))
    return data


def report(records: list[dict], repo: Path = provenance.REPO) -> tuple[list[str], dict[str, str]]:
    """(lines to print, group -> state) for ``records``; states: current, stale, missing, incomplete, dirty."""
    from tests.bench.run import group_staleness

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
        lines, states = report(records)
        if args.write_md:
            from tests.bench.run import group_staleness, render_markdown

            md = args.results.with_name("RESULTS.md")
            md.write_text(render_markdown(records, group_staleness(records)))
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
