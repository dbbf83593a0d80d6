"""``d3nav paper-tables``: the D³Nav paper's Tables 1-3, filled with what was measured here.

- **Table 1** (world model sizes): L, D_E, D_R, D_A, LR, F1, Prec, DTW, CE, FPS per GPT
  run given (``--gpt RUN``: a ``d3nav train-gpt --out`` folder, or a checkpoint), on the
  dataset's test split (:func:`models.gpt_eval.evaluate_dataset`). F1 is the macro F1
  over templates, Prec the top-1 accuracy (the paper's micro F1 = precision), DTW in
  metres, CE the trajectory cross-entropy in nats, FPS trajectory predictions per second
  at batch 1. Every paper size (:data:`models.gpt.SIZES`, XS-XL) without a run gets a row
  that says it was not trained on this machine.
- **Table 2** (tokenizers): RMSE, masked RMSE, a1, a2, a3 and the compression
  (pixels per token) of each ``--tokenizer CKPT`` on the held-out frames given by
  ``--frames`` (``frames.npy`` folders, e.g. the test recordings' ingest outputs) with
  their ``--importance`` maps (:func:`models.tokenizer_train.eval_tokenizer`). The
  paper's four rows (V16x8 and V32x16, each plain and with importance maps) are always
  listed; a variant without a checkpoint says so.
- **Table 3** (next frame): Abs Rel, Sq Rel, RMSE, a1, a2, a3 of the decoded next frame
  against the decoded ground-truth tokens (:class:`models.vqvae.ReconMetrics` on
  intensities in [0, 1]), for each GPT run and for copying the last input frame.

Everything is computed in this call on the current checkpoints; nothing is copied from
an earlier run. The tables go to ``OUT/paper_tables.md`` and the numbers behind them to
``OUT/paper_tables.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

from models.gpt import SIZES, WorldModelError

log = logging.getLogger(__name__)

NOT_TRAINED = "not trained on this machine"
NO_CHECKPOINT = "not measured: no checkpoint of this variant given"
TABLE2_ROWS = (("V16x8", "8x16", False), ("V16x8 + importance", "8x16", True),
               ("V32x16", "16x32", False), ("V32x16 + importance", "16x32", True))


def _ckpt_of(run: str | Path) -> Path:
    """A checkpoint, or a train-gpt output folder's fine-tuned best checkpoint."""
    p = Path(run)
    if p.is_dir():
        for cand in (p / "finetune" / "best.pt", p / "finetune" / "last.pt", p / "best.pt"):
            if cand.is_file():
                return cand
        raise WorldModelError(f"{p}: no finetune/best.pt, finetune/last.pt or best.pt (a d3nav train-gpt --out "
                              f"folder holds finetune/best.pt)")
    if not p.is_file():
        raise WorldModelError(f"{p}: no such checkpoint or train-gpt folder")
    return p


def _size_of(mc: dict) -> str:
    """The paper size whose layer count and width the model has, else a description."""
    for name, s in SIZES.items():
        if s.get("n_layer") == mc.get("n_layer") and s.get("n_embd") == mc.get("n_embd"):
            return name
    return f"{mc.get('n_layer')}x{mc.get('n_embd')}"


def _check_splits(data: Path) -> None:
    info = data / "meta" / "info.json"
    if not info.is_file():
        raise WorldModelError(f"{data}: no meta/info.json; --data is a dataset folder built by d3nav build")
    splits = json.loads(info.read_text()).get("splits")
    if splits is None:  # no row counts recorded: the shard files say which splits exist
        missing = [s for s in ("train", "test") if not list((data / "data").glob(f"{s}-*.parquet"))]
    else:
        missing = [s for s in ("train", "test") if not (splits.get(s) or {}).get("rows")]
    if missing:
        raise WorldModelError(f"{data}: the split(s) {missing} are missing or empty; the tables need train "
                              f"(for the baselines) and test (held out)")


