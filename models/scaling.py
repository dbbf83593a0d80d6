"""The world model's data-scaling curve (#22 item 5): does training on more drives help?

``scaling_curve(data_dir, out_dir)`` trains the same recipe on nested shares (default 1/8,
1/4, 1/2 and all) of a dataset's training recordings, with the same wall-clock budget per
training frame (a share of the frames gets that share of the full run's budget, so the
steps scale with the data as :func:`models.gpt_train.prepare_run` fits them), and scores
each model on the whole **test** split (never trained on, never used to choose a
checkpoint; each run picks its ``best.pt`` on the whole validation split) with
:func:`models.gpt_eval.evaluate_dataset`: trajectory DTW (m), top-1 accuracy, the
teacher-forced trajectory and image-token cross-entropies (nats per token), beside
constant velocity / constant turn rate / the past-token table on the same windows (the
physics baselines do not depend on the share; the table is fitted on the windows of the
share's own drives, as the model is trained on them).

The shares are nested (a seeded permutation of the recording ids, each share a prefix of
it), so a bigger share only adds drives. ``<out>/scaling.json`` holds the rows,
``<out>/scaling.png`` the figure (:func:`plot_curve`), which ``d3nav report`` shows when it
finds the file. A re-run resumes: each share trains into ``<out>/share-<n>of<N>/``.

``main(argv)`` is ``d3nav scaling-curve``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from models.gpt import WorldModelError

log = logging.getLogger(__name__)

FRACTIONS = (0.125, 0.25, 0.5, 1.0)
RESULT_FILE = "scaling.json"
FIGURE_FILE = "scaling.png"


def nested_shares(recordings: list[str], fractions: tuple[float, ...], seed: int = 0) -> dict[float, list[str]]:
    """For each fraction in (0, 1], the first ``max(1, round(f * n))`` recordings of one seeded
    permutation of ``recordings`` (sorted first, so the shares do not depend on their order)."""
    if not recordings:
        raise WorldModelError("no training recordings to share out")
    bad = [f for f in fractions if not 0 < f <= 1]
    if bad:
        raise WorldModelError(f"fractions must be in (0, 1], got {bad}")
    order = [sorted(recordings)[i] for i in np.random.default_rng(seed).permutation(len(recordings))]
    return {f: order[:max(1, round(f * len(order)))] for f in sorted(fractions)}


def scaling_curve(data_dir: str | Path, out_dir: str | Path, fractions: tuple[float, ...] = FRACTIONS,
                  recipe=None, full_budget_s: float | None = None, seed: int = 0,
                  max_test_windows: int | None = None) -> dict:
    """Train and score one model per share (module doc); returns and writes the rows.

    ``recipe``: a :class:`models.gpt_train.GPTTrainConfig` (default: the CPU recipe);
    ``full_budget_s``: the budget of the run on all recordings (default the recipe's
    ``max_time_s``), each share getting its share of the training frames times it."""
    from models.gpt_data import ShardWindows
    from models.gpt_train import cpu_recipe, train_gpt

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    recipe = recipe or cpu_recipe()
    full = full_budget_s if full_budget_s is not None else recipe.max_time_s
    if full is None:
        raise WorldModelError("a scaling curve needs a budget for the full run (full_budget_s or the recipe's "
                              "max_time_s): the same budget per frame is what makes the shares comparable")
    frames = ShardWindows(data_dir, recipe.train_split, recipe.n_in, recipe.n_out, recipe.stride_s,
                          "frames").frames_by_recording()
    total = sum(len(v) for v in frames.values())
    shares = nested_shares(list(frames), fractions, seed)
    rows = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for f, recs in shares.items():
        n_frames = sum(len(frames[r]) for r in recs)
        budget = full * n_frames / total
        run = out_dir / f"share-{len(recs)}of{len(frames)}"
        cfg = dataclasses.replace(recipe, train_recordings=recs, max_time_s=budget)
        log.info("scaling curve: %d of %d training recordings (%d frames), budget %.0f s -> %s", len(recs),
                 len(frames), n_frames, budget, run)
        t0 = time.perf_counter()
        summary = train_gpt(data_dir, run, cfg)
        train_s = time.perf_counter() - t0
        if summary.get("status") == "nan":
            raise WorldModelError(f"{run}: training stopped on a non-finite loss")
        rows.append({"fraction": f, "recordings": len(recs), "frames": n_frames, "budget_s": budget,
                     "train_s": train_s, "steps": [summary["pretrain"].get("step"), summary["finetune"]["step"]],
                     **score_share(run, data_dir, recs, recipe, max_test_windows), "run": str(run)})
    result = {"data_dir": str(data_dir), "split": "test", "full_budget_s": full, "seed": seed,
              "train_recordings": len(frames), "train_frames": total, "rows": rows,
              "recipe": dataclasses.asdict(dataclasses.replace(recipe, train_recordings=None))}
    (out_dir / RESULT_FILE).write_text(json.dumps(result, indent=1, default=float) + "\n")
    plot_curve(result, out_dir / FIGURE_FILE)
    return result


def score_share(run: str | Path, data_dir: str | Path, recordings: list[str], recipe,
                max_test_windows: int | None = None) -> dict:
    """One share's row figures: its ``run/finetune/best.pt`` on the whole test split, beside
    the baselines, the past-token table fitted on ``recordings`` (the share's drives) only.
    DTW in metres, cross-entropies in nats per token."""
    from models.gpt_eval import evaluate_dataset

    res = evaluate_dataset(Path(run) / "finetune" / "best.pt", data_dir, None, "test", recipe.n_in, recipe.n_out,
                           recipe.stride_s, max_windows=max_test_windows, frames=False, speed_repeats=1,
                           train_recordings=recordings)
    tr, ce = res["traj"], res["ce"]
    return {"test_windows": res["windows"], "dtw_m": tr["model"]["dtw_m"], "accuracy": tr["model"]["accuracy"],
            "traj_ce": ce["traj"], "image_ce": ce["video"], "cv_dtw_m": tr["cv"]["dtw_m"],
            "ctrv_dtw_m": tr["ctrv"]["dtw_m"], "past_table_dtw_m": tr["past_table"]["dtw_m"],
            "past_table_accuracy": tr["past_table"]["accuracy"],
            "baseline_train_windows": res["baseline_train_windows"]}


def plot_curve(result: dict, png: str | Path | None = None):
    """The curve as a matplotlib figure (test DTW against training recordings, log2 axis,
    with the physics baselines; the cross-entropies on a second panel); saved to ``png``
    when given. Returns the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(result["rows"], key=lambda r: r["recordings"])
    x = [r["recordings"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=100)
    a.plot(x, [r["dtw_m"] for r in rows], "o-", label="world model")
    a.plot(x, [r["past_table_dtw_m"] for r in rows], "s--", label="past-token table (same share)")
    a.axhline(min(rows[0]["cv_dtw_m"], rows[0]["ctrv_dtw_m"]), color="grey", ls=":",
              label="best of constant velocity / turn rate")
    a.set(xscale="log", xlabel="training recordings", ylabel="test DTW (m)", title="trajectory")
    a.set_xticks(x, [str(v) for v in x])
    a.legend(fontsize=7)
    b.plot(x, [r["traj_ce"] for r in rows], "o-", label="trajectory tokens")
    b.plot(x, [r["image_ce"] for r in rows], "s-", label="output-frame image tokens")
    b.set(xscale="log", xlabel="training recordings", ylabel="test CE (nats/token)", title="cross-entropy")
    b.set_xticks(x, [str(v) for v in x])
    b.legend(fontsize=7)
    fig.suptitle(f"data scaling: same recipe, {result['full_budget_s'] / max(1, result['train_frames']):.2f} s of "
                 f"training per frame", fontsize=9)
    fig.tight_layout()
    if png is not None:
        fig.savefig(png, dpi=100, bbox_inches="tight")
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="d3nav scaling-curve",
                                 description="Train the world model on 1/8, 1/4, 1/2 and all of a dataset's training "
                                             "recordings (same recipe, same budget per frame) and score each on the "
                                             "test split; writes scaling.json and scaling.png. A re-run resumes.")
    ap.add_argument("--data", type=Path, required=True, help="dataset folder")
    ap.add_argument("--out", type=Path, required=True, help="output folder (one run per share inside)")
    ap.add_argument("--fractions", default=",".join(str(f) for f in FRACTIONS),
                    help="comma-separated shares of the training recordings (default 0.125,0.25,0.5,1.0)")
    ap.add_argument("--full-budget", type=float, default=None,
                    help="seconds of training for all recordings (default: the CPU recipe's 1800); a share gets its "
                         "share of the frames times this")
    ap.add_argument("--config", type=Path, help="JSON GPTTrainConfig to use instead of the CPU recipe")
    ap.add_argument("--max-test-windows", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0, help="the permutation of the recordings")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from models.gpt_train import read_train_config

    try:
        fr = tuple(float(x) for x in args.fractions.split(",") if x.strip())
        recipe = read_train_config(args.config) if args.config else None
        res = scaling_curve(args.data, args.out, fr, recipe, args.full_budget, args.seed, args.max_test_windows)
    except (WorldModelError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in res["rows"]:
        log.info("%d recordings: test DTW %.1f m, accuracy %.3f, trajectory CE %.3f, image CE %.3f", r["recordings"],
                 r["dtw_m"], r["accuracy"], r["traj_ce"], r["image_ce"] if r["image_ce"] is not None else math.nan)
    print(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
