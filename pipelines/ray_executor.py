"""The Ray executor: per-recording stage runs as Ray tasks (``d3nav build --executor ray``).

- Cluster: ``build.ray_address`` (``--ray-address``) names an existing cluster
  (``"auto"``, ``"ray://head:10001"``); without it a local cluster is started with
  ``num_cpus = --workers``, so ``--workers`` bounds the parallelism as with the local
  executor.
- Resources: each task asks for ``build.threads_per_worker`` CPUs (one by default) and,
  for stages that use torch, one GPU when the cluster has GPUs.
- Storage: tasks read and write the content-addressed cache under ``build.workdir``,
  which must be a path every node sees (the same local path on one machine; a shared
  mount such as NFS on a real cluster). Object stores (s3://) are not supported as the
  workdir: stages write plain files and rename folders into place, which needs a POSIX
  file system.
- Faults: a task whose worker process dies is retried by Ray (``max_retries``); a stage
  that raises is not retried (a deterministic failure would fail again) and is reported
  with its recording id, the other recordings' outputs kept, exactly as locally.
- Determinism: the task body is the local executor's ``run_task`` (same seeds, same
  thread limits, same atomic commit), so both executors give byte-identical outputs.

Global stages run in the driver process, after their inputs.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from pipelines.contracts.errors import D3navError
from pipelines.tasks import TaskOutcome, run_task

log = logging.getLogger(__name__)

MAX_RETRIES = 3


class RayPool:
    def __init__(self, config, workers: int):
        self.config = config
        self.workers = workers
        self.started = False
        self._remote = None

    def __enter__(self):
        try:
            import ray
        except ImportError as e:
            raise D3navError("the ray executor needs Ray: pip install 'd3nav[ray]' (or pip install 'ray[default]')") from e
        address = self.config.build.ray_address
        repo = str(Path(__file__).resolve().parents[1])
        env = {"PYTHONPATH": os.pathsep.join([repo, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        for var in ("TOY_SLEEP_S",):  # test hooks that must reach the workers
            if var in os.environ:
                env[var] = os.environ[var]
        if not ray.is_initialized():
            kwargs = {"include_dashboard": False, "log_to_driver": False, "runtime_env": {"env_vars": env}}
            if address:
                ray.init(address=address, **kwargs)
            else:
                ray.init(num_cpus=self.workers, **kwargs)
            self.started = True
        self._ray = ray
        self._gpus = ray.cluster_resources().get("GPU", 0) > 0
        self._remote = ray.remote(max_retries=MAX_RETRIES, retry_exceptions=False)(run_task)
        log.info("ray executor: %s", ray.cluster_resources())
        return self

    def __exit__(self, *exc):
        if self.started:
            self._ray.shutdown()
        return False

    def run(self, jobs: list[tuple], progress: bool, desc: str, inline: bool):
        if inline:
            return [run_task(*j, progress=False) for j in jobs]
        task_of = {}
        for j in jobs:
            stage = j[0]
            opts = {"num_cpus": self.config.build.threads_per_worker}
            if stage.uses_torch and self._gpus:
                opts["num_gpus"] = 1
            task_of[self._remote.options(**opts).remote(*j)] = j[1]
        out = []
        pending = list(task_of)
        refs = pending
        bar = None
        if progress:
            from pipelines.progress import progress_bar

            bar = progress_bar(len(refs), desc, "recording")
        while pending:
            done, pending = self._ray.wait(pending, num_returns=1)
            try:
                out.append(self._ray.get(done[0]))
            except self._ray.exceptions.RayError as e:  # the worker died MAX_RETRIES + 1 times
                task = task_of[done[0]]
                out.append(TaskOutcome(task, "failed", error=f"Ray task lost after {MAX_RETRIES} retries: {e}"))
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return out
