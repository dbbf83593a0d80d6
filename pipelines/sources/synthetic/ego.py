"""The ego vehicle: a kinematic bicycle driven along the road, integrated at the IMU rate.

Model (reference point = rear-axle centre on the road, the body origin; body frame
x forward, y left, z up). Over each IMU step ``k`` of length ``dt`` the controls are
held: longitudinal acceleration ``a_k`` and steering angle ``delta_k``. The yaw rate
is constant over the step, ``omega_k = v_mid tan(delta_k) / L`` with
``v_mid = v_k + a_k dt / 2``; the speed is linear, ``v(t) = v_k + a_k (t - t_k)``.
The position follows in closed form (:func:`arc_increment`)::

    p(t_k + tau) = p_k + Re/Im[ e^{i psi_k} (v_k E1(omega_k, tau) + a_k E2(omega_k, tau)) ]
    E1 = int_0^tau e^{i omega u} du,   E2 = int_0^tau u e^{i omega u} du
    psi(t_k + tau) = psi_k + omega_k tau

So the clean IMU (gyro z = omega_k, accel x = a_k, accel y = v(t) omega_k, accel z = g)
and the speed ``v(t)`` reproduce the poses exactly when integrated with these formulas.

The camera sits ``camera_height_m`` above the body origin, pitched down by
``camera_pitch_rad``; GPS is the camera's (the phone's) position.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

import numpy as np

from pipelines.sources.synthetic.causes import (
    CAUSE_ID,
    CAUSE_VEHICLES,
    POTHOLE_SPEED_MPS,
    SWERVE_CLEARANCE_M,
    CauseTrack,
    Crossing,
    ParkedInPath,
    StandingVehicle,
    pothole_samples,
)
from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.road import DS, EGO_START_S, Road

GRAVITY = 9.80665  # m/s^2
EGO_LENGTH_FRONT = 3.4  # body extends this far ahead of the rear axle, metres
EGO_LENGTH_REAR = 1.0
EGO_HALF_WIDTH = 0.9
A_ACCEL = 2.0  # m/s^2, comfortable acceleration
A_BRAKE = 1.8  # m/s^2, planned deceleration
A_LAT = 2.2  # m/s^2, lateral acceleration the speed plan allows in curves


def arc_increment(v: np.ndarray, a: np.ndarray, psi: np.ndarray, omega: np.ndarray,
                  tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar displacement ``(dx, dy)`` after ``tau`` seconds with speed ``v + a t``,
    heading ``psi + omega t`` (all arrays broadcast; float64, metres)."""
    v, a, psi, omega, tau = (np.asarray(q, dtype=np.float64) for q in (v, a, psi, omega, tau))
    x = omega * tau
    ix = 1j * x
    small = np.abs(x) < 0.5
    # series (exact to rounding for |x| < 0.5 with 18 terms)
    e1s = np.zeros(np.broadcast(x).shape, dtype=np.complex128)
    e2s = np.zeros_like(e1s)
    term = np.ones_like(e1s)  # (ix)^n / n!
    for n in range(18):
        e1s = e1s + term / (n + 1)
        e2s = e2s + term / (n + 2)
        term = term * ix / (n + 1)
    e1s, e2s = e1s * tau, e2s * tau * tau
    # closed form for the rest
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(small, 1.0, omega)
        ew = np.exp(1j * w * tau)
        e1c = (ew - 1.0) / (1j * w)
        e2c = tau * ew / (1j * w) + (ew - 1.0) / (w * w)
    e1 = np.where(small, e1s, e1c)
    e2 = np.where(small, e2s, e2c)
    z = np.exp(1j * psi) * (v * e1 + a * e2)
    return z.real, z.imag


def _arc_increment_scalar(v: float, a: float, psi: float, omega: float,
                          tau: float) -> tuple[float, float]:
    """:func:`arc_increment` for Python floats (the inner loop of :func:`simulate_ego`)."""
    x = omega * tau
    if abs(x) < 0.5:
        e1 = e2 = 0j
        term = 1 + 0j
        for n in range(18):
            e1 += term / (n + 1)
            e2 += term / (n + 2)
            term *= 1j * x / (n + 1)
        e1, e2 = e1 * tau, e2 * tau * tau
    else:
        ew = cmath.exp(1j * x)
        e1 = (ew - 1.0) / (1j * omega)
        e2 = tau * ew / (1j * omega) + (ew - 1.0) / (omega * omega)
    z = cmath.exp(1j * psi) * (v * e1 + a * e2)
    return z.real, z.imag


