"""Ray executor against itself with 1 worker and against the local executor (same stages, same recordings)."""

from __future__ import annotations

import json
import shutil
import time

from tests.bench.harness import Figure, register


def _timed_build(workdir, executor: str, workers: int, recs: list[str], only=("ingest", "tracks", "vo")) -> float:
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages import default_stages

    stages = [s for s in default_stages() if s.name in only]
    pipe = Pipeline(stages)
    ids = [f"synth-s{int(r.split('seed=')[1].split(',')[0]):04d}" for r in recs]
    cfg = load_config(None, [f"build.workdir={workdir}", f"build.workers={workers}", f"build.executor={executor}",
                             f"recordings={json.dumps(recs)}", f"splits.train={json.dumps(ids)}",
                             "splits.required=[train]"], pipe.config_classes())
    shutil.rmtree(workdir, ignore_errors=True)
    t0 = time.perf_counter()
    report = build(pipe, cfg)
    dt = time.perf_counter() - t0
    if not report.ok:
        raise RuntimeError(f"benchmark build failed: {report.failed_recordings}")
    return dt


@register("ray", figures=["ray.speedup_2_vs_1_worker", "ray.ratio_vs_local_2_workers"],
          sources=["pipelines/ray_executor.py", "pipelines/runner.py", "pipelines/engine.py", "pipelines/cache.py",
                   "pipelines/stages/ingest.py", "pipelines/stages/tracks.py", "pipelines/stages/vo.py",
                   "pipelines/sources/synthetic"])
def bench_ray(quick: bool) -> list[Figure]:
    import ray

    from tests.conftest import REPO

    n, frames = (2, 10) if quick else (4, 60)
    recs = [f"synthetic:seed={100 + i},frames={frames}" for i in range(n)]
    base = REPO / "work" / "bench" / "ray"
    t_local2 = _timed_build(base / "local2", "local", 2, recs)
    times = {}
    for w in (1, 2):
        ray.init(num_cpus=w, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
        try:
            times[w] = _timed_build(base / f"ray{w}", "ray", w, recs)
        finally:
            ray.shutdown()
    note = (f"ingest+tracks+vo on {n} synthetic recordings x {frames} frames (rendering included); "
            f"wall s: ray1 {times[1]:.1f}, ray2 {times[2]:.1f}, local2 {t_local2:.1f}")
    return [
        Figure("ray.speedup_2_vs_1_worker", times[1] / times[2], "x", target=1.6, target_op=">=", note=note),
        Figure("ray.ratio_vs_local_2_workers", t_local2 / times[2], "x", target=0.85, target_op=">=", note=note),
    ]
