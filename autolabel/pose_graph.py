"""The gtsam pose graph: VO + GPS + IMU + wheel speed + camera height (+ extra relative poses).

Variables: one ``Pose3`` per dataset frame, the vehicle **body** pose (x forward, y left,
z up, origin on the road below the camera) in a local gravity-aligned world (ENU
around the first GPS fix when there is GPS, else the first body frame). Camera poses
follow as ``T_world_cam = T_world_body @ T_body_cam`` (:func:`autolabel.scale.body_from_camera`).

Factors (each switchable in :class:`PoseGraphConfig`; a missing stream drops its
factors and the graph keeps what is left):

- **VO**: between consecutive valid frames, the VO relative pose moved to the body
  frame, its translation multiplied by the metric scale of that frame; with an IMU, a
  step whose rotation disagrees with the gyro is an outlier (rotation left to the gyro,
  translation loosened, counted as ``vo_gyro_outliers``);
- **scale** of the monocular VO: from wheel speed (distance per frame) when present,
  else from the camera height over the road plane fitted to the VO map
  (:mod:`autolabel.scale`), else from GPS displacement; robustly smoothed over time;
- **GPS**: position factors in ENU (equirectangular around the first fix), with a
  Huber robust kernel and a gate that rejects fixes far from the dead-reckoned path
  (GPS jumps), counted;
- **IMU**: gyro integrated between frame times → relative rotation factors; the
  accelerometer's gravity direction → roll/pitch priors; NaN samples dropped, samples
  out of time order sorted, both counted;
- **speed**: relative translation (v dt forward, ~0 sideways and up: the vehicle does
  not slide);
- **upright**: without an IMU, a weak road-plane prior on roll/pitch;
- **bridge**: a frame step nothing measures gets a weak constant-velocity prior (wheel
  speed, else the nearest usable VO steps: the last one before, and in the batch solve
  also the first one after);
- **extra**: relative body poses from other sources (KISS-ICP on point clouds from
  VO-independent depth), with their own noise.

The smoothed estimate is one batch Levenberg-Marquardt solve; the causal estimate
adds the same factors frame by frame to iSAM2 (causal VO poses, causal scale) and
records each frame's pose right after its own update, so it uses data up to that frame
only.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from autolabel.geodesy import latlon_to_enu
from autolabel.geometry import exp_so3, inv, rot_z, yaw_of
from autolabel.scale import body_from_camera, robust_smooth

log = logging.getLogger(__name__)

GRAVITY = 9.80665

# per-frame flags of the fused estimate
PG_OK = 0
PG_DEAD_RECKONING = 1  # no VO, speed or GPS information reaches this frame
PG_DIVERGED = 2  # non-finite or implausible solution (kept out of the labels)


@dataclass(frozen=True)
class PoseGraphConfig:
    use_vo: bool = True
    use_gps: bool = True
    use_imu: bool = True
    use_speed: bool = True
    use_camera_height: bool = True
    use_upright_prior: bool = True
    use_extra: bool = True
    # VO noise per frame: rotation (deg), translation (fraction of the step, floor in m).
    vo_rot_sigma_deg: float = 0.05
    vo_trans_sigma_rel: float = 0.05
    vo_trans_sigma_min_m: float = 0.02
    # Along the direction of travel the VO step length is only as good as its scale:
    # its sigma (fraction of the step) when GPS or wheel speed can measure the length
    # instead, and when the scale comes from the camera height alone.
    vo_forward_sigma_rel_aided: float = 0.5
    vo_forward_sigma_rel_height: float = 0.1
    # With an IMU: a VO step whose rotation differs from the gyro's by more than this
    # (deg per frame step; 0 = off) is an outlier (a moving object or a corrupted map
    # turns it): its rotation is left to the gyro and its translation sigmas grow by
    # ``vo_outlier_sigma_factor`` (a wrong rotation also bends the translation). Counted.
    vo_gyro_gate_deg: float = 0.5
    vo_outlier_sigma_factor: float = 5.0
    # GPS: 1-sigma horizontal (m) when the stream has no accuracy; vertical multiplier;
    # Huber kernel width (in sigmas: the influence of a bad fix stays bounded without
    # letting a drifting VO explain GPS away); fixes further than gate_m + 25 m/s * dt
    # from most of their neighbouring fixes are dropped as jumps.
    gps_sigma_m: float = 2.5
    gps_vertical_factor: float = 5.0
    gps_huber_k: float = 2.0
    gps_gate_m: float = 25.0
    # IMU: gyro white noise (rad/s/sqrt(Hz)) and bias (rad/s) for rotation factors; gravity prior (deg).
    gyro_noise: float = 0.003
    gyro_bias_sigma: float = 0.003
    gravity_sigma_deg: float = 3.0
    # Speed: noise (m/s); lateral / vertical slip (m per frame).
    speed_sigma_mps: float = 0.15
    slip_sigma_m: float = 0.03
    # Road-plane prior on roll and pitch (deg) when there is no IMU.
    upright_sigma_deg: float = 3.0
    # Scale smoothing window (frames each side).
    scale_half_window: int = 15
    # Weak motion prior bridging frames without any measurement (rotation deg, translation m).
    bridge_rot_sigma_deg: float = 10.0
    bridge_trans_sigma_m: float = 3.0
    # Causal window: at every frame, the causal (iSAM2) estimate of the frames of the last
    # this many seconds is kept as that frame saw it (past paths are read from it, so a
    # GPS fix that moves the current pose moves its recent past with it).
    causal_window_s: float = 6.0


@dataclass
class PoseGraphInputs:
    """Everything the graph can use for one recording (N dataset frames)."""

    t_ns: np.ndarray  # (N,) int64 frame times
    vo_poses: np.ndarray | None = None  # (N, 4, 4) camera-to-world, up to scale (final VO)
    vo_causal: np.ndarray | None = None  # (N, 4, 4) causal VO poses
    vo_valid: np.ndarray | None = None  # (N,) bool
    road_height: np.ndarray | None = None  # (N,) camera height over the road, VO units (final map)
    road_height_causal: np.ndarray | None = None  # (N,) same, causal
    camera_height_m: float | None = None
    camera_pitch_rad: float | None = None
    gps: object | None = None  # GpsStream
    imu: object | None = None  # ImuStream
    speed: object | None = None  # SpeedStream
    # extra relative body poses: list of (k, k2, T_k_k2 (4x4), sigmas (6,) [rad x3, m x3])
    extra: list = field(default_factory=list)


@dataclass
class PoseGraphResult:
    body: np.ndarray  # (N, 4, 4) smoothed body-to-world
    camera: np.ndarray  # (N, 4, 4) smoothed camera-to-world
    body_causal: np.ndarray
    camera_causal: np.ndarray
    speed_mps: np.ndarray  # (N,)
    yaw_rate: np.ndarray  # (N,) rad/s
    flags: np.ndarray  # (N,) int8
    scale: np.ndarray  # (N,) VO scale used (metres per VO unit), NaN if unused
    origin_latlon: tuple[float, float] | None
    counts: dict = field(default_factory=dict)
    # per frame k: the first frame of its causal window and the body positions (m) of
    # frames window_start[k]..k as estimated at frame k (data up to k only)
    causal_window_start: np.ndarray | None = None  # (N,) int
    causal_window: list | None = None  # N arrays (k - start + 1, 3)

    @property
    def valid(self) -> np.ndarray:
        return self.flags == PG_OK


# ------------------------------------------------------------------ helpers


def integrate_gyro(imu, t0: int, t1: int) -> tuple[np.ndarray | None, int]:
    """Rotation body(t0) → body(t1) from gyro samples in [t0, t1); (None, 0) if no sample."""
    t = imu.t_ns
    i0 = np.searchsorted(t, t0, side="left")
    i1 = np.searchsorted(t, t1, side="left")
    if i1 <= i0:
        # no sample inside: use the last one before, if recent
        if i0 == 0 or t0 - t[i0 - 1] > 0.1e9:
            return None, 0
        w = imu.gyro[i0 - 1]
        return exp_so3(w * (t1 - t0) / 1e9), 1
    R = np.eye(3)
    # piecewise constant: sample j holds from max(t_j, t0) to the next sample (or t1)
    edges = np.concatenate([[t0], t[i0 + 1:i1], [t1]]).astype(np.float64)
    if i0 > 0 and t[i0] > t0:
        R = R @ exp_so3(imu.gyro[i0 - 1] * (t[i0] - t0) / 1e9)
        edges[0] = t[i0]
    for j, idx in enumerate(range(i0, i1)):
        dt = (edges[j + 1] - edges[j]) / 1e9
        R = R @ exp_so3(imu.gyro[idx] * dt)
    return R, i1 - i0


def clean_imu(imu, counts: dict):
    """Drop NaN samples and sort by time (both counted); returns a new stream or None."""
    from pipelines.contracts.streams import ImuStream

    t = np.asarray(imu.t_ns, np.int64)
    ok = np.isfinite(imu.gyro).all(1) & np.isfinite(imu.accel).all(1)
    counts["imu_nan_samples"] = int((~ok).sum())
    order = np.argsort(t[ok], kind="stable")
    unsorted = int(np.sum(np.diff(t[ok]) < 0))
    counts["imu_out_of_order"] = unsorted
    if counts["imu_nan_samples"]:
        log.warning("IMU: dropped %d samples with NaN", counts["imu_nan_samples"])
    if unsorted:
        log.warning("IMU: %d samples out of time order, sorted", unsorted)
    t2 = t[ok][order]
    keep = np.ones(len(t2), bool)
    keep[1:] = np.diff(t2) > 0
    if keep.sum() < 2:
        return None
    return ImuStream(t_ns=t2[keep], gyro=imu.gyro[ok][order][keep], accel=imu.accel[ok][order][keep])


def speed_at(speed, t_ns: np.ndarray) -> np.ndarray:
    """Wheel speed interpolated at times (NaN outside the stream or at NaN samples)."""
    ok = np.isfinite(speed.speed)
    if ok.sum() < 2:
        return np.full(len(t_ns), np.nan)
    ts, vs = speed.t_ns[ok].astype(np.float64), speed.speed[ok]
    v = np.interp(t_ns.astype(np.float64), ts, vs)
    v[(t_ns < ts[0] - 0.2e9) | (t_ns > ts[-1] + 0.2e9)] = np.nan
    return v


def gps_jumps(t_ns: np.ndarray, en: np.ndarray, ok: np.ndarray, gate_m: float, v_max: float = 25.0,
              neighbours: int = 4) -> np.ndarray:
    """Flag fixes farther than ``gate_m + v_max |dt|`` from most of their ±``neighbours`` fixes."""
    idx = np.flatnonzero(ok)
    jumps = np.zeros(len(t_ns), bool)
    for a, j in enumerate(idx):
        lo, hi = max(0, a - neighbours), min(len(idx), a + neighbours + 1)
        others = [i for i in idx[lo:hi] if i != j]
        if len(others) < 2:
            continue
        far = [np.linalg.norm(en[j] - en[i]) > gate_m + v_max * abs(int(t_ns[j]) - int(t_ns[i])) / 1e9
               for i in others]
        jumps[j] = sum(far) > len(others) / 2
    return jumps


# ------------------------------------------------------------------ scale


def vo_scale(inp: PoseGraphInputs, cfg: PoseGraphConfig, causal: bool, counts: dict) -> tuple[np.ndarray, str]:
    """Metric scale (metres per VO unit) per frame, and where it came from."""
    poses = inp.vo_causal if causal else inp.vo_poses
    n = len(inp.t_ns)
    steps = np.full(n, np.nan)
    steps[1:] = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    valid = inp.vo_valid if inp.vo_valid is not None else np.ones(n, bool)
    steps[~valid] = np.nan
    steps[1:][~valid[:-1]] = np.nan
    dt = np.diff(inp.t_ns.astype(np.float64)) / 1e9
    hw = cfg.scale_half_window
    if cfg.use_speed and inp.speed is not None and len(inp.speed):
        v = speed_at(inp.speed, inp.t_ns)
        ref = np.full(n, np.nan)
        ref[1:] = 0.5 * (v[1:] + v[:-1]) * dt
        ratio = np.where((steps > 1e-6) & (ref > 0.05), ref / np.where(steps > 0, steps, 1), np.nan)
        s = robust_smooth(ratio, hw, causal)
        if np.isfinite(s).any():
            return _fill(s), "speed"
    if cfg.use_camera_height and inp.camera_height_m:
        h = inp.road_height_causal if causal else inp.road_height
        if h is not None and np.isfinite(h).sum() >= 3:
            hs = robust_smooth(h, hw, causal)
            s = inp.camera_height_m / hs
            if np.isfinite(s).any():
                return _fill(s), "camera_height"
    if cfg.use_gps and inp.gps is not None and len(inp.gps) >= 2:
        g = inp.gps
        ok = np.isfinite(g.lat) & np.isfinite(g.lon)
        if ok.sum() >= 2:
            en = latlon_to_enu(g.lat[ok], g.lon[ok], g.lat[ok][0], g.lon[ok][0])
            idx = np.clip(np.searchsorted(inp.t_ns, g.t_ns[ok]), 0, n - 1)
            ratios = []
            for a in range(len(idx)):
                for b in range(a + 1, len(idx)):
                    d_gps = np.linalg.norm(en[b] - en[a])
                    d_vo = np.linalg.norm(poses[idx[b], :3, 3] - poses[idx[a], :3, 3])
                    if d_gps > 20 and d_vo > 1e-6:
                        ratios.append(d_gps / d_vo)
                        break
            if ratios:
                return np.full(n, float(np.median(ratios))), "gps"
    counts["scale_unknown"] = 1
    return np.ones(n), "none"


def _fill(s: np.ndarray) -> np.ndarray:
    """Fill NaN by the nearest finite value (forward, then backward)."""
    s = s.copy()
    idx = np.flatnonzero(np.isfinite(s))
    if len(idx) == 0:
        return np.ones_like(s)
    for i in range(len(s)):
        if not np.isfinite(s[i]):
            j = idx[np.argmin(np.abs(idx - i))]
            s[i] = s[j]
    return s


# ------------------------------------------------------------------ graph


class _Builder:
    """Creates the factors of frame k (shared by the batch and the incremental solve)."""

    def __init__(self, inp: PoseGraphInputs, cfg: PoseGraphConfig, causal: bool, counts: dict):
        import gtsam

        self.g = gtsam
        self.inp, self.cfg, self.causal, self.counts = inp, cfg, causal, counts
        n = len(inp.t_ns)
        self.n = n
        h = inp.camera_height_m if inp.camera_height_m else 1.5
        p = inp.camera_pitch_rad if inp.camera_pitch_rad is not None else 0.0
        self.T_bc = body_from_camera(h, p)
        self.T_cb = inv(self.T_bc)
        self.has_vo = cfg.use_vo and inp.vo_poses is not None
        if self.has_vo:
            self.scale, self.scale_source = vo_scale(inp, cfg, causal, counts)
        else:
            self.scale, self.scale_source = np.full(n, np.nan), "none"
        self.imu = clean_imu(inp.imu, counts) if (cfg.use_imu and inp.imu is not None and len(inp.imu)) else None
        self.v = speed_at(inp.speed, inp.t_ns) if (cfg.use_speed and inp.speed is not None and len(inp.speed)) else None
        self.gps_by_frame = self._gps_by_frame()
        self.extra_by_frame: dict[int, list] = {}
        if cfg.use_extra:
            for k, k2, T, sig in inp.extra:
                self.extra_by_frame.setdefault(max(k, k2), []).append((k, k2, T, sig))
        self.informed = np.zeros(n, bool)
        self.informed[0] = True
        self._gyro_cache: dict[int, np.ndarray | None] = {}
        self._vo_steps: np.ndarray | None = None  # frames k whose VO step k-1 → k is usable

    def X(self, k):
        return self.g.symbol("x", k)

    def _gps_by_frame(self) -> dict[int, list]:
        out: dict[int, list] = {}
        inp, cfg = self.inp, self.cfg
        self.origin = None
        if not (cfg.use_gps and inp.gps is not None and len(inp.gps)):
            return out
        g = inp.gps
        ok = np.isfinite(g.lat) & np.isfinite(g.lon)
        self.counts["gps_fixes"] = int(ok.sum())
        self.counts["gps_missing"] = int((~ok).sum())
        if ok.sum() == 0:
            return out
        lat0, lon0 = float(g.lat[ok][0]), float(g.lon[ok][0])
        self.origin = (lat0, lon0)
        en = latlon_to_enu(g.lat, g.lon, lat0, lon0)
        alt = np.where(np.isfinite(g.alt), g.alt - (g.alt[ok][0] if np.isfinite(g.alt[ok][0]) else 0.0), np.nan)
        acc = np.where(np.isfinite(g.accuracy) & (g.accuracy > 0), g.accuracy, cfg.gps_sigma_m)
        period = np.median(np.diff(inp.t_ns)) if self.n > 1 else 1e8
        jumps = gps_jumps(g.t_ns, en, ok, cfg.gps_gate_m)
        self.counts["gps_rejected_jumps"] = int(jumps.sum())
        if jumps.any():
            log.warning("GPS: rejected %d fixes inconsistent with their neighbours (jumps)", int(jumps.sum()))
        for j in np.flatnonzero(ok & ~jumps):
            k = int(np.argmin(np.abs(inp.t_ns - g.t_ns[j])))
            if abs(int(inp.t_ns[k]) - int(g.t_ns[j])) > period:
                continue
            dt = (int(g.t_ns[j]) - int(inp.t_ns[k])) / 1e9
            out.setdefault(k, []).append((en[j], alt[j], acc[j], dt))
        return out

    def relative_vo(self, k: int) -> np.ndarray | None:
        """Body-frame relative pose k-1 → k from VO (metric), or None if not usable."""
        inp = self.inp
        if not self.has_vo:
            return None
        valid = inp.vo_valid
        if valid is not None and not (valid[k] and valid[k - 1]):
            return None
        P = inp.vo_causal if self.causal else inp.vo_poses
        rel = inv(P[k - 1]) @ P[k]
        rel[:3, 3] *= self.scale[k]
        return self.T_bc @ rel @ self.T_cb

    def factors(self, k: int, estimate) -> list:
        """Factors that connect frame k to earlier frames (k >= 1), plus its unary factors."""
        g, cfg, inp = self.g, self.cfg, self.inp
        fs = []
        dt = (int(inp.t_ns[k]) - int(inp.t_ns[k - 1])) / 1e9 if k > 0 else 0.0
        motion = False
        if k > 0:
            rel = self.relative_vo(k)
            if rel is not None:
                step = float(np.linalg.norm(rel[:3, 3]))
                ts = max(cfg.vo_trans_sigma_min_m, cfg.vo_trans_sigma_rel * step)
                aided = bool(self.gps_by_frame) or self.v is not None
                fwd_rel = cfg.vo_forward_sigma_rel_aided if aided else cfg.vo_forward_sigma_rel_height
                tf = max(cfg.vo_trans_sigma_min_m, fwd_rel * step)
                rs = np.radians(cfg.vo_rot_sigma_deg)
                dR = self._gyro(k)
                if dR is not None and cfg.vo_gyro_gate_deg > 0:
                    ang = np.degrees(np.arccos(np.clip((np.trace(dR.T @ rel[:3, :3]) - 1) / 2, -1, 1)))
                    if ang > cfg.vo_gyro_gate_deg:
                        rs, ts, tf = 1e2, ts * cfg.vo_outlier_sigma_factor, tf * cfg.vo_outlier_sigma_factor
                        self.counts["vo_gyro_outliers"] = self.counts.get("vo_gyro_outliers", 0) + 1
                # body x is the direction of travel: loose along it, tight across it
                fs.append(g.BetweenFactorPose3(self.X(k - 1), self.X(k), g.Pose3(rel),
                                               g.noiseModel.Diagonal.Sigmas(np.array([rs, rs, rs, tf, ts, ts]))))
                motion = True
                self.counts["vo_factors"] = self.counts.get("vo_factors", 0) + 1
            if self.imu is not None:
                dR = self._gyro(k)
                if dR is not None:
                    rs = cfg.gyro_noise * np.sqrt(max(dt, 1e-3)) + cfg.gyro_bias_sigma * dt
                    T = np.eye(4)
                    T[:3, :3] = dR
                    fs.append(g.BetweenFactorPose3(self.X(k - 1), self.X(k), g.Pose3(T),
                                                   g.noiseModel.Diagonal.Sigmas(np.array([rs, rs, rs, 1e3, 1e3, 1e3]))))
                    self.counts["imu_factors"] = self.counts.get("imu_factors", 0) + 1
            if self.v is not None and np.isfinite(self.v[k]) and np.isfinite(self.v[k - 1]):
                d = 0.5 * (self.v[k] + self.v[k - 1]) * dt
                T = np.eye(4)
                T[0, 3] = d
                sig = np.array([1e2, 1e2, 1e2, cfg.speed_sigma_mps * dt + 0.005, cfg.slip_sigma_m, cfg.slip_sigma_m])
                fs.append(g.BetweenFactorPose3(self.X(k - 1), self.X(k), g.Pose3(T), g.noiseModel.Diagonal.Sigmas(sig)))
                motion = True
                self.counts["speed_factors"] = self.counts.get("speed_factors", 0) + 1
            for k0, k2, T, sig in self.extra_by_frame.get(k, []):
                fs.append(g.BetweenFactorPose3(self.X(k0), self.X(k2), g.Pose3(T),
                                               g.noiseModel.Diagonal.Sigmas(np.asarray(sig, np.float64))))
                motion = True
                self.counts["extra_factors"] = self.counts.get("extra_factors", 0) + 1
        # GPS
        for en, alt, acc, gdt in self.gps_by_frame.get(k, []):
            pred = estimate(k)
            z = alt if np.isfinite(alt) else (pred[2, 3] if pred is not None else 0.0)
            vz = cfg.gps_vertical_factor * acc if np.isfinite(alt) else 1e3
            sig = np.array([acc, acc, vz]) + abs(gdt) * 15.0  # time offset at up to 15 m/s
            noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Huber.Create(cfg.gps_huber_k),
                                               g.noiseModel.Diagonal.Sigmas(sig))
            fs.append(g.GPSFactor(self.X(k), np.array([en[0], en[1], z]), noise))
            motion = True
            self.counts["gps_factors"] = self.counts.get("gps_factors", 0) + 1
        # gravity / road plane
        pred = estimate(k)
        if pred is not None:
            up_sigma = None
            if self.imu is not None:
                up_sigma = np.radians(cfg.gravity_sigma_deg)
            elif cfg.use_upright_prior:
                up_sigma = np.radians(cfg.upright_sigma_deg)
            if up_sigma is not None:
                T = np.eye(4)
                T[:3, :3] = rot_z(yaw_of(pred[:3, :3]))
                T[:3, 3] = pred[:3, 3]
                if self.imu is not None:
                    T[:3, :3] = T[:3, :3] @ self._gravity_tilt(k)
                fs.append(g.PriorFactorPose3(self.X(k), g.Pose3(T), g.noiseModel.Diagonal.Sigmas(
                    np.array([up_sigma, up_sigma, 1e2, 1e4, 1e4, 1e4]))))
        if k > 0 and not motion:
            # nothing measured this step: bridge with a weak constant-velocity prior
            prev = self._last_motion(k)
            rs, ts = np.radians(cfg.bridge_rot_sigma_deg), cfg.bridge_trans_sigma_m
            fs.append(g.BetweenFactorPose3(self.X(k - 1), self.X(k), g.Pose3(prev),
                                           g.noiseModel.Diagonal.Sigmas(np.array([rs, rs, rs, ts, ts, ts]))))
            self.counts["bridged_frames"] = self.counts.get("bridged_frames", 0) + 1
        else:
            self.informed[k] = True
        return fs

    def _gyro(self, k: int) -> np.ndarray | None:
        """Gyro rotation body(k-1) → body(k) (3x3), None without IMU samples (cached)."""
        if self.imu is None:
            return None
        if k not in self._gyro_cache:
            self._gyro_cache[k] = integrate_gyro(self.imu, int(self.inp.t_ns[k - 1]), int(self.inp.t_ns[k]))[0]
        return self._gyro_cache[k]

    def _gravity_tilt(self, k: int) -> np.ndarray:
        """Roll/pitch rotation from the mean accelerometer around frame k (identity if moving hard)."""
        t = self.imu.t_ns
        i0 = np.searchsorted(t, self.inp.t_ns[k] - 50_000_000)
        i1 = np.searchsorted(t, self.inp.t_ns[k] + 50_000_000)
        if i1 <= i0:
            return np.eye(3)
        a = self.imu.accel[i0:i1].mean(0)
        if abs(np.linalg.norm(a) - GRAVITY) > 0.3:  # accelerating or turning: not a gravity reading
            return np.eye(3)
        z = a / np.linalg.norm(a)  # body-frame up
        roll = np.arctan2(z[1], z[2])
        pitch = -np.arcsin(np.clip(z[0], -1, 1))
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return Ry @ Rx

    def _last_motion(self, k: int) -> np.ndarray:
        """Best guess of the body motion k-1 → k (4x4) when no sensor measures it.

        Wheel speed when known (straight ahead); else constant velocity from the
        nearest usable VO steps: the last one before k (causal), averaged with the first
        one after k in the batch solve; else no motion.
        """
        v = self.v[k - 1] if self.v is not None and np.isfinite(self.v[k - 1]) else None
        T = np.eye(4)
        if v is not None:
            T[0, 3] = v * (int(self.inp.t_ns[k]) - int(self.inp.t_ns[k - 1])) / 1e9
            return T
        if not self.has_vo:
            return T
        if self._vo_steps is None:
            self._vo_steps = np.flatnonzero([self.relative_vo(j) is not None for j in range(1, self.n)]) + 1
        steps = self._vo_steps
        i = np.searchsorted(steps, k)
        near = [int(steps[i - 1])] if i > 0 else []
        if not self.causal and i < len(steps):
            near.append(int(steps[i]))
        if not near:
            return T
        import gtsam

        xi = np.mean([gtsam.Pose3.Logmap(gtsam.Pose3(self.relative_vo(j))) for j in near], axis=0)
        return gtsam.Pose3.Expmap(xi).matrix()

    def initial(self, k: int, prev: np.ndarray | None) -> np.ndarray:
        """Initial guess of frame k from frame k-1's estimate and the best relative motion."""
        if prev is None:
            T = np.eye(4)
            if self.gps_by_frame.get(0):
                en = self.gps_by_frame[0][0][0]
                T[:2, 3] = en
            return T
        rel = self.relative_vo(k)
        if rel is None:
            rel = self._last_motion(k)
            if self.imu is not None:
                dR, _ = integrate_gyro(self.imu, int(self.inp.t_ns[k - 1]), int(self.inp.t_ns[k]))
                if dR is not None:
                    rel[:3, :3] = dR
        return prev @ rel