@dataclass
class EgoTrack:
    """Ego states at the IMU ticks ``t0_ns + k dt_ns``, k = 0..K, and the held controls.

    ``x, y, psi, v``: (K+1,) metres, rad, m/s; ``a, omega, steer``: (K,) per step.
    """

    t0_ns: int
    dt_ns: int
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    a: np.ndarray
    omega: np.ndarray
    steer: np.ndarray
    camera_height: float
    camera_pitch: float
    cause: np.ndarray | None = None  # (K,) uint8 ids into causes.CAUSES, per step
    cause_event: np.ndarray | None = None  # (K,) int16 index into ``causes``, -1 = none
    causes: list[CauseTrack] = field(default_factory=list)  # agents that cause events

    @property
    def n_steps(self) -> int:
        return int(self.a.shape[0])

    @property
    def t_ns(self) -> np.ndarray:
        return self.t0_ns + np.arange(self.n_steps + 1, dtype=np.int64) * self.dt_ns

    def _step(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_ns, dtype=np.int64)
        k = np.clip((t - self.t0_ns) // self.dt_ns, 0, self.n_steps - 1)
        tau = (t - (self.t0_ns + k * self.dt_ns)).astype(np.float64) * 1e-9
        return k, tau

    def steps_at(self, t_ns: np.ndarray) -> np.ndarray:
        """Indices of the IMU steps (the tick grid every track is on) that times ``t_ns``
        (ns) fall in."""
        return self._step(t_ns)[0]

    def causes_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cause ids and event indices (-1 = none) of the IMU steps that times ``t_ns``
        (ns) fall in."""
        k = self.steps_at(t_ns)
        return self.cause[k], self.cause_event[k]

    def state_at(self, t_ns: np.ndarray) -> dict[str, np.ndarray]:
        """Body state at arbitrary times (ns): x, y, psi, v, a, omega (arrays like t_ns)."""
        k, tau = self._step(t_ns)
        dx, dy = arc_increment(self.v[k], self.a[k], self.psi[k], self.omega[k], tau)
        return {
            "x": self.x[k] + dx,
            "y": self.y[k] + dy,
            "psi": self.psi[k] + self.omega[k] * tau,
            "v": self.v[k] + self.a[k] * tau,
            "a": self.a[k],
            "omega": self.omega[k],
        }

    def camera_poses(self, t_ns: np.ndarray) -> np.ndarray:
        """Camera-to-world poses (N, 3, 4) at times ``t_ns`` (OpenCV camera axes)."""
        st = self.state_at(np.atleast_1d(t_ns))
        return camera_pose(st["x"], st["y"], st["psi"], self.camera_height, self.camera_pitch)


def body_to_camera_rotation(pitch: float) -> np.ndarray:
    """R_body_cam: columns are the camera axes (x right, y down, z forward) in the body
    frame (x forward, y left, z up) for a camera pitched down by ``pitch``."""
    c, s = math.cos(pitch), math.sin(pitch)
    xc = np.array([0.0, -1.0, 0.0])
    zc = np.array([c, 0.0, -s])
    yc = np.cross(zc, xc)
    return np.stack([xc, yc, zc], axis=1)


def camera_pose(x: np.ndarray, y: np.ndarray, psi: np.ndarray, height: float,
                pitch: float) -> np.ndarray:
    """(N, 3, 4) camera-to-world poses for body positions/headings (N,)."""
    x, y, psi = np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(psi)
    n = x.shape[0]
    c, s = np.cos(psi), np.sin(psi)
    rz = np.zeros((n, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    out = np.zeros((n, 3, 4))
    out[:, :, :3] = rz @ body_to_camera_rotation(pitch)
    out[:, 0, 3], out[:, 1, 3], out[:, 2, 3] = x, y, height
    return out


def curve_speed_cap(curvature: np.ndarray, a_lat: float = A_LAT) -> np.ndarray:
    """Speed (m/s) per sample of ``curvature`` (1/m) at which the lateral acceleration is
    ``a_lat`` (m/s^2)."""
    return np.sqrt(a_lat / np.maximum(np.abs(curvature), 1e-6))


def _nearly_straight(road: Road, lo: float, hi: float, max_curvature: float) -> bool:
    """|curvature| < ``max_curvature`` (1/m) over arc lengths (lo, hi) metres."""
    near = (road.s > lo) & (road.s < hi)
    return bool((np.abs(road.curvature[near]) < max_curvature).all())


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _speed_plan(cfg: WorldConfig, road: Road, rng: np.random.Generator, off: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Target speed (m/s) and its cause id per centreline sample.

    One cruise speed per recording; rare stretches at another speed with no visible
    cause (``random_speed_changes`` per minute); capped in bends by lateral
    acceleration and over potholes on the ego's line; braking (A_BRAKE) ahead of every
    slower stretch, which inherits that stretch's cause.
    """
    n = road.s.shape[0]
    base = float(np.clip(cfg.cruise_speed_mps * rng.uniform(0.85, 1.15), 1.5, cfg.max_speed_mps))
    v = np.full(n, base)
    expected = cfg.duration_s * cfg.cruise_speed_mps * 0.6
    for _ in range(int(rng.poisson(cfg.random_speed_changes * cfg.duration_s / 60.0))):
        i = int((EGO_START_S + expected * rng.uniform(0.0, 1.0)) / DS)
        span = int(rng.uniform(20.0, 60.0) / DS)
        v[i:i + span] = np.clip(base * rng.uniform(0.55, 1.45), 1.5, cfg.max_speed_mps)
    win = int(20.0 / DS) | 1
    v = np.convolve(np.pad(v, win // 2, mode="edge"), np.ones(win) / win, mode="valid")
    cause = np.where(np.abs(v - base) > 0.05, CAUSE_ID["unexplained"], CAUSE_ID["free"])
    for cap, name in ((curve_speed_cap(road.curvature), "bend"),
                      (np.where(pothole_samples(road, off, cfg.pothole_density),
                                POTHOLE_SPEED_MPS, np.inf), "pothole")):
        binding = cap < v
        v = np.where(binding, cap, v)
        cause = np.where(binding, CAUSE_ID[name], cause)
    for j in range(n - 2, -1, -1):  # brake ahead of slow stretches
        ramp = math.sqrt(v[j + 1] ** 2 + 2 * A_BRAKE * DS)
        if ramp < v[j]:
            v[j], cause[j] = ramp, cause[j + 1]
    return v, cause


def _plan_stops(road: Road, rng: np.random.Generator, n: int, expected: float) -> list[float]:
    """Arc lengths (m) of the ``n`` stops, sorted: on the expected drive, 40 m or more
    apart, where the road is nearly straight over the 35 m before them (so the camera
    sees what stops the ego, not a facade around a bend)."""
    out: list[float] = []
    for _ in range(n):
        for _try in range(30):
            s_at = EGO_START_S + expected * rng.uniform(0.25, 0.9)
            if _nearly_straight(road, s_at - 35.0, s_at + 5.0, 0.03) and all(abs(s_at - o) > 40.0 for o in out):
                out.append(float(s_at))
                break
    return sorted(out)


def _plan_swerves(cfg: WorldConfig, road: Road, rng: np.random.Generator, off: np.ndarray,
                  avoid_s: list[float]) -> tuple[np.ndarray, np.ndarray, list[ParkedInPath]]:
    """Vehicles parked on the ego's line and the line bent around them.

    Returns the new offset (n,), per sample the index of the vehicle being passed (n,)
    (-1 = none) and the vehicles. Each
    stands where the road is nearly straight, 35 m or more from ``avoid_s`` (the stops),
    covering the planned line; the line moves to pass it with SWERVE_CLEARANCE_M,
    easing in over 14 m before it and out over 12 m after.
    """
    n_sw = min(cfg.swerves, int(cfg.duration_s // 8.0))
    expected = cfg.duration_s * cfg.cruise_speed_mps * 0.6
    w = road.width
    which = np.full(off.shape, -1, np.int16)
    parked: list[ParkedInPath] = []
    for _ in range(n_sw):
        kind = "car" if rng.uniform() < 0.6 else "auto"
        hl, hw = CAUSE_VEHICLES[kind]
        for _try in range(20):
            sp = EGO_START_S + expected * rng.uniform(0.2, 0.9)
            if _nearly_straight(road, sp - 15.0, sp + 15.0, 0.04) and all(abs(sp - a) > 35.0 for a in avoid_s):
                break
        else:
            continue
        avoid_s.append(sp)
        i = int(round(sp / DS))
        d_obs = float(min(off[i] + 0.4 + 0.3 * hw, w[i] / 2 - hw - 0.1))
        target = d_obs - hw - EGO_HALF_WIDTH - SWERVE_CLEARANCE_M
        ramp_in = _smoothstep((road.s - (sp - hl - 20.0)) / 14.0)
        ramp_out = 1.0 - _smoothstep((road.s - (sp + hl + 3.0)) / 12.0)
        wgt = np.minimum(ramp_in, ramp_out)
        new = np.maximum(off + wgt * (np.minimum(off, target) - off), -w / 2 + 1.4)
        which[(wgt > 0) & (off - new > 0.2)] = len(parked)
        off = new
        parked.append(ParkedInPath(kind, sp, d_obs))
    return off, which, parked


def simulate_ego(cfg: WorldConfig, road: Road, rng: np.random.Generator,
                 extra_s: float = 1.0) -> EgoTrack:
    """Drive the road with pure-pursuit steering and a speed plan that reacts to causes.

    Integrated at the IMU rate from the first frame time until ``extra_s`` seconds after
    the last one. The lateral offset from the centreline wanders (no lane discipline)
    but keeps the car on the left half-ish of the road, and bends around vehicles parked
    on it. Each stop has a visible cause (a pedestrian crossing ahead or a vehicle
    standing ahead, see :mod:`~pipelines.sources.synthetic.causes`); the cause in force
    at every step is recorded in :attr:`EgoTrack.cause`.
    """
    dt_ns = cfg.imu_dt_ns
    dt = dt_ns * 1e-9
    t0_ns = cfg.start_time_ms * 1_000_000
    k_total = int(math.ceil((cfg.duration_s + extra_s) / dt))
    L = cfg.wheelbase_m

    # path the ego follows: centreline + wandering offset
    w = road.width
    phase = rng.uniform(0, 2 * math.pi, 2)
    off = 0.2 * w + 0.5 * np.sin(2 * math.pi * road.s / rng.uniform(90, 160) + phase[0]) \
        + 0.35 * np.sin(2 * math.pi * road.s / rng.uniform(25, 45) + phase[1])
    off = np.clip(off, -w / 2 + 1.4, w / 2 - 1.4)

    # stops, each with a cause: where it will be (arc length), what it is
    n_stops = min(cfg.stops, int(cfg.duration_s // 9.0))
    expected = cfg.duration_s * cfg.cruise_speed_mps * 0.6
    stop_s = _plan_stops(road, rng, n_stops, expected)
    off, swerving, parked = _plan_swerves(cfg, road, rng, off, list(stop_s))
    px, py = road.to_world(road.s, off)
    v_plan, plan_cause = _speed_plan(cfg, road, rng, off)
    v_cap_road = curve_speed_cap(road.curvature)
    events: list = []
    for s_at in stop_s:
        i = int(round(s_at / DS))
        if rng.uniform() < 0.5:
            # mostly from the far (right) kerb, so they are in the ego's way when it arrives
            side = 1.0 if rng.uniform() < 0.3 else -1.0
            d0 = side * (float(w[i]) / 2 + 0.6)
            events.append(Crossing(s=s_at, d0=d0, d1=-d0, speed=float(rng.uniform(0.9, 1.3)),
                                   ego_d=float(off[i]), ego_half_width=EGO_HALF_WIDTH))
        else:
            kind = "car" if rng.uniform() < 0.6 else "auto"
            events.append(StandingVehicle(kind=kind, s_rear=s_at, hold_s=float(rng.uniform(1.0, 3.0)),
                                          cruise=float(v_plan[i] * rng.uniform(0.8, 1.3))))

    x = np.empty(k_total + 1)
    y = np.empty(k_total + 1)
    psi = np.empty(k_total + 1)
    v = np.empty(k_total + 1)
    a = np.empty(k_total)
    om = np.empty(k_total)
    st = np.empty(k_total)
    cause = np.empty(k_total, np.uint8)
    cause_event = np.full(k_total, -1, np.int16)
    i0 = int(EGO_START_S / DS)
    x[0], y[0] = px[i0], py[i0]
    psi[0] = math.atan2(py[i0 + 1] - py[i0 - 1], px[i0 + 1] - px[i0 - 1])
    v[0] = float(v_plan[i0]) * 0.8
    delta = 0.0
    idx = i0
    n_path = px.shape[0]
    for k in range(k_total):
        t = k * dt
        # nearest path sample, searched forward from the last one
        lo, hi = idx, min(idx + 40, n_path - 1)
        seg = (px[lo:hi + 1] - x[k]) ** 2 + (py[lo:hi + 1] - y[k]) ** 2
        idx = lo + int(np.argmin(seg))
        s_front = road.s[idx] + EGO_LENGTH_FRONT
        # steering: pure pursuit on the rear axle
        look = float(np.clip(2.5 + 0.6 * v[k], 4.0, 14.0))
        j = min(idx + int(look / DS), n_path - 1)
        dxp, dyp = px[j] - x[k], py[j] - y[k]
        alpha = math.atan2(dyp, dxp) - psi[k]
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        target = math.atan2(2.0 * L * math.sin(alpha), max(math.hypot(dxp, dyp), 1e-3))
        target = float(np.clip(target, -cfg.max_steer_rad, cfg.max_steer_rad))
        delta += float(np.clip(target - delta, -0.8 * dt, 0.8 * dt))
        # speed: the plan, then whatever stands or steps into the way
        v_t = float(v_plan[idx])
        c = int(plan_cause[idx])
        if swerving[idx] >= 0:
            c, cause_event[k] = CAUSE_ID["swerve"], len(events) + swerving[idx]
        swerve_event = int(cause_event[k])
        for e_i, ev in enumerate(events):
            lim = ev.limit(t, s_front, float(v[k]))
            if lim < v_t:
                v_t, cause_event[k] = lim, e_i
                c = CAUSE_ID["stop_pedestrian"] if isinstance(ev, Crossing) else \
                    CAUSE_ID["stop_vehicle" if ev.v == 0.0 else "follow"]
            if isinstance(ev, StandingVehicle):
                ev.step(t, dt, float(np.interp(ev.s_rear, road.s, v_cap_road)))
        cause[k] = c
        # a stop for something in the way tracks its braking curve closely (gain 3/s);
        # the plan's changes are gentler (1.2/s)
        stopping = cause_event[k] >= 0 and cause_event[k] != swerve_event
        gain, floor = (3.0, -6.0) if stopping else (1.2, -4.0)
        acc = float(np.clip(gain * (v_t - v[k]), floor, A_ACCEL))
        if v_t == 0.0 and v[k] < 0.3:
            acc = -v[k] / dt if v[k] <= 4.0 * dt else -4.0
        v_next = v[k] + acc * dt
        if v_next < 0.0 or (v_t == 0.0 and v_next < 1e-9):
            acc, v_next = -v[k] / dt, 0.0
        if v_next > cfg.max_speed_mps:
            acc, v_next = (cfg.max_speed_mps - v[k]) / dt, cfg.max_speed_mps
        v_mid = v[k] + acc * dt / 2
        omega = v_mid * math.tan(delta) / L
        dx, dy = _arc_increment_scalar(v[k], acc, psi[k], omega, dt)
        x[k + 1], y[k + 1] = x[k] + dx, y[k] + dy
        psi[k + 1] = psi[k] + omega * dt
        v[k + 1] = v_next
        a[k], om[k], st[k] = acc, omega, delta
    t_grid = np.arange(k_total + 1) * dt
    tracks = []
    for ev in events:
        if isinstance(ev, Crossing):
            tracks.append(CauseTrack("pedestrian", "stop_pedestrian", *ev.track(t_grid)))
        else:
            s_rear = np.asarray(ev.s_track + [ev.s_rear])
            s_c = s_rear + CAUSE_VEHICLES[ev.kind][0]
            tracks.append(CauseTrack(ev.kind, "stop_vehicle", s_c, np.interp(s_c, road.s, off)))
    for pv in parked:
        tracks.append(CauseTrack(pv.kind, "swerve", np.full(k_total + 1, pv.s),
                                 np.full(k_total + 1, pv.d), parked=True))
    return EgoTrack(t0_ns=t0_ns, dt_ns=dt_ns, x=x, y=y, psi=psi, v=v, a=a, omega=om, steer=st,
                    camera_height=cfg.camera_height_m, camera_pitch=cfg.camera_pitch_rad,
                    cause=cause, cause_event=cause_event, causes=tracks)
