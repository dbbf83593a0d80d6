"""Running a pipeline: the build loop (tasks run in :mod:`pipelines.tasks`, on the local or
Ray executor).

``build()`` reads like the plan it runs:

1. lock the workdir and remove leftovers of an interrupted build;
2. fingerprint the recordings and assign splits (the registry);
3. compute every task's cache key; skip the ones already in the cache;
4. run each stage in DAG order — per-recording stages over a process pool
   (``--workers``), global stages once — each into a temporary folder renamed into
   place when complete;
5. write the manifest (resolved config, keys, status, timings, counts, metrics,
   versions) and return it.

A failing recording is reported with its id; the others' finished outputs stay in the
cache. Without ``keep_going`` the build stops after the stage that failed; with it the
failed recordings are left out of every later stage (the manifest lists them).
"""

from __future__ import annotations

import fcntl
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from pipelines.cache import Cache
from pipelines.config import Config
from pipelines.contracts.errors import D3navError, PipelineError, StageFailed
from pipelines.engine import Pipeline, Planner, Task, select_stages
from pipelines.registry import Registry, build_registry
from pipelines.tasks import TaskOutcome, missing_inputs

log = logging.getLogger(__name__)


@contextmanager
def workdir_lock(workdir: Path):
    workdir.mkdir(parents=True, exist_ok=True)
    f = open(workdir / ".lock", "w")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            raise D3navError(f"another build is using {workdir} (lock {workdir / '.lock'})") from e
        yield
    finally:
        f.close()


@dataclass
class BuildReport:
    config: Config
    registry: Registry
    outcomes: list[TaskOutcome]
    duration_s: float
    manifest_path: Path | None = None
    failed_recordings: dict[str, str] = field(default_factory=dict)
    cache_root: Path | None = None
    exported: Path | None = None

    def by_status(self, status: str) -> list[TaskOutcome]:
        return [o for o in self.outcomes if o.status == status]

    def output_dir(self, stage: str, recording: str | None = None) -> Path:
        for o in self.outcomes:
            if o.task.stage == stage and o.task.recording == recording and o.status in ("ran", "cached"):
                return Cache(self.cache_root).path(stage, o.task.key)
        raise KeyError((stage, recording))

    @property
    def ok(self) -> bool:
        return not self.by_status("failed")


def absolute_workdir(config: Config, base_dir: Path) -> Config:
    """The config with ``build.workdir`` made absolute (workers may run elsewhere)."""
    import dataclasses

    wd = Path(config.build.workdir)
    if not wd.is_absolute():
        wd = (base_dir / wd).resolve()
    return dataclasses.replace(config, build=dataclasses.replace(config.build, workdir=str(wd)))


def plan(pipeline: Pipeline, config: Config, registry: Registry | None = None,
         base_dir: Path | None = None, only=(), from_=(), force=()) -> list[tuple[Task, str]]:
    """``(task, "cached" | "run")`` for every task a build would consider."""
    base_dir = Path(base_dir or Path.cwd())
    config = absolute_workdir(config, base_dir)
    registry = registry or build_registry(config, base_dir)
    planner = Planner(pipeline, config, registry, base_dir)
    cache = Cache(Path(config.build.workdir) / "cache")
    stages, forced = select_stages(pipeline, only, from_, force)
    out = []
    for s in stages:
        for t in planner.tasks(s):
            hit = cache.exists(t.stage, t.key) and s.name not in forced
            out.append((t, "cached" if hit else "run"))
    return out


def _export_dest(config: Config, base_dir: Path) -> Path:
    dest = Path(config.build.output) if config.build.output else Path(config.build.workdir) / "dataset"
    return dest if dest.is_absolute() else (base_dir / dest).resolve()


def _check_export(stages, planner, config: Config, base_dir: Path, overwrite: bool) -> None:
    """Before anything runs: refuse a build whose export would be refused at its end."""
    dest = _export_dest(config, base_dir)
    for stage in stages:
        fn = getattr(stage, "export_conflict", None)
        if fn is None or stage.scope != "global":
            continue
        conflict = fn(dest, planner.tasks(stage)[0].key, overwrite)
        if conflict:
            why, replaceable = conflict
            hint = ("pass --overwrite (make dataset ARGS=--overwrite) to replace it, or set build.output to "
                    "another folder" if replaceable else
                    "--overwrite only replaces a d3nav dataset: set build.output to another folder (or empty it)")
            raise PipelineError(f"{why}: {hint}; nothing was run")


def _export(stages, report, cache: Cache, config: Config, base_dir: Path, overwrite: bool) -> Path | None:
    """Global stages with an ``export`` method place their result at ``build.output``."""
    dest = _export_dest(config, base_dir)
    out = None
    for stage in stages:
        fn = getattr(stage, "export", None)
        if fn is None or stage.scope != "global":
            continue
        done = [o for o in report.outcomes if o.task.stage == stage.name and o.status in ("ran", "cached")]
        if done:
            out = fn(cache.path(stage.name, done[0].task.key), dest, overwrite)
            log.info("%s: %s", stage.name, out)
    return out


