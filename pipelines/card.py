"""The dataset card: ``README.md`` of a dataset folder, rendered from the build and checked offline.

:func:`render_card` fills ``dataset_cards/default.md`` (a :class:`string.Template`) from

- the dataset's meta files (``meta/info.json``, ``meta/stats.json``,
  ``meta/recordings.parquet``, the shards' schemas and Parquet metadata), and
- the build record: the manifest of the build that made the dataset
  (``<workdir>/manifest.json``, found by the dataset's ``dataset_id`` = the ``shards``
  key), or the dataset's own ``meta/build.json``, the deterministic extract of that
  manifest :func:`write_card` stores beside the card (config, registry, every stage
  run's key, counts, metrics, models, provenance and warnings; no timings, no command
  line), so a published copy can be re-rendered for another target without the
  workdir.

The card has YAML front matter (``license``, ``task_categories``, ``tags``,
``size_categories``, ``configs`` with ``data_files``, ``dataset_info`` with the
features of every config from the shards' Arrow schemas and each split's
``num_examples`` and ``num_bytes`` (uncompressed bytes from the Parquet metadata)) and
the prose sections of :data:`REQUIRED_SECTIONS`. ``datasets.load_dataset(DIR)`` reads
the folder through ``configs`` and verifies ``num_examples`` against the rows it reads.

Licences: a dataset carries the licence of its sources (:data:`SOURCE_LICENCES`):
synthetic → CC-BY-4.0, kitti → CC-BY-NC-SA-3.0, cityscapes → ``other`` (the Cityscapes
terms); ``bdd`` and ``video`` recordings are the user's, whose licence is declared with
``licences={"bdd": "cc-by-nc-4.0"}`` (a Hugging Face licence id, or a mapping
``{"license": "other", "license_name": ..., "license_link": ...}``); undeclared, the card
says ``unknown`` and :func:`check_card` with ``for_publish=True`` refuses it. Recordings
of several licences give ``license: other`` naming each.

:func:`check_card` is the offline check (``huggingface_hub.DatasetCard.validate`` needs
the Hub's web API): the card parses with ``huggingface_hub.DatasetCard``; required
fields exist with the right types; configs match the files; split sizes and features
match the shards; every required section has content; no placeholder text; the load
snippet parses; the citation names the paper and its authors.
"""

from __future__ import annotations

import ast
import json
import logging
import os
import re
import uuid
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.licence import LICENCE_ID_RE, Licence
from pipelines.contracts.schema import SPLITS, Vocab, frame_block_len, sequence_len

log = logging.getLogger(__name__)

BUILD_FILE = "meta/build.json"
BUILD_FORMAT = "d3nav-build/1"
REDACTED = "***"
NOT_RECORDED = "not recorded (redacted in the manifest)"

