"""Stage ``ingest`` (per recording): the raw recording → the dataset's frame grid.

Input: the raw recording (``RAW``). Outputs:

``frames/``
    ``frames.npy``  uint8 (N, 128, 256, 3) RGB tokenizer frames (autolabel.frames rule)
    ``index.parquet``  frame_index int32, timestamp_ns int64, source_index int32,
                        time_error_ns int64 (chosen source frame − grid time),
                        cause string (why the ego drives as it does, from the source's
                        ground truth; null where the source has none)
    ``camera.json``  intrinsics of the source frames and of the 128x256 frames, the crop
                     plan, camera height (m) and pitch (rad) when known
``streams/``
    ``recording.json``  the source's description (capabilities, read report)
    ``gps.parquet`` / ``imu.parquet`` / ``speed.parquet`` (t_ns + values, SI units),
    each present only when the recording has that stream

Resampling to ``fps`` by timestamp: grid times ``t0 + k / fps`` up to the last frame;
each takes the nearest source frame if it lies within ``tolerance * period`` of it;
grid times without one are gaps (counted; windows never span them). Sizes: 300 frames
→ 29 MB of frames.npy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from autolabel.frames import apply_crop, crop_plan, resample_indices
from pipelines.contracts.errors import SourceError
from pipelines.engine import RAW, Stage, StageResult

# Files this stage writes.
FRAMES_FILE = "frames.npy"  # uint8 (N, 3, 128, 256) tokenizer frames
INDEX_FILE = "index.parquet"  # frame_index, timestamp_ns, source_index per dataset frame
CAMERA_FILE = "camera.json"  # intrinsics of the 128x256 frames, height, pitch, crop plan
RECORDING_FILE = "recording.json"  # the source's description



@dataclass(frozen=True)
class IngestConfig:
    # Dataset frame rate, Hz (meta/info.json fps).
    fps: float = 10.0
    # Fraction of a period a source frame may be off its grid time.
    tolerance: float = 0.5
    # Horizon position in the 128x256 crop, fraction of the height from the top.
    horizon_frac: float = 0.45
    # Keep at most this many frames (None = all).
    max_frames: int | None = None
    # Without a calibration (the camera prior), estimate the focal length from the tracks of the
    # first window of frames in which the camera moves (autolabel/self_calibration.py); False
    # keeps the assumed field of view.
    self_calibration: bool = True

    def __post_init__(self):
        if not self.fps > 0:
            raise ValueError(f"fps={self.fps}: the dataset frame rate must be positive (Hz)")
        if not 0 < self.tolerance <= 1:
            raise ValueError(f"tolerance={self.tolerance}: a fraction of the frame period in (0, 1]")
        if not 0 < self.horizon_frac < 1:
            raise ValueError(f"horizon_frac={self.horizon_frac}: a fraction of the height in (0, 1)")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames={self.max_frames}: at least 1 (or null for all frames)")


class Ingest(Stage):
    name = "ingest"
    version = "3"  # 3: self-calibration over the first window in which the camera moves
    scope = "recording"
    inputs = (RAW,)
    outputs = ("frames", "streams")
    Config = IngestConfig
    description = ("reads the recording, resamples it to the dataset rate and makes the 128x256 frames "
                   "(resize + crop that keeps the horizon)")

    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from pipelines.sources.spec import parse_spec

        cfg: IngestConfig = ctx.config
        rec = ctx.open_recording()
        n_src = len(rec)
        if n_src == 0:
            raise SourceError(None, f"recording '{ctx.recording_id}' has no frames")
        grid, src_idx, gaps = resample_indices(rec.timestamps_ns, cfg.fps, cfg.tolerance)
        clip = parse_spec(ctx.entry.spec).clip
        if clip is not None:
            t0 = int(rec.timestamps_ns[0])
            keep = (grid >= t0 + clip[0] * 1e9) & (grid < t0 + clip[1] * 1e9)
            if not keep.any():
                raise SourceError(None, f"recording '{ctx.recording_id}': clip={clip[0]:g}-{clip[1]:g} s holds no "
                                        f"frame (the recording lasts {(rec.timestamps_ns[-1] - t0) / 1e9:.1f} s)")
            grid, src_idx = grid[keep], src_idx[keep]
        if cfg.max_frames is not None:
            grid, src_idx = grid[: cfg.max_frames], src_idx[: cfg.max_frames]
        cam, calibration = rec.camera, rec.calibration
        if cfg.self_calibration and (calibration.get("intrinsics") or {}).get("source") == "prior":
            cam, calibration = _self_calibrated(ctx, rec, src_idx)
        plan = crop_plan(cam.width, cam.height, cam.fy, cam.cy, rec.camera_pitch_rad,
                         horizon_frac=cfg.horizon_frac)
        cam_out = cam.scaled(plan.sx, plan.sy, plan.resized_w, plan.resized_h).cropped(
            plan.x0, plan.y0, plan.out_w, plan.out_h)

        frames_dir = ctx.output("frames")
        arr = np.lib.format.open_memmap(frames_dir / FRAMES_FILE, mode="w+", dtype=np.uint8,
                                        shape=(len(src_idx), plan.out_h, plan.out_w, 3))
        for k, (_i, img) in enumerate(ctx.bar(rec.frames([int(i) for i in src_idx]),
                                             total=len(src_idx), desc="ingest")):
            if img.shape[:2] != (cam.height, cam.width):
                from pipelines.contracts.errors import FrameSizeError

                raise FrameSizeError(None, f"frame {int(src_idx[k])} of '{ctx.recording_id}' is "
                                           f"{img.shape[1]}x{img.shape[0]}, expected {cam.width}x{cam.height}")
            arr[k] = apply_crop(img, plan)
        arr.flush()
        del arr
        ts = rec.timestamps_ns
        causes = rec.ego_causes()
        table = pa.table({
            "frame_index": pa.array(np.arange(len(src_idx), dtype=np.int32)),
            "timestamp_ns": pa.array(grid.astype(np.int64)),
            "source_index": pa.array(src_idx.astype(np.int32)),
            "time_error_ns": pa.array((ts[src_idx] - grid).astype(np.int64)),
            "cause": pa.array([causes[int(i)] for i in src_idx] if causes is not None else
                              [None] * len(src_idx), pa.string()),
        })
        pq.write_table(table, frames_dir / INDEX_FILE)
        (frames_dir / CAMERA_FILE).write_text(json.dumps({
            "source_camera": cam.to_dict(),
            "camera_128x256": cam_out.to_dict(),
            "crop_plan": plan.to_dict(),
            "camera_height_m": rec.camera_height_m,
            "camera_pitch_rad": rec.camera_pitch_rad,
            "calibration": calibration,
            "fps": cfg.fps,
        }, indent=1, sort_keys=True))

        streams = ctx.output("streams")
        (streams / RECORDING_FILE).write_text(json.dumps(rec.describe(), indent=1, sort_keys=True, default=str))
        counts = {"frames": int(len(src_idx)), "source_frames": int(n_src), "gaps": gaps}
        gps = rec.gps()
        if gps is not None and len(gps):
            pq.write_table(pa.table({"t_ns": gps.t_ns, "lat": gps.lat, "lon": gps.lon,
                                     "alt": gps.alt, "accuracy": gps.accuracy}), streams / "gps.parquet")
            counts["gps"] = len(gps)
        imu = rec.imu()
        if imu is not None and len(imu):
            cols = {"t_ns": imu.t_ns}
            for j, ax in enumerate("xyz"):
                cols[f"gyro_{ax}"] = imu.gyro[:, j]
            for j, ax in enumerate("xyz"):
                cols[f"accel_{ax}"] = imu.accel[:, j]
            pq.write_table(pa.table(cols), streams / "imu.parquet")
            counts["imu"] = len(imu)
        sp = rec.speed()
        if sp is not None and len(sp):
            pq.write_table(pa.table({"t_ns": sp.t_ns, "speed": sp.speed}), streams / "speed.parquet")
            counts["speed"] = len(sp)
        rep = rec.report.to_dict()
        counts["dropped_duplicate_timestamps"] = rep["dropped_duplicate_timestamps"]
        warnings = list(rep["notes"])
        if gaps:
            warnings.append(f"{gaps} grid times at {cfg.fps} Hz had no source frame within tolerance")
        metrics = {"max_abs_time_error_ms": float(np.abs(ts[src_idx] - grid).max() / 1e6)}
        intr = calibration.get("intrinsics") or {}
        if "self_calibration" in intr:  # the manifest keeps what was estimated, or why not
            from pipelines.sources.camera_prior import PRIOR_HFOV_DEG

            sc = intr["self_calibration"]
            if intr.get("source") == "self-calibrated":
                warnings.append(f"focal length estimated from the video: fx = {intr['fx']:.1f} +- "
                                f"{intr['fx_sigma_px']:.1f} px ({intr['hfov_deg']:.1f} deg field of view)")
                metrics.update(self_calibrated_fx_px=float(intr["fx"]), self_calibrated_fx_sigma_px=float(
                    intr["fx_sigma_px"]))
            else:
                warnings.append(f"focal length not estimated from the video ({sc['reason']}): the assumed "
                                f"{intr.get('hfov_deg', PRIOR_HFOV_DEG):g} deg field of view stays")
        return StageResult(counts=counts, warnings=warnings, metrics=metrics)


def _self_calibrated(ctx, rec, src_idx: np.ndarray):
    """The recording's camera with its focal length estimated from the tracks of its dataset-rate
    frames (the frames the VO will see; the first window of them in which the camera moves), and
    the calibration record saying how (:func:`pipelines.sources.camera_prior.self_calibrated`;
    default tracker and VO settings)."""
    from autolabel.self_calibration import SelfCalibConfig
    from autolabel.tracking import KLTTracker, TrackerConfig
    from pipelines.sources.camera_prior import self_calibrated, too_sparse_to_self_calibrate

    sc = SelfCalibConfig()
    scan = [int(i) for i in src_idx[:sc.max_frames * sc.max_windows]]
    ts = np.asarray(rec.timestamps_ns)[scan[:sc.max_frames]]
    if too_sparse_to_self_calibrate(ts):  # said and recorded by self_calibrated, no tracking
        return self_calibrated(ctx.recording_id, [], rec.camera, rec.calibration, timestamps_ns=ts)
    # tracked here, as the tracks stage will track them (that stage reads this one's camera),
    # lazily: only as far as the first window in which the camera moves
    tr = KLTTracker(TrackerConfig())
    frames = ctx.bar(rec.frames(scan), total=len(scan), desc="self-calibration")
    try:
        return self_calibrated(ctx.recording_id, (tr.step(img) for _i, img in frames), rec.camera,
                               rec.calibration, None, rec.camera_pitch_rad, timestamps_ns=ts)
    finally:
        close = getattr(frames, "close", None)
        if close is not None:  # a bar (or a decoder) read only part of the way ends here
            close()

