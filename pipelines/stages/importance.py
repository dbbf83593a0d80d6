"""The ``importance`` stage (per recording): where the tokenizer should spend its bits.

:class:`Importance`, inputs RAW + ``frames``; or :class:`ImportanceFromLabels`,
inputs ``frames``, ``depth``, ``segmentation`` (same name and output; a pipeline holds one
of them). Output ``importance/``:

``importance.npy``  float16 (N, 128, 256) maps in [floor, 1] (:mod:`autolabel.importance`)
``formula.json``    the formula text and parameters (for the dataset card)
``figure.png``      three frames beside their maps (the paper's Figure 2)

:class:`Importance` takes the recording's own labels (``rec.semantic(i)``, ``rec.depth(i)``,
or depth from disparity and ``Camera.bf``), mapped to 128x256 with the frames' crop plan
(nearest neighbour); provenance ``source-provided``. :class:`ImportanceFromLabels` reads
``depth/depth_128x256.npy`` float16 metres (0 = invalid) and
``segmentation/semantic_128x256.npy`` uint8, both (N, 128, 256).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass

import numpy as np

from autolabel.importance import (
    ImportanceParams,
    figure,
    formula,
    ground_mask,
    importance_map,
    with_ground,
)
from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import D3navError
from pipelines.engine import RAW, Stage, StageResult
from pipelines.stages.depth import DEPTH_FILE
from pipelines.stages.ingest import CAMERA_FILE, FRAMES_FILE, INDEX_FILE
from pipelines.stages.segmentation import SEMANTIC_FILE

log = logging.getLogger(__name__)

# Files this stage writes.
IMPORTANCE_FILE = "importance.npy"  # float16 (N, 128, 256) in [floor, 1]
FORMULA_FILE = "formula.json"  # the formula and its parameters


FIGURE_FRAMES = 3


@dataclass(frozen=True)
class ImportanceConfig(ImportanceParams):
    """``importance:`` section of :class:`Importance`: the map's parameters plus label handling."""

    # Frames whose mask has no road pixel (the bdd palette has no road class): background
    # pixels on the road plane (autolabel.importance.ground_mask, from the depth and the
    # camera's height and pitch) count as road. Needs depth and a known camera height.
    ground_from_depth: bool = True
    ground_tol_m: float = 0.2  # |height above the road plane| below this (+1 % of depth) is ground


def _write_importance(ctx, maps_iter, n: int, params: ImportanceParams, frames: np.ndarray,
                      labels: dict | None = None) -> dict:
    """Write importance.npy, formula.json and figure.png; returns summary metrics."""
    import cv2

    out = ctx.output("importance")
    arr = np.lib.format.open_memmap(out / IMPORTANCE_FILE, mode="w+", dtype=np.float16, shape=(n, 128, 256))
    total, high = 0.0, 0
    for k, m in enumerate(ctx.bar(maps_iter, total=n, desc="importance")):
        arr[k] = m.astype(np.float16)
        total += float(m.mean())
        high += int((m >= 0.5).sum())
    arr.flush()
    pick = np.unique(np.linspace(0, n - 1, min(FIGURE_FRAMES, n)).round().astype(int)) if n else []
    if n:
        img = figure(np.asarray(frames[pick]), np.asarray(arr[pick], np.float32))
        cv2.imwrite(str(out / "figure.png"), np.ascontiguousarray(img[:, :, ::-1]))
    del arr
    (out / FORMULA_FILE).write_text(json.dumps({**formula(params), **({"labels": labels} if labels else {})},
                                                 indent=1, sort_keys=True))
    return {"mean_importance": total / max(n, 1), "fraction_ge_0_5": high / max(n * 128 * 256, 1)}


