"""Running one task: the context a stage sees, seeding, and the atomic commit of its output.

Both executors (:mod:`pipelines.local_executor`, :mod:`pipelines.ray_executor`) run
:func:`run_task` as the task body, so they give byte-identical outputs.
"""

from __future__ import annotations

import logging
import os
import random
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.cache import Cache
from pipelines.config import Config
from pipelines.contracts.errors import D3navError, PipelineError
from pipelines.engine import Stage, StageResult, Task, seed_for
from pipelines.registry import Registry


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
        """Progress when the build shows it (a bar in a terminal, a log line every ~10 s
        otherwise: :mod:`pipelines.progress`); the plain iterable when it does not."""
        if not self.progress:
            return iterable
        from pipelines.progress import track

        label = f"{self.stage.name}[{self.recording_id}] {desc}".strip() if self.recording_id else self.stage.name
        return track(iterable, total=total, desc=label, unit=unit, leave=False)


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


def input_dirs_of(task: Task, cache: Cache) -> dict[str, Any]:
    """``{input name: folder}`` of a task's inputs (``{recording: folder}`` for a global stage
    reading a per-recording output), from the runs the planner resolved."""
    dirs: dict[str, Any] = {}
    for name, run in task.inputs.items():
        if isinstance(run, dict):
            dirs[name] = {r: cache.path(u.stage, u.key) / name for r, u in run.items()}
        else:
            dirs[name] = cache.path(run.stage, run.key) / name
    return dirs


def missing_inputs(task: Task, cache: Cache) -> list[str]:
    """Labels (``stage`` or ``stage[recording]``) of the input runs not in the cache."""
    return [u.label for u in task.input_runs() if not cache.exists(u.stage, u.key)]


def run_task(stage: Stage, task: Task, config: Config, registry: Registry,
             cache_root: Path, base_dir: Path, progress: bool = False) -> TaskOutcome:
    """Run one task into a temporary folder and commit it. Runs in a worker process."""
    from threadpoolctl import threadpool_limits

    cache = Cache(cache_root)
    input_dirs = input_dirs_of(task, cache)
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


def worker_init(threads: int) -> None:
    """Initializer of a pool worker: dies with the build, fixed BLAS thread counts."""
    _die_with_parent()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    logging.basicConfig(level=logging.WARNING)


