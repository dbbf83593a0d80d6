"""The synthetic world: determinism, geometric consistency of the ground truth, sensor
streams that integrate back to the poses, textures that track, non-convex agents."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from pipelines.contracts.classes import CLASS_ID
from pipelines.contracts.errors import MissingFileError, SpecError
from pipelines.sources.synthetic import (
    GENERATOR_VERSION,
    SyntheticRecording,
    WorldConfig,
    default_id,
    generate,
    open_synthetic,
    spec_identity,
)
from pipelines.sources.synthetic.recording import cache_key
from pipelines.sources.synthetic.sensors import geodetic_to_enu

SMALL = {"seed": 3, "frames": 30, "width": 256, "height": 128}
STATIC = [CLASS_ID[c] for c in ("road", "footpath", "building", "vegetation", "pole")]


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    return generate(WorldConfig.from_params(SMALL), tmp_path_factory.mktemp("small"))


@pytest.fixture(scope="module")
def rec(small) -> SyntheticRecording:
    return SyntheticRecording(small)


def integrate_planar(psi0, x0, y0, gyro_z, speed, dt):
    """Exact integration of constant-yaw-rate, linear-speed steps (module ego's model)."""
    xs, ys, psis = [x0], [y0], [psi0]
    x, y, psi = x0, y0, psi0
    for k in range(len(gyro_z) - 1):
        om, v, a = gyro_z[k], speed[k], (speed[k + 1] - speed[k]) / dt
        w = om * dt
        if abs(w) < 1e-3:  # series of the two integrals, exact to rounding here
            e1 = dt * (1 + 1j * w / 2 - w * w / 6 - 1j * w ** 3 / 24 + w ** 4 / 120)
            e2 = dt * dt * (1 / 2 + 1j * w / 3 - w * w / 8 - 1j * w ** 3 / 30 + w ** 4 / 144)
        else:
            ew = complex(math.cos(w), math.sin(w))
            e1 = (ew - 1) / (1j * om)
            e2 = dt * ew / (1j * om) + (ew - 1) / (om * om)
        z = complex(math.cos(psi), math.sin(psi)) * (v * e1 + a * e2)
        x, y, psi = x + z.real, y + z.imag, psi + om * dt
        xs.append(x)
        ys.append(y)
        psis.append(psi)
    return np.array(xs), np.array(ys), np.array(psis)


# --- determinism and parameters -----------------------------------------------------------


def test_same_seed_same_bytes(small, tmp_path):
    again = generate(WorldConfig.from_params(SMALL), tmp_path)
    a, b = tree_hashes(small), tree_hashes(again)
    assert len(a) > 6 * SMALL["frames"]
    assert a == b


def test_different_seeds_differ(tmp_path):
    tiny = {"frames": 3, "width": 64, "height": 32}
    a = generate(WorldConfig.from_params({**tiny, "seed": 11}), tmp_path / "a")
    b = generate(WorldConfig.from_params({**tiny, "seed": 12}), tmp_path / "b")
    assert a.name == "synth-s0011" and b.name == "synth-s0012"
    assert (a / "gt/poses.txt").read_bytes() != (b / "gt/poses.txt").read_bytes()
    fa = sorted((a / "rgb_img").iterdir())[0].read_bytes()
    fb = sorted((b / "rgb_img").iterdir())[0].read_bytes()
    assert fa != fb


def test_params_validation_and_identity():
    cfg = WorldConfig.from_params({"seed": "3", "frames": "30", "width": 256, "height": "128"})
    assert cfg == WorldConfig.from_params(SMALL)
    ident = spec_identity(cfg)
    assert ident["generator_version"] == GENERATOR_VERSION
    assert json.loads(json.dumps(ident)) == ident
    assert spec_identity(WorldConfig.from_params({**SMALL, "seed": 4})) != ident
    assert default_id(cfg) == "synth-s0003"
    assert WorldConfig.from_params({"sensor_noise": "false"}).sensor_noise is False
    for bad, key in [({"nonsense": 1}, "nonsense"), ({"frames": "abc"}, "frames"),
                     ({"frames": 2.5}, "frames"), ({"width": 5}, "width"),
                     ({"sensor_noise": "maybe"}, "sensor_noise"), ({"fps": True}, "fps"),
                     ({"imu_rate_hz": 300}, "imu_rate_hz"), ({"gps_noise_m": "nan"}, "gps_noise_m")]:
        with pytest.raises(SpecError, match=key):
            WorldConfig.from_params(bad)


def test_layout_and_recording(rec, small):
    cfg = WorldConfig.from_params(SMALL)
    assert rec.source == "synthetic" and rec.id == "synth-s0003" and len(rec) == cfg.frames
    assert {"gps", "imu", "speed", "disparity", "semantic", "poses", "ground_truth"} <= rec.capabilities
    names = sorted(p.name for p in (small / "rgb_img").iterdir())
    assert names == sorted(f"{ms}.png" for ms in cfg.frame_times_ms())
    assert np.array_equal(rec.timestamps_ns, np.array(cfg.frame_times_ms(), np.int64) * 1_000_000)
    cam = rec.camera
    assert (cam.width, cam.height, cam.fx, cam.cx, cam.cy) == (256, 128, cfg.focal_x, 127.5, 63.5)
    assert cam.bf == pytest.approx(0.5 * cfg.focal_x)
    assert rec.camera_height_m == 1.5 and rec.camera_pitch_rad == cfg.camera_pitch_rad
    assert rec.frame(0).shape == (128, 256, 3) and rec.frame(0).dtype == np.uint8
    # streams at their native rates, from gt/
    assert len(rec.imu()) == int(cfg.duration_s * 100) + 1
    assert len(rec.speed()) == int(cfg.duration_s * 20) + 1
    assert np.all(np.diff(rec.imu().t_ns) == 10_000_000)
    assert np.array_equal(rec.poses(), rec.ground_truth.poses())
    world = rec.ground_truth.world()
    assert world["seed"] == 3 and world["generator_version"] == GENERATOR_VERSION
    assert world["camera"]["height_m"] == 1.5
    files = rec.files()
    assert files == sorted(files) and all(p.is_file() for p in files)
    assert small / "gt" / "agents.parquet" in files
    with pytest.raises(MissingFileError, match=r"gt/world\.json: not a synthetic recording"):
        SyntheticRecording(small / "rgb_img")


# --- ground truth ----------------------------------------------------------------------------


def test_depth_consistent_with_pose_and_intrinsics(rec):
    """A static pixel back-projected with its depth in frame t and projected into t+1
    lands on the same surface: same depth and class there."""
    gt = rec.ground_truth
    K = rec.camera.K
    Kinv = np.linalg.inv(K)
    poses = gt.poses()
    H, W = rec.camera.height, rec.camera.width
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rel_err, same_class, n_used = [], [], 0
    for t in range(0, len(rec) - 1, 4):
        d0, s0 = gt.depth(t), gt.semantic(t)
        d1, s1, i1 = gt.depth(t + 1), gt.semantic(t + 1), gt.instances(t + 1)
        m = np.isin(s0, STATIC) & (d0 > 1.0) & (d0 < 40.0)
        pix = np.stack([u[m], v[m], np.ones(m.sum())])
        pc = Kinv @ pix * d0[m]
        pw = poses[t, :, :3] @ pc + poses[t, :, 3:]
        p1 = poses[t + 1, :, :3].T @ (pw - poses[t + 1, :, 3:])
        uv1 = K @ p1
        u1, v1 = uv1[0] / uv1[2], uv1[1] / uv1[2]
        ui, vi = np.rint(u1).astype(int), np.rint(v1).astype(int)
        ok = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H) & (p1[2] > 0.5)
        ui, vi, z1 = ui[ok], vi[ok], p1[2][ok]
        free = i1[vi, ui] == 0  # not covered by an agent that moved in between
        got = d1[vi, ui][free]
        rel_err.append(np.abs(got - z1[free]) / z1[free])
        same_class.append(s1[vi, ui][free] == s0[m][ok][free])
        n_used += int(free.sum())
    rel = np.concatenate(rel_err)
    assert n_used > 5000
    assert np.median(rel) < 0.005
    assert np.mean(rel < 0.03) > 0.9
    assert np.mean(np.concatenate(same_class)) > 0.95


