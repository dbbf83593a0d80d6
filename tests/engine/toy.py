"""Toy stages that prove the engine without the real labellers.

gen (per recording, RAW) → double (per recording) → fit (global, train split)
→ apply (per recording, double + model). Outputs are small NPY/JSON files whose
content depends on the recording's spec, the per-run seed and the configs, so a wrong
cache key or a non-deterministic run shows up as different bytes.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.engine import RAW, Pipeline, Stage, StageResult


@dataclass(frozen=True)
class GenConfig:
    n: int = 64
    fail_ids: tuple[str, ...] = ()
    marker_dir: str | None = None


class Gen(Stage):
    name = "gen"
    inputs = (RAW,)
    outputs = ("gen",)
    Config = GenConfig

    def run(self, ctx):
        cfg = ctx.config
        if cfg.marker_dir:
            Path(cfg.marker_dir).mkdir(parents=True, exist_ok=True)
            (Path(cfg.marker_dir) / f"started-{ctx.recording_id}").write_text(str(os.getpid()))
        if ctx.recording_id in cfg.fail_ids:
            raise RuntimeError(f"toy failure for {ctx.recording_id}")
        out = ctx.output("gen")
        half = ctx.rng.normal(size=cfg.n)
        np.save(out / "part1.npy", half)
        sleep_s = float(os.environ.get("TOY_SLEEP_S", "0"))  # not in the config: keys unchanged
        if sleep_s:
            time.sleep(sleep_s)  # a kill here leaves a half-written output
        seedval = int(ctx.entry.fingerprint[:8], 16)
        np.save(out / "part2.npy", ctx.rng.normal(size=cfg.n) + seedval % 97)
        return StageResult(counts={"values": 2 * cfg.n})


@dataclass(frozen=True)
class DoubleConfig:
    factor: float = 2.0


class Double(Stage):
    name = "double"
    inputs = ("gen",)
    outputs = ("double",)
    Config = DoubleConfig

    def run(self, ctx):
        src = ctx.input("gen")
        x = np.concatenate([np.load(src / "part1.npy"), np.load(src / "part2.npy")])
        np.save(ctx.output("double") / "x.npy", x * ctx.config.factor)


class Fit(Stage):
    name = "fit"
    scope = "global"
    inputs = ("double",)
    outputs = ("model",)
    splits = ("train",)

    def run(self, ctx):
        xs = {rid: np.load(p / "x.npy") for rid, p in sorted(ctx.inputs("double").items())}
        mean = float(np.mean(np.concatenate(list(xs.values()))))
        (ctx.output("model") / "model.json").write_text(json.dumps({"mean": mean, "trained_on": sorted(xs)}))
        return StageResult(metrics={"mean": mean}, models={"toy": "0" * 64})


class Apply(Stage):
    name = "apply"
    inputs = ("double", "model")
    outputs = ("applied",)

    def run(self, ctx):
        mean = json.loads((ctx.input("model") / "model.json").read_text())["mean"]
        x = np.load(ctx.input("double") / "x.npy")
        np.save(ctx.output("applied") / "y.npy", x - mean)


def toy_pipeline() -> Pipeline:
    return Pipeline([Gen(), Double(), Fit(), Apply()])


def toy_config(workdir: Path, overrides: list[str] | None = None, n_recordings: int = 4):
    from pipelines.config import load_config

    recs = [f"synthetic:seed={i},frames=5" for i in range(1, n_recordings + 1)]
    ids = [f"synth-s{i:04d}" for i in range(1, n_recordings + 1)]
    base = [
        f"build.workdir={workdir}",
        "build.workers=1",
        f"recordings={json.dumps(recs)}",
        f"splits.train={json.dumps(ids[:-2])}",
        f"splits.validation={json.dumps(ids[-2:-1])}",
        f"splits.test={json.dumps(ids[-1:])}",
    ]
    return load_config(None, base + list(overrides or []), toy_pipeline().config_classes())


def main() -> None:
    """``python -m tests.engine.toy WORKDIR [overrides...]``: a toy build (used by the kill test)."""
    from pipelines.runner import build

    workdir = Path(sys.argv[1])
    cfg = toy_config(workdir, sys.argv[2:])
    report = build(toy_pipeline(), cfg, base_dir=workdir)
    sys.exit(0 if report.ok else 1)


if __name__ == "__main__":
    main()
