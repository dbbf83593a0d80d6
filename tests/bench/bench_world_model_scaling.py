"""The world model's data-scaling curve (#22 item 5; ``make bench BENCH=world_model_scaling``).

``make scaling-curve``'s run, ``d3nav scaling-curve --data work/world-model/dataset --out
work/world-model/scaling --full-budget 3600`` (:func:`models.scaling.scaling_curve`): the
CPU recipe trained on nested shares (1/8, 1/4, 1/2, all) of the world-model build's 40
training drives with the same budget per training frame, each model scored on the whole
**test** split (never trained on, never used to pick a checkpoint). About 80 min on this
2-core machine, so the curve in ``work/world-model/scaling`` is reused when this group's code
made it (its ``bench-code.txt``, as ``world_model`` reuses its checkpoint); otherwise the
folder is cleared and the curve made again.

- ``world_model_scaling.dtw_ratio_all_vs_smallest``: test DTW of the model trained on all
  drives over that of the one trained on the smallest share (below 1: more drives helped);
  reference: the same ratio of the past-token table fitted on the same shares;
- ``world_model_scaling.image_ce_ratio_all_vs_smallest``: the same for the output frames'
  image-token CE;
- ``world_model_scaling.test_dtw_m`` / ``world_model_scaling.accuracy``: the all-drives
  model, beside constant velocity, constant turn rate and the past-token table on the same
  windows. It is a second, independent training of the shipped recipe, so its difference
  from ``world_model.traj_dtw_m`` shows the spread between runs.

Every note carries the whole curve. Quick mode: the tiny recipe on
:mod:`tests.bench.quick_data`'s one training drive (one share): a smoke run, not a result.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from pathlib import Path

import torch

from tests.bench.bench_gpt import CODE_TAG
from tests.bench.bench_world_model import GROUP as WM_GROUP
from tests.bench.bench_world_model import world_model_data
from tests.bench.harness import GROUPS, Figure, register

REPO = Path(__file__).resolve().parents[2]
CURVE_DIR = REPO / "work" / "world-model" / "scaling"
FULL_BUDGET_S = 3600.0  # make scaling-curve's --full-budget (make world-model's hour)
GROUP = "world_model_scaling"

log = logging.getLogger(__name__)


def _reusable_curve(out: Path, fractions: tuple[float, ...]) -> str | None:
    """Why the curve in ``out`` cannot be reused (None = it can): this group's code must have
    made it (``bench-code.txt``) and ``scaling.json`` must hold a row per fraction."""
    from models.scaling import RESULT_FILE
    from tests.bench.provenance import code_fingerprint

    tag, result = out / CODE_TAG, out / RESULT_FILE
    if not tag.is_file() or tag.read_text().strip() != code_fingerprint(GROUP):
        return f"{out} was made by other code than this commit's (no or another {CODE_TAG})"
    try:
        rows = json.loads(result.read_text())["rows"]
    except (OSError, json.JSONDecodeError, KeyError) as e:
        return f"{result} is unreadable ({e})"
    have = sorted(float(r["fraction"]) for r in rows)
    if have != sorted(fractions):
        return f"{result} holds the shares {have}, not {sorted(fractions)}"
    return None


def curve_line(rows: list[dict]) -> str:
    """The whole curve in one line (the figures' notes)."""
    return "; ".join(
        f"{r['recordings']} drives ({r['frames']} frames, budget {r['budget_s']:.0f} s, trained in "
        f"{r['train_s']:.0f} s, {r['steps'][0]} + {r['steps'][1]} steps): test DTW {r['dtw_m']:.1f} m (past-token "
        f"table {r['past_table_dtw_m']:.1f}), accuracy {r['accuracy']:.3f} (table {r['past_table_accuracy']:.3f}; the table fitted on {r['baseline_train_windows']} windows of these drives), "
        f"trajectory CE {r['traj_ce']:.3f}, image CE {r['image_ce']:.3f}" for r in rows)


@register(GROUP, figures=["world_model_scaling.dtw_ratio_all_vs_smallest",
                          "world_model_scaling.image_ce_ratio_all_vs_smallest",
                          "world_model_scaling.test_dtw_m", "world_model_scaling.accuracy"],
          sources=["models/scaling.py", *GROUPS[WM_GROUP].sources])
def bench_world_model_scaling(quick: bool) -> list[Figure]:
    from models.gpt_train import cpu_recipe
    from models.scaling import FRACTIONS, RESULT_FILE, scaling_curve
    from tests.bench.provenance import code_fingerprint

    recipe = cpu_recipe(quick)
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory(prefix="bench_scaling_") as tmp:
        if quick:
            from tests.bench.quick_data import quick_dataset

            data, out, fractions, budget = quick_dataset(), Path(tmp) / "scaling", (1.0,), recipe.max_time_s
            result = scaling_curve(data, out, fractions, recipe, budget, max_test_windows=12)
            source = "QUICK: the tiny recipe on one drive, a smoke run"
        else:
            data, out, fractions, budget = world_model_data(GROUP), CURVE_DIR, FRACTIONS, FULL_BUDGET_S
            if data is None:
                return []
            why = _reusable_curve(out, fractions)
            if why is None:
                result = json.loads((out / RESULT_FILE).read_text())
                made = f": {result['note']}" if result.get("note") else ""
                source = f"reused {out.relative_to(REPO)} (made by this group's code{made})"
            else:
                log.info("%s: making the curve (%s)", GROUP, why)
                if out.exists():
                    shutil.rmtree(out)
                result = scaling_curve(data, out, fractions, recipe, budget)
                (out / CODE_TAG).write_text(code_fingerprint(GROUP) + "\n")
                source = f"made in this run ({why})"
    rows = sorted(result["rows"], key=lambda r: r["recordings"])
    small, full = rows[0], rows[-1]
    head = (f"the CPU recipe ('{recipe.size}') on {', '.join(str(r['recordings']) for r in rows)} of "
            f"{result['train_recordings']} training drives, {budget:.0f} s for all of them "
            f"({budget / max(1, result['train_frames']):.2f} s per training frame), scored on the "
            f"{full['test_windows']} test windows; {source}; curve: {curve_line(rows)}")
    table_ratio = full["past_table_dtw_m"] / small["past_table_dtw_m"]
    return [
        Figure("world_model_scaling.dtw_ratio_all_vs_smallest", full["dtw_m"] / small["dtw_m"], "x",
               baseline=table_ratio, baseline_name="the past-token table's own ratio, fitted on the same shares",
               note=f"test DTW with {full['recordings']} drives over with {small['recordings']} (below 1: more "
                    f"drives helped); {head}"),
        Figure("world_model_scaling.image_ce_ratio_all_vs_smallest", full["image_ce"] / small["image_ce"], "x",
               note=f"test image-token CE with {full['recordings']} drives over with {small['recordings']}; {head}"),
        Figure("world_model_scaling.test_dtw_m", full["dtw_m"], "m", better="lower",
               baselines={"constant velocity": full["cv_dtw_m"], "constant turn rate": full["ctrv_dtw_m"],
                          "past-token table": full["past_table_dtw_m"]},
               note=f"the model trained on all {full['recordings']} drives, a second training of the shipped "
                    f"recipe beside world_model.traj_dtw_m's; {head}"),
        Figure("world_model_scaling.accuracy", full["accuracy"], "top-1 accuracy", better="higher",
               baselines={"past-token table": full["past_table_accuracy"]},
               note=f"top-1 template accuracy of the model trained on all {full['recordings']} drives; {head}"),
    ]
