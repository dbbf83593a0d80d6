"""The ``trajectory_quantizer`` stage (global, train split): trajectory templates.

Input ``trajectories``; output
``trajectory_quantizer/``:

``templates.npy``      float32 (K, 2N) template paths (ego frame, metres); its sha256 is
                       the templates' identity (``sha256sum templates.npy``)
``templates.parquet``  the table of :func:`templates_table` (also ``meta/trajectory_templates.parquet``)
``info.json``          sha256, K, k_fitted, N waypoints, horizon, fit counts, fit report, metrics
``templates.png``      all templates from above, coloured by mean speed

K-means (:mod:`models.trajectory_quantizer`) on the train recordings' valid future paths
and mirrored valid past paths, seeded by the stage seed, with K chosen from the number of
those paths unless ``trajectory_quantizer.k`` pins it (one template per 20 paths, between
``k_min`` 16 and ``k_max`` 256; the choice and why are in ``info.json`` and the card); or
pinned templates
(``trajectory_quantizer.templates: PATH`` + ``.sha256: HEX``; PATH relative to the
config's folder), which are loaded, checked and measured on the train paths, never
refitted. Metrics (ADE/FDE/DTW, by speed bin) are in-sample on the train paths; the
held-out ones are in the dataset's ``meta/stats.json`` (validation/test splits).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import ConfigError, DatasetError
from pipelines.contracts.schema import TRAJ_HORIZON_S
from pipelines.dataset.writer import fixed_list, write_json
from pipelines.engine import Stage, StageResult
from pipelines.stages.trajectories import read_trajectories

log = logging.getLogger(__name__)

RUN_INFO = "info.json"  # sha256, K, k_fitted, waypoints, horizon, fit counts and report, metrics


TEMPLATES_TABLE = "templates.parquet"


@dataclass(frozen=True)
class TrajectoryQuantizerConfig:
    # Codebook size K. None = chosen from the train paths (models.trajectory_quantizer.k_for_paths:
    # paths / 20, between k_min and k_max; with pinned templates, the file's K); a number pins it
    # (the vocabulary keeps it even when fewer distinct paths exist).
    k: int | None = None
    k_min: int = 16
    k_max: int = 256
    # Pinned templates: a templates.npy (or a folder holding one) and its sha256.
    templates: str | None = None
    sha256: str | None = None
    # K-means: seeded restarts, iterations; MiniBatchKMeans above this many paths.
    n_init: int = 4
    max_iter: int = 300
    minibatch_above: int = 50_000


def templates_table(quantizer, train_counts: np.ndarray | None, horizon_s: float):
    """The templates as a table: template int16, path (2N float32), final_x/final_y/length_m/
    mean_speed_mps float32, fitted bool (False for repeated slots), train_count int64."""
    import pyarrow as pa

    from models.trajectory_quantizer import path_length

    t = quantizer.templates
    k = len(t)
    length = path_length(t).astype(np.float32)
    counts = np.zeros(k, np.int64) if train_counts is None else np.asarray(train_counts, np.int64)
    typ = pa.list_(pa.float32(), t.shape[1])
    return pa.table({
        "template": pa.array(np.arange(k, dtype=np.int16)),
        "path": fixed_list(t, typ),
        "final_x": pa.array(t[:, -2].astype(np.float32)),
        "final_y": pa.array(t[:, -1].astype(np.float32)),
        "length_m": pa.array(length),
        "mean_speed_mps": pa.array((length / np.float32(horizon_s)).astype(np.float32)),
        "fitted": pa.array(np.arange(k) < quantizer.k_fitted),
        "train_count": pa.array(counts),
    })


def _horizon_s(ctx) -> float:
    cfg = ctx.full_config.stages.get("trajectories")
    return float(getattr(cfg, "horizon_s", TRAJ_HORIZON_S))


def _resolve(path: str, ctx) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(ctx.base_dir) / p


class TrajectoryQuantizerStage(Stage):
    name = "trajectory_quantizer"
    version = "1"
    scope = "global"
    inputs = ("trajectories",)
    outputs = ("trajectory_quantizer",)
    splits = ("train",)
    Config = TrajectoryQuantizerConfig
    description = "K-means trajectory templates on the train split's future and mirrored past paths"

    def run(self, ctx) -> StageResult:
        import pyarrow.parquet as pq

        from models.trajectory_quantizer import (
            FitConfig,
            TemplateError,
            TrajectoryQuantizer,
            k_for_paths,
            mirror,
            plot_templates,
            quantization_report,
        )

        cfg: TrajectoryQuantizerConfig = ctx.config
        if (cfg.templates is None) != (cfg.sha256 is None):
            raise ConfigError("trajectory_quantizer.templates",
                              "pinning needs both templates (PATH) and sha256 (HEX), or neither")
        horizon = _horizon_s(ctx)
        dirs = ctx.inputs("trajectories")
        fut, past, n_rec = [], [], 0
        for rid in sorted(dirs):
            tr = read_trajectories(dirs[rid])
            ok_f = tr["future_valid"] & np.isfinite(tr["future"]).all(1)
            ok_p = tr["past_valid"] & np.isfinite(tr["past"]).all(1)
            fut.append(tr["future"][ok_f])
            past.append(mirror(tr["past"][ok_p]))
            n_rec += 1
        width = next((a.shape[1] for a in fut), None)
        fut_a = np.concatenate(fut) if fut else np.zeros((0, width or 0), np.float32)
        past_a = np.concatenate(past) if past else np.zeros((0, width or 0), np.float32)
        paths = np.concatenate([fut_a, past_a]) if n_rec else np.zeros((0, 0), np.float32)
        warnings: list[str] = []
        try:
            if cfg.templates is not None:
                q = TrajectoryQuantizer.load(_resolve(cfg.templates, ctx), cfg.sha256, k=cfg.k,
                                             waypoints=(width // 2) if width else None)
                fit = {"method": "pinned", "path": str(cfg.templates), "K": q.K, "k_fitted": q.k_fitted,
                       "n_paths": int(len(paths))}
                k_choice = {"rule": "templates", "why": f"the K of the pinned templates file {cfg.templates}"}
            else:
                if not n_rec:
                    raise DatasetError(
                        "trajectory_quantizer: the train split has no recordings, so there is nothing to fit "
                        "the templates on; add train recordings or pin templates with "
                        "trajectory_quantizer.templates=PATH and trajectory_quantizer.sha256=HEX")
                if not len(paths):
                    raise DatasetError(
                        f"trajectory_quantizer: the {n_rec} train recording(s) have no valid trajectory "
                        "(odometry failed or they are shorter than the past + future horizon); pin templates "
                        "with trajectory_quantizer.templates=PATH and .sha256=HEX or add recordings")
                if cfg.k is not None:
                    k, k_choice = cfg.k, {"rule": "pinned", "why": f"trajectory_quantizer.k={cfg.k}"}
                else:
                    k, why = k_for_paths(len(paths), cfg.k_min, cfg.k_max)
                    k_choice = {"rule": "from_paths", "why": why, "k_min": cfg.k_min, "k_max": cfg.k_max}
                    log.info("trajectory_quantizer: K = %d, %s", k, why)
                q, rep = TrajectoryQuantizer.fit(paths, FitConfig(k=k, seed=ctx.seed, n_init=cfg.n_init,
                                                                  max_iter=cfg.max_iter,
                                                                  minibatch_above=cfg.minibatch_above))
                fit = rep.to_dict()
                warnings += rep.warnings
        except TemplateError as e:
            raise DatasetError(f"trajectory_quantizer: {e}") from e

        out = ctx.output("trajectory_quantizer")
        sha = q.save(out)
        tok_f, tok_p = q.encode(fut_a), q.encode(past_a)
        counts = np.bincount(np.concatenate([tok_f, tok_p]).astype(np.int64), minlength=q.K)[: q.K]
        pq.write_table(templates_table(q, counts, horizon), out / TEMPLATES_TABLE, compression="zstd")
        metrics = {}
        for name, p, t in (("future", fut_a, tok_f), ("past_mirrored", past_a, tok_p), ("all", paths,
                                                                                       np.r_[tok_f, tok_p])):
            if len(p):
                metrics[name] = quantization_report(p, t, q, horizon)
        info = {
            "sha256": sha, "K": q.K, "k_fitted": q.k_fitted, "waypoints": q.waypoints, "horizon_s": horizon,
            "fit_counts": {"recordings": n_rec, "future_paths": int(len(fut_a)),
                           "mirrored_past_paths": int(len(past_a)), "total": int(len(paths))},
            "k_choice": k_choice, "fit": fit, "metrics": metrics, "metrics_scope": "in-sample: the train paths",
            "pinned": cfg.templates is not None, "warnings": warnings,
        }
        write_json(out / RUN_INFO, info)
        plot_templates(q.templates, out / "templates.png", counts=counts, horizon_s=horizon)
        flat = {}
        if "all" in metrics:
            m = metrics["all"]
            flat = {k: m[k] for k in ("ade_mean_m", "ade_p95_m", "fde_mean_m", "fde_p95_m", "dtw_mean_m",
                                      "ade_pct_of_length", "perplexity", "templates_used")}
        return StageResult(counts={"K": q.K, "k_fitted": q.k_fitted, **info["fit_counts"]}, metrics=flat,
                           models={"trajectory_templates": sha}, warnings=warnings)
