"""Running a pipeline: the stage context, seeding, the local executor, the build loop.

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
import os
import random
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.cache import Cache
from pipelines.config import Config
from pipelines.contracts.errors import D3navError, PipelineError, StageFailed
from pipelines.engine import (
    RAW,
    Pipeline,
    Planner,
    Stage,
    StageResult,
    Task,
    seed_for,
    select_stages,
)
from pipelines.registry import Registry, build_registry

log = logging.getLogger(__name__)


class StageContext:
    """What a stage's ``run`` sees.

    - ``config``: the stage's frozen config; ``build``: the build config;
    - ``recording_id`` / ``entry`` (per-recording stages), ``registry``;
    - ``input(name)``: folder of an input artifact (for a global stage reading a
      per-recording output: ``inputs(name)`` → ``{recording_id: folder}``);
    - ``output(name)``: the (temporary) folder to write an output into;
    - ``scratch``: a folder kept across restarts of this run (checkpoints);
    - ``seed`` / ``rng``: this run's seed and a numpy Generator seeded with it;
    - ``open_recording()``: the raw recording (stages that declare ``RAW``).
    """

    def __init__(self, stage: Stage, task: Task, config: Config, registry: Registry,
                 input_dirs: dict[str, Any], out_dir: Path, scratch: Path, base_dir: Path,
                 progress: bool = False):
        self.stage = stage
        self.task = task
        self.config = config.stages[stage.name]
        self.build = config.build
        self.full_config = config
        self.registry = registry
        self.recording_id = task.recording
        self.entry = registry.get(task.recording) if task.recording else None
        self._inputs = input_dirs
        self._out = out_dir
        self.scratch = scratch
        self.base_dir = base_dir
        self.progress = progress
        self.seed = seed_for(config.build.seed, task.recording, stage.name)
        self.rng = np.random.default_rng(self.seed)
        self.log = logging.getLogger(f"d3nav.stage.{stage.name}")
        self._recording = None

    def input(self, name: str) -> Path:
        v = self._inputs[name]
        if isinstance(v, dict):
            raise PipelineError(f"stage '{self.stage.name}': input '{name}' is per recording; use inputs()")
        return v

    def inputs(self, name: str) -> dict[str, Path]:
        v = self._inputs[name]
        if not isinstance(v, dict):
            raise PipelineError(f"stage '{self.stage.name}': input '{name}' is global; use input()")
        return v

    def output(self, name: str) -> Path:
        if name not in self.stage.outputs:
            raise PipelineError(f"stage '{self.stage.name}' writes undeclared output '{name}'")
        p = self._out / name
        p.mkdir(parents=True, exist_ok=True)
        return p

    def open_recording(self):
        if self.entry is None:
            raise PipelineError(f"global stage '{self.stage.name}' has no recording")
        if self._recording is None:
            import dataclasses

            from pipelines.sources.spec import open_recording, parse_spec

            spec = dataclasses.replace(parse_spec(self.entry.spec), id=self.entry.id)
            self._recording = open_recording(spec, base_dir=self.base_dir,
                                             cache_dir=Path(self.build.workdir) / "sources")
        return self._recording

    def bar(self, iterable, total: int | None = None, desc: str = "", unit: str = "frames"):
        """A progress bar when the build shows progress; the plain iterable otherwise."""
        if not self.progress:
            return iterable
        from tqdm import tqdm

        label = f"{self.stage.name}[{self.recording_id}] {desc}".strip() if self.recording_id else self.stage.name
        return tqdm(iterable, total=total, desc=label, unit=unit, leave=False)


def seed_everything(seed: int, threads: int, torch_too: bool) -> None:
    """Seed python, numpy's global state, OpenCV's RNG (RANSAC) and optionally torch."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    try:
        import cv2

        cv2.setRNGSeed(seed % (2**31))
        cv2.setNumThreads(threads)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass
    if torch_too:
        import torch

        torch.manual_seed(seed)
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(True, warn_only=True)


@dataclass
class TaskOutcome:
    task: Task
    status: str  # "ran", "cached", "failed", "skipped"
    duration_s: float = 0.0
    result: StageResult = field(default_factory=StageResult)
    error: str | None = None
    traceback: str | None = None


def run_task(stage: Stage, task: Task, config: Config, registry: Registry,
             input_dirs: dict[str, Any], cache_root: Path, base_dir: Path,
             progress: bool = False) -> TaskOutcome:
    """Run one task into a temporary folder and commit it. Runs in a worker process."""
    from threadpoolctl import threadpool_limits

    cache = Cache(cache_root)
    threads = config.build.threads_per_worker
    t0 = time.perf_counter()
    tmp = cache.begin(task.stage, task.key)
    try:
        with threadpool_limits(limits=threads):
            ctx = StageContext(stage, task, config, registry, input_dirs, tmp,
                               cache.scratch(task.stage, task.key), base_dir, progress)
            seed_everything(ctx.seed, threads, stage.uses_torch)
            result = StageResult.coerce(stage.run(ctx))
        cache.commit(task.stage, task.key, tmp, result)
        return TaskOutcome(task, "ran", time.perf_counter() - t0, result)
    except Exception as e:  # noqa: BLE001 - reported per task, never lost
        cache.abort(tmp)
        msg = str(e) if isinstance(e, D3navError) else f"{type(e).__name__}: {e}"
        return TaskOutcome(task, "failed", time.perf_counter() - t0, error=msg,
                           traceback=traceback.format_exc())


