"""Benchmarks of the world model on the world-model dataset (#22; ``make bench BENCH=world_model``).

The input is ``work/world-model/dataset`` (``make world-model`` builds it from
``pipelines/configs/world-model.yaml``: 50 reactive synthetic drives, 40 / 5 / 5 whole
drives per split; skipped when absent). The model is what ``make world-model`` trains,
``d3nav train-gpt --data work/world-model/dataset --out work/world-model/gpt --max-time
3600`` (the device's recipe, on a CPU :func:`models.gpt_train.cpu_recipe` with its steps
fitted to the data and the hour); a checkpoint is reused when this group's code trained it
on this build (as ``gpt_synth`` does), else the bench runs that command itself, timed from
the outside. Every figure is measured on the **test** drives (never used to fit a model,
the templates or the baselines, or to choose a checkpoint), every competitor on the same
windows in the same run (:func:`models.gpt_eval.evaluate_dataset`):

- ``world_model.traj_dtw_m``: mean DTW (m) of the decoded greedy template against the true
  future path, judged against the strongest of constant velocity, constant turn rate, the
  past-token table (its most frequent template, and its mean future path, per past template)
  and the training mean path (the note says whether #22's target, the
  better of the two physics baselines, ``world_model.traj_dtw_best_physics_m``, is met);
- ``world_model.traj_accuracy``: top-1 template accuracy (the paper's F1 = Prec), judged
  against the past-token table (``world_model.traj_accuracy_past_table``) and the nearest
  templates of the path baselines;
- ``world_model.stop_dtw_ratio_vs_cv``: on the windows whose 4 s horizon holds a stop for a
  visible cause (the rows' ``cause``: a pedestrian crossing, a vehicle standing in the
  way), the model's DTW over constant velocity's; target <= 0.8 (20 % better). Only when
  the test split has such windows;
- ``world_model.image_ce``: teacher-forced CE (nats per token) of the output frames' image
  tokens, judged against ``world_model.image_ce_count_table``: "token given the window's
  previous frame's token at the same position" fitted on the training windows, back-off
  weight chosen on the validation windows (:func:`models.commavq.windows_count_table_ce`),
  scored on exactly those tokens;
- ``world_model.traj_future_ce``: teacher-forced CE (nats) of the future-trajectory token
  alone, against the past-token count table's on the same windows (the trajectory CE of
  the training log is mostly the six past-trajectory slots, which the frames nearly fix);
- ``world_model.train_s``: wall time of the training command (target <= 60 min on a CPU);
- ``world_model.build_fresh_s``: wall time of the newest build of the dataset in which no
  stage came from the cache (from its manifest; target <= 90 min). Absent when every
  recorded build reused a cache.

Quick mode builds :mod:`tests.bench.quick_data`'s small dataset, trains a ``tiny`` model for
a few steps and scores 12 windows: a smoke run, not a result.
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

import torch

from tests.bench.bench_gpt import GPT_SOURCES, TRAIN_RECORD, _reusable_checkpoint, run_training
from tests.bench.harness import Figure, register

REPO = Path(__file__).resolve().parents[2]
WM_DATA = REPO / "work" / "world-model" / "dataset"
WM_RUN = REPO / "work" / "world-model" / "gpt"
TRAIN_BUDGET_S = 3600  # make world-model's --max-time
GROUP = "world_model"

log = logging.getLogger(__name__)


def fresh_build_s(data: Path) -> tuple[float | None, str]:
    """Seconds of the newest recorded build of ``data`` that ran every stage (nothing from the
    cache), from the build manifests of its workdir; (None, why) when there is none."""
    from pipelines.manifest import manifests

    build = json.loads((data / "meta" / "build.json").read_text()) if (data / "meta" / "build.json").is_file() else {}
    workdir = Path(((build.get("config") or {}).get("build") or {}).get("workdir") or data.parent.parent)
    if not workdir.is_absolute():
        workdir = REPO / workdir
    try:
        paths = manifests(workdir)
    except FileNotFoundError as e:
        return None, str(e)
    seen = 0
    for p in paths:
        try:
            m = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        out = ((m.get("config") or {}).get("build") or {}).get("output")
        if out is None or (REPO / out).resolve() != data.resolve():
            continue
        seen += 1
        s = m.get("summary") or {}
        if s.get("cached") == 0 and s.get("failed", 0) == 0 and s.get("ran", 0) > 0:
            return float(s["duration_s"]), str(p)
    return None, f"none of the {seen} recorded builds of {data} in {workdir} ran without the cache"


def splits_differ(data: Path) -> str | None:
    """Which split of ``data`` (its ``meta/build.json``) holds other recordings than
    ``pipelines/configs/world-model.yaml`` says; None when they agree."""
    import yaml

    build = json.loads((data / "meta" / "build.json").read_text()) if (data / "meta" / "build.json").is_file() else {}
    built = (build.get("config") or {}).get("splits") or {}
    want = yaml.safe_load((REPO / "pipelines" / "configs" / "world-model.yaml").read_text())["splits"]
    out = []
    for sp in ("train", "validation", "test"):
        b, w = set(built.get(sp) or []), set(want.get(sp) or [])
        if b != w:
            out.append(f"{sp}: only built {sorted(b - w)}, only in the config {sorted(w - b)}")
    return "; ".join(out) or None


def world_model_data(group: str) -> Path | None:
    """``work/world-model/dataset`` when it is built (None, with a warning naming ``group``, when
    not); a RuntimeError when its splits are not the config's (a stale build measures nothing)."""
    if not (WM_DATA / "meta" / "info.json").is_file():
        log.warning("%s benchmark skipped: %s is absent (make world-model)", group, WM_DATA)
        return None
    stale = splits_differ(WM_DATA)
    if stale:
        raise RuntimeError(f"{WM_DATA} was built with other splits than pipelines/configs/world-model.yaml "
                           f"({stale}): rebuild it (make world-model) before measuring")
    return WM_DATA


