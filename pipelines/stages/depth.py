"""Stage ``depth`` (per recording): metric depth and confidence for every dataset frame.

Inputs: the raw recording (``RAW``: source-resolution frames when the processing size
exceeds 128x256 or boosting is on, right images for ``sgbm``, the recording's own
depth for ``source``), ``frames`` (the 128x256 frames, their intrinsics, crop plan,
camera height and pitch), ``pose_graph`` (metric camera poses for ``multiview``),
``vo`` and ``tracks`` (landmarks that make a relative network's depth metric).

Backends (``backend``, :mod:`autolabel.depth`): ``multiview`` (default: weights-free
plane sweep over neighbouring frames chosen by distance travelled,
``neighbour_targets_m``), ``sgbm`` (stereo recordings), ``source`` (the recording's
depth), ``transformers`` (DPT / Depth-Anything from ``transformers_path``, pinned by
``transformers_sha256``; relative outputs made metric by ``scale``). ``boost``
wraps the backend in depth boosting (:mod:`autolabel.depth.boosting`).

Frames: the default processing size is the 128x256 frames' own (ingest's
``frames.npy``: nothing to decode, output grid = label grid, ~0.2 s per frame for
``multiview`` on one core). Larger sizes and boosting read the source frames through
RAW, cropped to the same field of view, and the result is resampled onto the 128x256
grid (nearest neighbour after a valid-aware resize: depths are never blended across
an occlusion edge).

Output ``depth/``:

``depth_128x256.npy``       float16 (N, 128, 256) metres, 0 = invalid (flagged frames: all 0)
``confidence_128x256.npy``  float16 (N, 128, 256) in [0, 1], 0 where invalid
``png/<k:06d>.png``         uint16 millimetres at the processing resolution (``png``; 0 =
                            invalid or beyond 65.535 m)
``preview/<k:06d>.png``     colour-mapped depth beside the frame, every ``preview_every``-th frame
``frames.parquet``          ``frame_index`` int32, ``flag`` int8, ``flag_name``, ``valid_fraction``
                            float32, ``median_depth_m`` float32, ``neighbours`` list<int32>,
                            ``scale_source`` string, ``scale`` float64
``info.json``               backend, provenance, processing size, intrinsics, flags, settings

Sizes: 300 frames → 19.7 MB per npy, ~6 MB of PNGs. A frame the backend cannot
handle (no parallax, no pose, a missing right image, no source depth, no metric scale,
under ``min_valid_fraction`` valid pixels) is flagged and written all 0 — never NaN,
negative or guessed depth.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from autolabel.depth.base import (
    FLAG_FEW_VALID,
    FLAG_NAMES,
    FLAG_NO_PARALLAX,
    FLAG_NO_POSE,
    FLAG_NO_RIGHT,
    FLAG_NO_SCALE,
    FLAG_NO_SOURCE,
    FLAG_OK,
    METRIC,
    DepthEstimator,
    Neighbour,
    Prediction,
    View,
    crop_K,
    scale_K,
)
from autolabel.depth.boosting import BoostConfig
from autolabel.depth.multiview import PlaneSweepConfig
from autolabel.depth.sgbm import SGBMConfig
from pipelines.contracts.errors import D3navError, SourceError
from pipelines.engine import RAW, Stage, StageResult
from pipelines.stages.ingest import CAMERA_FILE, FRAMES_FILE, INDEX_FILE
from pipelines.stages.pose_graph import read_camera_geometry
from pipelines.stages.tracks import TRACKS_FILE
from pipelines.stages.vo import LANDMARKS_FILE, VO_FILE

log = logging.getLogger(__name__)

# Files this stage writes.
RUN_INFO = "info.json"  # backend, models, settings and metrics of the run
DEPTH_FILE = "depth_128x256.npy"  # float16 (N, 128, 256) metres, 0 = invalid
CONFIDENCE_FILE = "confidence_128x256.npy"  # float16 (N, 128, 256) in [0, 1]

GRID = (128, 256)


@dataclass(frozen=True)
class DepthConfig:
    backend: Literal["multiview", "sgbm", "source", "transformers"] = "multiview"
    # Processing resolution of the base estimator (pixels); 128x256 reads the ingest frames.
    height: int = 128
    width: int = 256
    # Depth boosting (low + high resolution merge, patch refinement); ~10x the cost.
    boost: bool = False
    boosting: BoostConfig = field(default_factory=BoostConfig)
    multiview: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    sgbm: SGBMConfig = field(default_factory=SGBMConfig)
    # multiview: signed distances travelled to the neighbours (m; negative = earlier frames),
    # searched within max_neighbour_offset frames. Short baselines keep pose errors small.
    neighbour_targets_m: tuple[float, ...] = (-1.5, -0.7, 0.7, 1.5)
    max_neighbour_offset: int = 15
    # Camera poses for multiview: the pose graph's (estimated) or the recording's own (evaluation).
    poses: Literal["pose_graph", "source"] = "pose_graph"
    # transformers backend: a save_pretrained folder and the sha256 of its weights, or a Hub
    # repo (e.g. depth-anything/Depth-Anything-V2-Small-hf) at a pinned 40-hex commit revision,
    # fetched through huggingface_hub into its cache (offline: from the cache only).
    transformers_path: str | None = None
    transformers_sha256: str | None = None
    transformers_repo: str | None = None
    transformers_revision: str | None = None
    # Metric scale of relative outputs: auto = source depth > VO landmarks > road plane.
    scale: Literal["auto", "landmarks", "road", "source"] = "auto"
    # Depths beyond this are written as invalid, metres.
    max_depth_m: float = 80.0
    # A frame with fewer valid pixels than this fraction is flagged few_valid_pixels.
    min_valid_fraction: float = 0.02
    # Write uint16 millimetre PNGs at the processing resolution.
    png: bool = True
    # Colour-mapped previews every k-th frame (0 = none).
    preview_every: int = 0

    def __post_init__(self):
        if self.height < 16 or self.width < 16:
            raise ValueError(f"depth processing size {self.height}x{self.width} is too small (>= 16x16)")
        if not self.neighbour_targets_m and self.backend == "multiview":
            raise ValueError("depth.neighbour_targets_m is empty: multiview needs neighbours")


def view_window(plan: dict, src_w: int, src_h: int) -> tuple[int, int, int, int]:
    """Integer window ``(x0, y0, w, h)`` of the source image that covers the 128x256 frame."""
    sx, sy = plan["resized_w"] / src_w, plan["resized_h"] / src_h
    x0 = int(np.floor(plan["x0"] / sx))
    y0 = int(np.floor(plan["y0"] / sy))
    x1 = min(src_w, int(np.ceil((plan["x0"] + plan["out_w"]) / sx)))
    y1 = min(src_h, int(np.ceil((plan["y0"] + plan["out_h"]) / sy)))
    return x0, y0, x1 - x0, y1 - y0


def _K(d: dict) -> np.ndarray:
    return np.array([[d["fx"], 0.0, d["cx"]], [0.0, d["fy"], d["cy"]], [0.0, 0.0, 1.0]])


class _Frames:
    """Images of the dataset frames at the resolution the estimator should see (cached)."""

    def __init__(self, frames: np.ndarray, K128: np.ndarray, rec, src_index: np.ndarray, cam: dict,
                 use_source: bool):
        self.frames = frames
        self.rec = rec
        self.src = src_index
        self.use_source = use_source
        sc = cam["source_camera"]
        self.window = view_window(cam["crop_plan"], int(sc["width"]), int(sc["height"]))
        x0, y0, _, _ = self.window
        self.K_crop = crop_K(_K(sc), x0, y0)  # intrinsics of crop(source image)
        self.K = self.K_crop if use_source else K128
        self._cache: dict[int, np.ndarray] = {}

    def crop(self, img: np.ndarray) -> np.ndarray:
        x0, y0, w, h = self.window
        return np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w])

    def __call__(self, k: int) -> np.ndarray:
        if not self.use_source:
            return np.asarray(self.frames[k])
        if k not in self._cache:
            if len(self._cache) > 40:  # neighbours span ~30 frames: keep a sliding window
                self._cache.pop(min(self._cache))
            self._cache[k] = self.crop(self.rec.frame(int(self.src[k])))
        return self._cache[k]


def _estimator(cfg: DepthConfig) -> DepthEstimator:
    from autolabel.depth import make_estimator

    if cfg.backend == "multiview":
        return make_estimator("multiview", config=cfg.multiview)
    if cfg.backend == "sgbm":
        return make_estimator("sgbm", config=cfg.sgbm)
    if cfg.backend == "source":
        return make_estimator("source", max_depth_m=cfg.max_depth_m)
    if cfg.transformers_repo is not None:
        if cfg.transformers_path is not None:
            raise D3navError("depth.transformers_path and depth.transformers_repo both set: give one")
        from autolabel.depth.transformers_backend import hub_snapshot

        folder = hub_snapshot(cfg.transformers_repo, cfg.transformers_revision)
        return make_estimator("transformers", path=folder, sha256=cfg.transformers_sha256)
    if cfg.transformers_path is None:
        raise D3navError("depth.backend=transformers needs depth.transformers_path (a folder written by "
                         "save_pretrained) or depth.transformers_repo + depth.transformers_revision (the Hub), "
                         "and depth.transformers_sha256")
    return make_estimator("transformers", path=cfg.transformers_path, sha256=cfg.transformers_sha256)


def _read_poses(folder: Path, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import pyarrow.parquet as pq

    t = pq.read_table(folder / "poses.parquet")
    if t.num_rows != n:
        raise D3navError(f"{folder / 'poses.parquet'} has {t.num_rows} rows, the frames {n}")
    P = np.tile(np.eye(4), (n, 1, 1))
    if n:
        P[:, :3, :] = np.stack(t.column("pose").to_numpy(zero_copy_only=False)).reshape(n, 3, 4)
    valid = t.column("valid").to_numpy(zero_copy_only=False).astype(bool)
    scale = t.column("vo_scale").to_numpy() if "vo_scale" in t.column_names else np.full(n, np.nan)
    return P, valid & np.isfinite(P).all((1, 2)), scale


class _Landmarks:
    """VO landmarks with metric depth per frame (for relative backends)."""

    def __init__(self, vo_dir: Path, tracks_dir: Path, vo_scale: np.ndarray):
        import pyarrow.parquet as pq

        vo = pq.read_table(vo_dir / VO_FILE)
        n = vo.num_rows
        self.poses = np.stack(vo.column("pose").to_numpy(zero_copy_only=False)).reshape(n, 3, 4) if n else None
        self.valid = vo.column("valid").to_numpy(zero_copy_only=False).astype(bool)
        lm = pq.read_table(vo_dir / LANDMARKS_FILE)
        self.ids = lm.column("id").to_numpy()
        self.xyz = np.stack([lm.column(c).to_numpy() for c in "xyz"], 1) if lm.num_rows else np.zeros((0, 3))
        tr = pq.read_table(tracks_dir / TRACKS_FILE)
        self.tid = tr.column("track_id").to_numpy()
        self.tframe = tr.column("frame").to_numpy()
        self.tuv = np.stack([tr.column("u").to_numpy(), tr.column("v").to_numpy()], 1)
        self.scale = vo_scale

    def observations(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        from autolabel.depth.metric import landmark_observations

        if self.poses is None or not self.valid[k]:
            return np.zeros((0, 2)), np.zeros(0)
        return landmark_observations(k, self.tid, self.tframe, self.tuv, self.ids, self.xyz, self.poses[k],
                                     float(self.scale[k]))


def source_to_grid(uv: np.ndarray, K_src: np.ndarray, K_grid: np.ndarray) -> np.ndarray:
    """Source-image pixels → pixels of another grid of the same camera (resize + crop)."""
    u = (uv[:, 0] - K_src[0, 2]) * (K_grid[0, 0] / K_src[0, 0]) + K_grid[0, 2]
    v = (uv[:, 1] - K_src[1, 2]) * (K_grid[1, 1] / K_src[1, 1]) + K_grid[1, 2]
    return np.stack([u, v], 1)


class Depth(Stage):
    name = "depth"
    version = "1"
    inputs = (RAW, "frames", "tracks", "vo", "pose_graph")
    outputs = ("depth",)
    Config = DepthConfig
    uses_torch = True  # the transformers backend; the engine then seeds torch and fixes its threads
    description = "metric depth per frame (multi-view plane sweep, stereo, the source's depth or a network)"

    def run(self, ctx) -> StageResult:
        import cv2
        import pyarrow as pa
        import pyarrow.parquet as pq

        from autolabel.depth.boosting import boost

        cfg: DepthConfig = ctx.config
        frames_dir = ctx.input("frames")
        cam = json.loads((frames_dir / CAMERA_FILE).read_text())
        index = pq.read_table(frames_dir / INDEX_FILE)
        src_idx = index.column("source_index").to_numpy()
        n = len(src_idx)
        frames = np.load(frames_dir / FRAMES_FILE, mmap_mode="r")
        K128 = _K(cam["camera_128x256"])
        size = (cfg.height, cfg.width)
        use_source = cfg.boost or size != GRID or cfg.backend in ("sgbm", "source")
        rec = ctx.open_recording()
        imgs = _Frames(frames, K128, rec, src_idx, cam, use_source)
        win = imgs.window
        K_proc = scale_K(imgs.K, size[1] / (win[2] if use_source else GRID[1]),
                         size[0] / (win[3] if use_source else GRID[0]))
        est = _estimator(cfg)
        geo = read_camera_geometry(ctx.input("pose_graph"), cam)  # the road plane's when the source has none
        pitch = float(geo["camera_pitch_rad"] or 0.0)
        height = geo["camera_height_m"]
        up = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])
        self._check_backend(cfg, rec, ctx.recording_id)

        poses = valid = vo_scale = None
        if cfg.backend == "multiview" or est.kind != METRIC:
            poses, valid, vo_scale = _read_poses(ctx.input("pose_graph"), n)
            if cfg.poses == "source":
                src_poses = rec.poses()
                if src_poses is None:
                    raise D3navError(f"depth.poses=source but recording '{ctx.recording_id}' has no poses")
                poses = np.tile(np.eye(4), (n, 1, 1))
                poses[:, :3, :] = np.asarray(src_poses)[src_idx][:, :3, :]
                valid = np.ones(n, bool)
        landmarks = None
        if est.kind != METRIC and cfg.scale in ("auto", "landmarks"):
            landmarks = _Landmarks(ctx.input("vo"), ctx.input("tracks"), vo_scale)
        bf = None
        if cfg.backend == "sgbm":
            bf = rec.camera.bf
        K_src = _K(cam["source_camera"])

        out = ctx.output("depth")
        depth_arr = np.lib.format.open_memmap(out / DEPTH_FILE, mode="w+", dtype=np.float16, shape=(n, *GRID))
        conf_arr = np.lib.format.open_memmap(out / CONFIDENCE_FILE, mode="w+", dtype=np.float16,
                                             shape=(n, *GRID))
        if cfg.png:
            (out / "png").mkdir()
        if cfg.preview_every:
            (out / "preview").mkdir()
        rows: dict[str, list] = {k: [] for k in ("flag", "valid_fraction", "median_depth_m", "neighbours",
                                                 "scale_source", "scale")}
        positions = None if poses is None else poses[:, :3, 3]
        for k in ctx.bar(range(n), total=n, desc="depth"):
            nb_ids: list[int] = []
            view_flag = FLAG_OK
            right = depth_src = None
            if cfg.backend == "multiview":
                from autolabel.depth.multiview import relative_pose, select_neighbours

                nb_ids = select_neighbours(positions, valid, k, cfg.neighbour_targets_m, cfg.max_neighbour_offset,
                                           cfg.multiview.min_baseline_m)
                if not valid[k]:
                    view_flag = FLAG_NO_POSE
                elif not nb_ids:
                    lo, hi = max(0, k - cfg.max_neighbour_offset), min(n, k + cfg.max_neighbour_offset + 1)
                    others = np.r_[valid[lo:k], valid[k + 1:hi]]
                    view_flag = FLAG_NO_PARALLAX if others.any() else FLAG_NO_POSE
            if cfg.backend == "sgbm":
                right = self._right(rec, int(src_idx[k]), imgs, ctx.recording_id, k)
                if right is None:
                    view_flag = FLAG_NO_RIGHT
            if cfg.backend == "source" or (est.kind != METRIC and cfg.scale in ("auto", "source")):
                d = rec.depth(int(src_idx[k]))
                depth_src = None if d is None else imgs.crop(np.asarray(d, np.float32))
                if cfg.backend == "source" and depth_src is None:
                    view_flag = FLAG_NO_SOURCE
            image = imgs(k)
            nbs = ()
            if cfg.backend == "multiview" and view_flag == FLAG_OK:
                nbs = tuple(Neighbour(imgs(j), imgs.K, relative_pose(poses[k], poses[j]), j - k) for j in nb_ids)
            view = View(image, imgs.K, nbs, right=right, baseline_m=None if bf is None else bf / K_src[0, 0],
                        depth=depth_src if cfg.backend == "source" else None, up=up, camera_height_m=height,
                        frame_index=k, flag=view_flag)
            pred = boost(est, view, cfg=cfg.boosting).merged if cfg.boost else est.estimate(view, size)
            scale_source, scale = ("metric", 1.0)
            if pred.flag == FLAG_OK and pred.kind != METRIC:
                pred, scale_source, scale = self._to_metric(pred, cfg, k, landmarks, depth_src, imgs.K_crop,
                                                            K_src, pitch, height, ctx.seed)
            grid = pred.to_grid(K128, GRID) if pred.size != GRID or not np.allclose(pred.K, K128) else pred
            d128 = np.where(grid.valid & (grid.values <= cfg.max_depth_m), grid.values, 0).astype(np.float32)
            flag = pred.flag
            if flag == FLAG_OK and (d128 > 0).mean() < cfg.min_valid_fraction:
                flag = FLAG_FEW_VALID
            if flag != FLAG_OK:
                d128[:] = 0
            depth_arr[k] = d128.astype(np.float16)
            conf_arr[k] = np.where(d128 > 0, np.clip(grid.confidence, 0, 1), 0).astype(np.float16)
            if cfg.png:
                proc = np.where(pred.valid & (pred.values <= cfg.max_depth_m), pred.values, 0) if flag == FLAG_OK \
                    else np.zeros(pred.size, np.float32)
                mm = np.rint(proc * 1000.0)
                cv2.imwrite(str(out / "png" / f"{k:06d}.png"), np.where(mm <= 65535, mm, 0).astype(np.uint16))
            if cfg.preview_every and k % cfg.preview_every == 0:
                write_preview(out / "preview" / f"{k:06d}.png", np.asarray(frames[k]), d128)
            rows["flag"].append(flag)
            rows["valid_fraction"].append(float((d128 > 0).mean()))
            rows["median_depth_m"].append(float(np.median(d128[d128 > 0])) if (d128 > 0).any() else 0.0)
            rows["neighbours"].append(nb_ids)
            rows["scale_source"].append(scale_source)
            rows["scale"].append(scale)
        depth_arr.flush()
        conf_arr.flush()
        del depth_arr, conf_arr
        flags = np.asarray(rows["flag"], np.int8)
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "flag": pa.array(flags),
            "flag_name": pa.array([FLAG_NAMES[int(f)] for f in flags]),
            "valid_fraction": pa.array(np.asarray(rows["valid_fraction"], np.float32)),
            "median_depth_m": pa.array(np.asarray(rows["median_depth_m"], np.float32)),
            "neighbours": pa.array(rows["neighbours"], type=pa.list_(pa.int32())),
            "scale_source": pa.array(rows["scale_source"]),
            "scale": pa.array(np.asarray(rows["scale"], np.float64)),
        }), out / "frames.parquet")
        prov = est.provenance() + (" + boosting" if cfg.boost else "")
        if cfg.backend == "multiview":
            prov += f" ({'recording' if cfg.poses == 'source' else 'pose-graph'} poses)"
        info = {"backend": cfg.backend, "provenance": prov, "processing_size": list(size),
                "frames": "source crop" if use_source else "frames_128x256", "K_processing": K_proc.tolist(),
                "K_128x256": K128.tolist(), "source_window": list(win), "boost": cfg.boost,
                "config": dataclasses.asdict(cfg), "models": est.models,
                "flags": {FLAG_NAMES[int(f)]: int((flags == f).sum()) for f in np.unique(flags)}}
        (out / RUN_INFO).write_text(json.dumps(info, indent=1, sort_keys=True, default=str))
        counts = {"frames": n, **{f"frames_{FLAG_NAMES[int(f)]}": int((flags == f).sum()) for f in np.unique(flags)}}
        vf = np.asarray(rows["valid_fraction"])
        warnings = []
        bad = int((flags != FLAG_OK).sum())
        if bad:
            warnings.append(f"{bad} of {n} frames without depth (" + ", ".join(
                f"{FLAG_NAMES[int(f)]}={int((flags == f).sum())}" for f in np.unique(flags) if f != FLAG_OK) + ")")
        return StageResult(counts=counts,
                           metrics={"valid_fraction": float(vf.mean()) if n else 0.0,
                                    "valid_fraction_ok_frames": float(vf[flags == FLAG_OK].mean())
                                    if (flags == FLAG_OK).any() else 0.0},
                           models=dict(est.models), provenance={"depth": prov}, warnings=warnings)

    @staticmethod
    def _check_backend(cfg: DepthConfig, rec, rid: str) -> None:
        """Refuse a backend the recording cannot feed at all (per-frame gaps become flags)."""
        from pipelines.sources.base import CAP_DEPTH, CAP_DISPARITY, CAP_STEREO

        if cfg.backend == "sgbm":
            if CAP_STEREO not in rec.capabilities or not hasattr(rec, "right_frame"):
                raise D3navError(f"depth.backend=sgbm needs a stereo recording; '{rid}' has no right camera")
            if rec.camera.bf is None:
                raise D3navError(f"depth.backend=sgbm: recording '{rid}' has no stereo baseline (Camera.bf)")
        if cfg.backend == "source" and not ({CAP_DEPTH, CAP_DISPARITY} & set(rec.capabilities)):
            raise D3navError(f"depth.backend=source: recording '{rid}' provides no depth")

    @staticmethod
    def _right(rec, i: int, imgs: _Frames, rid: str, k: int) -> np.ndarray | None:
        try:
            img = rec.right_frame(i)
        except SourceError as e:
            log.warning("recording %s frame %d: right image unreadable (%s); frame flagged", rid, k, e)
            return None
        return None if img is None else imgs.crop(img)

    @staticmethod
    def _to_metric(pred: Prediction, cfg: DepthConfig, k: int, landmarks, depth_src, K_view: np.ndarray,
                   K_src: np.ndarray, pitch: float, height: float | None, seed: int):
        from autolabel.depth.metric import fit_metric, road_targets

        rng = np.random.default_rng([seed, k])
        order = {"auto": ("source", "landmarks", "road")}.get(cfg.scale, (cfg.scale,))
        K_p = pred.K
        for src in order:
            if src == "source" and depth_src is not None:
                d = Prediction(depth_src, METRIC, depth_src > 0, (depth_src > 0).astype(np.float32), K_view)
                ref = d.to_grid(K_p, pred.size)
                vv, uu = np.nonzero(ref.valid)
                uv, z = np.stack([uu, vv], 1).astype(np.float64), ref.values[ref.valid].astype(np.float64)
            elif src == "landmarks" and landmarks is not None:
                uv_s, z = landmarks.observations(k)
                uv = source_to_grid(uv_s, K_src, K_p)
            elif src == "road" and height:
                uv, z = road_targets(K_p, pred.size, pitch, float(height))
            else:
                continue
            out, fit = fit_metric(pred, uv, z, src, rng)
            if fit.ok:
                return out, src, float(fit.scale)
        return Prediction.invalid(pred.size, pred.K, FLAG_NO_SCALE), "none", float("nan")


def write_preview(path: Path, frame: np.ndarray, depth: np.ndarray, max_depth: float = 40.0) -> None:
    """The frame above its depth (turbo colour map, near = red, invalid = black), PNG."""
    import cv2

    v = (np.clip(1.0 - depth / max_depth, 0, 1) * 255).astype(np.uint8)
    col = cv2.applyColorMap(v, cv2.COLORMAP_TURBO)
    col[depth <= 0] = 0
    cv2.imwrite(str(path), np.concatenate([np.asarray(frame)[:, :, ::-1], col], 0))