def test_flat_road_depth_matches_camera_model(tmp_path):
    """Road pixels at the bottom centre of a 4:3 frame: z = h / (sin p + cos p (v - cy) / fy)."""
    cfg = WorldConfig.from_params({"seed": 5, "frames": 3, "width": 320, "height": 240,
                                   "camera_height_m": 1.3, "camera_pitch_rad": 0.08})
    r = SyntheticRecording(generate(cfg, tmp_path))
    assert r.frame(1).shape == (240, 320, 3)
    assert (r.camera.fx, r.camera.cx, r.camera.cy) == (pytest.approx(160.0), 159.5, 119.5)
    depth, sem = r.ground_truth.depth(1), r.ground_truth.semantic(1)
    vv, uu = np.nonzero(sem == CLASS_ID["road"])
    sel = vv > 200
    assert sel.sum() > 1000
    p, h = cfg.camera_pitch_rad, cfg.camera_height_m
    z_model = h / (math.sin(p) + math.cos(p) * (vv[sel] - cfg.principal_y) / cfg.focal_y)
    z = depth[vv[sel], uu[sel]]
    assert np.max(np.abs(z - z_model)) < 0.002  # millimetre PNG quantisation
    disp = r.disparity(1)[vv[sel], uu[sel]]
    assert np.max(np.abs(disp - cfg.bf / z_model)) < 1 / 256 + 1e-3