def _initial_heading(b: _Builder, chain: np.ndarray) -> np.ndarray:
    """Rotate/translate a dead-reckoned chain onto the GPS fixes (2-D fit) for a good start."""
    if not b.gps_by_frame:
        return chain
    ks = sorted(b.gps_by_frame)
    src = np.array([chain[k, :2, 3] for k in ks])
    dst = np.array([b.gps_by_frame[k][0][0] for k in ks])
    if len(ks) < 2 or np.linalg.norm(src[-1] - src[0]) < 5.0:
        off = dst.mean(0) - src.mean(0)
        out = chain.copy()
        out[:, :2, 3] += off
        return out
    ms, md = src.mean(0), dst.mean(0)
    H = (src - ms).T @ (dst - md)
    U, _, Vt = np.linalg.svd(H)
    R2 = Vt.T @ U.T
    if np.linalg.det(R2) < 0:
        Vt[1] *= -1
        R2 = Vt.T @ U.T
    yaw = np.arctan2(R2[1, 0], R2[0, 0])
    T = np.eye(4)
    T[:3, :3] = rot_z(yaw)
    T[:2, 3] = md - R2 @ ms
    return T @ chain


def solve(inp: PoseGraphInputs, cfg: PoseGraphConfig = PoseGraphConfig()) -> PoseGraphResult:
    """Smoothed (batch) and causal (incremental) fused poses of one recording."""
    import gtsam

    n = len(inp.t_ns)
    if n == 0:
        raise ValueError("pose graph: recording has no frames")
    counts: dict = {}
    # ---- smoothed: batch LM
    b = _Builder(inp, cfg, causal=False, counts=counts)
    chain = np.zeros((n, 4, 4))
    for k in range(n):
        chain[k] = b.initial(k, chain[k - 1] if k else None)
    chain = _initial_heading(b, chain)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior_sig = np.array([1e-3, 1e-3, 1e-3 if not b.gps_by_frame else 3.0, 1e-3, 1e-3, 1e-3])
    if b.gps_by_frame:
        prior_sig[3:5] = 1e2
    graph.add(gtsam.PriorFactorPose3(b.X(0), gtsam.Pose3(chain[0]), gtsam.noiseModel.Diagonal.Sigmas(prior_sig)))
    for k in range(n):
        values.insert(b.X(k), gtsam.Pose3(chain[k]))
        for f in b.factors(k, lambda j: chain[j]):
            graph.add(f)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    body = np.stack([result.atPose3(b.X(k)).matrix() for k in range(n)])
    counts["final_error"] = float(graph.error(result))
    counts["scale_source"] = b.scale_source
    scale = b.scale.copy()
    informed = b.informed.copy()
    # ---- causal: iSAM2, frame by frame
    bc = _Builder(inp, cfg, causal=True, counts={})
    isam = gtsam.ISAM2()
    causal = np.zeros((n, 4, 4))
    est: dict[int, np.ndarray] = {}
    heading_fixed = not bool(bc.gps_by_frame)
    t_s = inp.t_ns.astype(np.float64) / 1e9
    win_start = np.searchsorted(t_s, t_s - cfg.causal_window_s - 1e-9).astype(np.int64)
    # the soft anchor of a frame the graph cannot determine yet: 0.5 rad, 50 m (a prediction, not a measurement)
    loose_prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.5, 0.5, 0.5, 50.0, 50.0, 50.0]))
    windows: list[np.ndarray] = []
    held = gtsam.NonlinearFactorGraph()  # every factor inside the ISAM2, to rebuild it after a failed update
    for k in range(n):
        g2 = gtsam.NonlinearFactorGraph()
        v2 = gtsam.Values()
        guess = bc.initial(k, est.get(k - 1))
        if k == 0:
            g2.add(gtsam.PriorFactorPose3(bc.X(0), gtsam.Pose3(guess), gtsam.noiseModel.Diagonal.Sigmas(prior_sig)))
        v2.insert(bc.X(k), gtsam.Pose3(guess))
        for f in bc.factors(k, lambda j, guess=guess, k=k: est.get(j, guess) if j < k else guess):
            g2.add(f)
        try:
            try:
                isam.update(g2, v2)
            except RuntimeError:
                # underdetermined (e.g. no VO factor for this frame yet). A failed update leaves
                # the new factors and values half inside the ISAM2 (a retry on it fails with
                # 'key already exists' and so does every later frame), so the graph is rebuilt
                # from every factor so far, with the new pose anchored softly at its prediction
                # so that it enters the graph and later factors can use it
                g2.add(gtsam.PriorFactorPose3(bc.X(k), gtsam.Pose3(guess), loose_prior))
                isam = _rebuilt_isam2(gtsam, held, g2, est, v2, bc.X)
                counts["causal_soft_anchored"] = counts.get("causal_soft_anchored", 0) + 1
            cur = isam.calculateEstimate()
            pose_k = cur.atPose3(bc.X(k)).matrix()
            seen = np.stack([cur.atPose3(bc.X(j)).translation() if cur.exists(bc.X(j)) else est[j][:3, 3]
                             for j in range(int(win_start[k]), k + 1)])
            held.push_back(g2)
        except RuntimeError as e:  # still indeterminate: keep the prediction, held by a firm prior alone
            log.warning("causal pose graph: update at frame %d failed (%s); keeping the prediction", k, e)
            counts["causal_failed_updates"] = counts.get("causal_failed_updates", 0) + 1
            pose_k = guess
            seen = np.stack([est[j][:3, 3] for j in range(int(win_start[k]), k)] + [guess[:3, 3]])
            g2 = gtsam.NonlinearFactorGraph()
            g2.add(gtsam.PriorFactorPose3(bc.X(k), gtsam.Pose3(guess), gtsam.noiseModel.Diagonal.Sigmas(prior_sig)))
            isam = _rebuilt_isam2(gtsam, held, g2, est, v2, bc.X)
            held.push_back(g2)
            cur = isam.calculateEstimate()
        est[k] = pose_k
        causal[k] = pose_k
        windows.append(np.asarray(seen, np.float64).reshape(-1, 3))
        if not heading_fixed and len([j for j in bc.gps_by_frame if j <= k]) >= 2:
            # once the heading is observable, later predictions start from the updated estimates
            heading_fixed = True
            for j in range(k + 1):
                if cur.exists(bc.X(j)):  # a frame whose update failed is not in the graph
                    est[j] = cur.atPose3(bc.X(j)).matrix()
    counts.update({f"causal_{k}": v for k, v in bc.counts.items() if k.endswith("rejected_jumps")})
    flags = np.where(informed, PG_OK, PG_DEAD_RECKONING).astype(np.int8)
    bad = ~np.isfinite(body).all((1, 2))
    if bad.any():
        counts["diverged_frames"] = int(bad.sum())
        log.error("pose graph: %d frames with non-finite poses", int(bad.sum()))
        body[bad] = np.eye(4)
        flags[bad] = PG_DIVERGED
    T_bc = b.T_bc
    camera = body @ T_bc
    camera_causal = causal @ T_bc
    speed, yaw_rate = kinematics(body, inp.t_ns)
    counts["flagged_frames"] = int((flags != PG_OK).sum())
    return PoseGraphResult(body=body, camera=camera, body_causal=causal, camera_causal=camera_causal,
                           speed_mps=speed, yaw_rate=yaw_rate, flags=flags, scale=scale,
                           origin_latlon=b.origin, counts=counts, causal_window_start=win_start,
                           causal_window=windows)


