"""Render a world and write it as a ``bdd``-layout folder plus ``gt/`` ground truth.

Layout of ``<out>/<id>/`` (frames named by their integer timestamp in milliseconds)::

    rgb_img/<ms>.png      RGB frames, 8-bit
    depth_img/<ms>.png    disparity, uint16 = round(256 * bf / depth); 0 = sky / invalid
                          (also 0 where the value would not fit 16 bits)
    seg_img/<ms>.png      Cityscapes palette: vehicle (0, 0, 142) for vehicles and
                          two-wheelers (riders included), pedestrian (220, 20, 60), else black
    <id>.csv              one row per frame: timestamp (ms) and the phone's sensors held at
                          the frame time (latest sample at or before it): latitude,
                          longitude, altitude, gps_accuracy (empty when the current GPS
                          epoch has no fix), speed, gyro_x..z, accel_x..z (noisy values)
    <id>_traj.csv         Timestamp (ms), x, y, z (camera centre, world metres) and rot:
                          the camera-to-world rotation, 9 numbers row-major separated by
                          spaces ("r00 r01 r02 r10 ... r22")
    calib.yaml            ORB-SLAM style (%YAML:1.0, Camera.fx ... Camera.bf,
                          Camera.mount_height m, Camera.mount_pitch rad)
    gt/poses.txt          KITTI: 12 numbers per frame, camera-to-world 3x4, row-major
    gt/depth/<ms>.png     z-depth, uint16 millimetres; 0 = sky or beyond 65.535 m
    gt/semantic/<ms>.png  uint8 class ids (pipelines.contracts.classes.CLASSES)
    gt/instance/<ms>.png  uint16 agent ids, 0 = none (ids are stable across frames)
    gt/agents.parquet     one row per agent per frame: frame, timestamp_ns, agent_id,
                          class_id, kind, centre_x/y/z, size_l/w/h, yaw, active, parked,
                          visible_px, cause (the ego cause this agent is at that frame,
                          "" when none; see pipelines.sources.synthetic.causes),
                          reaction (why a reactive moving vehicle drives as it does:
                          reactions.REACTIONS; "" for every other agent)
    gt/ego.parquet        one row per frame: frame, timestamp_ns, speed (m/s), accel
                          (m/s^2), yaw_rate (rad/s), cause (why the ego drives as it
                          does: causes.CAUSES), cause_agent_id (-1 = no agent)
    gt/gps.parquet        t_ns, lat, lon, alt, accuracy (fixes present) + *_clean columns
    gt/imu.parquet        t_ns, gyro_x..z, accel_x..z (noisy) + *_clean columns
    gt/speed.parquet      t_ns, speed (noisy), speed_clean
    gt/road.parquet       the road centreline: s, x, y, heading, curvature, width
    gt/world.json         seed, every parameter, generator version, camera, noise
                          realisation (IMU biases), counts, conventions

World frame: x east, y north, z up, metres, origin at (origin_lat, origin_lon,
origin_alt_m); camera frame OpenCV (x right, y down, z forward). Floats in text files
are written with ``repr`` (shortest exact round trip). PNGs are written by OpenCV, so
the same seed gives byte-identical files.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np

from pipelines.contracts.classes import CLASS_ID, CLASSES
from pipelines.sources.synthetic.causes import CAUSES
from pipelines.sources.synthetic.config import (
    GENERATOR_VERSION,
    WorldConfig,
    check_rec_id,
    default_id,
    spec_identity,
)
from pipelines.sources.synthetic.reactions import REACTIONS
from pipelines.sources.synthetic.sensors import Streams, hold_index, sample_streams
from pipelines.sources.synthetic.world import SENSORS, World, build_world, rng_for

log = logging.getLogger(__name__)

SEG_PALETTE = {  # d3nav class id -> RGB of the bdd 3-class palette
    CLASS_ID["vehicle"]: (0, 0, 142),
    CLASS_ID["two_wheeler"]: (0, 0, 142),
    CLASS_ID["pedestrian"]: (220, 20, 60),
}
CSV_COLUMNS = ("timestamp", "latitude", "longitude", "altitude", "gps_accuracy", "speed",
               "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
DEPTH_PNG_MAX_M = 65.535


def _r(x: float) -> str:
    """Shortest exact text of a float (empty for NaN)."""
    x = float(x)
    return "" if x != x else repr(x)


def _png(path: Path, img: np.ndarray) -> None:
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cv2.imwrite failed for {path}")


def _seg_lut() -> np.ndarray:
    lut = np.zeros((256, 3), np.uint8)
    for k, rgb in SEG_PALETTE.items():
        lut[k] = rgb[::-1]  # BGR for OpenCV
    return lut


def _agent_boxes(world: World, t_ns: int, lo: np.ndarray, hi: np.ndarray) -> dict[str, np.ndarray]:
    """3-D boxes of all agents at one time from their template bounds ``lo``/``hi`` (A, 3):
    centre (A, 3) world metres, size (A, 3) = (l, w, h), yaw (A,) rad, active (A,)."""
    st = world.traffic.states_at(t_ns)
    mid = (lo + hi) / 2
    c, s = np.cos(st.yaw), np.sin(st.yaw)
    centre = np.stack([st.x + c * mid[:, 0] - s * mid[:, 1], st.y + s * mid[:, 0] + c * mid[:, 1],
                       mid[:, 2]], 1)
    yaw = np.mod(st.yaw + np.pi, 2 * np.pi) - np.pi
    return {"centre": centre, "size": hi - lo, "yaw": yaw, "active": st.active}


def generate(cfg: WorldConfig, out_dir: Path, rec_id: str | None = None, progress: bool = False,
             *, threads: int = 1, replace: bool = True) -> Path:
    """Render the world of ``cfg`` into ``<out_dir>/<rec_id>/`` and return that folder.

    Written into a temporary folder next to the target and renamed at the end, so a
    folder that exists is complete. ``replace``: an existing target is replaced (else
    it is kept and returned, e.g. when another process won the race). ``threads``:
    open3d threads (1 = one core; results do not depend on it).
    """
    out_dir = Path(out_dir)
    rec_id = check_rec_id(rec_id or default_id(cfg))
    final = out_dir / rec_id
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".{rec_id}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    t_start = time.perf_counter()
    try:
        _write(cfg, tmp, rec_id, progress, threads)
        if final.exists():
            if not replace:
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            old = out_dir / f".{rec_id}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            try:
                os.rename(tmp, final)
            except OSError:
                if not final.exists():
                    raise
                log.info("%s appeared while rendering (another process); keeping it", final)
                shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("synthetic recording %s: %d frames %dx%d in %.1f s", final, cfg.frames, cfg.width,
             cfg.height, time.perf_counter() - t_start)
    return final


def _write(cfg: WorldConfig, root: Path, rec_id: str, progress: bool, threads: int) -> None:
    import cv2
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipelines.sources.synthetic.render import Renderer

    t0 = time.perf_counter()
    world = build_world(cfg)
    renderer = Renderer(cfg, world.static, world.traffic, world.ego, threads=threads)
    times_ms = cfg.frame_times_ms()
    times_ns = np.asarray(times_ms, np.int64) * 1_000_000
    log.debug("world built in %.2f s: %d static triangles, %d agents", time.perf_counter() - t0,
              world.static.faces.shape[0], len(world.traffic))
    dirs = {k: root / k for k in ("rgb_img", "depth_img", "seg_img", "gt/depth", "gt/semantic",
                                  "gt/instance")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    lut = _seg_lut()
    bf = cfg.bf
    n_agents = len(world.traffic)
    if n_agents:
        lo = np.stack([a.template.mesh.bounds()[0] for a in world.traffic.agents])
        hi = np.stack([a.template.mesh.bounds()[1] for a in world.traffic.agents])
    rows: dict[str, list] = {k: [] for k in (
        "frame", "timestamp_ns", "agent_id", "class_id", "kind", "centre_x", "centre_y", "centre_z",
        "size_l", "size_w", "size_h", "yaw", "active", "parked", "visible_px", "cause", "reaction")}
    cause_ids, cause_events = world.ego.causes_at(times_ns)
    ticks = world.ego.steps_at(times_ns)  # the traffic's tracks share the ego's tick grid
    frames = range(cfg.frames)
    if progress:
        from pipelines.progress import track

        frames = track(frames, desc=f"render {rec_id}", unit="frames")
    for i in frames:
        fr = renderer.render(i, int(times_ns[i]))
        name = f"{times_ms[i]}.png"
        _png(dirs["rgb_img"] / name, cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
        z = fr.depth
        with np.errstate(divide="ignore"):
            disp = np.where(z > 0, np.rint(256.0 * bf / np.where(z > 0, z, 1.0)), 0.0)
        _png(dirs["depth_img"] / name, np.where(disp <= 65535, disp, 0).astype(np.uint16))
        _png(dirs["seg_img"] / name, lut[fr.semantic])
        mm = np.rint(z * 1000.0)
        _png(dirs["gt/depth"] / name, np.where(mm <= 65535, mm, 0).astype(np.uint16))
        _png(dirs["gt/semantic"] / name, fr.semantic)
        _png(dirs["gt/instance"] / name, fr.instance)
        if n_agents:
            box = _agent_boxes(world, int(times_ns[i]), lo, hi)
            for a_i, ag in enumerate(world.traffic.agents):
                rows["frame"].append(i)
                rows["timestamp_ns"].append(int(times_ns[i]))
                rows["agent_id"].append(ag.id)
                rows["class_id"].append(ag.klass)
                rows["kind"].append(ag.kind)
                for j, k in enumerate("xyz"):
                    rows[f"centre_{k}"].append(float(box["centre"][a_i, j]))
                for j, k in enumerate("lwh"):
                    rows[f"size_{k}"].append(float(box["size"][a_i, j]))
                rows["yaw"].append(float(box["yaw"][a_i]))
                rows["active"].append(bool(box["active"][a_i]))
                rows["parked"].append(ag.parked)
                rows["visible_px"].append(int(fr.visible_px[ag.id]))
                mine = ag.event >= 0 and cause_events[i] == ag.event
                rows["cause"].append(CAUSES[cause_ids[i]] if mine else "")
                rows["reaction"].append(REACTIONS[int(ag.reaction[ticks[i]])] if ag.reaction is not None else "")

    poses = world.ego.camera_poses(times_ns)
    streams = sample_streams(cfg, world.ego, int(times_ns[-1]), rng_for(cfg, SENSORS))
    _write_text(cfg, root, rec_id, times_ms, times_ns, poses, streams)
    gt = root / "gt"
    agent_types = {
        "frame": pa.int32(), "timestamp_ns": pa.int64(), "agent_id": pa.int32(), "class_id": pa.uint8(),
        "kind": pa.string(), "active": pa.bool_(), "parked": pa.bool_(), "visible_px": pa.int32(),
        "cause": pa.string(), "reaction": pa.string(),
    }
    pq.write_table(pa.table({k: pa.array(v, type=agent_types.get(k, pa.float64()))
                             for k, v in rows.items()}), gt / "agents.parquet")
    state = world.ego.state_at(times_ns)
    agent_of_event = {a.event: a.id for a in world.traffic.agents if a.event >= 0}
    pq.write_table(pa.table({
        "frame": pa.array(np.arange(cfg.frames), pa.int32()),
        "timestamp_ns": pa.array(times_ns, pa.int64()),
        "speed": state["v"], "accel": state["a"], "yaw_rate": state["omega"],
        "cause": pa.array([CAUSES[c] for c in cause_ids], pa.string()),
        "cause_agent_id": pa.array([agent_of_event.get(int(e), -1) for e in cause_events], pa.int32()),
    }), gt / "ego.parquet")
    s = streams
    ok = s.gps_valid
    pq.write_table(pa.table({
        "t_ns": pa.array(s.gps_epoch_t_ns[ok], pa.int64()), "lat": s.lat[ok], "lon": s.lon[ok],
        "alt": s.alt[ok], "accuracy": s.accuracy[ok], "lat_clean": s.lat_clean[ok],
        "lon_clean": s.lon_clean[ok], "alt_clean": s.alt_clean[ok],
    }), gt / "gps.parquet")
    imu = {"t_ns": pa.array(s.imu_t_ns, pa.int64())}
    for j, ax in enumerate("xyz"):
        imu[f"gyro_{ax}"] = s.gyro[:, j]
    for j, ax in enumerate("xyz"):
        imu[f"accel_{ax}"] = s.accel[:, j]
    for j, ax in enumerate("xyz"):
        imu[f"gyro_{ax}_clean"] = s.gyro_clean[:, j]
    for j, ax in enumerate("xyz"):
        imu[f"accel_{ax}_clean"] = s.accel_clean[:, j]
    pq.write_table(pa.table(imu), gt / "imu.parquet")
    pq.write_table(pa.table({"t_ns": pa.array(s.speed_t_ns, pa.int64()), "speed": s.speed,
                             "speed_clean": s.speed_clean}), gt / "speed.parquet")
    rd = world.road
    pq.write_table(pa.table({"s": rd.s, "x": rd.x, "y": rd.y, "heading": rd.heading,
                             "curvature": rd.curvature, "width": rd.width}), gt / "road.parquet")
    _write_world_json(cfg, world, rec_id, gt / "world.json", streams, times_ms, cause_ids)


def _write_text(cfg: WorldConfig, root: Path, rec_id: str, times_ms: list[int],
                times_ns: np.ndarray, poses: np.ndarray, s: Streams) -> None:
    """poses.txt, <id>_traj.csv, <id>.csv and calib.yaml."""
    with open(root / "gt" / "poses.txt", "w", newline="\n") as f:
        for p in poses:
            f.write(" ".join(_r(v) for v in p.reshape(-1)) + "\n")
    with open(root / f"{rec_id}_traj.csv", "w", newline="\n") as f:
        f.write("Timestamp,x,y,z,rot\n")
        for ms, p in zip(times_ms, poses, strict=True):
            rot = " ".join(_r(v) for v in p[:, :3].reshape(-1))
            f.write(f"{ms},{_r(p[0, 3])},{_r(p[1, 3])},{_r(p[2, 3])},{rot}\n")
    gi = hold_index(s.gps_epoch_t_ns, times_ns)
    ii = hold_index(s.imu_t_ns, times_ns)
    si = hold_index(s.speed_t_ns, times_ns)
    with open(root / f"{rec_id}.csv", "w", newline="\n") as f:
        f.write(",".join(CSV_COLUMNS) + "\n")
        for j, ms in enumerate(times_ms):
            g = gi[j]
            vals = [str(ms), _r(s.lat[g]), _r(s.lon[g]), _r(s.alt[g]), _r(s.accuracy[g]),
                    _r(s.speed[si[j]])]
            vals += [_r(v) for v in s.gyro[ii[j]]] + [_r(v) for v in s.accel[ii[j]]]
            f.write(",".join(vals) + "\n")
    lines = [
        "%YAML:1.0",
        "---",
        "# d3nav synthetic world: pinhole camera without distortion.",
        "# Camera.bf = virtual stereo baseline (m) * fx (px), for the disparity PNGs in depth_img/.",
        '# Camera.mount_height: optical centre above the road (m); Camera.mount_pitch: rad, + = down.',
        'Camera.type: "PinHole"',
        f"Camera.fx: {_r(cfg.focal_x)}",
        f"Camera.fy: {_r(cfg.focal_y)}",
        f"Camera.cx: {_r(cfg.principal_x)}",
        f"Camera.cy: {_r(cfg.principal_y)}",
        "Camera.k1: 0.0",
        "Camera.k2: 0.0",
        "Camera.p1: 0.0",
        "Camera.p2: 0.0",
        "Camera.k3: 0.0",
        f"Camera.width: {cfg.width}",
        f"Camera.height: {cfg.height}",
        f"Camera.fps: {_r(cfg.fps)}",
        f"Camera.bf: {_r(cfg.bf)}",
        "Camera.RGB: 1",
        f"Camera.mount_height: {_r(cfg.camera_height_m)}",
        f"Camera.mount_pitch: {_r(cfg.camera_pitch_rad)}",
    ]
    (root / "calib.yaml").write_text("\n".join(lines) + "\n")


def _write_world_json(cfg: WorldConfig, world: World, rec_id: str, path: Path, s: Streams,
                      times_ms: list[int], cause_ids: np.ndarray) -> None:
    kinds: dict[str, int] = {}
    for a in world.traffic.agents:
        key = ("parked_" if a.parked else "") + a.kind
        kinds[key] = kinds.get(key, 0) + 1
    doc = {
        "generator": "d3nav.synthetic",
        "generator_version": GENERATOR_VERSION,
        "id": rec_id,
        "seed": cfg.seed,
        "params": cfg.to_dict(),
        "identity": spec_identity(cfg),
        "camera": {
            "fx": cfg.focal_x, "fy": cfg.focal_y, "cx": cfg.principal_x, "cy": cfg.principal_y,
            "width": cfg.width, "height": cfg.height, "bf": cfg.bf,
            "baseline_m": cfg.stereo_baseline_m, "height_m": cfg.camera_height_m,
            "pitch_rad": cfg.camera_pitch_rad, "distortion": [0.0] * 5,
            "mount": "above the body origin (rear-axle centre); GPS = camera position",
        },
        "frames": cfg.frames,
        "first_timestamp_ms": times_ms[0],
        "last_timestamp_ms": times_ms[-1],
        "classes": list(CLASSES),
        "sensor_noise": {
            "enabled": cfg.sensor_noise,
            "gyro_bias": s.gyro_bias.tolist(), "accel_bias": s.accel_bias.tolist(),
            "gyro_noise_std": cfg.gyro_noise_std, "accel_noise_std": cfg.accel_noise_std,
            "speed_noise_std": cfg.speed_noise_std, "gps_noise_m": cfg.gps_noise_m,
            "gps_noise_vertical_m": 1.5 * cfg.gps_noise_m, "gps_noise_tau_s": cfg.gps_noise_tau_s,
            "gps_dropout_prob": cfg.gps_dropout_prob,
            "gps_fixes": int(s.gps_valid.sum()), "gps_epochs": int(s.gps_valid.size),
        },
        "ego_model": {
            "type": "kinematic bicycle, rear-axle reference, integrated at imu_rate_hz",
            "integration": "per IMU step: constant yaw rate, linear speed, closed-form arc",
            "wheelbase_m": cfg.wheelbase_m,
        },
        "counts": {**world.static.counts, "agents": len(world.traffic), "agent_kinds": kinds},
        "road": {"length_m": world.road.length, "sharp_turn_s": world.road.sharp_turn_s.tolist()},
        "causes": {
            "frames": {c: int((cause_ids == i).sum()) for i, c in enumerate(CAUSES)},
            "agents": [{"agent_id": a.id, "kind": a.kind, "cause": world.ego.causes[a.event].cause,
                        "s_m": float(world.ego.causes[a.event].s[0])}
                       for a in world.traffic.agents if a.event >= 0],
        },
        "conventions": {
            "world": "x east, y north, z up, metres",
            "camera": "OpenCV: x right, y down, z forward; poses camera-to-world",
            "body": "x forward, y left, z up (IMU frame)",
            "depth_png": f"uint16 millimetres of z-depth; 0 = sky or beyond {DEPTH_PNG_MAX_M} m",
            "disparity_png": "uint16 = round(256 * bf / depth); 0 = invalid",
            "csv_sampling": "latest sample at or before the frame time; GPS empty without a fix",
        },
    }
    path.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
