"""The build record of a dataset: the manifest of the build that made it (found by the
dataset's ``dataset_id`` = the ``shards`` key), or the dataset's own ``meta/build.json``,
the deterministic extract of that manifest written beside the card (config, registry,
every stage run's key, counts, metrics, models, provenance and warnings; no timings, no
command line), so a published copy can be re-rendered for another target without the
workdir.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.licence import Licence
from pipelines.dataset.layout import BUILD_FILE, BUILD_FORMAT, DATASET_FOLDER, INFO_FILE

REDACTED = "***"
NOT_RECORDED = "not recorded (redacted in the manifest)"


def read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing ({what})") from e
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def dataset_root(folder: str | Path) -> Path:
    """The dataset folder (holds ``meta/info.json``) given it or the folder above ``dataset/``."""
    folder = Path(folder)
    for cand in (folder, folder / DATASET_FOLDER):
        if (cand / INFO_FILE).is_file():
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
    info = read_json(root / INFO_FILE, "dataset info")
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
    info = read_json(root / INFO_FILE, "dataset info")
    notes: list[str] = []
    if manifest_path is None and (root / BUILD_FILE).is_file():
        rec = read_json(root / BUILD_FILE, "the build record written with the card")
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
    m = read_json(Path(manifest_path), "build manifest")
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