def _rebuilt_isam2(gtsam, held, new_factors, est: dict[int, np.ndarray], new_values, key):
    """A fresh ISAM2 holding ``held`` and ``new_factors``, linearised at the causal estimates
    ``est`` (frame -> 4x4 pose) and ``new_values``; a RuntimeError when still indeterminate."""
    isam = gtsam.ISAM2()
    values = gtsam.Values()
    for j, pose in est.items():
        values.insert(key(j), gtsam.Pose3(pose))
    values.insert(new_values)
    graph = gtsam.NonlinearFactorGraph()
    graph.push_back(held)
    graph.push_back(new_factors)
    isam.update(graph, values)
    return isam


def kinematics(body: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and yaw rate (rad/s) per frame by central differences of body poses."""
    n = len(body)
    t = t_ns.astype(np.float64) / 1e9
    if n < 2:
        return np.zeros(n), np.zeros(n)
    p = body[:, :3, 3]
    yaw = np.unwrap(np.array([yaw_of(R) for R in body[:, :3, :3]]))
    lo = np.clip(np.arange(n) - 1, 0, n - 1)
    hi = np.clip(np.arange(n) + 1, 0, n - 1)
    dt = np.maximum(t[hi] - t[lo], 1e-9)
    speed = np.linalg.norm(p[hi] - p[lo], axis=1) / dt
    yaw_rate = (yaw[hi] - yaw[lo]) / dt
    return speed, yaw_rate