def test_semantic_classes_and_palette(rec):
    gt = rec.ground_truth
    seen = set()
    for i in range(len(rec)):
        sem = gt.semantic(i)
        seen |= set(np.unique(sem).tolist())
        if i % 5 == 0:  # the bdd 3-class segmentation is the palette image of the ground truth
            expect = np.zeros_like(sem)
            expect[np.isin(sem, [CLASS_ID["vehicle"], CLASS_ID["two_wheeler"]])] = CLASS_ID["vehicle"]
            expect[sem == CLASS_ID["pedestrian"]] = CLASS_ID["pedestrian"]
            assert np.array_equal(rec.semantic(i), expect)
    for c in ("road", "footpath", "building", "vegetation", "pole", "vehicle", "two_wheeler",
              "pedestrian", "sky"):
        assert CLASS_ID[c] in seen, c


def test_instances_and_agent_boxes(rec):
    gt = rec.ground_truth
    ag = gt.agents()
    n_agents = len(set(ag["agent_id"].to_pylist()))
    assert ag.num_rows == n_agents * len(rec)
    assert set(ag["kind"].to_pylist()) >= {"car", "two_wheeler", "pedestrian"}
    cls_of = dict(zip(ag["agent_id"].to_pylist(), ag["class_id"].to_pylist(), strict=True))
    frame = ag["frame"].to_numpy()
    vis = ag["visible_px"].to_numpy()
    ids = ag["agent_id"].to_numpy()
    for i in range(0, len(rec), 7):
        inst, sem = gt.instances(i), gt.semantic(i)
        assert inst.dtype == np.uint16
        for a in np.unique(inst[inst > 0]):
            assert np.all(sem[inst == a] == cls_of[int(a)])  # one class per id, every frame
        counts = np.bincount(inst.ravel(), minlength=int(ids.max()) + 1)
        rows = frame == i
        assert np.array_equal(vis[rows], counts[ids[rows]])
    # moving agents move between frames
    cx = ag["centre_x"].to_numpy()
    moved = [np.ptp(cx[(ids == a)]) for a in np.unique(ids)]
    assert sum(m > 1.0 for m in moved) >= 5


