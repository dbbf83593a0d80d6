"""The card's words and its sections about the build: formatting helpers, what each column
means, reading the dataset's meta files and shard metadata, the front matter, the sources,
the stages (their words come from the stages' ``description``), the models, the
importance maps and the provenance of every column.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.licence import Licence
from pipelines.contracts.schema import SPLITS
from pipelines.dataset.build_record import NOT_RECORDED, REDACTED
from pipelines.dataset.layout import RECORDINGS_FILE
from pipelines.dataset.licences import source_words

SIZE_BINS = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
             (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M"), (1_000_000_000, "100M<n<1B"))


# ================================================================ formatting helpers


def md_esc(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def md_table(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    out += ["| " + " | ".join(md_esc(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, sort_keys=True, separators=(", ", ": "))
    return str(v)


def flatten(d, prefix: str = "") -> list[tuple[str, object]]:
    if not isinstance(d, dict):
        return [(prefix or "value", d)]
    out: list[tuple[str, object]] = []
    for k in sorted(d):
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(d[k], dict) and d[k]:
            out += flatten(d[k], key)
        else:
            out.append((key, d[k]))
    return out


def count_of(n: int, what: str) -> str:
    return f"{n:,} {what}" + ("" if n == 1 else "s")


def duration_words(seconds: float) -> str:
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h} h {m:02d} min" if h else (f"{m} min {s:02d} s" if m else f"{seconds:.1f} s")


def stage_words(name: str, words: dict[str, str] | None = None) -> str:
    """What stage ``name`` does: ``words[name]`` (the caller's ``{name: Stage.description}``), else
    the ``description`` of a loaded :class:`pipelines.engine.Stage` subclass of that name."""
    if words and name in words:
        return words[name]
    from pipelines.engine import Stage

    todo, seen = list(Stage.__subclasses__()), set()
    while todo:
        cls = todo.pop()
        if cls in seen:
            continue
        seen.add(cls)
        todo += cls.__subclasses__()
        if getattr(cls, "name", None) == name and getattr(cls, "description", ""):
            return cls.description
    return "a stage outside the default DAG (it records no description)"


COLUMN_WORDS = {
    "recording_id": "the recording (meta/recordings.parquet)",
    "frame_index": "frame number within the recording at the dataset rate",
    "timestamp_ns": "grid time of the frame",
    "image_tokens": "codebook indices of the frame's token grid, row-major",
    "traj_future": "waypoints at t + H/N, ..., t + H (x1, y1, x2, y2, ...), ego frame at t: x forward, y left; "
                   "from the smoothed poses",
    "traj_past": "waypoints at t - H, ..., t - H/N, oldest first, from the causal poses (data up to t)",
    "traj_future_valid": "the future path lies inside the recording on valid poses",
    "traj_past_valid": "the past path lies inside the recording on valid causal poses",
    "traj_future_token": "nearest trajectory template in [0, K), -1 where the path is invalid",
    "traj_past_token": "template of the mirrored past path (time reversed, x and y negated), -1 where invalid",
    "pose": "3x4 camera-to-world, row-major (smoothed, metric)",
    "speed_mps": "speed of the vehicle",
    "yaw_rate": "yaw rate of the vehicle",
    "gps_lat": "raw GPS fix nearest in time (null where none)",
    "gps_lon": "raw GPS fix nearest in time (null where none)",
    "cause": "why the ego drives as it does at this frame, from the source's ground truth (the synthetic "
             "world: free, bend, pothole, stop_pedestrian, stop_vehicle, follow, swerve, unexplained); "
             "null where the source does not say",
    "depth_png": "PNG, uint16 millimetres at 128x256, 0 = invalid",
    "semantic_png": "PNG, uint8 d3nav class ids at 128x256",
    "importance_png": "PNG, uint8 importance x 255 at 128x256",
}


# ================================================================ reading the dataset


def read_recordings(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    p = root / RECORDINGS_FILE
    if not p.is_file():
        raise DatasetError(f"{p}: missing (the shards stage writes one row per recording)")
    return pq.read_table(p).to_pylist()


def split_files(root: Path, folder: str, split: str) -> list[Path]:
    return sorted((root / folder).glob(f"{split}-*.parquet"))


def config_info(root: Path, folder: str, with_rows: list[str]) -> dict | None:
    """Features (Hugging Face YAML list) and split sizes of one config's shards."""
    import datasets
    import pyarrow.parquet as pq

    files = [f for s in with_rows for f in split_files(root, folder, s)]
    if not files:
        return None
    schema = pq.read_schema(files[0])
    feats = datasets.Features.from_arrow_schema(schema)
    splits, download = [], 0
    for s in with_rows:
        n_rows = n_bytes = 0
        for f in split_files(root, folder, s):
            md = pq.read_metadata(f)
            n_rows += md.num_rows
            n_bytes += sum(md.row_group(i).total_byte_size for i in range(md.num_row_groups))
            download += f.stat().st_size
        splits.append({"name": s, "num_bytes": int(n_bytes), "num_examples": int(n_rows)})
    return {"features": feats._to_yaml_list(), "splits": splits, "download_size": int(download),
            "dataset_size": int(sum(x["num_bytes"] for x in splits)), "columns": list(schema.names)}


def size_category(n: int) -> str:
    for limit, name in SIZE_BINS:
        if n < limit:
            return name
    return "n>1B"


# ================================================================ the sections


def front_matter(info: dict, recs: list[dict], lic: Licence, configs: dict, title: str) -> str:
    import yaml

    with_rows = [s for s in SPLITS if info["splits"].get(s, {}).get("rows")]
    sources = sorted({r["source"] for r in recs})
    cfg_list = [{"config_name": "default", "default": True,
                 "data_files": [{"split": s, "path": f"data/{s}-*"} for s in with_rows]}]
    tasks = ["robotics", "time-series-forecasting"]
    if "labels" in configs:
        cfg_list.append({"config_name": "labels",
                         "data_files": [{"split": s, "path": f"labels/{s}-*"} for s in with_rows]})
        tasks += ["depth-estimation", "image-segmentation"]
    tags = ["autonomous-driving", "world-model", "trajectory-prediction", "vq-vae", "image-tokens", "d3nav",
            "unstructured-traffic", "parquet"]
    if "synthetic" in sources:
        tags.append("synthetic")
    front = {"pretty_name": title, "license": lic.id}
    if lic.name:
        front["license_name"] = lic.name
    if lic.link:
        front["license_link"] = lic.link
    front.update({
        "task_categories": tasks, "tags": tags,
        "size_categories": [size_category(int(info.get("total_rows", 0)))],
        "annotations_creators": ["machine-generated"],
        "source_datasets": ["original"] if sources == ["synthetic"] else [f"extended|{s}" for s in sources],
        "configs": cfg_list,
        "dataset_info": [{"config_name": name, **{k: v for k, v in c.items() if k != "columns"}}
                         for name, c in configs.items()],
    })
    return yaml.safe_dump(front, sort_keys=False, allow_unicode=True, width=1000)


def sources_section(recs: list[dict], per_lic: dict[str, Licence], fps: float) -> str:
    by: dict[str, list[dict]] = {}
    for r in recs:
        by.setdefault(r["source"], []).append(r)
    lines = []
    for s, rs in sorted(by.items()):
        frames = sum(int(r["frames"]) for r in rs)
        dur = sum(float(r["duration_s"]) for r in rs)
        lines.append(f"- **{s}**: {source_words(s, 'recordings read by the ' + s + ' source')}. "
                     f"{count_of(len(rs), 'recording')}, {count_of(frames, 'frame')} ({duration_words(dur)}); licence "
                     f"`{per_lic[s].id}`.")
    rows = []
    for r in sorted(recs, key=lambda r: (SPLITS.index(r["split"]) if r["split"] in SPLITS else 9,
                                         r["recording_id"])):
        h, p = r.get("camera_height_m"), r.get("camera_pitch_rad")
        rows.append([f"`{r['recording_id']}`", r["source"], f"`{r['spec']}`", r["split"], r["frames"],
                     f"{float(r['duration_s']):.1f}", r["windows"], r["traj_future_valid"],
                     _estimated(f"{r['fx']:.1f}, {r['fy']:.1f}, {r['cx']:.1f}, {r['cy']:.1f}", r, "intrinsics"),
                     _estimated("unknown" if h is None else f"{h:.2f}", r, "height"),
                     _estimated("unknown" if p is None else f"{p:.3f}", r, "pitch"),
                     f"`{r['fingerprint']}`"])
    table = md_table(["recording", "source", "spec", "split", "frames", "duration s", "windows",
                    "valid future paths", "fx, fy, cx, cy (128x256 px)", "camera height m", "pitch rad",
                    "fingerprint"], rows)
    clips = sorted({r["recording_id"] for r in recs if "clip=" in str(r.get("spec", ""))})
    blocks = (f" Recordings {', '.join(f'`{c}`' for c in clips)} are time blocks of a source recording "
              "(`clip=START-END` seconds in the spec; `d3nav build SPEC` makes the missing splits so when it is "
              "given fewer recordings than splits), contiguous, non-overlapping and at least the trajectory "
              "horizon apart, so no path or window crosses a split." if clips else "")
    assumed = sorted(r["recording_id"] for r in recs if "intrinsics: prior" in (r.get("camera_geometry") or ""))
    if assumed:
        from pipelines.sources.camera_prior import PRIOR_HEIGHT_M, PRIOR_HFOV_DEG

        blocks += (f" **No calibration** for {', '.join(f'`{a}`' for a in assumed)}: their camera is assumed "
                   f"(square pixels, principal point at the centre, no distortion, a {PRIOR_HFOV_DEG:g} degree "
                   f"horizontal field of view and, unless given, a {PRIOR_HEIGHT_M:g} m camera height; pitch from "
                   "the road plane), so their trajectories carry the error of that assumption. Give `calib=` or "
                   "`hfov=` in the spec to replace it.")
    estimated = sorted(r["recording_id"] for r in recs
                       if "intrinsics: self-calibrated" in (r.get("camera_geometry") or ""))
    if estimated:
        blocks += (f" **Focal length estimated from the video** for {', '.join(f'`{a}`' for a in estimated)}: "
                   "no calibration file, so the ingest stage ran the VO and a bundle adjustment with the focal "
                   "length free over the first window of frames in which the camera moves (square pixels, principal point at the centre, no "
                   "distortion assumed); the fx, fy in the table is that estimate, and each recording's "
                   "`camera.json` (ingest) holds its standard deviation and rounds. Give `calib=` in the spec to "
                   "replace it.")
    return ("\n".join(lines) + f"\n\nEvery recording is resampled by timestamp to {fps:g} Hz; splits are by "
            f"recording (no recording is in two splits).{blocks} The fingerprint hashes the raw files the source "
            "reads (paths, sizes and sampled content).\n\n" + table)


def stages_table(build: dict, words: dict[str, str] | None = None) -> str:
    rows = []
    for s in build["stages"]:
        runs = s["runs"]
        scope = "per recording" if s["scope"] == "recording" else "global"
        keys = f"`{runs[0]['key']}`" if len(runs) == 1 else f"{len(runs)} keys (below)"
        rows.append([f"`{s['name']}`", stage_words(s["name"], words), scope, s["version"], len(runs), keys])
    return md_table(["stage", "what it does", "scope", "version", "runs", "cache key"], rows)


def _mean_metrics(runs: list[dict]) -> list[tuple[str, str]]:
    vals: dict[str, list[float]] = {}
    other: dict[str, object] = {}
    for r in runs:
        for k, v in (r.get("metrics") or {}).items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                vals.setdefault(k, []).append(float(v))
            else:
                other[k] = v
    out = []
    for k, v in sorted(vals.items()):
        if len(v) == 1:
            out.append((k, fmt(v[0])))
        else:
            out.append((k, f"{fmt(sum(v) / len(v))} (mean of {len(v)}; {fmt(min(v))} to {fmt(max(v))})"))
    out += [(k, fmt(v)) for k, v in sorted(other.items())]
    return out


def stages_detail(build: dict, words: dict[str, str] | None = None) -> str:
    cfg = build["config"]
    parts = []
    for s in build["stages"]:
        runs = s["runs"]
        name = s["name"]
        head = f"#### `{name}` (version {s['version']}, {'per recording' if s['scope'] == 'recording' else 'global'})"
        body = [head, "", stage_words(name, words)[0].upper() + stage_words(name, words)[1:] + "."]
        if len(runs) > 1:
            body.append("\nKeys: " + ", ".join(f"`{r['recording']}` `{r['key']}`" for r in runs) + ".")
        params = cfg.get(name)
        if params is None or params == {}:
            body.append("\nParameters: none (the stage has no configuration).")
        elif params == NOT_RECORDED:
            body.append(f"\nParameters: {NOT_RECORDED}.")
        else:
            body.append("\n" + md_table(["parameter", "value"], [
                [f"`{k}`", "redacted (a secret-looking key)" if v == REDACTED else f"`{fmt(v)}`"]
                for k, v in flatten(params)]))
        models: dict[str, set] = {}
        for r in runs:
            for k, v in (r.get("models") or {}).items():
                models.setdefault(k, set()).add(v or "(none)")
        if models:
            body.append("\nModels: " + "; ".join(f"`{k}` sha256 " + ", ".join(f"`{x}`" for x in sorted(v))
                                                  for k, v in sorted(models.items())) + ".")
        counts: dict[str, float] = {}
        for r in runs:
            for k, v in (r.get("counts") or {}).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    counts[k] = counts.get(k, 0) + v
        if counts:
            what = f"summed over the {len(runs)} runs" if len(runs) > 1 else "of the run"
            body.append(f"\nCounts ({what}): " + ", ".join(f"{k} = {fmt(v)}" for k, v in sorted(counts.items()))
                        + ".")
        metrics = _mean_metrics(runs)
        if metrics:
            body.append("\nMetrics: " + ", ".join(f"{k} = {v}" for k, v in metrics) + ".")
        warns = [w for r in runs for w in (r.get("warnings") or [])]
        if warns:
            shown = "; ".join(md_esc(w) for w in warns[:3])
            more = f" (and {len(warns) - 3} more)" if len(warns) > 3 else ""
            body.append(f"\nWarnings ({len(warns)}): {shown}{more}.")
        parts.append("\n".join(body))
    notes = build.get("notes") or []
    if notes:
        parts.append("Notes on this build record: " + "; ".join(notes) + ".")
    return "\n\n".join(parts)


def _estimated(text: str, rec: dict, what: str) -> str:
    """``text`` marked as estimated (the road plane) or assumed (the no-calibration prior) or
    stated in the spec when the recording's ``camera_geometry`` says so for ``what``
    (height, pitch or intrinsics) rather than the source's files."""
    geo = rec.get("camera_geometry") or ""
    for source, words in (("road_plane", "estimated from the road plane"), ("prior", "assumed: no calibration"),
                          ("spec", "given in the spec"), ("self-calibrated", "estimated from the video")):
        if f"{what}: {source}" in geo:
            return f"{text} ({words})"
    return text


def models_section(info: dict, build: dict) -> str:
    tok = info.get("tokenizer") or {}
    tq = info.get("trajectory_templates") or {}
    fit = tq.get("fit_counts") or {}
    choice = tq.get("k_choice") or {}
    if tq.get("pinned"):
        origin = "pinned by the build's configuration."
    else:
        origin = (f"fitted by K-means on the train split ({fit.get('future_paths', 0)} future and "
                  f"{fit.get('mirrored_past_paths', 0)} mirrored past paths of {fit.get('recordings', 0)} recordings)")
        if choice.get("rule") == "from_paths":
            origin += f"; K is {choice['why']} (pin it with `trajectory_quantizer.k`)."
        elif choice.get("rule") == "pinned":
            origin += f"; K set by `{choice['why']}`."
        else:
            origin += "."
    lines = [
        f"- **Image tokenizer**: variant `{tok.get('variant')}`, token grid {tok.get('grid')}, T = {info['T']} "
        f"tokens per frame, codebook V_img = {info['V_img']}; checkpoint sha256 `{tok.get('sha256')}`.",
        f"- **Trajectory templates** (`meta/trajectory_templates.parquet`): K = {tq.get('K')} templates "
        f"({tq.get('k_fitted')} fitted), sha256 of templates.npy `{tq.get('sha256')}`, {origin}",
    ]
    seen: dict[tuple[str, str], list[str]] = {}
    for s in build["stages"]:
        for r in s["runs"]:
            for k, v in (r.get("models") or {}).items():
                seen.setdefault((k, v or "(none)"), [])
                if s["name"] not in seen[(k, v or "(none)")]:
                    seen[(k, v or "(none)")].append(s["name"])
    if seen:
        lines.append("\nEvery model or checkpoint the stages report (name, sha256, stages that used it):\n")
        lines.append(md_table(["model", "sha256", "used by"],
                            [[f"`{k}`", f"`{v}`", ", ".join(f"`{x}`" for x in st)] for (k, v), st in sorted(seen.items())]))
    return "\n".join(lines)


def importance_section(info: dict, build: dict) -> str:
    from autolabel.importance import ImportanceParams, formula
    from pipelines.config import from_dict

    cfg = build["config"].get("importance")
    prov = {k: v for k, v in (info.get("provenance") or {}).items() if k.startswith("importance")}
    for s in build["stages"]:
        if s["name"] == "importance":
            for r in s["runs"]:
                for k, v in (r.get("provenance") or {}).items():
                    prov.setdefault(k, v)
    used = isinstance(cfg, dict)
    import dataclasses

    known = {f.name for f in dataclasses.fields(ImportanceParams)}
    # the stage's config may carry stage-level keys beside the map's parameters
    params = from_dict(ImportanceParams, {k: v for k, v in (cfg or {}).items() if k in known},
                       "importance") if used else ImportanceParams()
    f = formula(params)
    p = f["parameters"]
    text = []
    if used:
        text.append("The `importance` stage computed one map per frame with these parameters "
                    "(`autolabel.importance.formula`):")
    else:
        text.append("This build ran no `importance` stage. For reference, d3nav defines the importance map "
                    "(which weights the tokenizer's reconstruction loss and the masked RMSE) with these default "
                    "parameters (`autolabel.importance.formula`):")
    text.append(f"\n```text\n{f['formula']}\n```\n")
    rng, res = f.get("range"), f.get("resolution")
    text.append("Parameters" + (f" (maps in [{rng[0]}, {rng[1]}]" if rng else "")
                + (f" at {res[0]}x{res[1]})" if res else (")" if rng else "")) + ":\n")
    text.append(md_table(["parameter", "value"], [[f"`{k}`", f"`{fmt(v)}`"] for k, v in p.items()
                                                 if k != "class_weights"]))
    if isinstance(p.get("class_weights"), dict):
        text.append("\nClass weights c[class]:\n")
        text.append(md_table(["class", "weight"], [[c, fmt(w)] for c, w in p["class_weights"].items()]))
    if prov:
        text.append("\nProvenance of the maps in this dataset: "
                    + "; ".join(f"`{k}`: {v}" for k, v in sorted(prov.items())) + ".")
    return "\n".join(text)


FRAME_COLUMN_STAGE = {
    "recording_id": "registry", "frame_index": "ingest", "timestamp_ns": "ingest",
    "image_tokens": "image_tokens", "traj_future": "trajectories", "traj_past": "trajectories",
    "traj_future_valid": "trajectories", "traj_past_valid": "trajectories",
    "traj_future_token": "trajectory_tokens", "traj_past_token": "trajectory_tokens", "pose": "pose_graph",
    "speed_mps": "pose_graph", "yaw_rate": "pose_graph", "gps_lat": "ingest (GPS stream)",
    "gps_lon": "ingest (GPS stream)", "cause": "ingest (source ground truth)",
}


def provenance_section(info: dict, build: dict, recs: list[dict]) -> str:
    """One row per (column, source): the dataset-wide provenance of ``info.json`` and the
    stages' per-recording provenance, with the recordings each applies to ("all" only
    when it is every recording)."""
    n_rec = len(recs)
    per: dict[str, dict[str, set]] = {}
    for s in build["stages"]:
        for r in s["runs"]:
            for col, src in (r.get("provenance") or {}).items():
                per.setdefault(col, {}).setdefault(f"{src} (stage `{s['name']}`)", set()).add(r["recording"] or "all")
    for srcs in per.values():  # a global stage repeating what the per-recording runs said adds nothing
        if any("all" not in rids for rids in srcs.values()):
            for k in [k for k, rids in srcs.items() if rids == {"all"}]:
                del srcs[k]

    def who(rids: set) -> str:
        return "all" if "all" in rids or len(rids) >= n_rec else ", ".join(f"`{x}`" for x in sorted(rids))

    rows, shown = [], set()
    for col, src in sorted((info.get("provenance") or {}).items()):
        same = [k for k in per.get(col, {}) if k.startswith(src)]
        rids = set().union(*(per[col][k] for k in same)) if same else {"all"}
        shown.update((col, k) for k in same)
        rows.append([f"`{col}`", src, who(rids)])
    for col, srcs in sorted(per.items()):
        for src, rids in sorted(srcs.items()):
            if (col, src) not in shown:
                rows.append([f"`{col}`", src, who(rids)])
    pose_rows = [r for r in rows if r[0] == "`pose`"]
    pose_src = pose_rows[0][1] if len(pose_rows) == 1 else ("the `pose` rows above" if pose_rows else None)
    for col in ("traj_future", "traj_past", "speed_mps", "yaw_rate"):
        if not any(r[0] == f"`{col}`" for r in rows):
            rows.append([f"`{col}`", "computed from the poses" + (f"; `pose`: {pose_src}" if pose_src else ""), "all"])
    text = md_table(["column", "provenance", "recordings"], rows)
    depth_cfg = (build.get("config") or {}).get("depth")
    if any(r[0] == "`depth`" for r in rows) and isinstance(depth_cfg, dict):
        if depth_cfg.get("boost"):
            text += ("\n\nThe `depth` column is **boosted** (`depth.boost=true`): the backend ran at a low and a high "
                     "resolution of the source frames, merged by edge density, with patch refinement.")
        else:
            text += ("\n\nThe `depth` column is **not boosted** (`depth.boost=false`, the default): at the build's "
                     "128x256 processing, boosting (which reads the source frames) sharpens the depth edges but "
                     "costs several times the depth stage's CPU time and did not lower AbsRel on held-out synthetic "
                     "frames (bench figures `depth.default_boost_*`); set `depth.boost=true` for sharper edges.")
    return text

