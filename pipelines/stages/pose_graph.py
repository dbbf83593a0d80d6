"""The ``pose_graph`` stage (per recording): VO fused with GPS, IMU, speed and camera height.

Inputs ``vo``, ``tracks``, ``frames``, ``streams``; output ``pose_graph/``:

``poses.parquet``  per dataset frame: ``frame_index`` int32, ``timestamp_ns`` int64,
                   ``pose`` / ``pose_causal`` (12 float64: camera-to-world 3x4, metres,
                   smoothed / causal), ``body`` / ``body_causal`` (12 float64, body-to-world),
                   ``speed_mps``, ``yaw_rate`` (rad/s) float64, ``flag`` int8, ``valid`` bool,
                   ``vo_scale`` (m per VO unit), ``gps_lat`` / ``gps_lon`` (the raw fix nearest
                   in time within one frame period, NaN where none),
                   ``causal_window_start`` int32 + ``causal_window_xyz`` (list of float64: the body
                   positions, metres, of frames start..k as the causal estimate saw them at k)
``poses.txt`` / ``causal_poses.txt``  camera poses, KITTI format
``graph.json``     factor counts, scale source, GPS origin, and the camera geometry used:
                   ``camera_height_m``, ``camera_pitch_rad`` and ``camera_geometry``
                   (for each, its value, ``source``: ``source`` | ``road_plane`` | ``prior`` |
                   ``spec`` | ``unknown``, and how it was estimated; ``intrinsics``: ``source``,
                   or ``prior`` / ``spec`` for a video without a calibration file), and
                   ``road_heights``: which road plane set the heights and why

**Pitch and height from the road.** When the source gives no camera pitch, it is read off
the road plane of the final VO map: per frame, the plane through the landmarks below the
camera (RANSAC, normal within :data:`PITCH_SEARCH_DEG` of level), the median of the
frames' pitches (spread = 1.4826 MAD); the heights are then refitted with it, and once more
to the landmarks in the lane corridor (:data:`autolabel.scale.LANE_HALF_WIDTH` camera heights
either side), kept where they show a raised strip beside the lane (:data:`LANE_RAISED_MIN`),
so a kerb-raised footpath does not pass for the road; ``graph.json`` says which. When the
source gives no camera height but GPS or wheel speed make the scale metric, the height is
the median of the frames' road heights in metres. Both are recorded as estimated; the
shards' ``meta/recordings.parquet`` and the card carry them, so overlays and the report's
projected paths work on KITTI and on self-calibrated video.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from autolabel.geometry import write_kitti_poses
from autolabel.pose_graph import PoseGraphConfig, PoseGraphInputs, solve
from autolabel.scale import LANE_HALF_WIDTH, lane_height, pitch_from_road, road_plane, robust_smooth
from pipelines.contracts.camera import CameraModel
from pipelines.engine import Stage, StageResult
from pipelines.stages.ingest import CAMERA_FILE
from pipelines.stages.tracks import TRACKS_FILE
from pipelines.stages.vo import LANDMARKS_FILE, VO_FILE

log = logging.getLogger(__name__)

# Road-plane pitch search: the plane's normal may tilt this far from level (a dash cam looks
# down a few degrees; a steeper plane is a wall or a car's side), and this many frames with
# a plane are needed before the estimate replaces "unknown".
PITCH_SEARCH_DEG = 20.0
PITCH_MIN_FRAMES = 10
# The road under the car: the final road heights are fitted again within the lane corridor
# (autolabel.scale.LANE_HALF_WIDTH says how wide and why), its width measured with the first
# pass's heights: their median over this many frames either side.
LANE_REF_HALF_WINDOW = 10
# ... and the corridor's heights replace the whole view's only where they put the road at
# least this much farther below the camera (median over the frames): the sign of a raised
# strip beside the lane pulling the whole view's plane up. Without one the whole view,
# with more landmarks, is the steadier estimate: on the synthetic world (no kerbs) the
# corridor read 3-4 % closer (ratio 0.96-0.97) and took the mono ATE from 0.83 to 1.44 %
# of the path; on KITTI 06 it read 3 % farther and took the metric ATE from 2.1 to 0.27 %.
LANE_RAISED_MIN = 1.01
# Scale sources that make the road heights metres (not the camera height itself).
METRIC_SCALES = ("gps", "speed")

# Files this stage writes.
GRAPH_FILE = "graph.json"  # factor counts, scale source, GPS origin


POSES_FILE = "poses.parquet"  # this stage's output (module docstring); read_poses reads it


def load_streams(folder):
    """GPS / IMU / speed streams written by ``ingest`` (None where absent)."""
    import pyarrow.parquet as pq

    from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream

    gps = imu = speed = None
    if (folder / "gps.parquet").exists():
        t = pq.read_table(folder / "gps.parquet")
        gps = GpsStream(*(t.column(c).to_numpy() for c in ("t_ns", "lat", "lon", "alt", "accuracy")))
    if (folder / "imu.parquet").exists():
        t = pq.read_table(folder / "imu.parquet")
        imu = ImuStream(t.column("t_ns").to_numpy(),
                        np.stack([t.column(f"gyro_{a}").to_numpy() for a in "xyz"], 1),
                        np.stack([t.column(f"accel_{a}").to_numpy() for a in "xyz"], 1))
    if (folder / "speed.parquet").exists():
        t = pq.read_table(folder / "speed.parquet")
        speed = SpeedStream(t.column("t_ns").to_numpy(), t.column("speed").to_numpy())
    return gps, imu, speed


def final_road_heights(poses: np.ndarray, lm_ids: np.ndarray, lm_xyz: np.ndarray, tracks: dict,
                       pitch: float, seed: int, K: np.ndarray | None = None, dist=None,
                       max_reproj_px: float = 4.0, iterations: int = 300, max_tilt_deg: float = 10.0,
                       normals: np.ndarray | None = None,
                       lane_half_width: float | None = LANE_HALF_WIDTH, report: dict | None = None) -> np.ndarray:
    """Camera height over the road per frame from the final VO map (map units), (N,); NaN where unknown.

    ``normals``: an (N, 3) array that receives each frame's road-plane normal (camera
    coordinates, pointing up; left as it is where no plane was found). ``max_tilt_deg``: how
    far the plane may tilt from the one ``pitch`` predicts.

    ``poses`` (N, 4, 4) final VO camera-to-world; ``lm_ids`` (M,) / ``lm_xyz`` (M, 3) the map;
    ``tracks``: one row per (track, frame), sorted by frame: ``track_id``, ``frame`` and, for
    the reprojection gate, ``u`` / ``v`` (pixels of the tracked point). With ``K`` (3x3, the
    tracks' pixels; ``dist`` OpenCV distortion or None) and the pixels, a landmark counts for
    frame k only where it reprojects within ``max_reproj_px`` of its track there (the VO's own
    rule for a landmark that no longer fits): a track that slid along the road, or a landmark
    the final bundle adjustment left where an early triangulation put it, would otherwise
    form a false plane below the road. Without them every landmark counts.
    ``iterations``: RANSAC samples per frame (offline: more than the VO's causal fit).
    ``lane_half_width`` (camera heights; None: one pass): a second pass fits each frame's
    plane again to the landmarks within that distance left or right of the camera, the
    distance measured with the first pass's heights (median over nearby frames); a frame
    with too few of them there gets NaN (the scale fills it from its neighbours). The
    first pass is returned instead (logged) when the corridor holds a plane in under a
    third of the frames the first pass has one for, or when it does not put the road
    :data:`LANE_RAISED_MIN` farther below the camera than the whole view does (no raised
    strip beside the lane, :data:`LANE_RAISED_MIN` says why). ``report``: a dict that
    receives ``plane`` (``lane corridor`` | ``whole view``), ``why`` and, with both,
    ``corridor_over_whole`` (the median ratio of the two heights) and ``frames``.
    """
    from autolabel.geometry import inv

    rng = np.random.default_rng(seed)
    n = len(poses)
    out = np.full(n, np.nan)
    f = np.asarray(tracks["frame"])
    bounds = np.searchsorted(f, np.arange(n + 1))
    order = np.argsort(lm_ids)
    sid = lm_ids[order]
    gate = K is not None and "u" in tracks and "v" in tracks
    if gate:
        K = np.asarray(K, np.float64)
        uv_all = np.stack([np.asarray(tracks["u"], np.float64), np.asarray(tracks["v"], np.float64)], 1)
        if dist is not None and np.any(np.asarray(dist)) and len(uv_all):
            import cv2

            uv_all = cv2.undistortPoints(uv_all.reshape(-1, 1, 2), K, np.asarray(dist, np.float64),
                                         P=K).reshape(-1, 2)
    else:
        log.info("final road heights: no pixels or intrinsics, landmarks are not checked against their tracks")
    rejected = 0
    points: dict[int, np.ndarray] = {}  # frame -> its landmarks that count, camera coordinates
    for k in range(n):
        ids = np.asarray(tracks["track_id"][bounds[k]:bounds[k + 1]])
        pos = np.searchsorted(sid, ids)
        pos = np.clip(pos, 0, max(len(sid) - 1, 0))
        hit = (len(sid) > 0) & (sid[pos] == ids) if len(sid) else np.zeros(len(ids), bool)
        X = lm_xyz[order][pos[hit]] if len(sid) else np.zeros((0, 3))
        if len(X) < 15:
            continue
        Tcw = inv(poses[k])
        Xc = X @ Tcw[:3, :3].T + Tcw[:3, 3]
        if gate:
            z = Xc[:, 2]
            proj = Xc[:, :2] / np.maximum(z, 1e-9)[:, None] * K[[0, 1], [0, 1]] + K[:2, 2]
            ok = (z > 0) & (np.linalg.norm(proj - uv_all[bounds[k]:bounds[k + 1]][hit], axis=1) <= max_reproj_px)
            rejected += int((~ok).sum())
            Xc = Xc[ok]
            if len(Xc) < 15:
                continue
        points[k] = Xc
        h, _, normal = road_plane(Xc, pitch, rng, iterations=iterations, max_tilt_deg=max_tilt_deg)
        out[k] = h
        if normals is not None and normal is not None:
            normals[k] = normal
    if gate:
        log.debug("final road heights: %d landmark observations off their tracks by > %.1f px", rejected,
                  max_reproj_px)
    report = {} if report is None else report
    report.update(plane="whole view", why="no lane corridor asked for")
    if lane_half_width is None:
        return out
    ref = robust_smooth(out, LANE_REF_HALF_WINDOW)
    lane = np.full(n, np.nan)
    for k, Xc in points.items():
        if np.isfinite(ref[k]):
            lane[k] = lane_height(Xc, pitch, rng, ref[k], lane_half_width, iterations, max_tilt_deg)
    found, wide = int(np.isfinite(lane).sum()), int(np.isfinite(out).sum())
    if not wide:
        report["why"] = "no road plane in any frame"
        return out
    if found < max(3, wide // 3):
        report["why"] = f"a plane within the lane corridor in only {found} of {wide} frames"
        log.warning("final road heights: a road plane within the lane corridor in only %d of the %d frames with "
                    "one over the whole view; the whole view's planes are used (a footpath beside the lane may "
                    "read as the road)", found, wide)
        return out
    both = np.isfinite(lane) & np.isfinite(out)
    ratio = float(np.median(lane[both] / out[both]))
    report.update(corridor_over_whole=ratio, frames=int(both.sum()))
    if ratio < LANE_RAISED_MIN:
        report["why"] = (f"the corridor puts the road {ratio:.3f}x as far below the camera as the whole view "
                         f"(under {LANE_RAISED_MIN}: no raised strip beside the lane)")
        log.info("final road heights: the whole view's planes (%s)", report["why"])
        return out
    report.update(plane="lane corridor", why=f"the corridor puts the road {ratio:.3f}x as far below the camera as "
                                             "the whole view (a raised strip beside the lane)")
    log.info("final road heights: the lane corridor's planes (%s)", report["why"])
    return lane


def read_camera_geometry(folder, camera: dict) -> dict:
    """The camera height (m) and pitch (rad) a recording's later stages use, and where each
    came from: ``{"camera_height_m", "camera_pitch_rad", "camera_geometry"}``. The pose
    graph's ``graph.json`` (``folder``: its output) when it records them (the source's
    values, or the road plane's estimate); else ``camera`` (the frames' ``camera.json``)."""
    path = Path(folder) / GRAPH_FILE
    info = json.loads(path.read_text()) if path.is_file() else {}
    if "camera_geometry" not in info:
        h, p = camera.get("camera_height_m"), camera.get("camera_pitch_rad")
        return {"camera_height_m": h, "camera_pitch_rad": p, "camera_geometry": source_geometry(camera)}
    return {k: info.get(k) for k in ("camera_height_m", "camera_pitch_rad", "camera_geometry")}


def source_geometry(camera: dict) -> dict:
    """Height, pitch and intrinsics as the source gave them (``camera``: the frames'
    ``camera.json``): ``{"height": {"value", "source"}, "pitch": ..., "intrinsics": ...}``;
    ``source`` is ``source`` (the recording's own files), ``prior`` / ``spec`` (assumed or
    stated in the spec, :mod:`pipelines.sources.camera_prior`), ``self-calibrated`` (the focal
    length estimated from the video) or ``unknown``."""
    h, p = camera.get("camera_height_m"), camera.get("camera_pitch_rad")
    calib = camera.get("calibration") or {}
    geo = {"height": {"value": h, "source": "source" if h is not None else "unknown"},
           "pitch": {"value": p, "source": "source" if p is not None else "unknown"},
           "intrinsics": {"source": "source"}}
    if (calib.get("height") or {}).get("source") in ("prior", "spec"):
        geo["height"].update({k: v for k, v in calib["height"].items() if k != "value"})
    intr = calib.get("intrinsics") or {}
    if intr.get("source") in ("prior", "spec", "self-calibrated"):
        geo["intrinsics"] = dict(intr)
    return geo


def geometry_words(geometry: dict) -> str:
    """``height: source, pitch: road_plane, intrinsics: prior`` (the sources of
    :func:`read_camera_geometry`; intrinsics only when not the recording's own)."""
    keys = ["height", "pitch"] + (["intrinsics"] if (geometry.get("intrinsics") or {}).get("source", "source")
                                  != "source" else [])
    return ", ".join(f"{k}: {(geometry.get(k) or {}).get('source', 'unknown')}" for k in keys)


def nearest_gps(gps, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lat = np.full(len(t_ns), np.nan)
    lon = np.full(len(t_ns), np.nan)
    if gps is None or len(gps) == 0:
        return lat, lon
    ok = np.isfinite(gps.lat) & np.isfinite(gps.lon)
    if not ok.any():
        return lat, lon
    gt, glat, glon = gps.t_ns[ok], gps.lat[ok], gps.lon[ok]
    period = float(np.median(np.diff(t_ns))) if len(t_ns) > 1 else 1e8
    j = np.clip(np.searchsorted(gt, t_ns), 0, len(gt) - 1)
    jm = np.clip(j - 1, 0, len(gt) - 1)
    best = np.where(np.abs(gt[jm] - t_ns) < np.abs(gt[j] - t_ns), jm, j)
    close = np.abs(gt[best] - t_ns) <= period
    lat[close], lon[close] = glat[best[close]], glon[best[close]]
    return lat, lon


def fuse(t_ns: np.ndarray, P: np.ndarray, Pc: np.ndarray, valid: np.ndarray, road_height_causal: np.ndarray,
         lm_ids: np.ndarray, lm_xyz: np.ndarray, tracks: dict, track_cam: CameraModel, cam: dict,
         gps, imu, speed, cfg: PoseGraphConfig, seed: int) -> dict:
    """The stage's work on arrays, also used by ``d3nav odometry`` for ``metric_poses.txt``.

    ``t_ns`` (N,) int64; ``P`` / ``Pc`` (N, 4, 4) final / causal VO camera-to-world (VO units);
    ``valid`` (N,) bool; ``road_height_causal`` (N,) the VO's causal road heights;
    ``lm_ids`` (M,) / ``lm_xyz`` (M, 3) the final map; ``tracks`` the track table
    (``track_id``, ``frame``, ``u``, ``v``); ``track_cam`` the tracks' camera; ``cam`` the
    frames' ``camera.json`` (height, pitch, calibration); ``gps`` / ``imu`` / ``speed``
    streams or None. Returns ``result`` (:class:`PoseGraphResult`), ``heights`` (N,) final
    road heights (VO units), ``road_heights`` (which plane they are: the ``report`` of
    :func:`final_road_heights`), ``camera_height_m``, ``camera_pitch_rad``, ``camera_geometry``
    and ``warnings``: pitch (and height) from the road plane when the source has none.
    """
    height, pitch = cam.get("camera_height_m"), cam.get("camera_pitch_rad")
    n = len(t_ns)

    def heights_at(p: float, **kw) -> np.ndarray:
        return final_road_heights(P, lm_ids, lm_xyz, tracks, p, seed,
                                  K=track_cam.K, dist=np.asarray(track_cam.dist), **kw)

    warnings = []
    geometry = source_geometry(cam)
    if pitch is None:
        normals = np.full((n, 3), np.nan)
        heights_at(0.0, max_tilt_deg=PITCH_SEARCH_DEG, normals=normals, lane_half_width=None)  # normals only
        est, spread, frames = pitch_from_road(normals)
        if frames >= PITCH_MIN_FRAMES:
            pitch = est
            geometry["pitch"] = {"value": est, "source": "road_plane", "spread_rad": spread, "frames": frames,
                                 "how": f"median pitch of the road planes of {frames} frames of the VO map"}
            warnings.append(f"camera pitch estimated from the road plane: {np.degrees(est):.2f} deg "
                            f"(spread {np.degrees(spread):.2f} deg over {frames} frames)")
        else:
            geometry["pitch"]["how"] = f"road plane found in {frames} frames, fewer than {PITCH_MIN_FRAMES}"
            warnings.append(f"camera pitch unknown: the source gives none and the road plane was found in only "
                            f"{frames} frames (pitch 0 assumed for the body frame)")
    road = {}
    heights = heights_at(0.0 if pitch is None else pitch, report=road)
    inp = PoseGraphInputs(t_ns=t_ns, vo_poses=P, vo_causal=Pc, vo_valid=valid, road_height=heights,
                          road_height_causal=road_height_causal,
                          camera_height_m=height, camera_pitch_rad=pitch, gps=gps, imu=imu, speed=speed)
    res = solve(inp, cfg)
    if height is None and res.counts.get("scale_source") in METRIC_SCALES:
        metres = heights * res.scale
        metres = metres[np.isfinite(metres) & (metres > 0)]
        if len(metres) >= PITCH_MIN_FRAMES:
            height = float(np.median(metres))
            geometry["height"] = {"value": height, "source": "road_plane",
                                  "spread_m": float(1.4826 * np.median(np.abs(metres - height))),
                                  "frames": int(len(metres)),
                                  "how": f"median road height of {len(metres)} frames in metres "
                                         f"({res.counts['scale_source']} scale)"}
            warnings.append(f"camera height estimated from the road plane: {height:.2f} m "
                            f"({res.counts['scale_source']} scale, {len(metres)} frames)")
    if not np.asarray(valid, bool).any():
        warnings.append(f"the VO found no camera motion in {n} frames (a parked car, a static camera, frames "
                        "without texture, or a clip too short to start from): every pose is the start pose and no trajectory is usable")
    elif res.counts.get("scale_unknown"):
        if height is not None and not np.isfinite(heights).any():
            warnings.append(f"the VO scale is unknown: the camera height ({height:g} m) is known but the road plane "
                            f"was found in none of the {n} frames (too short, too little road texture) and there "
                            "is no speed or GPS (poses not metric)")
        else:
            warnings.append("no speed, camera height or GPS: the VO scale is unknown (poses not metric)")
    return {"result": res, "heights": heights, "road_heights": road, "camera_height_m": height,
            "camera_pitch_rad": pitch, "camera_geometry": geometry, "warnings": warnings}


class PoseGraph(Stage):
    name = "pose_graph"
    # 2: causal windows (past paths from the estimate available at t);
    # 3: final road heights only from landmarks that reproject onto their tracks;
    # 4: pitch (and, with a metric scale, height) from the road plane when the source has none;
    # 5: final road heights from the lane corridor where a raised strip beside it shows
    version = "5"
    inputs = ("vo", "tracks", "frames", "streams")
    outputs = ("pose_graph",)
    Config = PoseGraphConfig
    description = "gtsam fusion of VO, GPS, IMU, wheel speed and camera height: metric smoothed and causal poses"

    def run(self, ctx) -> StageResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        vo = pq.read_table(ctx.input("vo") / VO_FILE)
        n = vo.num_rows
        t_ns = vo.column("timestamp_ns").to_numpy()
        P = np.tile(np.eye(4), (n, 1, 1))
        Pc = P.copy()
        P[:, :3, :] = np.stack(vo.column("pose").to_numpy(zero_copy_only=False)).reshape(n, 3, 4)
        Pc[:, :3, :] = np.stack(vo.column("causal_pose").to_numpy(zero_copy_only=False)).reshape(n, 3, 4)
        valid = vo.column("valid").to_numpy(zero_copy_only=False)
        cam = json.loads((ctx.input("frames") / CAMERA_FILE).read_text())
        lm = pq.read_table(ctx.input("vo") / LANDMARKS_FILE)
        tr = pq.read_table(ctx.input("tracks") / TRACKS_FILE, columns=["track_id", "frame", "u", "v"])
        tracks = {c: tr.column(c).to_numpy() for c in ("track_id", "frame", "u", "v")}
        track_cam = CameraModel.from_dict(json.loads((ctx.input("tracks") / CAMERA_FILE).read_text()))
        lm_xyz = np.stack([lm.column(c).to_numpy() for c in "xyz"], 1) if lm.num_rows else np.zeros((0, 3))

        gps, imu, speed = load_streams(ctx.input("streams"))
        fused = fuse(t_ns, P, Pc, valid, vo.column("road_height_causal").to_numpy(),
                     lm.column("id").to_numpy(), lm_xyz, tracks, track_cam, cam, gps, imu, speed,
                     ctx.config, ctx.seed)
        res, height, pitch, geometry = (fused[k] for k in ("result", "camera_height_m", "camera_pitch_rad",
                                                            "camera_geometry"))
        warnings = list(fused["warnings"])
        lat, lon = nearest_gps(gps, t_ns)
        out = ctx.output("pose_graph")
        flat = lambda A: pa.array(list(A[:, :3, :].reshape(n, 12)), type=pa.list_(pa.float64(), 12))  # noqa: E731
        pq.write_table(pa.table({
            "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "timestamp_ns": pa.array(t_ns.astype(np.int64)),
            "pose": flat(res.camera), "pose_causal": flat(res.camera_causal),
            "body": flat(res.body), "body_causal": flat(res.body_causal),
            "speed_mps": pa.array(res.speed_mps), "yaw_rate": pa.array(res.yaw_rate),
            "flag": pa.array(res.flags), "valid": pa.array(res.valid),
            "vo_scale": pa.array(res.scale), "gps_lat": pa.array(lat), "gps_lon": pa.array(lon),
            "causal_window_start": pa.array(res.causal_window_start.astype(np.int32)),
            "causal_window_xyz": pa.array([w.reshape(-1) for w in res.causal_window], type=pa.list_(pa.float64())),
        }), out / POSES_FILE)
        write_kitti_poses(out / "poses.txt", res.camera)
        write_kitti_poses(out / "causal_poses.txt", res.camera_causal)
        info = {"counts": res.counts, "origin_latlon": res.origin_latlon,
                "camera_height_m": height, "camera_pitch_rad": pitch, "camera_geometry": geometry,
                "road_heights": fused["road_heights"]}
        (out / GRAPH_FILE).write_text(json.dumps(info, indent=1, sort_keys=True, default=float))
        counts = {k: v for k, v in res.counts.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        if res.counts.get("gps_rejected_jumps"):
            warnings.append(f"{res.counts['gps_rejected_jumps']} GPS fixes rejected as jumps")
        return StageResult(counts=counts, metrics={"valid_fraction": float(res.valid.mean())},
                           provenance={"pose": f"pose graph ({res.counts.get('scale_source')} scale)"},
                           warnings=warnings)


def read_poses(folder) -> dict:
    import pyarrow.parquet as pq

    t = pq.read_table(folder / POSES_FILE)
    n = t.num_rows

    def m(col):
        A = np.tile(np.eye(4), (n, 1, 1))
        A[:, :3, :] = np.stack(t.column(col).to_numpy(zero_copy_only=False)).reshape(n, 3, 4) if n else A[:, :3, :]
        return A

    windows = None
    if "causal_window_xyz" in t.column_names:
        windows = (t.column("causal_window_start").to_numpy(),
                   [np.asarray(w, np.float64).reshape(-1, 3) for w in t.column("causal_window_xyz").to_pylist()])
    return {"t_ns": t.column("timestamp_ns").to_numpy(), "body": m("body"), "body_causal": m("body_causal"),
            "camera": m("pose"), "valid": t.column("valid").to_numpy(zero_copy_only=False), "table": t,
            "causal_windows": windows}
