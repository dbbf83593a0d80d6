"""The build manifest: one JSON file per build run.

Written to ``<workdir>/manifests/<UTC time>-<name>.json`` and copied to
``<workdir>/manifest.json`` (the latest). It holds the resolved config (secrets
redacted), the registry (ids, specs, splits, fingerprints), every task's stage, key,
status, duration, counts, metrics, models (name → sha256), label provenance and error,
the code version (package version and git commit) and the versions of the tools used.
"""

from __future__ import annotations

import json
import logging
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from pipelines import __version__
from pipelines.config import redact_command, redact_secrets

log = logging.getLogger(__name__)

TOOL_PACKAGES = (
    "numpy", "opencv-python-headless", "torch", "torchvision", "gtsam", "kiss-icp", "open3d",
    "pyarrow", "datasets", "huggingface_hub", "scikit-learn", "scipy", "osqp", "ray",
)


def tool_versions() -> dict[str, str | None]:
    out = {"python": platform.python_version()}
    for name in TOOL_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def code_version() -> dict:
    repo = Path(__file__).resolve().parents[1]
    info = {"d3nav": __version__, "git_commit": None, "git_dirty": None}
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=5)
        if commit.returncode == 0:
            info["git_commit"] = commit.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5)
            info["git_dirty"] = bool(dirty.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def manifest_dict(report, pipeline, command: str) -> dict:
    stages = []
    for s in pipeline.order:
        runs = [o for o in report.outcomes if o.task.stage == s.name]
        if not runs:
            continue
        stages.append({
            "name": s.name,
            "version": s.version,
            "scope": s.scope,
            "runs": [
                {
                    "recording": o.task.recording,
                    "key": o.task.key,
                    "status": o.status,
                    "duration_s": round(o.duration_s, 4),
                    **o.result.to_dict(),
                    "error": o.error,
                }
                for o in runs
            ],
        })
    counts = {st: len(report.by_status(st)) for st in ("ran", "cached", "failed", "skipped")}
    return redact_secrets({
        "format": "d3nav-manifest/1",
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": redact_command(command),
        "code": code_version(),
        "tools": tool_versions(),
        "platform": {"system": platform.system(), "machine": platform.machine(),
                     "python": sys.version.split()[0]},
        "config": report.config.to_dict(redact=True),
        "registry": report.registry.to_list(),
        "splits": report.registry.counts(),
        "stages": stages,
        "summary": {**counts, "duration_s": round(report.duration_s, 3),
                    "failed_recordings": dict(sorted(report.failed_recordings.items()))},
    })


def write_manifest(workdir: Path, report, pipeline, command: str = "") -> Path:
    d = manifest_dict(report, pipeline, command)
    out_dir = workdir / "manifests"
    out_dir.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path = out_dir / f"{stamp}-{report.config.build.name}.json"
    k = 1
    while path.exists():
        path = out_dir / f"{stamp}-{report.config.build.name}-{k}.json"
        k += 1
    text = json.dumps(d, indent=1, sort_keys=False, default=str)
    path.write_text(text)
    latest = workdir / "manifest.json"
    tmp = latest.with_suffix(".json.tmp")
    tmp.write_text(text)
    tmp.replace(latest)
    log.info("manifest: %s", path)
    return path


def manifests(workdir: str | Path) -> list[Path]:
    """The build manifests of ``workdir``, newest first: ``manifest.json`` (the latest build),
    then ``manifests/*.json`` by time. Raises ``FileNotFoundError`` when there is none."""
    workdir = Path(workdir)
    latest = workdir / "manifest.json"
    if not latest.is_file():
        raise FileNotFoundError(f"{latest}: no build manifest (run `d3nav build` with this workdir first)")
    history = sorted((workdir / "manifests").glob("*.json"), key=lambda p: (p.stat().st_mtime_ns, p.name),
                     reverse=True)
    return [latest, *history]


def find_run(workdir: str | Path, stage: str, recording: str | None = None) -> tuple[Path, dict]:
    """``<workdir>/cache/<stage>/<key>/`` of the newest finished run of ``stage`` (for
    ``recording``, of a per-recording stage) that is still in the cache, and the manifest
    that recorded it. The latest build comes first; older manifests are searched too, since
    a build of some stages only (``--only vo``) records no run of the others. Raises
    ``FileNotFoundError`` naming what is missing."""
    workdir = Path(workdir)
    paths = manifests(workdir)
    for mpath in paths:
        try:
            m = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        for st in m.get("stages", []):
            if st["name"] != stage:
                continue
            for r in st["runs"]:
                if ((recording is None or r.get("recording") == recording) and r.get("key")
                        and r.get("status") in ("ran", "cached")):
                    run = workdir / "cache" / stage / r["key"]
                    if run.is_dir():
                        return run, m
    raise FileNotFoundError(f"{paths[0]}: no finished '{stage}' run for recording '{recording}' in this workdir's "
                            f"{len(paths)} build manifest(s) whose output is still in the cache")


def built_output(workdir: str | Path, stage: str, output: str | None = None, recording: str | None = None) -> Path:
    """Folder of a stage's output in the cache, from the newest build that has it (:func:`find_run`).

    E.g. ``built_output("work", "tokenizer") / "checkpoint.pt"`` is the tokenizer the
    dataset was encoded with. ``output`` defaults to the stage name; ``recording`` picks
    the task of a per-recording stage. Raises ``FileNotFoundError`` naming what is missing.
    """
    run, _ = find_run(workdir, stage, recording)
    path = run / (output or stage)
    if not path.exists():
        raise FileNotFoundError(f"{path}: output '{output or stage}' of stage '{stage}' is not in the cache "
                                f"(cleaned? rebuild with `d3nav build`)")
    return path


def dataset_tokenizer(data_dir: str | Path) -> Path | None:
    """The tokenizer checkpoint ``data_dir`` was encoded with, from its build's cache, or None.

    Looks in the build's workdir (``meta/build.json``'s ``config.build.workdir``, then the
    dataset's parent folder): the manifest's tokenizer (:func:`built_output`)
    first, then every ``cache/tokenizer/*/tokenizer/checkpoint.pt``, and returns the first
    whose sha256 is ``meta/info.json``'s ``tokenizer.sha256`` (any, when the dataset names
    none). Several builds share a workdir (the manifest describes the last one only), so
    the hash, not the manifest, decides.
    """
    from pipelines.contracts.fsutil import sha256_file
    from pipelines.dataset.layout import INFO_FILE
    from pipelines.stages.tokenizer import CHECKPOINT_FILE
    from pipelines.stages.tokenizer import RUN_INFO as TOKENIZER_INFO

    root = Path(data_dir)
    want = None
    info_path = root / INFO_FILE
    if info_path.is_file():
        try:
            want = (json.loads(info_path.read_text()).get("tokenizer") or {}).get("sha256")
        except json.JSONDecodeError:
            pass
    workdirs = []
    bj = root / "meta" / "build.json"
    if bj.is_file():
        try:
            wd = json.loads(bj.read_text()).get("config", {}).get("build", {}).get("workdir")
            if wd:
                workdirs.append(Path(wd))
        except json.JSONDecodeError:
            log.warning("%s is not valid JSON; looking for the tokenizer beside the dataset", bj)
    workdirs.append(root.resolve().parent)

    def sha_of(ckpt: Path) -> str:
        side = ckpt.parent / TOKENIZER_INFO  # the tokenizer stage records the hash beside the file
        try:
            recorded = json.loads(side.read_text()).get("sha256") if side.is_file() else None
        except json.JSONDecodeError:
            recorded = None
        return recorded or sha256_file(ckpt)

    seen: set[Path] = set()
    for wd in workdirs:
        found = []
        try:
            found.append(built_output(wd, "tokenizer") / CHECKPOINT_FILE)
        except FileNotFoundError:
            pass
        found += sorted((wd / "cache" / "tokenizer").glob("*/tokenizer/checkpoint.pt"))
        for p in found:
            if p in seen or not p.is_file():
                continue
            seen.add(p)
            if want is None or sha_of(p).lower() == want.lower():
                return p
    if seen:
        log.warning("none of %d tokenizer checkpoints in the build cache has sha256 %s (meta/info.json)", len(seen), want)
    return None
