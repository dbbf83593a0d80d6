"""The K-means trajectory quantizer: one codebook of K template paths (DESIGN.md).

A path is N (x, y) waypoints in the ego frame (x forward, y left, metres), flattened
as ``(x1, y1, …, xN, yN)``: shape ``(2N,)``, N = 8 over H = 4 s by default.

- **Fit** (:meth:`TrajectoryQuantizer.fit`): K-means (scikit-learn; ``KMeans`` with
  ``n_init`` seeded restarts, ``MiniBatchKMeans`` above ``minibatch_above`` paths) on
  the train split's valid future paths **and** mirrored valid past paths
  (:func:`autolabel.trajectory.mirror_past`), so past and future share the ids. The
  distance is the squared Euclidean distance of the flattened ``2N`` vectors (the
  K-means objective, dominated by the far waypoints). Templates are sorted by their
  last waypoint (x, then y), so the order does not depend on K-means' cluster labels.
- **Fewer distinct paths than K**: the vocabulary keeps the configured K (token ids and
  a world model's vocabulary must not change when data is added). The distinct paths
  themselves become the first ``k_fitted = n_unique`` templates (zero quantization
  error); slots ``k_fitted…K-1`` repeat templates ``0, 1, …`` cyclically. Nearest-
  template ties go to the lowest index, so the repeats are never assigned: they are
  dead ids, reported in :class:`FitReport` (``k_fitted``) and as a warning. Fewer than
  ``20·K`` paths is warned too (the codebook is then under-determined).
- **Assign** (:meth:`encode`): the nearest template, ``-1`` where a path is invalid
  (or not finite). Past paths go through :meth:`encode_past` (mirrored first).
- **Decode** (:meth:`decode` / :meth:`decode_past`): token → template path; NaN rows
  for ``-1``.
- **Identity**: ``sha256`` of the ``templates.npy`` file :meth:`save` writes
  (``np.save`` of the float32 ``(K, 2N)`` array: ``sha256sum templates.npy`` gives the
  same hex). :meth:`load` verifies it when given.

Metrics (:func:`quantization_report`): per path, ADE (mean waypoint distance to its
template, m), FDE (last waypoint, m) and DTW (classic dynamic time warping between the
two N-point sequences with Euclidean point cost, accumulated along the warping path,
m); mean and 95th percentile, ADE as a percentage of the mean path length (polyline
from the ego origin through the waypoints), and all of it by speed bin (mean speed of
the path = its length / H).
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import D3navError

log = logging.getLogger(__name__)

# Mean-speed bins of the metrics, m/s (the synthetic world drives 0-15 m/s).
SPEED_BINS_MPS = (0.0, 2.0, 5.0, 10.0, 15.0, math.inf)
TEMPLATES_FILE = "templates.npy"
MIN_PATHS_PER_TEMPLATE = 20  # a template is fitted on >= 20 paths (K <= paths / 20) unless K is pinned
K_FLOOR = 16  # the smallest codebook chosen from the paths: fewer templates cannot tell turns from stops
K_CEILING = 256  # the largest chosen (DESIGN.md's K)


class TemplateError(D3navError, ValueError):
    """Templates are missing, of the wrong shape, or do not match their pinned sha256."""


def k_for_paths(n_paths: int, k_min: int = K_FLOOR, k_max: int = K_CEILING) -> tuple[int, str]:
    """The codebook size K for ``n_paths`` train paths and why: one template per
    :data:`MIN_PATHS_PER_TEMPLATE` paths, at least ``k_min``, at most ``k_max``. Fewer paths
    than ``k_min`` raise :class:`TemplateError` (not even the floor's templates can be fitted)."""
    if k_min < 1 or k_max < k_min:
        raise TemplateError(f"K bounds k_min={k_min}, k_max={k_max}: need 1 <= k_min <= k_max")
    if n_paths < k_min:
        raise TemplateError(
            f"the train split has {n_paths} valid paths, fewer than the floor of K ({k_min} templates): add train "
            f"recordings (each needs more than its past + future horizon), lower trajectory_quantizer.k_min, or pin "
            f"templates (trajectory_quantizer.templates=PATH and .sha256=HEX)")
    k = min(k_max, max(k_min, n_paths // MIN_PATHS_PER_TEMPLATE))
    if k == k_max:
        why = f"the ceiling {k_max} ({n_paths} train paths allow {n_paths // MIN_PATHS_PER_TEMPLATE})"
    elif k == k_min and n_paths // MIN_PATHS_PER_TEMPLATE < k_min:
        why = (f"the floor {k_min}: {n_paths} train paths would allow only {n_paths // MIN_PATHS_PER_TEMPLATE} "
               f"at {MIN_PATHS_PER_TEMPLATE} paths per template")
    else:
        why = f"{n_paths} train paths / {MIN_PATHS_PER_TEMPLATE} paths per template"
    return k, why


@dataclass(frozen=True)
class FitConfig:
    k: int = 256  # codebook size K of the vocabulary (DESIGN.md default)
    seed: int = 0  # K-means initialisation seed
    n_init: int = 4  # seeded K-means restarts (best inertia kept)
    max_iter: int = 300  # Lloyd iterations per restart
    minibatch_above: int = 50_000  # more paths than this: MiniBatchKMeans
    minibatch_size: int = 4096  # MiniBatchKMeans batch size
    # BLAS/OpenMP threads of the fit: 1 keeps the templates independent of the core count
    # (and is fastest here: 16-D points, thread start-up dominates)
    threads: int = 1


@dataclass
class FitReport:
    """How a codebook was fitted (goes to ``info.json``)."""

    k: int
    k_fitted: int
    n_paths: int
    n_unique: int
    method: str  # "kmeans", "minibatch-kmeans" or "unique-paths"
    inertia: float
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"K": self.k, "k_fitted": self.k_fitted, "n_paths": self.n_paths, "n_unique": self.n_unique,
                "method": self.method, "inertia": self.inertia, "warnings": list(self.warnings)}


def _as_paths(paths: np.ndarray, what: str = "paths") -> np.ndarray:
    p = np.asarray(paths)
    if p.ndim != 2 or p.shape[1] % 2 or p.shape[1] == 0:
        raise TemplateError(f"{what} must be (M, 2N) flattened waypoints, got shape {p.shape}")
    return p


def mirror(paths: np.ndarray) -> np.ndarray:
    """Past path ↔ path ahead: reverse time, negate x and y (an involution). (…, 2N) → (…, 2N)."""
    from autolabel.trajectory import mirror_past

    p = np.asarray(paths)
    return p.copy() if p.size == 0 else mirror_past(p)


class TrajectoryQuantizer:
    """K template paths ``(K, 2N)`` float32 and nearest-template assignment."""

    def __init__(self, templates: np.ndarray, k_fitted: int | None = None):
        """``templates``: (K, 2N) paths; ``k_fitted``: distinct ones (default: counted)."""
        t = _as_paths(templates, "templates").astype(np.float32)
        if not np.isfinite(t).all():
            raise TemplateError("templates contain NaN or inf")
        self.templates = t
        self.templates.setflags(write=False)
        self._t64 = t.astype(np.float64)
        self._tn = (self._t64 ** 2).sum(1)
        # index of each template's first copy: a repeated template maps to its first id
        _, first, inverse = np.unique(t, axis=0, return_index=True, return_inverse=True)
        self._first = first[inverse.reshape(-1)].astype(np.int16)
        # distinct templates (the fitted ones; repeats fill the rest of the vocabulary)
        self.k_fitted = int(k_fitted if k_fitted is not None else len(first))

    # ------------------------------------------------------------ sizes and identity
    @property
    def K(self) -> int:  # noqa: N802 - the design's name
        return int(self.templates.shape[0])

    @property
    def waypoints(self) -> int:
        return int(self.templates.shape[1] // 2)

    def npy_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(self.templates), allow_pickle=False)
        return buf.getvalue()

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.npy_bytes()).hexdigest()

    # ------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, paths: np.ndarray, cfg: FitConfig = FitConfig()) -> tuple[TrajectoryQuantizer, FitReport]:
        """K-means on ``paths`` (M, 2N) (already valid, finite; pasts already mirrored)."""
        p = _as_paths(paths).astype(np.float64)
        if cfg.k < 1:
            raise TemplateError(f"K={cfg.k}: the codebook needs at least one template")
        if not len(p):
            raise TemplateError("no valid paths to fit the trajectory templates on")
        if not np.isfinite(p).all():
            raise TemplateError("paths to fit contain NaN or inf")
        warnings: list[str] = []
        uniq = np.unique(p.astype(np.float32), axis=0)
        n_unique = len(uniq)
        if n_unique <= cfg.k:
            centers = uniq.astype(np.float64)
            method, inertia = "unique-paths", 0.0
            if n_unique < cfg.k:
                warnings.append(
                    f"only {n_unique} distinct train paths for K={cfg.k} templates: the {n_unique} paths are the "
                    f"templates, ids {n_unique}..{cfg.k - 1} repeat them and are never assigned")
        else:
            from sklearn.cluster import KMeans, MiniBatchKMeans
            from threadpoolctl import threadpool_limits

            if len(p) > cfg.minibatch_above:
                km = MiniBatchKMeans(n_clusters=cfg.k, batch_size=cfg.minibatch_size, n_init=max(cfg.n_init, 1),
                                     max_iter=cfg.max_iter, random_state=cfg.seed, reassignment_ratio=0.01)
                method = "minibatch-kmeans"
            else:
                km = KMeans(n_clusters=cfg.k, n_init=max(cfg.n_init, 1), max_iter=cfg.max_iter,
                            random_state=cfg.seed, algorithm="lloyd")
                method = "kmeans"
            with threadpool_limits(limits=cfg.threads):
                km.fit(p)
            centers, inertia = km.cluster_centers_, float(km.inertia_)
        if len(p) < MIN_PATHS_PER_TEMPLATE * cfg.k:
            warnings.append(f"templates fitted on {len(p)} paths, fewer than {MIN_PATHS_PER_TEMPLATE}·K = "
                            f"{MIN_PATHS_PER_TEMPLATE * cfg.k}: expect a larger quantization error on new data")
        centers = centers.astype(np.float32)
        order = np.lexsort((centers[:, -1], centers[:, -2]))  # last waypoint: x, then y
        centers = centers[order]
        k_fitted = len(centers)
        if k_fitted < cfg.k:
            centers = centers[np.arange(cfg.k) % k_fitted]
        for w in warnings:
            log.warning("trajectory templates: %s", w)
        q = cls(centers, k_fitted=k_fitted)
        return q, FitReport(cfg.k, k_fitted, len(p), n_unique, method, inertia, warnings)

    # ------------------------------------------------------------ assignment
    def distances(self, paths: np.ndarray) -> np.ndarray:
        """Squared Euclidean distances (M, K) float64 of flattened paths to the templates."""
        p = _as_paths(paths).astype(np.float64)
        if p.shape[1] != self.templates.shape[1]:
            raise TemplateError(f"paths have {p.shape[1] // 2} waypoints, the templates {self.waypoints}")
        d = (p ** 2).sum(1)[:, None] - 2.0 * (p @ self._t64.T) + self._tn[None, :]
        return np.maximum(d, 0.0)

    def encode(self, paths: np.ndarray, valid: np.ndarray | None = None, chunk: int = 65536) -> np.ndarray:
        """Nearest template index (M,) int16; -1 where ``valid`` is False or a path is not finite."""
        p = _as_paths(paths)
        ok = np.isfinite(p).all(1)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool)
        out = np.full(len(p), -1, dtype=np.int16)
        idx = np.flatnonzero(ok)
        for a in range(0, len(idx), chunk):
            sel = idx[a:a + chunk]
            out[sel] = self._first[np.argmin(self.distances(p[sel]), axis=1)]
        return out

    def encode_past(self, past: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """Past paths (M, 2N) metres, oldest first (DESIGN.md) → template ids (M,) int16 of their
        mirror images (-1 where ``valid`` (M,) is False)."""
        return self.encode(mirror(_as_paths(past, "past paths")), valid)

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """Template ids (M,) → paths (M, 2N) float32; NaN rows where the id is -1."""
        tok = np.asarray(tokens, dtype=np.int64)
        bad = (tok < -1) | (tok >= self.K)
        if bad.any():
            raise TemplateError(f"token {int(tok[bad][0])} outside [-1, {self.K})")
        out = self.templates[np.clip(tok, 0, None)].copy()
        out[tok < 0] = np.nan
        return out

    def decode_past(self, tokens: np.ndarray) -> np.ndarray:
        """Template ids (M,) of past paths → past paths (M, 2N) metres, oldest first."""
        return mirror(self.decode(tokens))

    # ------------------------------------------------------------ files
    def save(self, folder: Path) -> str:
        """Write ``folder/templates.npy``; returns its sha256."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        blob = self.npy_bytes()
        (folder / TEMPLATES_FILE).write_bytes(blob)
        return hashlib.sha256(blob).hexdigest()

    @classmethod
    def load(cls, path: Path, sha256: str | None = None, k: int | None = None,
             waypoints: int | None = None) -> TrajectoryQuantizer:
        """Templates from a ``templates.npy`` (or a folder holding one), verified by sha256 when given."""
        path = Path(path)
        if path.is_dir():
            path = path / TEMPLATES_FILE
        if not path.is_file():
            raise TemplateError(f"{path}: templates file not found (expected a {TEMPLATES_FILE} written by "
                                "the trajectory_quantizer stage)")
        blob = path.read_bytes()
        digest = hashlib.sha256(blob).hexdigest()
        if sha256 is not None and digest != sha256.lower():
            raise TemplateError(f"{path}: sha256 is {digest}, the config pins {sha256}")
        try:
            arr = np.load(io.BytesIO(blob), allow_pickle=False)
        except ValueError as e:
            raise TemplateError(f"{path}: not a .npy array ({e})") from e
        if arr.ndim != 2 or arr.dtype != np.float32:
            raise TemplateError(f"{path}: expected float32 (K, 2N) templates, got {arr.dtype} {arr.shape}")
        if k is not None and arr.shape[0] != k:
            raise TemplateError(f"{path}: holds K={arr.shape[0]} templates, the config asks for K={k}")
        if waypoints is not None and arr.shape[1] != 2 * waypoints:
            raise TemplateError(f"{path}: templates have {arr.shape[1] // 2} waypoints, the trajectories "
                                f"{waypoints}")
        return cls(arr)


    @classmethod
    def from_dataset(cls, data_dir: str | Path) -> TrajectoryQuantizer:
        """The templates of a built dataset: ``meta/trajectory_templates.parquet``, checked
        against the sha256 and K of ``meta/info.json``."""
        import json

        import pyarrow.parquet as pq

        root = Path(data_dir)
        info_path, path = root / "meta" / "info.json", root / "meta" / "trajectory_templates.parquet"
        for p in (info_path, path):
            if not p.is_file():
                raise TemplateError(f"{p}: missing (a dataset folder holds meta/info.json and "
                                    "meta/trajectory_templates.parquet)")
        want = json.loads(info_path.read_text()).get("trajectory_templates", {})
        t = pq.read_table(path, columns=["template", "path"])
        order = np.argsort(t.column("template").to_numpy())
        paths = np.asarray(t.column("path").to_pylist(), np.float32)[order]
        q = cls(paths, k_fitted=want.get("k_fitted"))
        if want.get("sha256") and q.sha256 != want["sha256"]:
            raise TemplateError(f"{path}: templates sha256 {q.sha256} differs from meta/info.json's {want['sha256']}")
        if want.get("K") is not None and q.K != int(want["K"]):
            raise TemplateError(f"{path}: {q.K} templates, meta/info.json says K={want['K']}")
        return q


# ---------------------------------------------------------------- metrics


def path_length(paths: np.ndarray) -> np.ndarray:
    """Polyline length (M,) metres from the ego origin through the N waypoints."""
    p = _as_paths(paths).astype(np.float64).reshape(len(paths), -1, 2)
    p = np.concatenate([np.zeros((len(p), 1, 2)), p], axis=1)
    return np.linalg.norm(np.diff(p, axis=1), axis=2).sum(1)


def dtw_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Classic DTW (M,) between N-point sequences (M, 2N): Euclidean point cost summed on the best path, m."""
    pa = _as_paths(a).astype(np.float64).reshape(len(a), -1, 2)
    pb = _as_paths(b).astype(np.float64).reshape(len(b), -1, 2)
    n = pa.shape[1]
    cost = np.linalg.norm(pa[:, :, None, :] - pb[:, None, :, :], axis=3)  # (M, N, N)
    acc = np.full((len(pa), n + 1, n + 1), np.inf)
    acc[:, 0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, n + 1):
            best = np.minimum(np.minimum(acc[:, i - 1, j], acc[:, i, j - 1]), acc[:, i - 1, j - 1])
            acc[:, i, j] = cost[:, i - 1, j - 1] + best
    return acc[:, n, n]


def path_errors(paths: np.ndarray, recon: np.ndarray) -> dict[str, np.ndarray]:
    """Per-path ADE, FDE, DTW (M,) metres between ``paths`` and their reconstructions."""
    p = _as_paths(paths).astype(np.float64).reshape(len(paths), -1, 2)
    r = _as_paths(recon).astype(np.float64).reshape(len(recon), -1, 2)
    d = np.linalg.norm(p - r, axis=2)
    return {"ade": d.mean(1), "fde": d[:, -1], "dtw": dtw_distance(paths, recon)}


def _summary(err: dict[str, np.ndarray], length: np.ndarray) -> dict:
    out: dict = {"n": int(len(length))}
    if not len(length):
        return out
    for name, v in err.items():
        out[f"{name}_mean_m"] = float(v.mean())
        out[f"{name}_p95_m"] = float(np.percentile(v, 95))
    out["mean_path_length_m"] = float(length.mean())
    out["ade_pct_of_length"] = float(100.0 * err["ade"].mean() / max(length.mean(), 1e-9))
    return out


def quantization_report(paths: np.ndarray, tokens: np.ndarray, quantizer: TrajectoryQuantizer,
                        horizon_s: float, speed_bins: tuple[float, ...] = SPEED_BINS_MPS) -> dict:
    """Quantization error of ``paths`` (M, 2N) against their templates ``tokens`` (M,), ids ≥ 0.

    Returns ``{n, ade/fde/dtw _mean_m/_p95_m, mean_path_length_m, ade_pct_of_length,
    templates_used, perplexity, by_speed: {"lo-hi m/s": {...}}}``.
    """
    p = _as_paths(paths)
    tok = np.asarray(tokens, dtype=np.int64)
    if len(tok) != len(p):
        raise TemplateError(f"{len(p)} paths but {len(tok)} tokens")
    if (tok < 0).any():
        raise TemplateError("quantization_report takes valid paths only (a token is -1)")
    recon = quantizer.decode(tok)
    err = path_errors(p, recon)
    length = path_length(p)
    rep = _summary(err, length)
    counts = np.bincount(tok, minlength=quantizer.K)
    rep["templates_used"] = int((counts > 0).sum())
    prob = counts[counts > 0] / max(counts.sum(), 1)
    rep["perplexity"] = float(np.exp(-(prob * np.log(prob)).sum())) if len(prob) else 0.0
    speed = length / horizon_s
    by_speed = {}
    for lo, hi in zip(speed_bins[:-1], speed_bins[1:], strict=True):
        m = (speed >= lo) & (speed < hi)
        name = f"{lo:g}-{hi:g} m/s" if math.isfinite(hi) else f">={lo:g} m/s"
        by_speed[name] = _summary({k: v[m] for k, v in err.items()}, length[m])
    rep["by_speed"] = by_speed
    return rep


# ---------------------------------------------------------------- picture


def plot_templates(templates: np.ndarray, out_png: Path, counts: np.ndarray | None = None,
                   horizon_s: float = 4.0, title: str = "") -> Path:
    """All templates seen from above (forward up, left to the left), coloured by mean speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = _as_paths(templates).astype(np.float64)
    xy = np.concatenate([np.zeros((len(t), 1, 2)), t.reshape(len(t), -1, 2)], axis=1)
    speed = path_length(t) / horizon_s
    cmap = plt.get_cmap("viridis")
    vmax = max(float(speed.max()), 1e-6)
    fig, ax = plt.subplots(figsize=(6, 7), dpi=100)
    for i in range(len(t)):
        lw = 0.6 if counts is None else 0.4 + 1.6 * float(np.sqrt(counts[i] / max(counts.max(), 1)))
        ax.plot(-xy[i, :, 1], xy[i, :, 0], color=cmap(speed[i] / vmax), lw=lw, alpha=0.8)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, label="mean speed [m/s]")
    ax.set_xlabel("right [m]")
    ax.set_ylabel("forward [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title(title or f"{len(t)} trajectory templates ({horizon_s:g} s)", fontsize=9)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, metadata={"Software": None})
    plt.close(fig)
    return out_png