def world_model_rows(runs: Sequence[str | Path], data: Path, tokenizer: Path | None,
                     max_windows: int | None, window: tuple[int, int, float] = (3, 3, 0.5)) -> list[dict]:
    """Table 1 and Table 3 measurements of every GPT run (one evaluation each)."""
    from models.gpt_checkpoint import load_checkpoint
    from models.gpt_eval import evaluate_dataset

    rows = []
    for run in runs:
        ckpt = _ckpt_of(run)
        train_cfg = load_checkpoint(ckpt).get("train_config") or {}
        res = evaluate_dataset(ckpt, data, tokenizer, "test", *window, max_windows=max_windows,
                               frames=tokenizer is not None, speed_repeats=2)
        mc, tr = res["model_config"], res["traj"]["model"]
        rows.append({
            "run": str(run), "checkpoint": str(ckpt), "size": _size_of(mc), "L": mc["n_layer"],
            "D_E": mc.get("dropout_emb"), "D_R": mc.get("dropout_resid"), "D_A": mc.get("dropout_attn"),
            "LR": train_cfg.get("lr"), "F1": tr["f1"], "Prec": tr["accuracy"], "DTW": tr["dtw_m"],
            "CE": res["ce"].get("traj"), "FPS": res["speed"]["traj_per_s_batch1"], "windows": res["windows"],
            "next_frame": res["next_frame"],
        })
    return rows


def tokenizer_rows(ckpts: Sequence[str | Path], frames: Sequence[str | Path],
                   importance: Sequence[str | Path] | None, max_frames: int) -> list[dict]:
    """Table 2 measurements of every tokenizer checkpoint on the held-out frames."""
    from models.tokenizer_train import eval_tokenizer
    from models.vqvae import load_checkpoint

    out = []
    for ck in ckpts:
        model, meta = load_checkpoint(ck)
        m = eval_tokenizer(ck, frames, importance, max_frames=max_frames)
        grid = tuple(model.cfg.grid)
        weighted = bool((meta.get("train_config") or {}).get("importance_weighting", False))
        out.append({"checkpoint": str(ck), "variant": model.cfg.variant, "importance": weighted,
                    "compression": 128 * 256 / (grid[0] * grid[1]), **{k: m.get(k) for k in (
                        "rmse", "masked_rmse", "a1", "a2", "a3", "psnr", "frames")}})
    return out