class Importance(Stage):
    """Importance maps from the recording's own labels (source-provided)."""

    name = "importance"
    version = "1"
    inputs = (RAW, "frames")
    outputs = ("importance",)
    Config = ImportanceConfig
    description = "importance maps: class weights x depth fall-off, a margin around objects"

    def run(self, ctx) -> StageResult:
        import pyarrow.parquet as pq

        from autolabel.frames import CropPlan, apply_crop_nearest

        cfg: ImportanceConfig = ctx.config
        params = ImportanceParams(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ImportanceParams)})
        fdir = ctx.input("frames")
        cam = json.loads((fdir / CAMERA_FILE).read_text())
        plan = CropPlan(**cam["crop_plan"])
        k128 = cam["camera_128x256"]
        height, pitch = cam.get("camera_height_m"), cam.get("camera_pitch_rad") or 0.0
        ground_ok = cfg.ground_from_depth and height is not None
        src = pq.read_table(fdir / INDEX_FILE, columns=["source_index"]).column("source_index").to_numpy()
        frames = np.load(fdir / FRAMES_FILE, mmap_mode="r")
        rec = ctx.open_recording()
        bf = (cam.get("source_camera") or {}).get("bf")
        seen = {"semantic": 0, "depth": 0, "depth_from_disparity": 0, "ground_from_depth": 0}

        def maps():
            for i in src:
                sem = rec.semantic(int(i))
                depth = rec.depth(int(i))
                if depth is None and bf:
                    disp = rec.disparity(int(i))
                    if disp is not None:
                        with np.errstate(divide="ignore", invalid="ignore"):
                            depth = np.where(disp > 0, np.float32(bf) / np.where(disp > 0, disp, 1), 0)
                        seen["depth_from_disparity"] += 1
                if sem is not None:
                    seen["semantic"] += 1
                    sem = apply_crop_nearest(np.asarray(sem, np.uint8), plan)
                else:
                    sem = np.zeros((plan.out_h, plan.out_w), np.uint8)  # all background
                if depth is not None:
                    seen["depth"] += 1
                    depth = apply_crop_nearest(np.asarray(depth, np.float32), plan)
                    if ground_ok and not (sem == CLASS_ID["road"]).any():
                        g = ground_mask(depth, k128["fx"], k128["fy"], k128["cx"], k128["cy"], height, pitch,
                                        cfg.ground_tol_m)
                        sem = with_ground(sem, g)
                        seen["ground_from_depth"] += 1
                yield importance_map(sem, depth, params)

        labels = {"ground_from_depth": cfg.ground_from_depth, "ground_tol_m": cfg.ground_tol_m,
                  "rule": "frames whose mask has no road pixel: background pixels on the road plane "
                          "(from depth, camera height and pitch) are road"}
        metrics = _write_importance(ctx, maps(), len(src), params, frames, labels)
        n = len(src)
        warnings, prov = [], {}
        prov["importance"] = "source-provided"
        prov["importance.semantic"] = "source-provided" if seen["semantic"] == n else (
            "absent (all background)" if seen["semantic"] == 0 else "source-provided (partial)")
        if seen["depth"] == 0:
            prov["importance.depth"] = "absent (no_depth_falloff: class weights alone)"
        else:
            how = "disparity and Camera.bf" if seen["depth_from_disparity"] else "depth"
            prov["importance.depth"] = f"source-provided ({how})" + ("" if seen["depth"] == n else ", partial")
        if seen["ground_from_depth"]:
            prov["importance.road"] = "ground plane from depth and camera height (weights-free)"
        if seen["semantic"] < n:
            warnings.append(f"{n - seen['semantic']} of {n} frames have no source semantic mask: "
                            "their importance uses the background weight")
        if seen["depth"] < n:
            warnings.append(f"{n - seen['depth']} of {n} frames have no source depth: "
                            f"their importance uses the class weights alone (no_depth_falloff={params.no_depth_falloff})")
        return StageResult(counts={"frames": n, "with_semantic": seen["semantic"], "with_depth": seen["depth"],
                                   "road_from_depth": seen["ground_from_depth"]},
                           metrics=metrics, provenance=prov, warnings=warnings)


class ImportanceFromLabels(Stage):
    """Importance maps from the ``depth`` and ``segmentation`` stages' 128x256 labels."""

    name = "importance"
    version = "2-labels"  # 2: road from depth + camera height where the semantic map has no road
    inputs = ("frames", "depth", "segmentation")
    outputs = ("importance",)
    Config = ImportanceConfig
    description = "importance maps: class weights x depth fall-off, a margin around objects"

    def run(self, ctx) -> StageResult:
        cfg: ImportanceConfig = ctx.config
        params = ImportanceParams(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ImportanceParams)})
        cam = json.loads((ctx.input("frames") / CAMERA_FILE).read_text())
        k128 = cam["camera_128x256"]
        height, pitch = cam.get("camera_height_m"), cam.get("camera_pitch_rad") or 0.0
        ground_ok = cfg.ground_from_depth and height is not None
        frames = np.load(ctx.input("frames") / FRAMES_FILE, mmap_mode="r")
        dpath = ctx.input("depth") / DEPTH_FILE
        spath = ctx.input("segmentation") / SEMANTIC_FILE
        depth = np.load(dpath, mmap_mode="r")
        sem = np.load(spath, mmap_mode="r")
        n = len(frames)
        for p, a in ((dpath, depth), (spath, sem)):
            if a.shape != (n, 128, 256):
                raise D3navError(f"{p} has shape {a.shape}: expected ({n}, 128, 256), one map per frame")
        road = [0]

        def maps():
            for k in range(n):
                s_k, d_k = np.asarray(sem[k]), np.asarray(depth[k], np.float32)
                if ground_ok and not (s_k == CLASS_ID["road"]).any():
                    g = ground_mask(d_k, k128["fx"], k128["fy"], k128["cx"], k128["cy"], height, pitch,
                                    cfg.ground_tol_m)
                    s_k = with_ground(s_k, g)
                    road[0] += 1
                yield importance_map(s_k, d_k, params)

        labels = {"ground_from_depth": cfg.ground_from_depth, "ground_tol_m": cfg.ground_tol_m,
                  "rule": "frames whose mask has no road pixel: background pixels on the road plane "
                          "(from the estimated depth, camera height and pitch) are road"}
        metrics = _write_importance(ctx, maps(), n, params, frames, labels)
        prov = {"importance": "derived from the depth and segmentation stages"}
        if road[0]:
            prov["importance.road"] = "ground plane from the depth stage and camera height (weights-free)"
        return StageResult(counts={"frames": n, "road_from_depth": road[0]}, metrics=metrics, provenance=prov)
