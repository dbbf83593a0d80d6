"""The card's sections about the dataset itself: its files, features, token and sequence
layouts, splits, windows, how to load it, limitations and licence."""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.contracts.licence import Licence
from pipelines.contracts.schema import SPLITS, Vocab, frame_block_len, sequence_len
from pipelines.dataset.card_sections import (
    COLUMN_WORDS,
    count_of,
    fmt,
    md_esc,
    md_table,
    split_files,
)
from pipelines.dataset.layout import BUILD_FILE


def files_section(root: Path, record_size: int) -> str:
    meta_words = {
        "meta/info.json": "schema with dtypes and shapes, fps, T, V_img, K, token ids, tokenizer and templates "
                          "sha256, code version, config hash, counts, every shard's size and sha256",
        "meta/stats.json": "per-column statistics per split, code and template histograms, held-out "
                           "quantization error",
        "meta/recordings.parquet": "one row per recording: id, source, split, frames, duration, intrinsics "
                                   "of the 128x256 frames, camera height and pitch, label provenance",
        "meta/trajectory_templates.parquet": "the K templates (2N float32 each) with length, speed, train count",
        "meta/windows.parquet": "valid training runs per split (split, recording_id, start_frame, n_frames)",
        BUILD_FILE: "the build record this card is rendered from: config, registry, every stage run's key, "
                    "counts, metrics, models and provenance",
        "README.md": "this card",
    }
    rows = []
    for rel, words in meta_words.items():
        p = root / rel
        if rel == "README.md":
            rows.append([f"`{rel}`", "this card", words])
        elif rel == BUILD_FILE:
            rows.append([f"`{rel}`", f"{record_size:,}", words])
        elif p.is_file():
            rows.append([f"`{rel}`", f"{p.stat().st_size:,}", words])
    for folder, what in (("data", "frame rows (config `default`)"), ("labels", "labels (config `labels`)")):
        for s in SPLITS:
            fs = split_files(root, folder, s)
            if fs:
                rows.append([f"`{folder}/{s}-*.parquet`", f"{sum(f.stat().st_size for f in fs):,}",
                             f"{what}, split {s}: {count_of(len(fs), 'shard')}, one Parquet row group per recording"])
    return md_table(["path", "bytes", "content"], rows)


ARROW_DTYPES = {"float": "float32", "double": "float64", "halffloat": "float16"}


def features_section(info: dict, config: str, columns: list[str]) -> str:
    feats = (info.get("configs", {}).get(config) or {}).get("features") or info.get("features") or {}
    rows = []
    for name in [c for c in columns if c in feats] + [c for c in feats if c not in columns]:
        f = feats[name]
        shape = "scalar" if f.get("shape") == [1] else "x".join(str(x) for x in f.get("shape", []))
        rows.append([f"`{name}`", ARROW_DTYPES.get(f.get("dtype"), f.get("dtype")), shape, f.get("unit", "-"),
                     "yes" if f.get("nullable") else "no", COLUMN_WORDS.get(name, "-")])
    return md_table(["column", "dtype", "shape", "unit", "nullable", "meaning"], rows)


def token_layout(info: dict) -> str:
    v = Vocab(image_vocab=int(info["V_img"]), traj_vocab=int(info["K"]))
    grid = info.get("grid") or (info.get("tokenizer") or {}).get("grid")
    rows = [
        ["image codes", f"[0, {v.image_vocab})", f"`image_tokens`: T = {info['T']} per frame"
         + (f", a {grid[0]}x{grid[1]} grid flattened row-major" if grid else "")],
        ["trajectory templates", f"[{v.traj_offset}, {v.traj_offset + v.traj_vocab})",
         f"template k is token {v.traj_offset} + k (`traj_*_token` stores k; -1 = invalid, never a token)"],
        ["BOS_FRAME", str(v.bos_frame), "starts every frame block"],
        ["BOS_TRAJ", str(v.bos_traj), "precedes the future trajectory token"],
        ["EOS", str(v.eos), "ends a window"],
        ["PAD", str(v.pad), "pads to the block size (no loss)"],
    ]
    return (md_table(["tokens", "ids", "meaning"], rows) + f"\n\nVocabulary size {v.size}. The ids are derived from "
            "V_img and K by `pipelines.contracts.schema.Vocab` and stored in `meta/info.json` `token_ids`; read them "
            "from there rather than hard-coding them.")


