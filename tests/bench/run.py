"""Run the registered benchmarks and write RESULTS.md + results.json.

    python -m tests.bench.run                 # all groups, full budgets
    python -m tests.bench.run --only world    # one group (make bench BENCH=world)
    python -m tests.bench.run --only real:camera   # one function of a group (bench_camera)
    python -m tests.bench.run --quick --out DIR   # reduced budgets (CI), elsewhere

Benchmark modules are ``tests/bench/bench_<group>.py``; each registers functions with
``tests.bench.harness.register``. A full run replaces the records of the groups it ran
and keeps the others, so ``make bench BENCH=x`` updates one group's figures. Every
record carries the commit it ran on, whether the tree was dirty (then or at the end of
the run), the group's wall time and the group; ``make bench-status`` says which stored
groups are stale (:mod:`tests.bench.status`). ``GROUP:FUNCTION`` runs one function of a
group (its name with or without ``bench_``): the group's other figures keep their records,
each with its own commit, as for a figure whose data is absent (:func:`merge`), so a group
whose other functions need what this checkout lacks (trained models) still records the rest. Quick runs are smoke runs: they never write
``tests/bench/results.json``. A group that raises, or returns a non-finite value or a
figure it did not declare, keeps its previous records and makes the run exit 1.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import pkgutil
import platform
import sys
import time
import traceback
from pathlib import Path

from tests.bench import provenance
from tests.bench.harness import GROUPS, REGISTRY
from tests.bench.records import REQUIRED_FIELDS, ResultsError, load_records

HERE = Path(__file__).resolve().parent
__all__ = ["REQUIRED_FIELDS", "main", "merge", "render_markdown", "group_staleness"]


def discover() -> None:
    for mod in sorted(m.name for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_")):
        importlib.import_module(f"tests.bench.{mod}")


# the packages whose version moves a figure (the OpenCV build alone moves the KITTI 06
# self-calibration by 3 %), so a record says what it was measured with
PACKAGES = ("opencv-python-headless", "gtsam", "numpy", "scipy", "torch")


def machine() -> str:
    """Where a record was measured: CPU, OS, Python and the versions of :data:`PACKAGES`."""
    import os
    from importlib import metadata

    def version(name: str) -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "absent"

    pkgs = " ".join(f"{p}=={version(p)}" for p in PACKAGES)
    return f"{platform.machine()} {os.cpu_count()} cpu {platform.system()} py{platform.python_version()} {pkgs}"


def fmt(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def render_markdown(records: list[dict], stale: dict[str, str | None] | None = None) -> str:
    """RESULTS.md of ``records``; ``stale``: group -> why its records are stale (None: current)."""
    stale = stale or {}
    lines = [
        "# Benchmark results",
        "",
        "Written by `make bench` (`python -m tests.bench.run`); `make bench-status` lists stale and missing",
        "groups. Each figure is judged against the **best** of its competitors, all measured in the same",
        "run (`best competitor`; `ratio` = value / that baseline; the others are in the notes): a figure",
        "that loses to its best competitor reads **no**, whatever else it beats. A baseline marked",
        "(reference) is context (an oracle, a ceiling, an ablation), not a competitor. `commit` is the",
        "code the record ran on; **stale** means the modules its group measures changed since.",
        "Absolute times on shared machines are noise: read the ratios.",
        "",
        "| figure | value | unit | best competitor | ratio | target | met | commit | date |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in sorted(records, key=lambda r: r["name"]):
        tgt = "—" if r.get("target") is None else f"{r['target_op']} {fmt(r['target'])}" + (
            " (ratio)" if r.get("target_on") == "ratio" else "")
        base = fmt(r.get("baseline"))
        if r.get("baseline_name"):
            kind = "" if r.get("baselines") else ", reference"
            base += f" ({r['baseline_name']}{kind})"
        met = {True: "yes", False: "**no**", None: "—"}[r.get("met")]
        commit = (r.get("commit") or "?")[:10] + (" dirty" if r.get("dirty") else "")
        if stale.get(r.get("group")):
            commit += " **stale**"
        lines.append(f"| `{r['name']}` | {fmt(r['value'])} | {r['unit']} | {base} | {fmt(r.get('ratio'))} | "
                     f"{tgt} | {met} | {commit} | {r.get('date', '')} |")
    notes = []
    for r in sorted(records, key=lambda r: r["name"]):
        parts = []
        if r.get("baselines"):
            comp = ", ".join(f"{k} {fmt(v)}" for k, v in sorted(r["baselines"].items(), key=lambda kv: kv[1]))
            how = f"better {r['better']}" + (f", by more than {r['margin']:.0%}" if r.get("margin") else "")
            parts.append(f"competitors ({how}): {comp}")
        if r.get("note"):
            parts.append(r["note"])
        if parts:
            notes.append(f"- `{r['name']}`: " + "; ".join(parts))
    if notes:
        lines += ["", "## Notes", ""] + notes
    groups: dict[str, dict] = {}
    for r in records:
        groups.setdefault(r["group"], r)
    lines += ["", "## Groups", "", "| group | commit | wall s | command | state |", "| --- | --- | --- | --- | --- |"]
    for g, r in sorted(groups.items()):
        why = stale.get(g)
        lines.append(f"| {g} | {(r.get('commit') or '?')[:10]} | {fmt(r.get('wall_s'))} | `{r.get('command')}` | "
                     f"{'**stale**: ' + why if why else 'current'} |")
    lines.append("")
    return "\n".join(lines)


def group_staleness(records: list[dict], repo: Path = provenance.REPO) -> dict[str, str | None]:
    """group -> why its stored records are stale (None: they describe the working tree's code)."""
    out: dict[str, str | None] = {}
    by_group: dict[str, set] = {}
    for r in records:
        by_group.setdefault(r.get("group"), set()).add(r.get("commit"))
    for g, commits in by_group.items():
        decl = GROUPS.get(g)
        if decl is None:
            out[g] = "not a registered group"
            continue
        files = provenance.dependency_files(decl.sources, repo)
        whys = [provenance.staleness(c, files, repo) for c in sorted(commits, key=str)]
        whys = [w for w in whys if w]
        out[g] = whys[0] if whys else None
    return out


def check_figures(group: str, figs: list, quick: bool) -> list[str]:
    """Problems with a group function's output: undeclared names, non-finite values."""
    decl = GROUPS[group]
    problems = []
    for f in figs:
        if f.name not in decl.figures and f.name not in decl.optional:
            problems.append(f"{f.name}: not declared by group {group}")
        vals = {"value": f.value, **{f"baseline {k}": v for k, v in f.baselines.items()}}
        if f.baseline is not None:
            vals["baseline"] = f.baseline
        for what, v in vals.items():
            try:
                ok = math.isfinite(float(v))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                problems.append(f"{f.name}: {what} is {v!r}, not a finite number")
    return problems


def merge(old: list[dict], new: list[dict]) -> list[dict]:
    """The stored records after a run: the groups that ran replace their records; a figure
    a group declares but did not write this time (its data absent) keeps its old record,
    with that record's own commit (so it reads stale when its code changed), and says so."""
    ran = {r["group"] for r in new}
    written = {r["name"] for r in new}
    kept = []
    for r in old:
        if r.get("group") not in ran:
            kept.append(r)
        elif r["name"] not in written and r["name"] in GROUPS[r["group"]].figures + GROUPS[r["group"]].optional:
            logging.warning("%s: not written by this run; its record from %s is kept", r["name"],
                            (r.get("commit") or "?")[:10])
            kept.append(r)
    return kept + new


def select(only: list[str]) -> dict[str, list]:
    """group -> the functions to run, from ``--only`` entries ``GROUP`` or ``GROUP:FUNCTION``
    (all groups when empty); KeyError with the message for an unknown group or function."""
    if not only:
        return {g: list(REGISTRY[g]) for g in sorted(REGISTRY)}
    out: dict[str, list] = {}
    for entry in only:
        g, _, fn_name = entry.partition(":")
        if g not in REGISTRY:
            raise KeyError(f"unknown benchmark group {g!r}; known: {sorted(REGISTRY)}")
        fns = REGISTRY[g]
        if fn_name:
            names = {fn.__name__.removeprefix("bench_"): fn for fn in fns}
            fn = names.get(fn_name.removeprefix("bench_"))
            if fn is None:
                raise KeyError(f"group {g!r} has no benchmark {fn_name!r}; its functions: {sorted(names)}")
            fns = [fn]
        have = out.setdefault(g, [])
        have += [fn for fn in fns if fn not in have]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", action="append", default=[], help="benchmark group(s) to run (comma-separated too)")
    ap.add_argument("--quick", action="store_true", help="reduced budgets (CI); needs --out elsewhere")
    ap.add_argument("--out", type=Path, default=HERE, help="folder for RESULTS.md / results.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    discover()
    only = [g for o in args.only for g in o.split(",") if g]
    try:
        selected = select(only)
    except KeyError as e:
        print(e.args[0], file=sys.stderr)
        return 2
    groups = list(selected)
    if args.quick and args.out.resolve() == HERE.resolve():
        print(f"quick runs are smoke runs and never write {HERE / 'results.json'}: give --out DIR "
              "(make bench-quick writes tests/bench/_scratch)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.out / "results.json"
    try:  # checked before any benchmark runs: a corrupt file must not cost a run's results
        old = load_records(json_path)
    except ResultsError as e:
        print(f"{e}\nmend or move the file before running benchmarks into {args.out}", file=sys.stderr)
        return 2
    command = "make bench-quick" if args.quick else ("make bench" + (f" BENCH={','.join(only)}" if only else ""))
    commit = provenance.head_commit()
    dirty_at_start = provenance.dirty_files()
    if dirty_at_start:
        logging.warning("the tree has uncommitted changes (%s): these records will be marked dirty",
                        ", ".join(dirty_at_start[:5]))
    new: list[dict] = []
    failed = []
    for g in groups:
        t_group = time.perf_counter()
        recs: list[dict] = []
        ok = True
        for fn in selected[g]:
            t0 = time.perf_counter()
            try:
                figs = fn(args.quick)
            except Exception:  # noqa: BLE001 - one broken benchmark must not hide the others
                traceback.print_exc()
                ok = False
                continue
            problems = check_figures(g, figs, args.quick)
            if problems:
                print(f"benchmark {g}.{fn.__name__}: " + "; ".join(problems), file=sys.stderr)
                ok = False
                continue
            for f in figs:
                rec = f.to_record()
                rec.update(group=g, command=command, date=time.strftime("%Y-%m-%d"), machine=machine(),
                           quick=args.quick, seconds=round(time.perf_counter() - t0, 2), commit=commit)
                recs.append(rec)
                print(f"{rec['name']:<45} {rec['value']!s:>12} {rec['unit']:<10} ratio={rec['ratio']} met={rec['met']}")
        if not ok:
            failed.append(g)
            print(f"group {g} failed: its previous records are kept", file=sys.stderr)
            continue
        wall = round(time.perf_counter() - t_group, 3)
        dirty = bool(dirty_at_start) or provenance.is_dirty()
        for rec in recs:
            rec.update(wall_s=wall, dirty=dirty)
        new += recs
    records = merge(old, new)
    json_path.write_text(json.dumps(records, indent=1, default=float, allow_nan=False))
    (args.out / "RESULTS.md").write_text(render_markdown(records, group_staleness(records)))
    print(f"wrote {json_path} and {args.out / 'RESULTS.md'}")
    if failed:
        print(f"failed groups: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
