"""Run the registered benchmarks and write RESULTS.md + results.json.

    python -m tests.bench.run                 # all groups, full budgets
    python -m tests.bench.run --only world    # one group (make bench BENCH=world)
    python -m tests.bench.run --quick --out DIR   # reduced budgets (CI), elsewhere

Benchmark modules are ``tests/bench/bench_<group>.py``; each registers functions with
``tests.bench.harness.register``. A full run replaces the records of the groups it ran
and keeps the others, so ``make bench BENCH=x`` updates one group's figures.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import pkgutil
import platform
import sys
import time
import traceback
from pathlib import Path

from tests.bench.harness import REGISTRY

HERE = Path(__file__).resolve().parent


def discover() -> None:
    for mod in sorted(m.name for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_")):
        importlib.import_module(f"tests.bench.{mod}")


def machine() -> str:
    import os

    return f"{platform.machine()} {os.cpu_count()} cpu {platform.system()} py{platform.python_version()}"


def render_markdown(records: list[dict]) -> str:
    lines = [
        "# Benchmark results",
        "",
        "Written by `make bench` (`python -m tests.bench.run`). Each figure is compared with a",
        "baseline measured in the same run; `ratio` = value / baseline. Absolute times on shared",
        "machines are noise: read the ratios.",
        "",
        "| figure | value | unit | baseline | ratio | target | met | machine | date |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def fmt(x):
        if x is None:
            return "—"
        if isinstance(x, float):
            return f"{x:.4g}"
        return str(x)

    for r in sorted(records, key=lambda r: r["name"]):
        tgt = "—" if r.get("target") is None else f"{r['target_op']} {fmt(r['target'])}" + (
            " (ratio)" if r.get("target_on") == "ratio" else "")
        base = fmt(r.get("baseline"))
        if r.get("baseline_name"):
            base += f" ({r['baseline_name']})"
        met = {True: "yes", False: "**no**", None: "—"}[r.get("met")]
        lines.append(f"| `{r['name']}` | {fmt(r['value'])} | {r['unit']} | {base} | {fmt(r.get('ratio'))} | "
                     f"{tgt} | {met} | {r.get('machine', '')} | {r.get('date', '')} |")
    notes = [r for r in records if r.get("note")]
    if notes:
        lines += ["", "## Notes", ""]
        lines += [f"- `{r['name']}`: {r['note']}" for r in sorted(notes, key=lambda r: r["name"])]
    lines += ["", "Commands: " + ", ".join(sorted({f"`{r['command']}`" for r in records})), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", action="append", default=[], help="benchmark group(s) to run")
    ap.add_argument("--quick", action="store_true", help="reduced budgets (CI)")
    ap.add_argument("--out", type=Path, default=HERE, help="folder for RESULTS.md / results.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    discover()
    groups = args.only or sorted(REGISTRY)
    unknown = [g for g in groups if g not in REGISTRY]
    if unknown:
        print(f"unknown benchmark group(s) {unknown}; known: {sorted(REGISTRY)}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.out / "results.json"
    old = json.loads(json_path.read_text()) if json_path.exists() else []
    command = "make bench-quick" if args.quick else ("make bench" + (f" BENCH={','.join(args.only)}" if args.only else ""))
    new: list[dict] = []
    failed = 0
    for g in groups:
        for fn in REGISTRY[g]:
            t0 = time.perf_counter()
            try:
                figs = fn(args.quick)
            except Exception:  # noqa: BLE001 - one broken benchmark must not hide the others
                failed += 1
                traceback.print_exc()
                continue
            for f in figs:
                rec = f.to_record()
                rec.update(group=g, command=command, date=time.strftime("%Y-%m-%d"), machine=machine(),
                           quick=args.quick, seconds=round(time.perf_counter() - t0, 2))
                new.append(rec)
                print(f"{rec['name']:<45} {rec['value']!s:>12} {rec['unit']:<10} ratio={rec['ratio']} met={rec['met']}")
    ran = set(groups)
    records = [r for r in old if r.get("group") not in ran] + new
    json_path.write_text(json.dumps(records, indent=1, default=float))
    (args.out / "RESULTS.md").write_text(render_markdown(records))
    print(f"wrote {json_path} and {args.out / 'RESULTS.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