def test_agents_are_not_convex(rec):
    """Composite meshes: the instance silhouettes fill clearly less than their bounding
    rectangles and are not convex (solidity well below 1)."""
    gt = rec.ground_truth
    fill, solidity = [], []
    for i in range(0, len(rec), 3):
        inst = gt.instances(i)
        for a in np.unique(inst[inst > 0]):
            m = (inst == a).astype(np.uint8)
            if m.sum() < 80:
                continue
            cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            c = max(cs, key=cv2.contourArea)
            x, y, w, h = cv2.boundingRect(c)
            hull = np.zeros_like(m)
            cv2.fillPoly(hull, [cv2.convexHull(c)], 1)
            fill.append(m.sum() / (w * h))
            solidity.append(m.sum() / hull.sum())  # pixels of the mask / of its convex hull
    assert len(fill) >= 10
    assert np.mean(np.array(fill) < 0.85) > 0.6
    assert np.median(solidity) < 0.95


def test_features_track_like_video(tmp_path):
    cfg = WorldConfig.from_params({"seed": 7, "frames": 8})
    r = SyntheticRecording(generate(cfg, tmp_path))
    corners, tracked = [], []
    for i in range(0, len(r) - 1, 2):
        a = cv2.cvtColor(r.frame(i), cv2.COLOR_RGB2GRAY)
        b = cv2.cvtColor(r.frame(i + 1), cv2.COLOR_RGB2GRAY)
        p = cv2.goodFeaturesToTrack(a, 2000, 0.01, 7)
        q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, None)
        fb = np.linalg.norm((back - p).reshape(-1, 2), axis=1)
        corners.append(len(p))
        tracked.append(np.mean((st.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0)))
    assert min(corners) >= 200
    assert np.median(tracked) > 0.6


# --- sensor streams ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> SyntheticRecording:
    cfg = WorldConfig.from_params({"seed": 5, "frames": 150, "width": 64, "height": 32,
                                   "sensor_noise": False, "speed_rate_hz": 100})
    return SyntheticRecording(generate(cfg, tmp_path_factory.mktemp("clean")))


def test_clean_imu_and_speed_integrate_to_the_poses(clean):
    imu = clean.ground_truth.imu_table()
    sp = clean.ground_truth.speed_table()
    t = imu["t_ns"].to_numpy()
    assert np.array_equal(t, sp["t_ns"].to_numpy())
    gz, v = imu["gyro_z"].to_numpy(), sp["speed"].to_numpy()
    assert np.abs(gz).max() > 0.02 and np.ptp(v) > 1.0  # the drive turns and changes speed
    poses = clean.ground_truth.poses()
    fwd = poses[0, :, 2]
    x, y, psi = integrate_planar(math.atan2(fwd[1], fwd[0]), poses[0, 0, 3], poses[0, 1, 3], gz, v, 0.01)
    k = np.searchsorted(t, clean.timestamps_ns)
    assert np.array_equal(t[k], clean.timestamps_ns)
    err = np.hypot(x[k] - poses[:, 0, 3], y[k] - poses[:, 1, 3])
    path = np.hypot(np.diff(poses[:, 0, 3]), np.diff(poses[:, 1, 3])).sum()
    assert path > 20.0
    assert err.max() < 1e-6 * path
    yaw = np.arctan2(poses[:, 1, 2], poses[:, 0, 2])  # camera z axis, pitch does not change yaw
    assert np.abs(np.angle(np.exp(1j * (psi[k] - yaw)))).max() < 1e-9
    # the accelerometer is the specific force of the same motion
    ax, ay, az = (imu[f"accel_{a}"].to_numpy() for a in "xyz")
    assert np.allclose(ax[:-1], np.diff(v) / 0.01, atol=1e-9)
    assert np.allclose(ay, v * gz, atol=1e-12)
    assert np.allclose(az, 9.80665) and not imu["gyro_x"].to_numpy().any()
    # clean GPS is the camera position at the fix times
    g = clean.ground_truth.gps_table()
    world = clean.ground_truth.world()["params"]
    gx, gy, gz_ = geodetic_to_enu(g["lat"].to_numpy(), g["lon"].to_numpy(), g["alt"].to_numpy(),
                                  world["origin_lat"], world["origin_lon"], world["origin_alt_m"])
    j = np.searchsorted(t, g["t_ns"].to_numpy())
    assert np.hypot(gx - x[j], gy - y[j]).max() < 1e-6
    assert np.allclose(gz_, 1.5)