@register(GROUP, figures=["world_model.traj_dtw_m", "world_model.traj_dtw_best_physics_m",
                          "world_model.traj_accuracy", "world_model.traj_accuracy_past_table",
                          "world_model.image_ce", "world_model.image_ce_count_table", "world_model.traj_future_ce",
                          "world_model.train_s"],
          # only with a stop for a visible cause in the test split / a build recorded without the cache
          optional=["world_model.stop_dtw_ratio_vs_cv", "world_model.build_fresh_s"],
          sources=[*GPT_SOURCES, "models/gpt_plan.py", "models/gpt_eval.py", "models/eval_windows.py",
                   "models/next_frame.py", "models/traj_metrics.py", "models/traj_baselines.py",
                   "models/trajectory_quantizer.py", "pipelines/configs/world-model.yaml"])
def bench_world_model(quick: bool) -> list[Figure]:
    from models.commavq import windows_count_table_ce
    from models.eval_windows import load_windows
    from models.gpt_data import read_info
    from models.gpt_eval import evaluate_dataset
    from models.gpt_train import cpu_recipe, past_template_table, train_gpt
    from pipelines.manifest import dataset_tokenizer

    if quick:
        from tests.bench.quick_data import quick_dataset

        data = quick_dataset()
    else:
        data = world_model_data(GROUP)
        if data is None:
            return []
    torch.set_num_threads(2)
    recipe = cpu_recipe(quick)
    ckpt = WM_RUN / "finetune" / "best.pt"
    why = "quick mode" if quick else _reusable_checkpoint(ckpt, data, WM_RUN, GROUP)
    command = f"d3nav train-gpt --data work/world-model/dataset --out work/world-model/gpt --max-time {TRAIN_BUDGET_S}"
    with tempfile.TemporaryDirectory(prefix="bench_world_model_") as tmp:
        if why is None:
            rec = json.loads((WM_RUN / TRAIN_RECORD).read_text()) if (WM_RUN / TRAIN_RECORD).is_file() else {}
            train_s, steps = rec.get("wall_s"), rec.get("steps", "?")
            source = (f"reused {ckpt.relative_to(REPO)} (trained by this group's code on this build by "
                      f"`{rec.get('command', '?')}` in {train_s or float('nan'):.0f} s, {steps} steps)")
        elif quick:
            t0 = time.perf_counter()
            train_gpt(data, Path(tmp), recipe)
            train_s = time.perf_counter() - t0
            ckpt = Path(tmp) / "finetune" / "best.pt"
            source = f"QUICK recipe (train_gpt in-process), {train_s:.0f} s"
        else:
            summary, train_s = run_training(data, WM_RUN, GROUP, command, ["--max-time", str(TRAIN_BUDGET_S)], why)
            steps = f"{summary['pretrain']['step']} + {summary['finetune']['step']}"
            cut = "; cut short: " + " / ".join(summary["cut_short"]) if summary.get("cut_short") else ""
            source = f"trained in this run ({why}) by `{command}`: {steps} steps, {train_s:.0f} s wall{cut}"
        res = evaluate_dataset(ckpt, data, dataset_tokenizer(data), "test", recipe.n_in, recipe.n_out,
                               recipe.stride_s, max_windows=12 if quick else None, speed_repeats=1 if quick else 2,
                               threads=2)
    tr, sub, ce = res["traj"], res["subsets"], res["ce"]
    # the count table of the windows' image tokens, scored on the very tokens of the model's video CE
    wins = {sp: load_windows(data, sp, recipe.n_in, recipe.n_out, recipe.stride_s,
                             max_windows=12 if (quick and sp == "test") else None)
            for sp in ("train", "validation", "test")}
    table = windows_count_table_ce(wins["train"].image_tokens, wins["validation"].image_tokens,
                                   wins["test"].image_tokens, recipe.n_in, read_info(data).vocab.image_vocab)
    # the future template's CE: the model's (teacher-forced, whole vocabulary) and the past-token
    # count table's (back-off weight chosen on the validation windows) on the same test windows
    last = recipe.n_in - 1
    fut_table, fut_info = past_template_table(
        wins["train"].past_tokens[:, last], wins["train"].future_token, wins["validation"].past_tokens[:, last],
        wins["validation"].future_token, read_info(data).vocab.traj_vocab)
    fut_table_ce = float(-fut_table[wins["test"].past_tokens[:, last], wins["test"].future_token].mean())
    mc = res["model_config"]
    head = (f"test drives {', '.join(res['recordings'])} ({res['windows']} windows of {recipe.n_in}+{recipe.n_out} "
            f"frames {recipe.stride_s} s apart); model '{recipe.size}' ({mc['n_layer']} layers x {mc['n_embd']}), "
            f"{source}{'; QUICK mode: a smoke run' if quick else ''}")

    def subset_line(name: str) -> str:
        s = sub.get(name)
        if not s or not s["n"]:
            return f"{name}: none"
        a, f = s["ade_m"], s["fde_m"]
        return (f"{name} (n={s['n']}): DTW model {s['model']:.1f} / cv {s['cv']:.1f} / ctrv {s['ctrv']:.1f} / "
                f"past-table {s['past_table']:.1f} / mean path {s['mean_path']:.1f} m; ADE/FDE model "
                f"{a['model']:.2f}/{f['model']:.2f}, cv {a['cv']:.2f}/{f['cv']:.2f}, ctrv {a['ctrv']:.2f}/"
                f"{f['ctrv']:.2f}, past-table {a['past_table']:.2f}/{f['past_table']:.2f} m; accuracy model "
                f"{s['model_accuracy']:.3f}, past-table {s['past_table_accuracy']:.3f}; macro F1 model "
                f"{s['model_f1']:.3f}")

    subsets = "; ".join(subset_line(k) for k in ("cause_stop", "cause_turn", "cause_free", "turning", "stopping"))
    paths = (f"ADE / FDE model {tr['model']['ade_m']:.2f} / {tr['model']['fde_m']:.2f} m, constant velocity "
             f"{tr['cv']['ade_m']:.2f} / {tr['cv']['fde_m']:.2f}, constant turn rate {tr['ctrv']['ade_m']:.2f} / "
             f"{tr['ctrv']['fde_m']:.2f}, past-token table {tr['past_table']['ade_m']:.2f} / "
             f"{tr['past_table']['fde_m']:.2f}; ground-truth template (quantization floor) DTW "
             f"{tr['oracle_template']['dtw_m']:.1f} m; macro F1 model {tr['model']['f1']:.3f}, past-token table "
             f"{tr['past_table']['f1']:.3f}; the decodings of least expected squared error: the "
             f"model's probability-weighted template mix DTW {tr['model_expected']['dtw_m']:.1f} m, the past-token "
             f"table's mean path per past template {tr['past_table_mean']['dtw_m']:.1f} m")
    physics = {"constant velocity": tr["cv"]["dtw_m"], "constant turn rate": tr["ctrv"]["dtw_m"]}
    best_physics = min(physics, key=physics.get)
    figs = [
        Figure("world_model.traj_dtw_m", tr["model"]["dtw_m"], "m",
               baselines={**physics, "past-token table": tr["past_table"]["dtw_m"],
                          "past-token table's mean path": tr["past_table_mean"]["dtw_m"],
                          "training mean path": tr["mean_path"]["dtw_m"]}, better="lower",
               note=f"{head}; greedy template decoded vs the row's traj_future (4 s). #22's target is the better "
                    f"of constant velocity and constant turn rate ({best_physics}, {physics[best_physics]:.1f} m): "
                    f"{'met' if tr['model']['dtw_m'] < physics[best_physics] else 'not met'}; the verdict is "
                    f"against every competitor. {paths}; by subset: {subsets}"),
        Figure("world_model.traj_dtw_best_physics_m", physics[best_physics], "m",
               baselines={"training mean path": tr["mean_path"]["dtw_m"],
                          "past-token table": tr["past_table"]["dtw_m"],
                          "past-token table's mean path": tr["past_table_mean"]["dtw_m"]}, better="lower",
               note=f"{best_physics} (the better of constant velocity and constant turn rate) on the same windows"),
        Figure("world_model.traj_accuracy", tr["model"]["accuracy"], "top-1 accuracy",
               baselines={"past-token table": tr["past_table"]["accuracy"],
                          "most frequent template": tr["mostfreq"]["accuracy"],
                          "constant turn rate's nearest template": tr["ctrv"]["accuracy_nearest_template"],
                          "constant velocity's nearest template": tr["cv"]["accuracy_nearest_template"]},
               better="higher", note=f"{head}; top-1 accuracy of the greedy template (the paper's F1 = Prec)"),
        Figure("world_model.traj_accuracy_past_table", tr["past_table"]["accuracy"], "top-1 accuracy",
               note="the count table 'future template given the last input frame's past template', fitted on the "
                    "training windows"),
        Figure("world_model.image_ce", ce["video"], "nats/token",
               baselines={"previous-frame count table": table["ce"]}, better="lower",
               note=f"{head}; teacher-forced CE of the output frames' image tokens ({ce['n_video']} tokens; input "
                    f"frames {ce['image']:.3f}, trajectory {ce['traj']:.3f} nats)"),
        Figure("world_model.image_ce_count_table", table["ce"], "nats/token",
               note=f"token given the window's previous frame's token at the same position, fitted on every "
                    f"frame pair of the training windows, back-off alpha {table['alpha']:g} chosen on the validation "
                    f"windows, scored on the test windows' output frames ({table['n_tokens']} tokens)"),
        Figure("world_model.traj_future_ce", ce["future_traj"], "nats", better="lower",
               baselines={"past-token count table": fut_table_ce},
               note=f"{head}; teacher-forced CE of the future-trajectory token alone ({ce['n_future_traj']} windows; "
                    f"over the whole vocabulary, so not below the CE over the K templates; top-1 among the "
                    f"templates {ce['future_traj_acc']:.3f}); the table: 'future template given the last input "
                    f"frame's past template' fitted on the training windows, back-off alpha {fut_info['alpha']:g} "
                    f"chosen on the validation windows ({len(wins['test'])} test windows)"),
        Figure("world_model.train_s", train_s, "s", target=3600.0, target_op="<=", better="lower",
               note=f"wall time of `{command}` (make world-model's training) on this machine, plan probe "
                    f"included; {source}"),
    ]
    stop = sub.get("cause_stop")
    if stop and stop["n"] and stop["cv"]:
        figs.append(Figure(
            "world_model.stop_dtw_ratio_vs_cv", stop["model"] / stop["cv"], "x", target=0.8, target_op="<=",
            better="lower", baselines={"constant turn rate / constant velocity": stop["ctrv"] / stop["cv"],
                                       "past-token table / constant velocity": stop["past_table"] / stop["cv"]},
            note=f"{head}; on the {stop['n']} test windows with a stop for a visible cause within the horizon: "
                 f"model {stop['model']:.1f} m, constant velocity {stop['cv']:.1f} m (target from #22: 20 % better)"))
    if not quick:
        built, where = fresh_build_s(data)
        if built is not None:
            figs.append(Figure("world_model.build_fresh_s", built, "s", target=5400.0, target_op="<=",
                               better="lower",
                               note=f"a build of pipelines/configs/world-model.yaml with no stage from the cache "
                                    f"(its manifest {where}: summary.duration_s) on this machine"))
        else:
            log.warning("world_model.build_fresh_s not measured: %s", where)
    return figs