def sequence_layout(info: dict) -> str:
    T = int(info["T"])
    n_in = n_out = 6
    length = sequence_len(n_in, n_out, T)
    return ("A training window of F_in input and F_out output frames is laid out as\n\n```text\n"
            "for each input frame i:   BOS_FRAME  past_traj_token(i)  image_tokens(i)[0..T)\n"
            "then:                     BOS_TRAJ   future_traj_token(last input frame)\n"
            "for each output frame j:  BOS_FRAME  past_traj_token(j)  image_tokens(j)[0..T)\n"
            "EOS, then PAD to the block size (PAD positions carry no loss)\n```\n\n"
            f"so the trajectory comes after one forward pass over the inputs, before any future frame is "
            f"generated. A frame block is {frame_block_len(T)} tokens (2 + T); a window of {n_in} + {n_out} "
            f"frames is {length} tokens before padding (`pipelines.contracts.schema.sequence_len`).")


def splits_section(info: dict) -> str:
    rows = []
    for s in SPLITS:
        d = info["splits"].get(s, {})
        rows.append([s, d.get("recordings", 0), d.get("rows", 0), d.get("shards", 0), d.get("windows", 0),
                     d.get("frames_in_windows", 0), d.get("recordings_without_valid_trajectories", 0)])
    empty = [s for s in SPLITS if not info["splits"].get(s, {}).get("rows")]
    tail = (f"\n\nSplit(s) {', '.join(empty)} hold no rows and are not in `configs`." if empty else "")
    return md_table(["split", "recordings", "frames", "shards", "windows (runs)", "frames in windows",
                   "recordings without valid trajectories"], rows) + tail


def windows_section(info: dict) -> str:
    w = info.get("windows") or {}
    return (f"`meta/windows.parquet` lists runs: {w.get('definition', 'stretches of valid frames')}. Runs have at "
            f"least {w.get('min_frames')} frames (contiguous: consecutive timestamps one period apart within "
            f"{w.get('gap_tolerance')} of a period). A loader of F_in + F_out frames at a stride of s frames "
            "may start at every frame `start` of a run with `start + (F_in + F_out - 1) * s < start_frame + "
            "n_frames`.")


def load_code(repo: str, hub: bool, info: dict, labels: bool) -> str:
    with_rows = [s for s in SPLITS if info["splits"].get(s, {}).get("rows")]
    first = with_rows[0]
    lines = ["import json", "from pathlib import Path", "", "from datasets import load_dataset"]
    if hub:
        lines.insert(3, "from huggingface_hub import hf_hub_download")
    lines += ["", f"REPO = {json.dumps(repo)}" + ("  # the dataset on the Hugging Face Hub" if hub else
                                                    "  # the dataset folder"),
              f"ds = load_dataset(REPO)  # config 'default': splits {', '.join(with_rows)}",
              f"row = ds[{json.dumps(first)}][0]",
              f"assert len(row[\"image_tokens\"]) == {int(info['T'])} and len(row[\"traj_future\"]) == "
              f"{2 * int(info['N_waypoints'])}", ""]
    if hub:
        lines.append('info = json.loads(Path(hf_hub_download(REPO, "meta/info.json", repo_type="dataset")).read_text())')
    else:
        lines.append('info = json.loads((Path(REPO) / "meta" / "info.json").read_text())')
    lines += ['ids = info["token_ids"]  # BOS_FRAME, BOS_TRAJ, EOS, PAD, traj_offset, vocab_size',
              'windows = load_dataset(REPO, data_files="meta/windows.parquet", split="train")  # valid runs',
              'templates = load_dataset(REPO, data_files="meta/trajectory_templates.parquet", split="train")',
              'assert len(templates) == info["K"]']
    if labels:
        lines += ["", "import io", "", "import numpy as np", "from PIL import Image", "",
                  f"labels = load_dataset(REPO, \"labels\", split={json.dumps(first)})",
                  'depth_mm = np.array(Image.open(io.BytesIO(labels[0]["depth_png"])))  # uint16 mm, 0 = invalid',
                  "assert depth_mm.shape == (128, 256)"]
    return "\n".join(lines)


def load_section(repo: str, hub: bool, info: dict, labels: bool) -> str:
    return ("With the `datasets` library (the card's `configs` name the shards of every split):\n\n```python\n"
            + load_code(repo, hub, info, labels) + "\n```\n\n"
            "`pipelines.dataset.reader.DatasetReader` of d3nav streams ready-made world-model windows "
            "(the sequence layout above) from a copy of this folder.")