def _die_with_parent() -> None:
    """Linux: SIGKILL this worker when the build process dies (a killed build must not leave
    workers writing into the cache after its workdir lock is gone)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        except OSError:  # no glibc: workers outlive a killed parent until their task ends
            pass
        if os.getppid() == 1:  # the parent died before prctl took effect
            os._exit(1)


def _worker_init(threads: int) -> None:
    _die_with_parent()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    logging.basicConfig(level=logging.WARNING)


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


def input_dirs_for(pipeline: Pipeline, planner: Planner, cache: Cache, stage: Stage,
                   recording: str | None, exclude: frozenset[str]) -> dict[str, Any]:
    dirs: dict[str, Any] = {}
    for name in stage.inputs:
        if name == RAW:
            continue
        p = pipeline.producer[name]
        if p.scope == "global":
            dirs[name] = cache.path(p.name, planner.key(p, None, exclude)) / name
        elif stage.scope == "recording":
            dirs[name] = cache.path(p.name, planner.key(p, recording, exclude)) / name
        else:
            recs = [r for r in planner.recordings_for(stage, p) if r not in exclude]
            dirs[name] = {r: cache.path(p.name, planner.key(p, r, exclude)) / name for r in recs}
    return dirs


def _missing_inputs(pipeline: Pipeline, planner: Planner, cache: Cache, stage: Stage,
                    recording: str | None, exclude: frozenset[str]) -> list[str]:
    missing = []
    for p in pipeline.upstream(stage):
        if p.scope == "global":
            if not cache.exists(p.name, planner.key(p, None, exclude)):
                missing.append(p.name)
        elif stage.scope == "recording":
            if not cache.exists(p.name, planner.key(p, recording, exclude)):
                missing.append(f"{p.name}[{recording}]")
        else:
            for r in planner.recordings_for(stage, p):
                if r not in exclude and not cache.exists(p.name, planner.key(p, r, exclude)):
                    missing.append(f"{p.name}[{r}]")
    return missing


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
            pool_cm = LocalPool(config, workers)
        outcomes: list[TaskOutcome] = []
        failed: dict[str, str] = {}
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
                        missing = _missing_inputs(pipeline, planner, cache, stage, t.recording, exclude)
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
                    jobs = [
                        (stage, t, config, registry,
                         input_dirs_for(pipeline, planner, cache, stage, t.recording, exclude),
                         cache.root, base_dir)
                        for t in todo
                    ]
                    results = pool.run(jobs, progress=progress, desc=stage.name,
                                       inline=stage.scope == "global")
                    results.sort(key=lambda o: (o.task.recording or ""))
                    for o in results:
                        outcomes.append(o)
                        if o.status == "failed":
                            log.error("%s failed: %s", o.task.label, o.error)
                            log.debug("%s", o.traceback)
                            failed[o.task.recording or "<global>"] = o.error or ""
                    stage_failures = [o for o in results if o.status == "failed"]
                    if stage_failures and (not keep_going or stage.scope == "global"):
                        first = stage_failures[0]
                        raise StageFailed(stage.name, first.task.recording, first.error or "")
                report.exported = _export(stages, report, cache, config, base_dir, overwrite)
        finally:
            report.duration_s = time.perf_counter() - t_start
            report.manifest_path = write_manifest(workdir, report, pipeline, command)
    return report


class LocalPool:
    """Per-recording tasks in a process pool (spawned workers, fixed thread counts)."""

    def __init__(self, config: Config, workers: int):
        self.workers = workers
        self.threads = config.build.threads_per_worker
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        return False

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            import multiprocessing as mp

            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=mp.get_context("spawn"),
                initializer=_worker_init, initargs=(self.threads,),
            )
        return self._pool

    def run(self, jobs: list[tuple], progress: bool, desc: str, inline: bool) -> list[TaskOutcome]:
        if inline or self.workers == 1 or len(jobs) == 1:
            out = []
            it = jobs
            if progress and len(jobs) > 1:
                from tqdm import tqdm

                it = tqdm(jobs, desc=desc, unit="recording")
            for j in it:
                out.append(run_task(*j, progress=progress))
            return out
        pool = self._get_pool()
        futures = [pool.submit(run_task, *j) for j in jobs]
        out = []
        it = as_completed(futures)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(futures), desc=desc, unit="recording")
        for f in it:
            out.append(f.result())
        return out
