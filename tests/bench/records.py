"""The stored record format of ``tests/bench/results.json`` and its check.

Shared by the runner (which refuses to add to a file it cannot trust) and
``make bench-status``; neither imports the other for it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

from tests.bench.harness import GROUPS, Figure

REQUIRED_FIELDS = ("name", "value", "unit", "group", "commit", "dirty", "wall_s", "met", "command", "date",
                   "machine")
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