def left_out_words(failed: dict[str, str], failed_in: dict[str, str]) -> str:
    """One line per recording a later stage did without: which stage it failed in and why."""
    lines = [f"  - '{rid}' failed in stage '{failed_in.get(rid, '?')}': {(err or '').splitlines()[0][:300]}"
             for rid, err in sorted(failed.items())]
    return f"{len(failed)} recording(s) were left out because they failed upstream (--keep-going):\n" + "\n".join(lines)


def build(pipeline: Pipeline, config: Config, *, base_dir: Path | None = None,
          only=(), from_=(), force=(), keep_going: bool = False, progress: bool = False,
          workers: int | None = None, executor: str | None = None,
          command: str = "", overwrite: bool = False) -> BuildReport:
    """Run the pipeline for ``config``; see the module docstring."""
    from pipelines.manifest import write_manifest

    base_dir = Path(base_dir or Path.cwd())
    config = absolute_workdir(config, base_dir)
    workdir = Path(config.build.workdir)
    workers = int(config.build.workers if workers is None else workers)
    executor = executor or config.build.executor
    if workers < 1:
        raise PipelineError("--workers must be >= 1")
    if executor not in ("local", "ray"):
        raise PipelineError(f"--executor {executor!r}: expected 'local' or 'ray'")
    t_start = time.perf_counter()
    with workdir_lock(workdir):
        cache = Cache(workdir / "cache")
        cache.clean_stale()
        registry = build_registry(config, base_dir)
        planner = Planner(pipeline, config, registry, base_dir)
        stages, forced = select_stages(pipeline, only, from_, force)
        _check_export(stages, planner, config, base_dir, overwrite)
        if executor == "ray":
            from pipelines.ray_executor import RayPool

            pool_cm = RayPool(config, workers)
        else:
            from pipelines.local_executor import LocalPool

            pool_cm = LocalPool(config, workers)
        outcomes: list[TaskOutcome] = []
        failed: dict[str, str] = {}
        failed_in: dict[str, str] = {}  # recording -> the stage it failed in
        report = BuildReport(config, registry, outcomes, 0.0, failed_recordings=failed,
                             cache_root=cache.root)
        try:
            with pool_cm as pool:
                for stage in stages:
                    exclude = frozenset(failed) if keep_going else frozenset()
                    tasks = planner.tasks(stage, exclude)
                    todo = []
                    for t in tasks:
                        if cache.exists(t.stage, t.key) and stage.name not in forced:
                            outcomes.append(TaskOutcome(t, "cached", 0.0, cache.result(t.stage, t.key)))
                            continue
                        missing = missing_inputs(t, cache)
                        if missing:
                            if only or from_:
                                raise PipelineError(
                                    f"stage '{stage.name}' needs {', '.join(missing)}, which is not built; "
                                    "run the build without --only/--from first"
                                )
                            outcomes.append(TaskOutcome(t, "skipped", error="inputs missing: " + ", ".join(missing)))
                            continue
                        todo.append(t)
                    if not todo:
                        continue
                    log.info("stage %s: %d to run, %d cached", stage.name, len(todo), len(tasks) - len(todo))
                    jobs = [(stage, t, config, registry, cache.root, base_dir) for t in todo]
                    results = pool.run(jobs, progress=progress, desc=stage.name,
                                       inline=stage.scope == "global")
                    results.sort(key=lambda o: (o.task.recording or ""))
                    for o in results:
                        outcomes.append(o)
                        if o.status == "failed":
                            log.error("%s failed: %s", o.task.label, o.error)
                            log.debug("%s", o.traceback)
                            failed[o.task.recording or "<global>"] = o.error or ""
                            failed_in.setdefault(o.task.recording or "<global>", stage.name)
                    stage_failures = [o for o in results if o.status == "failed"]
                    if stage_failures and (not keep_going or stage.scope == "global"):
                        first = stage_failures[0]
                        cause = first.error or ""
                        upstream = {r: e for r, e in failed.items() if r != "<global>" and failed_in[r] != stage.name}
                        if stage.scope == "global" and upstream:
                            # the global stage saw fewer recordings than the config lists: say which and why
                            cause += "\n" + left_out_words(upstream, failed_in)
                        raise StageFailed(stage.name, first.task.recording, cause)
                report.exported = _export(stages, report, cache, config, base_dir, overwrite)
        finally:
            report.duration_s = time.perf_counter() - t_start
            report.manifest_path = write_manifest(workdir, report, pipeline, command)
    return report
