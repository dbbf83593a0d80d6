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
from dataclasses import dataclass

import numpy as np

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


def _speed_plan(cfg: WorldConfig, road: Road, rng: np.random.Generator) -> np.ndarray:
    """Target speed (m/s) per centreline sample: random stretches, capped in curves and
    ramped down ahead of them with A_BRAKE."""
    n = road.s.shape[0]
    v = np.empty(n)
    i = 0
    while i < n:
        span = int(rng.uniform(40.0, 120.0) / DS)
        v[i:i + span] = np.clip(cfg.cruise_speed_mps * rng.uniform(0.5, 1.6), 1.5,
                                cfg.max_speed_mps)
        i += span
    win = int(20.0 / DS) | 1
    v = np.convolve(np.pad(v, win // 2, mode="edge"), np.ones(win) / win, mode="valid")
    kappa = np.abs(road.curvature)
    v = np.minimum(v, np.sqrt(A_LAT / np.maximum(kappa, 1e-6)))
    for j in range(n - 2, -1, -1):  # brake ahead of slow stretches
        v[j] = min(v[j], math.sqrt(v[j + 1] ** 2 + 2 * A_BRAKE * DS))
    return v


def simulate_ego(cfg: WorldConfig, road: Road, rng: np.random.Generator,
                 extra_s: float = 1.0) -> EgoTrack:
    """Drive the road with pure-pursuit steering and a speed plan with stops.

    Integrated at the IMU rate from the first frame time until ``extra_s`` seconds after
    the last one. The lateral offset from the centreline wanders (no lane discipline)
    but keeps the car on the left half-ish of the road.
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
    px, py = road.to_world(road.s, off)
    v_plan = _speed_plan(cfg, road, rng)

    # stops: arc lengths along the expected drive, only when there is time for them
    n_stops = min(cfg.stops, int(cfg.duration_s // 9.0))
    expected = cfg.duration_s * cfg.cruise_speed_mps * 0.6
    stops = sorted((EGO_START_S + expected * rng.uniform(0.15, 0.9, n_stops)).tolist())
    holds = rng.uniform(1.5, 4.0, n_stops).tolist()

    x = np.empty(k_total + 1)
    y = np.empty(k_total + 1)
    psi = np.empty(k_total + 1)
    v = np.empty(k_total + 1)
    a = np.empty(k_total)
    om = np.empty(k_total)
    st = np.empty(k_total)
    i0 = int(EGO_START_S / DS)
    x[0], y[0] = px[i0], py[i0]
    psi[0] = math.atan2(py[i0 + 1] - py[i0 - 1], px[i0 + 1] - px[i0 - 1])
    v[0] = float(v_plan[i0]) * 0.8
    delta = 0.0
    idx = i0
    stop_i, hold_left = 0, 0.0
    n_path = px.shape[0]
    for k in range(k_total):
        # nearest path sample, searched forward from the last one
        lo, hi = idx, min(idx + 40, n_path - 1)
        seg = (px[lo:hi + 1] - x[k]) ** 2 + (py[lo:hi + 1] - y[k]) ** 2
        idx = lo + int(np.argmin(seg))
        s_now = road.s[idx]
        # steering: pure pursuit on the rear axle
        look = float(np.clip(2.5 + 0.6 * v[k], 4.0, 14.0))
        j = min(idx + int(look / DS), n_path - 1)
        dxp, dyp = px[j] - x[k], py[j] - y[k]
        alpha = math.atan2(dyp, dxp) - psi[k]
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        target = math.atan2(2.0 * L * math.sin(alpha), max(math.hypot(dxp, dyp), 1e-3))
        target = float(np.clip(target, -cfg.max_steer_rad, cfg.max_steer_rad))
        delta += float(np.clip(target - delta, -0.8 * dt, 0.8 * dt))
        # speed: plan, stop constraint, hold
        v_t = float(v_plan[idx])
        if stop_i < len(stops):
            gap = stops[stop_i] - s_now
            if hold_left > 0:
                v_t = 0.0
                hold_left -= dt
                if hold_left <= 0:
                    stop_i += 1
            elif gap < 0.6 or v[k] < 0.05 and gap < 3.0:
                v_t = 0.0
                if v[k] == 0.0:
                    hold_left = holds[stop_i]
            else:
                v_t = min(v_t, math.sqrt(2 * A_BRAKE * max(gap - 0.5, 0.0)))
        acc = float(np.clip(1.2 * (v_t - v[k]), -4.0, A_ACCEL))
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
    return EgoTrack(t0_ns=t0_ns, dt_ns=dt_ns, x=x, y=y, psi=psi, v=v, a=a, omega=om, steer=st,
                    camera_height=cfg.camera_height_m, camera_pitch=cfg.camera_pitch_rad)