def limitations_section(info: dict, build: dict, recs: list[dict], stats: dict) -> str:
    sources = sorted({r["source"] for r in recs})
    out = []
    if sources == ["synthetic"]:
        out.append("- **Synthetic, not real.** Every frame is rendered by d3nav's procedural world: simple "
                   "geometry and procedural textures, no weather, night, motion blur, rolling shutter or "
                   "sensor noise of a real camera; traffic follows scripted behaviours. Models trained here "
                   "need real data before they can be trusted on a road.")
    elif "synthetic" in sources:
        out.append("- **Synthetic and real recordings are mixed** (`source` in `meta/recordings.parquet`); "
                   "the synthetic ones lack the appearance and behaviour statistics of real traffic.")
    else:
        out.append(f"- **Real recordings from {', '.join(sources)}**: a few cameras, routes and times of day; "
                   "they are not a balanced sample of roads, weather or traffic.")
    prov = []
    for s in build["stages"]:
        for r in s["runs"]:
            prov += [f"{k}: {v}" for k, v in (r.get("provenance") or {}).items()]
    prov += [f"{k}: {v}" for k, v in (info.get("provenance") or {}).items()]
    gt = sorted({p for p in prov if "ground truth" in p.lower() or "source-provided" in p.lower()})
    out.append("- **Auto-labels, not ground truth.** Poses, trajectories and (where present) depth, "
               "segmentation and importance maps were computed by the build's labellers, so they carry their "
               "errors (odometry drift, scale, missed objects); the provenance table above says which labeller "
               "made each column." + (" Columns that are the recordings' own labels (source-provided or ground "
                                     "truth) instead: " + "; ".join(gt) + "." if gt else ""))
    figures = []
    for s in ("validation", "test"):
        q = (stats.get(s) or {}).get("trajectory_quantization", {}).get("future")
        if q:
            figures.append(f"{s} future paths: template ADE {q['ade_mean_m']:.2f} m, FDE {q['fde_mean_m']:.2f} m")
    for st in build["stages"]:
        if st["scope"] == "global":
            for r in st["runs"]:
                for k, v in sorted((r.get("metrics") or {}).items()):
                    if k.startswith("validation_") and isinstance(v, (int, float)) and st["name"] != "shards":
                        figures.append(f"`{st['name']}` {k} = {fmt(v)}")
    if figures:
        out.append("- **Quantization error.** Tokens are lossy: " + "; ".join(figures) + ".")
    else:
        out.append("- **Quantization error.** Image and trajectory tokens are lossy codes; `meta/stats.json` "
                   "holds the held-out quantization error of the trajectory templates.")
    no_traj = sum(info["splits"].get(s, {}).get("recordings_without_valid_trajectories", 0) for s in SPLITS)
    n_rows = int(info.get("total_rows", 0))
    valid = sum(int(r["traj_future_valid"]) for r in recs)
    out.append(f"- **Coverage.** {valid:,} of {n_rows:,} frames have a valid future path (the first and last "
               f"{info['horizon_s']:g} s of a recording have none)"
               + (f"; {no_traj} recording(s) have no valid trajectory at all (odometry failed)" if no_traj else "")
               + f". The templates were fitted on the train split only, so rare manoeuvres map to the "
                 f"nearest of K = {info['K']} templates.")
    out.append("- **Biases.** The trajectory distribution follows the recorded drives (mostly forward driving "
               "at city speeds); GPS is raw and often missing (`gps_lat` null); frames are cropped to 128x256 "
               "around the horizon, so nearby objects at the image edges are cut.")
    warns = info.get("warnings") or []
    if warns:
        out.append(f"- **Build warnings** ({len(warns)}): " + "; ".join(md_esc(w) for w in warns[:5])
                   + (f" (and {len(warns) - 5} more in meta/info.json)" if len(warns) > 5 else "") + ".")
    return "\n".join(out)


def licence_section(lic: Licence, per: dict[str, Licence]) -> str:
    head = f"`{lic.id}`" + (f" ({lic.name}, {lic.link})" if lic.name else (f" ({lic.link})" if lic.link else ""))
    lines = [f"The dataset's licence: {head}. A dataset carries the licence of the recordings it is made from:",
             ""]
    for s, L in sorted(per.items()):
        extra = f", {L.link}" if L.link else ""
        lines.append(f"- `{s}`: `{L.id}`{' (' + L.name + ')' if L.name else ''}{extra}: {L.text}.")
    if lic.id == "unknown":
        lines.append("\nThe licence is not declared, so this card must not be published as it is.")
    lines.append("\nThe d3nav code that built it is MIT-licensed; the citation below is requested.")
    return "\n".join(lines)

