"""The local executor: per-recording tasks in a process pool (``--workers``)."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed

from pipelines.config import Config
from pipelines.tasks import TaskOutcome, run_task, worker_init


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
                initializer=worker_init, initargs=(self.threads,),
            )
        return self._pool

    def run(self, jobs: list[tuple], progress: bool, desc: str, inline: bool) -> list[TaskOutcome]:
        if inline or self.workers == 1 or len(jobs) == 1:
            out = []
            it = jobs
            if progress and len(jobs) > 1:
                from pipelines.progress import track

                it = track(jobs, desc=desc, unit="recording")
            for j in it:
                out.append(run_task(*j, progress=progress))
            return out
        pool = self._get_pool()
        futures = [pool.submit(run_task, *j) for j in jobs]
        out = []
        it = as_completed(futures)
        if progress:
            from pipelines.progress import track

            it = track(it, total=len(futures), desc=desc, unit="recording")
        for f in it:
            out.append(f.result())
        return out
