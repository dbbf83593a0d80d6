"""A small dataset for the quick (smoke) runs of benchmarks that read a built dataset.

The default config (``pipelines/configs/default.yaml``) cut down to three 256x128
synthetic recordings of 160 frames, one per split (16 s leave room for windows of
3 + 3 frames 0.5 s apart between the trajectories' 4 s of past and of future), the
world's own depth, 4 tokenizer steps and K = 8 templates, built by the real stages into
``work/bench/quick-dataset``. The engine caches it there, so a second call costs a
second. It is a smoke-test input, never a source of reported figures.
"""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import REPO

WORKDIR = REPO / "work" / "bench" / "quick-dataset"
SEEDS = (41, 42, 43)


def overrides(workdir: Path = WORKDIR) -> list[str]:
    recs = [f"synthetic:seed={s},frames=160,width=256,height=128" for s in SEEDS]
    ids = [f"synth-s{s:04d}" for s in SEEDS]
    return [f"build.workdir={workdir}", f"build.output={workdir / 'dataset'}", "build.workers=1",
            f"recordings={json.dumps(recs)}", f"splits.train={json.dumps(ids[:1])}",
            f"splits.validation={json.dumps(ids[1:2])}", f"splits.test={json.dumps(ids[2:])}",
            "trajectory_quantizer.k=8", "tokenizer.train.steps=4", "tokenizer.train.warmup_steps=1",
            "depth.backend=source"]


def quick_dataset(workdir: Path = WORKDIR) -> Path:
    """Build (or find cached) the quick dataset; its folder."""
    from pipelines.cli import default_config_path
    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.stages import default_stages

    pipe = Pipeline(default_stages())
    cfg = load_config(default_config_path(), overrides(workdir), pipe.config_classes())
    report = build(pipe, cfg, base_dir=workdir.parent, overwrite=True)
    if not report.ok:
        raise RuntimeError(f"quick bench dataset build failed: {report.failed_recordings}")
    return workdir / "dataset"
