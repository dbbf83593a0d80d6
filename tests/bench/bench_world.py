"""Synthetic-world benchmarks: render speed at 512x256 in one process (open3d on one
thread), against a bare ray cast of the same scene, and the time of a whole
300-frame recording (rendering, PNGs, ground truth)."""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)


@register("world", figures=["world.render_fps", "world.generate_300_frames_s"],
          sources=["pipelines/sources/synthetic"])
def bench_world(quick: bool) -> list[Figure]:
    import numpy as np

    from pipelines.sources.synthetic import WorldConfig, generate
    from pipelines.sources.synthetic.render import Renderer
    from pipelines.sources.synthetic.world import build_world

    n = 20 if quick else 100
    cfg = WorldConfig(seed=1, frames=300)
    t0 = time.perf_counter()
    world = build_world(cfg)
    t_build = time.perf_counter() - t0
    renderer = Renderer(cfg, world.static, world.traffic, world.ego, threads=1)
    times = world.frame_times_ns[np.linspace(0, cfg.frames - 1, n).round().astype(int)]
    renderer.render(0, int(times[0]))  # warm-up (imports, caches)

    def timed(fn) -> tuple[float, float]:
        w, c = time.perf_counter(), time.process_time()
        for i, t in enumerate(times):
            fn(i, int(t))
        return n / (time.perf_counter() - w), n / (time.process_time() - c)

    cast_fps, cast_cpu_fps = timed(lambda i, t: renderer.cast_only(t))
    fps, cpu_fps = timed(renderer.render)

    frames = 30 if quick else 300
    with tempfile.TemporaryDirectory() as tmp:
        w = time.perf_counter()
        generate(WorldConfig(seed=1, frames=frames), Path(tmp))
        gen_s = (time.perf_counter() - w) * (300 / frames)
    note_q = " (quick: 30 frames, scaled to 300)" if quick else ""
    return [
        Figure("world.render_fps", fps, "frames/s", baseline=cast_fps,
               baseline_name="bare cast_rays of the same scene and agents, no texturing/shading",
               note=f"512x256, {n} frames spread over a 300-frame drive, open3d nthreads=1; "
                    f"CPU-time rates: render {cpu_fps:.1f}/s, cast {cast_cpu_fps:.1f}/s; "
                    f"{world.static.faces.shape[0]} static triangles, {len(world.traffic)} agents, "
                    f"world built in {t_build:.2f} s"),
        Figure("world.generate_300_frames_s", gen_s, "s", baseline=300 / cast_fps,
               baseline_name="300 bare ray casts", target=60.0, target_op="<=",
               note="whole recording at 512x256: world, render, 6 PNGs per frame, parquet, json"
                    + note_q),
    ]