def test_noisy_streams_have_the_configured_statistics(tmp_path):
    cfg = WorldConfig.from_params({"seed": 6, "frames": 200, "width": 32, "height": 16,
                                   "gps_rate_hz": 20, "speed_rate_hz": 50, "n_pedestrians": 0,
                                   "n_parked": 0})
    r = SyntheticRecording(generate(cfg, tmp_path))
    gt = r.ground_truth
    noise = gt.world()["sensor_noise"]
    imu = gt.imu_table()
    n = imu.num_rows
    for kind, std in (("gyro", cfg.gyro_noise_std), ("accel", cfg.accel_noise_std)):
        for j, a in enumerate("xyz"):
            res = imu[f"{kind}_{a}"].to_numpy() - imu[f"{kind}_{a}_clean"].to_numpy()
            assert abs(res.mean() - noise[f"{kind}_bias"][j]) < 4 * std / math.sqrt(n)
            assert res.std() == pytest.approx(std, rel=0.08)
    sp = gt.speed_table()
    moving = sp["speed_clean"].to_numpy() > 1.0
    res = (sp["speed"].to_numpy() - sp["speed_clean"].to_numpy())[moving]
    assert moving.sum() > 300
    assert abs(res.mean()) < 4 * cfg.speed_noise_std / math.sqrt(res.size)
    assert res.std() == pytest.approx(cfg.speed_noise_std, rel=0.12)
    g = gt.gps_table()
    ex, ny, up = geodetic_to_enu(g["lat"].to_numpy(), g["lon"].to_numpy(), g["alt"].to_numpy(),
                                 cfg.origin_lat, cfg.origin_lon, cfg.origin_alt_m)
    cx, cy, cz = geodetic_to_enu(g["lat_clean"].to_numpy(), g["lon_clean"].to_numpy(),
                                 g["alt_clean"].to_numpy(), cfg.origin_lat, cfg.origin_lon,
                                 cfg.origin_alt_m)
    for res, std in ((ex - cx, cfg.gps_noise_m), (ny - cy, cfg.gps_noise_m), (up - cz, 1.5 * cfg.gps_noise_m)):
        assert abs(res.mean()) < 4 * std / math.sqrt(res.size)
        assert res.std() == pytest.approx(std, rel=0.2)
    epochs = noise["gps_epochs"]
    assert epochs == int(cfg.duration_s * 20) + 1
    dropped = 1 - g.num_rows / epochs
    assert abs(dropped - cfg.gps_dropout_prob) < 0.04
    assert np.all(g["accuracy"].to_numpy() == cfg.gps_noise_m)
    # the per-frame CSV leaves the GPS cells empty where the current epoch has no fix
    rows = (r.root / f"{r.id}.csv").read_text().splitlines()[1:]
    empty = sum(1 for row in rows if row.split(",")[1] == "")
    assert empty == len(rows) - len({int(t) for t in g["t_ns"].to_numpy() // 1_000_000} &
                                    {int(row.split(",")[0]) for row in rows})


# --- cache and preview ------------------------------------------------------------------------


def test_open_synthetic_caches_and_survives_a_race(tmp_path):
    params = {"seed": 8, "frames": 3, "width": 64, "height": 32}
    r1 = open_synthetic(params, tmp_path)
    key = cache_key(WorldConfig.from_params(params))
    assert r1.root == tmp_path / "synthetic" / key / "synth-s0008"
    stamp = (r1.root / "gt" / "world.json").stat().st_mtime_ns
    r2 = open_synthetic({k: str(v) for k, v in params.items()}, tmp_path)
    assert r2.root == r1.root and (r2.root / "gt" / "world.json").stat().st_mtime_ns == stamp
    # a process that loses the rename race keeps the winner's folder and cleans up
    kept = generate(WorldConfig.from_params(params), r1.root.parent, "synth-s0008", replace=False)
    assert kept == r1.root and (kept / "gt" / "world.json").stat().st_mtime_ns == stamp
    assert sorted(p.name for p in r1.root.parent.iterdir()) == ["synth-s0008"]
    other = open_synthetic(params, tmp_path, rec_id="mine")
    assert other.id == "mine" and other.root.name == "mine"
    with pytest.raises(SpecError):
        open_synthetic({"seed": 1, "bogus": 2}, tmp_path)
    with pytest.raises(SpecError):
        open_synthetic(params, tmp_path, rec_id="../escape")


def test_contact_sheet(rec, tmp_path):
    from pipelines.sources.synthetic.preview import contact_sheet

    out = contact_sheet(rec, tmp_path / "sheet.png", n_frames=3)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    assert pq.read_table(rec.root / "gt" / "road.parquet").num_rows > 100


def test_image_formation_flags(tmp_path):
    """Motion blur and exposure change alter the colour only; the labels stay exact."""
    base = {"seed": 9, "frames": 6, "width": 96, "height": 48}
    plain = generate(WorldConfig.from_params(base), tmp_path / "a")
    blur = generate(WorldConfig.from_params({**base, "motion_blur": True, "exposure_change": True,
                                             "image_noise": False}), tmp_path / "b")
    ha, hb = tree_hashes(plain), tree_hashes(blur)
    for k in ha:
        if k.startswith(("gt/depth", "gt/semantic", "gt/instance", "depth_img", "seg_img")) \
                or k.endswith(("poses.txt", "_traj.csv", "agents.parquet", "imu.parquet")):
            assert ha[k] == hb[k], k
    ra, rb = SyntheticRecording(plain), SyntheticRecording(blur)
    assert all(not np.array_equal(ra.frame(i), rb.frame(i)) for i in range(len(ra)))
    quiet = generate(WorldConfig.from_params({**base, "image_noise": False}), tmp_path / "c")
    rq = SyntheticRecording(quiet)
    noise = ra.frame(2).astype(float) - rq.frame(2).astype(float)
    assert 0.8 < noise.std() < 2.5  # image_noise_std = 1.5 grey levels (clipped at 0 and 255)


def test_synth_cli_never_replaces_without_asking(tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    args = ["synth", "--out", str(tmp_path), "--seed", "3", "--frames", "3", "--set", "width=128", "--set", "height=64"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    world = (tmp_path / "synth-s0003" / "gt" / "world.json").read_bytes()
    r = CliRunner().invoke(app, args[:6] + ["4"] + args[7:])
    assert r.exit_code == 2 and "already holds a synthetic recording; pass --overwrite" in r.output
    assert (tmp_path / "synth-s0003" / "gt" / "world.json").read_bytes() == world
    r = CliRunner().invoke(app, args[:6] + ["4"] + args[7:] + ["--overwrite"])
    assert r.exit_code == 0 and len(SyntheticRecording(tmp_path / "synth-s0003")) == 4
    # a folder of that name that is not a synthetic recording: refused even with --overwrite
    (tmp_path / "other" / "synth-s0003").mkdir(parents=True)
    (tmp_path / "other" / "synth-s0003" / "notes.txt").write_text("mine")
    r = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "other"), "--seed", "3", "--frames", "3",
                                 "--overwrite"])
    assert r.exit_code == 2 and "is not a synthetic recording; refusing" in r.output
    assert (tmp_path / "other" / "synth-s0003" / "notes.txt").read_text() == "mine"
    (tmp_path / "afile").write_text("x")
    r = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "afile"), "--frames", "3"])
    assert r.exit_code == 2 and "exists and is not a folder" in r.output and "Traceback" not in r.output