def _f(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def render(t1: list[dict], t2: list[dict], data: Path, frames_note: str) -> str:
    """The three tables as Markdown."""
    lines = [f"# D³Nav paper tables, measured on `{data}` (test split)", ""]
    lines += ["## Table 1: world model", "",
              "| size | L | D_E | D_R | D_A | LR | F1 | Prec | DTW (m) | CE | FPS |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    done = {r["size"] for r in t1}
    for r in t1:
        lines.append(f"| {r['size']} | {r['L']} | {_f(r['D_E'], 2)} | {_f(r['D_R'], 2)} | {_f(r['D_A'], 2)} | "
                     f"{_f(r['LR'], 6) if r['LR'] is not None else 'n/a'} | {_f(r['F1'])} | {_f(r['Prec'])} | "
                     f"{_f(r['DTW'], 2)} | {_f(r['CE'])} | {_f(r['FPS'], 1)} |")
    for name, s in SIZES.items():
        if name not in done and name in ("XS", "S", "M", "L", "XL"):
            lines.append(f"| {name} | {s['n_layer']} | {NOT_TRAINED} | | | | | | | | |")
    lines += ["", "F1: macro over templates; Prec: top-1 accuracy (the paper's micro F1 = precision); "
                  "CE: trajectory cross-entropy (nats/token); FPS: trajectory predictions per second at batch 1.",
              "", "## Table 2: tokenizer", "",
              "| tokenizer | RMSE | masked RMSE | a1 | a2 | a3 | compression |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for label, variant, weighted in TABLE2_ROWS:
        got = [r for r in t2 if r["variant"] == variant and r["importance"] == weighted]
        if not got:
            lines.append(f"| {label} | {NO_CHECKPOINT} | | | | | |")
        for r in got:
            lines.append(f"| {label} | {_f(r['rmse'], 4)} | {_f(r['masked_rmse'], 4)} | {_f(r['a1'])} | "
                         f"{_f(r['a2'])} | {_f(r['a3'])} | {r['compression']:.0f}x |")
    lines += ["", f"On {frames_note}; intensities in [0, 1]; compression = pixels per token.", "",
              "## Table 3: next frame", "",
              "| method | Abs Rel | Sq Rel | RMSE | a1 | a2 | a3 |", "| --- | --- | --- | --- | --- | --- | --- |"]
    copy_row = None
    for r in t1:
        nf = r["next_frame"]
        if nf.get("skipped"):
            lines.append(f"| GPT {r['size']} | not measured: {nf['skipped']} | | | | | |")
            continue
        m = nf["model"]["table3"]
        lines.append(f"| GPT {r['size']} | {_f(m['abs_rel'])} | {_f(m['sq_rel'], 4)} | {_f(m['rmse'], 4)} | "
                     f"{_f(m['a1'])} | {_f(m['a2'])} | {_f(m['a3'])} |")
        copy_row = copy_row or nf["copy_last"]["table3"]
    if copy_row:
        c = copy_row
        lines.append(f"| copy last frame | {_f(c['abs_rel'])} | {_f(c['sq_rel'], 4)} | {_f(c['rmse'], 4)} | "
                     f"{_f(c['a1'])} | {_f(c['a2'])} | {_f(c['a3'])} |")
    if not t1:
        lines.append(f"| GPT | {NOT_TRAINED} | | | | | |")
    lines += ["", "Decoded first output frame against the decoded ground-truth tokens (the world model, not the "
                  "tokenizer), intensities in [0, 1].", ""]
    return "\n".join(lines)


def paper_tables(data: str | Path, out: str | Path, gpt_runs: Sequence[str | Path] = (),
                 tokenizers: Sequence[str | Path] = (), frames: Sequence[str | Path] = (),
                 importance: Sequence[str | Path] | None = None, tokenizer: str | Path | None = None,
                 max_windows: int | None = None, max_frames: int = 512,
                 window: tuple[int, int, float] = (3, 3, 0.5)) -> Path:
    """Measure and write ``OUT/paper_tables.md`` (+ ``.json``); returns the Markdown path.

    ``tokenizer``: the dataset's tokenizer checkpoint for decoding next frames (Table 3);
    ``tokenizers`` need ``frames`` to be measured on. Raises :class:`WorldModelError`
    naming what is missing. ``window``: the GPT runs' (n_in, n_out, stride_s), as trained.
    """
    data, out = Path(data), Path(out)
    _check_splits(data)
    if tokenizers and not frames:
        raise WorldModelError("--tokenizer checkpoints need --frames: held-out frames.npy folders to measure on")
    if not gpt_runs and not tokenizers:
        raise WorldModelError("nothing to measure: give --gpt RUN (train-gpt output) and/or --tokenizer CKPT "
                              "with --frames")
    t1 = world_model_rows(gpt_runs, data, Path(tokenizer) if tokenizer else None, max_windows, window)
    t2 = tokenizer_rows(tokenizers, frames, importance, max_frames) if tokenizers else []
    out.mkdir(parents=True, exist_ok=True)
    frames_note = f"{len(frames)} held-out frame folder(s)" if frames else "no frames given"
    md = out / "paper_tables.md"
    md.write_text(render(t1, t2, data, frames_note))
    (out / "paper_tables.json").write_text(json.dumps({"table1": t1, "table2": t2}, indent=1, default=str) + "\n")
    log.info("paper tables written to %s", md)
    return md


def main(argv: list[str] | None = None, find_tokenizer=None) -> int:
    ap = argparse.ArgumentParser(prog="d3nav paper-tables", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="dataset folder (its test split is measured)")
    ap.add_argument("--out", required=True, help="output folder: paper_tables.md and paper_tables.json")
    ap.add_argument("--gpt", nargs="*", default=[], help="train-gpt output folders or GPT checkpoints (Table 1, 3)")
    ap.add_argument("--tokenizer", nargs="*", default=[], help="tokenizer checkpoints (Table 2)")
    ap.add_argument("--frames", nargs="*", default=[], help="held-out frames.npy folders for Table 2")
    ap.add_argument("--importance", nargs="*", default=None, help="importance map folders, one per --frames")
    ap.add_argument("--decoder", default=None, help="tokenizer that decodes the next frames (default: the dataset's)")
    ap.add_argument("--max-windows", type=int, default=None, help="evenly spaced test windows (default: all)")
    ap.add_argument("--n-in", type=int, default=3, help="input frames of the GPT runs' windows (train-gpt's 3)")
    ap.add_argument("--n-out", type=int, default=3, help="output frames (train-gpt's 3)")
    ap.add_argument("--stride", type=float, default=0.5, help="seconds between window frames (train-gpt's 0.5)")
    a = ap.parse_args(argv)
    decoder = a.decoder or (find_tokenizer(a.data) if find_tokenizer and a.gpt else None)
    try:
        md = paper_tables(a.data, a.out, a.gpt, a.tokenizer, a.frames, a.importance, decoder, a.max_windows,
                          window=(a.n_in, a.n_out, a.stride))
    except WorldModelError as e:
        log.error("%s", e)
        return 2
    print(md.read_text())
    return 0