REQUIRED_SECTIONS = (
    "Dataset summary", "How it was made", "Dataset structure", "How to load", "Intended uses",
    "Limitations and biases", "Licence", "Citation",
)
PLACEHOLDERS = (
    r"\[More Information Needed\]", r"\bTODO\b", r"\bTBD\b", r"\bFIXME\b", r"\bXXX\b", r"lorem ipsum",
    r"\{\{", r"\}\}", r"\*\*\*", r"<fill", r"\bplaceholder\b", r"\bN/A\b",
)
CITATION_AUTHORS = ("Aditya NG", "Dhruval PB", "Jehan Shalabi", "Shubhankar Jape", "Xueji Wang", "Zubin Jacob")
PAPER_TITLE = "Data-Driven Driving Agents for Autonomous Vehicles in Unstructured Traffic"
HF_TASK_CATEGORIES = frozenset({
    "robotics", "time-series-forecasting", "depth-estimation", "image-segmentation", "image-to-image",
    "video-classification", "reinforcement-learning", "image-feature-extraction", "other",
})
SIZE_BINS = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
             (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M"), (1_000_000_000, "100M<n<1B"))


# ================================================================ licences


SOURCE_LICENCES: dict[str, Licence | None] = {
    "synthetic": Licence("cc-by-4.0", text="rendered by d3nav's procedural world of unstructured traffic; the "
                                           "generated data are released under Creative Commons Attribution 4.0"),
    "kitti": Licence("cc-by-nc-sa-3.0", link="https://www.cvlibs.net/datasets/kitti/",
                     text="derived from the KITTI odometry benchmark, whose data are licensed Creative Commons "
                          "Attribution-NonCommercial-ShareAlike 3.0: non-commercial use only, derivatives share "
                          "alike, attribution to Geiger et al."),
    "cityscapes": Licence("other", name="cityscapes-terms", link="https://www.cityscapes-dataset.com/license/",
                          text="derived from Cityscapes-layout data (Cityscapes or IDD), whose terms allow "
                               "non-commercial research and teaching use only and forbid redistributing the "
                               "images; check that your use of the derived tokens and labels is covered"),
    # the user's own recordings: the licence must be declared (licences={"bdd": ...})
    "bdd": None,
    "video": None,
}

SOURCE_CITATIONS = {
    "kitti": ("Geiger, A., Lenz, P., Urtasun, R. \"Are we ready for Autonomous Driving? The KITTI Vision "
              "Benchmark Suite\". CVPR 2012."),
    "cityscapes": ("Cordts, M. et al. \"The Cityscapes Dataset for Semantic Urban Scene Understanding\". "
                   "CVPR 2016."),
}

SOURCE_WORDS = {
    "synthetic": "d3nav's procedural synthetic world of unstructured traffic: ray-cast 3-D scenes, no real "
                 "camera data",
    "bdd": "Bengaluru Driving Dataset-layout recordings (phone video with GPS / IMU)",
    "video": "video files with calibration and optional sensor logs",
    "kitti": "KITTI odometry sequences",
    "cityscapes": "Cityscapes-layout image sequences",
}


def licences_for(sources: list[str], declared: dict | None = None) -> tuple[Licence, dict[str, Licence]]:
    """(the dataset's licence, {source: licence}) for the source kinds of its recordings."""
    declared = dict(declared or {})
    per: dict[str, Licence] = {}
    for s in sorted(set(sources)):
        if s in declared:
            per[s] = Licence.coerce(declared[s], s)
        elif SOURCE_LICENCES.get(s) is not None:
            per[s] = SOURCE_LICENCES[s]
        else:
            per[s] = Licence("unknown", text=f"the `{s}` recordings are the builder's own and their licence was "
                                             f"not declared (declare it: licences={{'{s}': ID}}, "
                                             f"d3nav publish --license {s}=ID)")
    kinds = {(lic.id, lic.name) for lic in per.values()}
    if len(kinds) == 1:
        return next(iter(per.values())), per
    if any(lic.id == "unknown" for lic in per.values()):
        return Licence("unknown", text="some sources have no declared licence"), per
    return Licence("other", name="mixed-source-licences",
                   text="the recordings come from sources with different licences; each recording keeps "
                        "its source's licence and the most restrictive one governs the dataset as a whole"), per


# ================================================================ the build record


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing ({what})") from e
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def dataset_root(folder: str | Path) -> Path:
    """The dataset folder (holds ``meta/info.json``) given it or the folder above ``dataset/``."""
    folder = Path(folder)
    for cand in (folder, folder / "dataset"):
        if (cand / "meta" / "info.json").is_file():
            return cand
    raise DatasetError(f"{folder}: not a d3nav dataset folder (no meta/info.json; expected the build's "
                       "dataset, e.g. work/dataset)")


def _shards_key(manifest: dict) -> str | None:
    for s in manifest.get("stages", []):
        if s.get("name") == "shards":
            for r in s.get("runs", []):
                return r.get("key")
    return None


def find_manifest(dataset_dir: str | Path) -> Path | None:
    """The manifest of the build that made ``dataset_dir`` (its ``shards`` key = ``dataset_id``).

    Looks in ``meta/build.json``'s workdir, the folder above the dataset (the default
    ``build.output`` is ``<workdir>/dataset``) and the workdir of a cache copy
    (``<workdir>/cache/shards/<key>/dataset``): ``manifest.json`` first, then
    ``manifests/*.json`` newest first. None when no manifest matches.
    """
    root = dataset_root(dataset_dir)
    info = _read_json(root / "meta" / "info.json", "dataset info")
    want = info.get("dataset_id")
    workdirs: list[Path] = []
    bpath = root / BUILD_FILE
    if bpath.is_file():
        try:
            wd = json.loads(bpath.read_text()).get("config", {}).get("build", {}).get("workdir")
            if wd:
                workdirs.append(Path(wd))
        except (json.JSONDecodeError, AttributeError):
            pass
    absroot = root.absolute()
    workdirs.append(absroot.parent)
    if len(absroot.parents) > 3 and absroot.parents[2].name == "cache":
        workdirs.append(absroot.parents[3])
    seen: set[Path] = set()
    for wd in workdirs:
        if wd in seen:
            continue
        seen.add(wd)
        cands = [wd / "manifest.json"]
        if (wd / "manifests").is_dir():
            cands += sorted((wd / "manifests").glob("*.json"), reverse=True)
        for c in cands:
            if not c.is_file():
                continue
            try:
                if _shards_key(json.loads(c.read_text())) == want:
                    return c
            except (OSError, json.JSONDecodeError):
                continue
    return None


def _has_redacted(obj) -> bool:
    if isinstance(obj, str):
        return obj == REDACTED
    if isinstance(obj, dict):
        return any(_has_redacted(v) for v in obj.values())
    if isinstance(obj, list):
        return any(_has_redacted(v) for v in obj)
    return False


def _replace_redacted(obj):
    if isinstance(obj, str):
        return NOT_RECORDED if obj == REDACTED else obj
    if isinstance(obj, dict):
        return {k: _replace_redacted(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_replace_redacted(v) for v in obj]
    return obj


RESULT_FIELDS = ("counts", "metrics", "models", "provenance", "warnings")


def _unredact(build: dict, notes: list[str]) -> None:
    """Recover values the manifest redacted from the cache (``_stage.json``, stage ``info.json``).

    The manifest redacts every key containing a secret-looking word, which also hits
    harmless keys such as ``tokenizer`` or ``image_tokens``; a stage run's own
    ``_stage.json`` in the cache holds the exact StageResult.
    """
    wd = build.get("config", {}).get("build", {}).get("workdir")
    cache = Path(wd) / "cache" if wd else None
    recovered, lost = set(), set()
    for st in build["stages"]:
        for run in st["runs"]:
            if not any(_has_redacted(run.get(f)) for f in RESULT_FIELDS):
                continue
            p = cache / st["name"] / run["key"] / "_stage.json" if cache else None
            if p is not None and p.is_file():
                res = json.loads(p.read_text())
                for f in RESULT_FIELDS:
                    run[f] = res.get(f, run.get(f))
                recovered.add(st["name"])
            else:
                lost.add(st["name"])
    cfg = build.get("config", {})
    for name, section in list(cfg.items()):
        if section != REDACTED:
            continue
        st = next((s for s in build["stages"] if s["name"] == name), None)
        found = None
        if st is not None and cache is not None:
            for run in st["runs"][:1]:
                d = cache / name / run["key"]
                for info in sorted(d.glob("*/info.json")) if d.is_dir() else []:
                    try:
                        data = json.loads(info.read_text())
                    except json.JSONDecodeError:
                        continue
                    if isinstance(data.get("config"), dict):
                        found = {"model": data["config"]}
                        if isinstance(data.get("train_config"), dict):
                            found["train"] = data["train_config"]
                        break
        if found is not None:
            cfg[name] = found
            notes.append(f"the manifest redacted the `{name}` parameters (its key contains a secret-looking "
                         f"word); they were read from the stage's output info.json")
        else:
            cfg[name] = NOT_RECORDED
            notes.append(f"the manifest redacted the `{name}` parameters (its key contains a secret-looking "
                         "word) and no copy of them was found")
    if recovered:
        notes.append("stage results the manifest redacted were read from the cache's _stage.json of: "
                     + ", ".join(sorted(recovered)))
    if lost:
        notes.append("some values of " + ", ".join(sorted(lost)) + " were redacted in the manifest and the "
                     "cache no longer holds them")
    build["stages"] = _replace_redacted(build["stages"])


def load_build(dataset_dir: str | Path, manifest_path: str | Path | None = None) -> dict:
    """The build record of a dataset (see the module docstring).

    ``manifest_path`` given: that manifest (it must be the build of this dataset: its
    ``shards`` key equals ``meta/info.json`` ``dataset_id``). Else ``meta/build.json``
    when present, else :func:`find_manifest`. Runs carry ``status`` and ``duration_s``
    only when read from a manifest. Raises :class:`DatasetError` when nothing is found.
    """
    root = dataset_root(dataset_dir)
    info = _read_json(root / "meta" / "info.json", "dataset info")
    notes: list[str] = []
    if manifest_path is None and (root / BUILD_FILE).is_file():
        rec = _read_json(root / BUILD_FILE, "the build record written with the card")
        if rec.get("format") != BUILD_FORMAT:
            raise DatasetError(f"{root / BUILD_FILE}: format {rec.get('format')!r}, expected {BUILD_FORMAT!r}")
        if rec.get("dataset_id") != info.get("dataset_id"):
            raise DatasetError(f"{root / BUILD_FILE}: record of dataset {rec.get('dataset_id')}, but "
                               f"meta/info.json is dataset {info.get('dataset_id')}; re-render the card")
        rec["source"] = BUILD_FILE
        return rec
    if manifest_path is None:
        manifest_path = find_manifest(root)
        if manifest_path is None:
            raise DatasetError(f"{root}: no build record: no {BUILD_FILE} and no manifest of dataset "
                               f"{info.get('dataset_id')} beside it; pass the build's manifest "
                               "(<workdir>/manifest.json)")
    m = _read_json(Path(manifest_path), "build manifest")
    if _shards_key(m) != info.get("dataset_id"):
        raise DatasetError(f"{manifest_path}: manifest of another build (shards key {_shards_key(m)}), this "
                           f"dataset is {info.get('dataset_id')}; pass the manifest of the build that made it")
    stages = []
    for s in m.get("stages", []):
        stages.append({"name": s["name"], "version": s.get("version"), "scope": s.get("scope"),
                       "runs": [{k: r.get(k) for k in ("recording", "key", "status", "duration_s", *RESULT_FIELDS,
                                                      "error")} for r in s.get("runs", [])]})
    build = {
        "format": BUILD_FORMAT, "dataset_id": info.get("dataset_id"), "config": m.get("config", {}),
        "registry": m.get("registry", []), "stages": stages, "code": m.get("code", {}),
        "tools": m.get("tools", {}), "created_utc": m.get("created_utc"), "summary": m.get("summary", {}),
        "source": str(manifest_path), "notes": notes,
    }
    for run in (r for s in stages for r in s["runs"]):
        for f in RESULT_FIELDS:
            run[f] = run.get(f) or ([] if f == "warnings" else {})
    _unredact(build, notes)
    return build


def build_record_json(build: dict, licences: dict | None = None) -> dict:
    """The deterministic part of a build record, as ``meta/build.json`` stores it."""
    keep_run = ("recording", "key", *RESULT_FIELDS)
    return {
        "format": BUILD_FORMAT, "dataset_id": build["dataset_id"], "config": build["config"],
        "registry": build["registry"], "code": build["code"], "tools": build["tools"],
        "stages": [{"name": s["name"], "version": s["version"], "scope": s["scope"],
                    "runs": [{k: r.get(k) for k in keep_run} for r in s["runs"]]} for s in build["stages"]],
        "notes": list(build.get("notes", [])),
        "card": {"licences": {k: licence_json(v) for k, v in sorted((licences or {}).items())}},
    }


def licence_json(value) -> str | dict:
    """A declared licence as ``meta/build.json`` stores it (what :meth:`Licence.coerce` reads)."""
    if isinstance(value, Licence):
        return {"license": value.id, "license_name": value.name, "license_link": value.link, "text": value.text}
    return value


# ================================================================ formatting helpers


def _esc(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _table(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    out += ["| " + " | ".join(_esc(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _fmt(v) -> str:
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


def _flatten(d, prefix: str = "") -> list[tuple[str, object]]:
    if not isinstance(d, dict):
        return [(prefix or "value", d)]
    out: list[tuple[str, object]] = []
    for k in sorted(d):
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(d[k], dict) and d[k]:
            out += _flatten(d[k], key)
        else:
            out.append((key, d[k]))
    return out


def _n(n: int, what: str) -> str:
    return f"{n:,} {what}" + ("" if n == 1 else "s")


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h} h {m:02d} min" if h else (f"{m} min {s:02d} s" if m else f"{seconds:.1f} s")


STAGE_WORDS = {
    "registry": "lists the recordings, fingerprints their raw files and assigns splits",
    "ingest": "reads the recording, resamples it to the dataset rate and makes the 128x256 frames "
              "(resize + crop that keeps the horizon)",
    "tracks": "Shi-Tomasi corners tracked by pyramidal KLT with a forward-backward check",
    "vo": "monocular visual odometry: 5-point RANSAC, PnP, gtsam sliding-window and final bundle adjustment",
    "depth": "metric depth per frame (multi-view plane sweep, stereo, the source's depth or a network)",
    "pose_graph": "gtsam fusion of VO, GPS, IMU, wheel speed and camera height: metric smoothed and causal poses",
    "trajectories": "future (smoothed poses) and past (causal poses) ego paths of every frame",
    "segmentation": "instances and semantic maps of vehicles, two-wheelers and pedestrians",
    "importance": "importance maps: class weights x depth fall-off, a margin around objects",
    "tokenizer": "VQ-VAE frame tokenizer trained on the train split (or a pinned checkpoint)",
    "image_tokens": "every frame encoded by the tokenizer to T codebook indices",
    "trajectory_quantizer": "K-means trajectory templates on the train split's future and mirrored past paths",
    "trajectory_tokens": "nearest template of every valid future and mirrored past path",
    "shards": "frame rows written as sharded Parquet with meta/ (this dataset)",
}


def _stage_words(name: str) -> str:
    if name in STAGE_WORDS:
        return STAGE_WORDS[name]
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
    "depth_png": "PNG, uint16 millimetres at 128x256, 0 = invalid",
    "semantic_png": "PNG, uint8 d3nav class ids at 128x256",
    "importance_png": "PNG, uint8 importance x 255 at 128x256",
}


# ================================================================ reading the dataset


def _recordings(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    p = root / "meta" / "recordings.parquet"
    if not p.is_file():
        raise DatasetError(f"{p}: missing (the shards stage writes one row per recording)")
    return pq.read_table(p).to_pylist()


def _split_files(root: Path, folder: str, split: str) -> list[Path]:
    return sorted((root / folder).glob(f"{split}-*.parquet"))


def _config_info(root: Path, folder: str, with_rows: list[str]) -> dict | None:
    """Features (Hugging Face YAML list) and split sizes of one config's shards."""
    import datasets
    import pyarrow.parquet as pq

    files = [f for s in with_rows for f in _split_files(root, folder, s)]
    if not files:
        return None
    schema = pq.read_schema(files[0])
    feats = datasets.Features.from_arrow_schema(schema)
    splits, download = [], 0
    for s in with_rows:
        n_rows = n_bytes = 0
        for f in _split_files(root, folder, s):
            md = pq.read_metadata(f)
            n_rows += md.num_rows
            n_bytes += sum(md.row_group(i).total_byte_size for i in range(md.num_row_groups))
            download += f.stat().st_size
        splits.append({"name": s, "num_bytes": int(n_bytes), "num_examples": int(n_rows)})
    return {"features": feats._to_yaml_list(), "splits": splits, "download_size": int(download),
            "dataset_size": int(sum(x["num_bytes"] for x in splits)), "columns": list(schema.names)}


def _size_category(n: int) -> str:
    for limit, name in SIZE_BINS:
        if n < limit:
            return name
    return "n>1B"


# ================================================================ the sections


def _front_matter(info: dict, recs: list[dict], lic: Licence, configs: dict, title: str) -> str:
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
        "size_categories": [_size_category(int(info.get("total_rows", 0)))],
        "annotations_creators": ["machine-generated"],
        "source_datasets": ["original"] if sources == ["synthetic"] else [f"extended|{s}" for s in sources],
        "configs": cfg_list,
        "dataset_info": [{"config_name": name, **{k: v for k, v in c.items() if k != "columns"}}
                         for name, c in configs.items()],
    })
    return yaml.safe_dump(front, sort_keys=False, allow_unicode=True, width=1000)


def _sources_section(recs: list[dict], per_lic: dict[str, Licence], fps: float) -> str:
    by: dict[str, list[dict]] = {}
    for r in recs:
        by.setdefault(r["source"], []).append(r)
    lines = []
    for s, rs in sorted(by.items()):
        frames = sum(int(r["frames"]) for r in rs)
        dur = sum(float(r["duration_s"]) for r in rs)
        lines.append(f"- **{s}**: {SOURCE_WORDS.get(s, 'recordings read by the ' + s + ' source')}. "
                     f"{_n(len(rs), 'recording')}, {_n(frames, 'frame')} ({_duration(dur)}); licence "
                     f"`{per_lic[s].id}`.")
    rows = []
    for r in sorted(recs, key=lambda r: (SPLITS.index(r["split"]) if r["split"] in SPLITS else 9,
                                         r["recording_id"])):
        h, p = r.get("camera_height_m"), r.get("camera_pitch_rad")
        rows.append([f"`{r['recording_id']}`", r["source"], f"`{r['spec']}`", r["split"], r["frames"],
                     f"{float(r['duration_s']):.1f}", r["windows"], r["traj_future_valid"],
                     f"{r['fx']:.1f}, {r['fy']:.1f}, {r['cx']:.1f}, {r['cy']:.1f}",
                     "unknown" if h is None else f"{h:.2f}", "unknown" if p is None else f"{p:.3f}",
                     f"`{r['fingerprint']}`"])
    table = _table(["recording", "source", "spec", "split", "frames", "duration s", "windows",
                    "valid future paths", "fx, fy, cx, cy (128x256 px)", "camera height m", "pitch rad",
                    "fingerprint"], rows)
    return ("\n".join(lines) + f"\n\nEvery recording is resampled by timestamp to {fps:g} Hz; splits are by "
            "recording (no recording is in two splits). The fingerprint hashes the raw files the source "
            "reads (paths, sizes and sampled content).\n\n" + table)


def _stages_table(build: dict) -> str:
    rows = []
    for s in build["stages"]:
        runs = s["runs"]
        scope = "per recording" if s["scope"] == "recording" else "global"
        keys = f"`{runs[0]['key']}`" if len(runs) == 1 else f"{len(runs)} keys (below)"
        rows.append([f"`{s['name']}`", _stage_words(s["name"]), scope, s["version"], len(runs), keys])
    return _table(["stage", "what it does", "scope", "version", "runs", "cache key"], rows)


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
            out.append((k, _fmt(v[0])))
        else:
            out.append((k, f"{_fmt(sum(v) / len(v))} (mean of {len(v)}; {_fmt(min(v))} to {_fmt(max(v))})"))
    out += [(k, _fmt(v)) for k, v in sorted(other.items())]
    return out


def _stages_detail(build: dict) -> str:
    cfg = build["config"]
    parts = []
    for s in build["stages"]:
        runs = s["runs"]
        name = s["name"]
        head = f"#### `{name}` (version {s['version']}, {'per recording' if s['scope'] == 'recording' else 'global'})"
        body = [head, "", _stage_words(name)[0].upper() + _stage_words(name)[1:] + "."]
        if len(runs) > 1:
            body.append("\nKeys: " + ", ".join(f"`{r['recording']}` `{r['key']}`" for r in runs) + ".")
        params = cfg.get(name)
        if params is None or params == {}:
            body.append("\nParameters: none (the stage has no configuration).")
        elif params == NOT_RECORDED:
            body.append(f"\nParameters: {NOT_RECORDED}.")
        else:
            body.append("\n" + _table(["parameter", "value"], [
                [f"`{k}`", "redacted (a secret-looking key)" if v == REDACTED else f"`{_fmt(v)}`"]
                for k, v in _flatten(params)]))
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
            body.append(f"\nCounts ({what}): " + ", ".join(f"{k} = {_fmt(v)}" for k, v in sorted(counts.items()))
                        + ".")
        metrics = _mean_metrics(runs)
        if metrics:
            body.append("\nMetrics: " + ", ".join(f"{k} = {v}" for k, v in metrics) + ".")
        warns = [w for r in runs for w in (r.get("warnings") or [])]
        if warns:
            shown = "; ".join(_esc(w) for w in warns[:3])
            more = f" (and {len(warns) - 3} more)" if len(warns) > 3 else ""
            body.append(f"\nWarnings ({len(warns)}): {shown}{more}.")
        parts.append("\n".join(body))
    notes = build.get("notes") or []
    if notes:
        parts.append("Notes on this build record: " + "; ".join(notes) + ".")
    return "\n\n".join(parts)


def _models_section(info: dict, build: dict) -> str:
    tok = info.get("tokenizer") or {}
    tq = info.get("trajectory_templates") or {}
    fit = tq.get("fit_counts") or {}
    lines = [
        f"- **Image tokenizer**: variant `{tok.get('variant')}`, token grid {tok.get('grid')}, T = {info['T']} "
        f"tokens per frame, codebook V_img = {info['V_img']}; checkpoint sha256 `{tok.get('sha256')}`.",
        f"- **Trajectory templates** (`meta/trajectory_templates.parquet`): K = {tq.get('K')} templates "
        f"({tq.get('k_fitted')} fitted), sha256 of templates.npy `{tq.get('sha256')}`, "
        + ("pinned by the build's configuration." if tq.get("pinned") else
           f"fitted by K-means on the train split ({fit.get('future_paths', 0)} future and "
           f"{fit.get('mirrored_past_paths', 0)} mirrored past paths of {fit.get('recordings', 0)} recordings)."),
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
        lines.append(_table(["model", "sha256", "used by"],
                            [[f"`{k}`", f"`{v}`", ", ".join(f"`{x}`" for x in st)] for (k, v), st in sorted(seen.items())]))
    return "\n".join(lines)


def _importance_section(info: dict, build: dict) -> str:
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
    text.append(_table(["parameter", "value"], [[f"`{k}`", f"`{_fmt(v)}`"] for k, v in p.items()
                                                 if k != "class_weights"]))
    if isinstance(p.get("class_weights"), dict):
        text.append("\nClass weights c[class]:\n")
        text.append(_table(["class", "weight"], [[c, _fmt(w)] for c, w in p["class_weights"].items()]))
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
    "gps_lon": "ingest (GPS stream)",
}


def _provenance_section(info: dict, build: dict, recs: list[dict]) -> str:
    n_rec = len(recs)
    per: dict[str, dict[str, set]] = {}
    for s in build["stages"]:
        for r in s["runs"]:
            for col, src in (r.get("provenance") or {}).items():
                per.setdefault(col, {}).setdefault(f"{src} (stage `{s['name']}`)", set()).add(r["recording"] or "all")
    rows = []
    for col, src in sorted((info.get("provenance") or {}).items()):
        rows.append([f"`{col}`", src, "all"])
    for col, srcs in sorted(per.items()):
        for src, rids in sorted(srcs.items()):
            if any(row[0] == f"`{col}`" and src.startswith(row[1]) for row in rows):
                continue
            who = "all" if "all" in rids or len(rids) == n_rec else ", ".join(f"`{x}`" for x in sorted(rids))
            rows.append([f"`{col}`", src, who])
    pose_src = next((r[1] for r in rows if r[0] == "`pose`"), None)
    derived = []
    for col in ("traj_future", "traj_past", "speed_mps", "yaw_rate"):
        if not any(r[0] == f"`{col}`" for r in rows):
            derived.append([f"`{col}`", "computed from the poses" + (f"; `pose`: {pose_src}" if pose_src else ""),
                            "all"])
    rows += derived
    return _table(["column", "provenance", "recordings"], rows)


def _files_section(root: Path, record_size: int) -> str:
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
            fs = _split_files(root, folder, s)
            if fs:
                rows.append([f"`{folder}/{s}-*.parquet`", f"{sum(f.stat().st_size for f in fs):,}",
                             f"{what}, split {s}: {_n(len(fs), 'shard')}, one Parquet row group per recording"])
    return _table(["path", "bytes", "content"], rows)


ARROW_DTYPES = {"float": "float32", "double": "float64", "halffloat": "float16"}


def _features_section(info: dict, config: str, columns: list[str]) -> str:
    feats = (info.get("configs", {}).get(config) or {}).get("features") or info.get("features") or {}
    rows = []
    for name in [c for c in columns if c in feats] + [c for c in feats if c not in columns]:
        f = feats[name]
        shape = "scalar" if f.get("shape") == [1] else "x".join(str(x) for x in f.get("shape", []))
        rows.append([f"`{name}`", ARROW_DTYPES.get(f.get("dtype"), f.get("dtype")), shape, f.get("unit", "-"),
                     "yes" if f.get("nullable") else "no", COLUMN_WORDS.get(name, "-")])
    return _table(["column", "dtype", "shape", "unit", "nullable", "meaning"], rows)


def _token_layout(info: dict) -> str:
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
    return (_table(["tokens", "ids", "meaning"], rows) + f"\n\nVocabulary size {v.size}. The ids are derived from "
            "V_img and K by `pipelines.contracts.schema.Vocab` and stored in `meta/info.json` `token_ids`; read them "
            "from there rather than hard-coding them.")


def _sequence_layout(info: dict) -> str:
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


def _splits_section(info: dict) -> str:
    rows = []
    for s in SPLITS:
        d = info["splits"].get(s, {})
        rows.append([s, d.get("recordings", 0), d.get("rows", 0), d.get("shards", 0), d.get("windows", 0),
                     d.get("frames_in_windows", 0), d.get("recordings_without_valid_trajectories", 0)])
    empty = [s for s in SPLITS if not info["splits"].get(s, {}).get("rows")]
    tail = (f"\n\nSplit(s) {', '.join(empty)} hold no rows and are not in `configs`." if empty else "")
    return _table(["split", "recordings", "frames", "shards", "windows (runs)", "frames in windows",
                   "recordings without valid trajectories"], rows) + tail


def _windows_section(info: dict) -> str:
    w = info.get("windows") or {}
    return (f"`meta/windows.parquet` lists runs: {w.get('definition', 'stretches of valid frames')}. Runs have at "
            f"least {w.get('min_frames')} frames (contiguous: consecutive timestamps one period apart within "
            f"{w.get('gap_tolerance')} of a period). A loader of F_in + F_out frames at a stride of s frames "
            "may start at every frame `start` of a run with `start + (F_in + F_out - 1) * s < start_frame + "
            "n_frames`.")


def _snippet(repo: str, hub: bool, info: dict, labels: bool) -> str:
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


def _load_section(repo: str, hub: bool, info: dict, labels: bool) -> str:
    return ("With the `datasets` library (the card's `configs` name the shards of every split):\n\n```python\n"
            + _snippet(repo, hub, info, labels) + "\n```\n\n"
            "`pipelines.dataset.reader.DatasetReader` of d3nav streams ready-made world-model windows "
            "(the sequence layout above) from a copy of this folder.")


def _limitations(info: dict, build: dict, recs: list[dict], stats: dict) -> str:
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
                        figures.append(f"`{st['name']}` {k} = {_fmt(v)}")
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
        out.append(f"- **Build warnings** ({len(warns)}): " + "; ".join(_esc(w) for w in warns[:5])
                   + (f" (and {len(warns) - 5} more in meta/info.json)" if len(warns) > 5 else "") + ".")
    return "\n".join(out)


def _licence_section(lic: Licence, per: dict[str, Licence]) -> str:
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


# ================================================================ render, check, write


def _title(info: dict) -> str:
    return f"D³Nav driving tokens and trajectories: {info.get('name') or 'dataset'}"


def render_card(dataset_dir: str | Path, manifest_path: str | Path | None = None, *, repo: str | None = None,
                licences: dict | None = None, hub: bool = False, build: dict | None = None) -> str:
    """The card text of a dataset folder (see the module docstring).

    ``manifest_path``: the build's manifest (default: ``meta/build.json``, else the
    manifest found beside the dataset); or ``build``: a build record already loaded
    (:func:`card_record`). ``repo``: what the load snippet opens (a Hub repo id with
    ``hub=True``; default the dataset folder's absolute path). ``licences``:
    ``{source kind: licence}`` for sources without a fixed licence (``bdd``, ``video``)
    or to override one; default those stored in the build record.
    """
    from dataset_cards import template

    root = dataset_root(dataset_dir)
    info = _read_json(root / "meta" / "info.json", "dataset info")
    if build is None:
        build = load_build(root, manifest_path)
    stored = (build.get("card") or {}).get("licences") or {}
    declared = {**stored, **(licences or {})}
    try:
        stats = json.loads((root / "meta" / "stats.json").read_text())
    except (OSError, ValueError):
        stats = {}
    recs = _recordings(root)
    lic, per = licences_for([r["source"] for r in recs], declared)
    with_rows = [s for s in SPLITS if info["splits"].get(s, {}).get("rows")]
    if not with_rows:
        raise DatasetError(f"{root}: no split holds rows; there is nothing to describe")
    configs = {"default": _config_info(root, "data", with_rows)}
    lab = _config_info(root, "labels", with_rows) if (root / "labels").is_dir() else None
    if lab is not None:
        configs["labels"] = lab
    title = _title(info)
    n_rows, n_rec = int(info.get("total_rows", 0)), int(info.get("total_recordings", 0))
    dur = sum(float(r["duration_s"]) for r in recs)
    sources = sorted({r["source"] for r in recs})
    split_words = ", ".join(f"{s} {_n(info['splits'][s]['rows'], 'frame')} of "
                            f"{_n(info['splits'][s]['recordings'], 'recording')}" for s in with_rows)
    code = info.get("code_version") or build.get("code") or {}
    code_words = f"d3nav {code.get('d3nav')}, git commit `{code.get('git_commit')}`" + \
        (" with uncommitted changes" if code.get("git_dirty") else "")
    tools = build.get("tools") or {}
    tool_words = ", ".join(f"{k} {v}" for k, v in sorted(tools.items()) if v) or "not recorded"
    labels_sentence = ("The `labels` config adds per-frame 128x256 depth, semantic and importance maps as PNG "
                       "bytes (for training tokenizers and for inspection)." if lab is not None else
                       "This build has no `labels` config (no per-frame depth, semantic or importance maps).")
    src_cites = "\n".join(f"\nThe {s} recordings: {SOURCE_CITATIONS[s]}" for s in sources if s in SOURCE_CITATIONS)
    values = {
        "front_matter": _front_matter(info, recs, lic, configs, title),
        "title": title,
        "summary": (f"{_n(n_rows, 'frame')} ({_duration(dur)} of driving) from {_n(n_rec, 'recording')} "
                    f"({', '.join(sources)}); {split_words}. Dataset id `{info.get('dataset_id')}`, config hash "
                    f"`{info.get('config_hash')}`, format version {info.get('format_version')}."),
        "what_it_is": ("A driving dataset in the format of the **Bengaluru embeddings and trajectory dataset** "
                       f"of D³Nav, built by the d3nav toolkit from {'; '.join(SOURCE_WORDS.get(s, s) for s in sources)}."),
        "fps": f"{float(info['fps']):g}", "tokens_per_frame": str(info["T"]),
        "waypoints": str(info["N_waypoints"]), "horizon_s": f"{float(info['horizon_s']):g}", "k": str(info["K"]),
        "labels_sentence": labels_sentence,
        "sources_section": _sources_section(recs, per, float(info["fps"])),
        "code_version": code_words, "tool_versions": tool_words,
        "stages_table": _stages_table(build), "stages_detail": _stages_detail(build),
        "models_section": _models_section(info, build),
        "importance_section": _importance_section(info, build),
        "provenance_section": _provenance_section(info, build, recs),
        "files_section": _files_section(root, len(record_bytes(build_record_json(build, declared)))),
        "features_section": _features_section(info, "default", configs["default"]["columns"]),
        "labels_features_section": ("\n### Label rows (config `labels`)\n\n"
                                    + _features_section(info, "labels", lab["columns"]) + "\n")
                                   if lab is not None else "",
        "token_layout": _token_layout(info), "sequence_layout": _sequence_layout(info),
        "splits_section": _splits_section(info), "windows_section": _windows_section(info),
        "load_section": _load_section(repo or str(root.absolute()), hub, info, lab is not None),
        "intended_extra": ("- Training depth, segmentation or importance predictors on the `labels` config "
                           "(auto-labels: see their provenance).\n" if lab is not None else ""),
        "limitations_section": _limitations(info, build, recs, stats),
        "licence_section": _licence_section(lic, per),
        "source_citations": src_cites,
    }
    return template("default").substitute(values)


def _front_and_body(text: str) -> tuple[dict | None, str, str | None]:
    import yaml

    if not text.startswith("---\n"):
        return None, text, "the card does not start with YAML front matter (---)"
    end = text.find("\n---\n", 4)
    if end < 0:
        return None, text, "the YAML front matter is not closed by a --- line"
    try:
        front = yaml.safe_load(text[4:end])
    except yaml.YAMLError as e:
        return None, text, f"the YAML front matter does not parse: {e}"
    if not isinstance(front, dict):
        return None, text, "the YAML front matter is not a mapping"
    return front, text[end + 5:], None


def sections(body: str) -> dict[str, str]:
    """``{H2 heading: its text}`` of a card body (code blocks are not headings)."""
    out: dict[str, list[str]] = {}
    cur = None
    fence = False
    for line in body.splitlines():
        if line.startswith("```"):
            fence = not fence
        if not fence and line.startswith("## "):
            cur = line[3:].strip()
            out[cur] = []
        elif cur is not None:
            out[cur].append(line)
    return {k: "\n".join(v).strip() for k, v in out.items()}


def load_snippet(text: str) -> str:
    """The Python code block of the card's "How to load" section."""
    _front, body, _err = _front_and_body(text)
    sec = sections(body).get("How to load", "")
    m = re.search(r"```python\n(.*?)\n```", sec, re.S)
    if not m:
        raise DatasetError("the card's 'How to load' section has no ```python block")
    return m.group(1)


def check_card(text: str, dataset_dir: str | Path | None = None, for_publish: bool = False) -> list[str]:
    """Offline checks of a rendered card; the problems found (empty: the card is fine).

    With ``dataset_dir``: the configs' data_files must match its shards, the split sizes
    and features its meta and schemas. ``for_publish``: the licence must be declared.
    """
    from huggingface_hub import DatasetCard

    problems: list[str] = []
    front, body, err = _front_and_body(text)
    if err:
        return [err]
    try:
        DatasetCard(text, ignore_metadata_errors=False)
    except Exception as e:  # noqa: BLE001 - any parse failure is the problem reported
        problems.append(f"huggingface_hub.DatasetCard cannot parse the card: {type(e).__name__}: {e}")

    def need(key: str, typ, nonempty: bool = True):
        v = front.get(key)
        if not isinstance(v, typ) or (nonempty and not v):
            problems.append(f"front matter: '{key}' must be a non-empty {typ.__name__}, got {v!r}")
            return None
        return v

    lic = need("license", str)
    if lic is not None:
        if not LICENCE_ID_RE.match(lic):
            problems.append(f"front matter: license {lic!r} is not a Hugging Face licence id")
        if lic == "other" and not front.get("license_name"):
            problems.append("front matter: license 'other' needs license_name")
        if for_publish and lic == "unknown":
            problems.append("front matter: license 'unknown': declare the licence of the builder's own recordings "
                            "(licences={'bdd': ID} / --license bdd=ID) before publishing")
    need("pretty_name", str)
    tasks = need("task_categories", list)
    for t in tasks or []:
        if t not in HF_TASK_CATEGORIES:
            problems.append(f"front matter: task category {t!r} is not one of {sorted(HF_TASK_CATEGORIES)}")
    tags = need("tags", list)
    if tags is not None and not all(isinstance(t, str) and t for t in tags):
        problems.append("front matter: tags must be non-empty strings")
    sizes = need("size_categories", list)
    if sizes is not None and not all(s in {b for _, b in SIZE_BINS} | {"n>1B"} for s in sizes):
        problems.append(f"front matter: size_categories {sizes} are not Hugging Face size bins")
    configs = need("configs", list) or []
    names = []
    for c in configs:
        if not isinstance(c, dict) or not isinstance(c.get("config_name"), str):
            problems.append(f"front matter: config {c!r} has no config_name")
            continue
        names.append(c["config_name"])
        df = c.get("data_files")
        if not isinstance(df, list) or not df:
            problems.append(f"front matter: config '{c['config_name']}' has no data_files list")
            continue
        for item in df:
            if not (isinstance(item, dict) and item.get("split") in SPLITS and isinstance(item.get("path"), str)):
                problems.append(f"front matter: config '{c['config_name']}' data_files entry {item!r} needs a "
                                f"split in {list(SPLITS)} and a path")
    if configs and "default" not in names:
        problems.append("front matter: no 'default' config")
    infos = need("dataset_info", list) or []
    by_cfg = {}
    for d in infos:
        if not isinstance(d, dict):
            problems.append(f"front matter: dataset_info entry {d!r} is not a mapping")
            continue
        name = d.get("config_name", "default")
        by_cfg[name] = d
        feats = d.get("features")
        if not isinstance(feats, list) or not feats or not all(isinstance(f, dict) and "name" in f and
                                                              ("dtype" in f or "list" in f) for f in feats):
            problems.append(f"front matter: dataset_info '{name}' features must be a list of {{name, dtype | list}}")
        spl = d.get("splits")
        if not isinstance(spl, list) or not spl or not all(
                isinstance(s, dict) and s.get("name") in SPLITS and isinstance(s.get("num_examples"), int) and
                isinstance(s.get("num_bytes"), int) and s["num_examples"] >= 0 for s in spl):
            problems.append(f"front matter: dataset_info '{name}' splits must list name, num_examples and "
                            "num_bytes (integers)")
    for n in names:
        if n not in by_cfg:
            problems.append(f"front matter: config '{n}' has no dataset_info entry")

    # ---- against the dataset folder
    if dataset_dir is not None:
        import fnmatch

        root = dataset_root(dataset_dir)
        info = json.loads((root / "meta" / "info.json").read_text())
        files = sorted(str(p.relative_to(root)) for p in root.rglob("*.parquet"))
        for c in configs:
            for item in c.get("data_files") or []:
                if isinstance(item, dict) and isinstance(item.get("path"), str) and \
                        not fnmatch.filter(files, item["path"]):
                    problems.append(f"front matter: config '{c.get('config_name')}' split {item.get('split')}: "
                                    f"path {item['path']!r} matches no file in {root}")
        with_rows = [s for s in SPLITS if info["splits"].get(s, {}).get("rows")]
        for name, d in by_cfg.items():
            got = {s.get("name"): s.get("num_examples") for s in d.get("splits") or [] if isinstance(s, dict)}
            want = {s: int(info["splits"][s]["rows"]) for s in with_rows}
            if got != want:
                problems.append(f"front matter: dataset_info '{name}' split sizes {got}, meta/info.json has {want}")
            folder = "data" if name == "default" else "labels"
            cinfo = _config_info(root, folder, with_rows) if (root / folder).is_dir() else None
            if cinfo is None:
                problems.append(f"front matter: dataset_info '{name}' describes {folder}/, which holds no shards")
            elif [f.get("name") for f in d.get("features") or []] != cinfo["columns"]:
                problems.append(f"front matter: dataset_info '{name}' features "
                                f"{[f.get('name') for f in d.get('features') or []]} differ from the shards' "
                                f"columns {cinfo['columns']}")

    # ---- prose
    secs = sections(body)
    for s in REQUIRED_SECTIONS:
        if s not in secs:
            problems.append(f"section '## {s}' is missing")
        elif len(re.sub(r"\s+", " ", secs[s])) < 40:
            problems.append(f"section '## {s}' is empty or a stub: {secs[s]!r}")
    # sub-sections must have content too
    fence = False
    lines = body.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("```"):
            fence = not fence
        if fence or not line.startswith("#"):
            continue
        nxt = next((x for x in lines[i + 1:] if x.strip()), "")
        level = len(line) - len(line.lstrip("#"))
        if nxt.startswith("#") and len(nxt) - len(nxt.lstrip("#")) <= level:
            problems.append(f"heading {line.strip()!r} has no content")
    for pat in PLACEHOLDERS:
        m = re.search(pat, text, re.I if pat == "lorem ipsum" else 0)
        if m:
            ctx = text[max(0, m.start() - 40): m.end() + 40].replace("\n", " ")
            problems.append(f"placeholder text {m.group(0)!r} in the card: ...{ctx}...")
    try:
        from dataset_cards import fields

        for f in fields():
            if re.search(r"\$\{" + f + r"\}|\$" + f + r"\b", text):
                problems.append(f"template field ${f} was not filled")
    except ImportError:  # pragma: no cover - dataset_cards is part of the distribution
        pass
    try:
        ast.parse(load_snippet(text))
    except (DatasetError, SyntaxError) as e:
        problems.append(f"load snippet: {e}")
    cite = secs.get("Citation", "")
    if PAPER_TITLE not in cite or "BMVC" not in cite or not all(a in cite for a in CITATION_AUTHORS):
        problems.append("section 'Citation' does not cite the D³Nav paper (BMVC 2024) with all its authors")
    return problems


def _atomic_write(path: Path, data: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.write_text(data, encoding="utf-8")
    os.replace(tmp, path)


def card_record(dataset_dir: str | Path, manifest_path: str | Path | None = None,
                licences: dict | None = None) -> dict:
    """The build record to render a card from and to store as ``meta/build.json``.

    :func:`load_build` of the manifest (or of the stored ``meta/build.json``), its
    deterministic part (:func:`build_record_json`), with the declared ``licences``
    merged over those stored before.
    """
    root = dataset_root(dataset_dir)
    build = load_build(root, manifest_path)
    stored = {}
    if (root / BUILD_FILE).is_file():
        try:
            stored = json.loads((root / BUILD_FILE).read_text()).get("card", {}).get("licences", {})
        except json.JSONDecodeError:
            stored = {}
    stored = {**stored, **((build.get("card") or {}).get("licences") or {})}
    return build_record_json(build, {**stored, **(licences or {})})


def record_bytes(record: dict) -> bytes:
    """``meta/build.json`` as written (canonical JSON, so the same record gives the same bytes)."""
    return (json.dumps(record, indent=1, sort_keys=True) + "\n").encode("utf-8")


def write_card(dataset_dir: str | Path, manifest_path: str | Path | None = None, *, licences: dict | None = None,
               repo: str | None = None) -> Path:
    """Render the card into ``<dataset>/README.md`` (and ``meta/build.json``); returns the card's path.

    ``manifest_path``: the build's manifest (default: the stored ``meta/build.json``,
    else the manifest found beside the dataset). Refuses the build cache's own copy
    (``cache/shards/<key>/dataset``: cache entries never change) and a card that fails
    :func:`check_card`.
    """
    root = dataset_root(dataset_dir)
    from pipelines.cache import RESULT_FILE

    if (root.parent / RESULT_FILE).is_file():
        raise DatasetError(f"{root} is the build cache's copy of the dataset, which never changes; write the "
                           "card into the exported dataset (build.output, default <workdir>/dataset)")
    record = card_record(root, manifest_path, licences)
    _atomic_write(root / BUILD_FILE, record_bytes(record).decode("utf-8"))
    text = render_card(root, repo=repo, build=record)
    problems = check_card(text, root)
    if problems:
        raise DatasetError(f"the card rendered for {root} fails its checks:\n  " + "\n  ".join(problems))
    _atomic_write(root / "README.md", text)
    log.info("dataset card: %s", root / "README.md")
    return root / "README.md"
