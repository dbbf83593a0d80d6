"""The vehicle both controllers drive: kinematic bicycle, actuators, commands, reference paths.

Frame and units follow DESIGN.md: x forward, y left, z up, metres, radians, seconds. A
state is ``[x, y, yaw, v]`` of the **rear-axle centre** (m, m, rad, m/s) in whatever
planar frame the reference path is given in (the ego frame at the time the path was
made, or a world frame in the simulator). Controls are the road-wheel angle ``delta``
(rad, left positive) and the net longitudinal acceleration ``a`` (m/s²), held constant
over one control period (zero-order hold, like a CAN command).

Kinematic bicycle (rear-axle reference point, no slip)::

    x'   = v cos(yaw)        y' = v sin(yaw)
    yaw' = v tan(delta) / L  v' = a

The module also holds what the MPC (:mod:`models.mpc`), the pure-pursuit baseline
(:mod:`models.pure_pursuit`) and the simulator (:mod:`models.sim`) share:

- :class:`ActuatorLimits` and :func:`clip_command`: the box and rate limits every
  applied command satisfies (steering angle and rate, acceleration and jerk).
- :class:`Powertrain`: the documented map between a commanded acceleration and the
  pedals (throttle and brake in [0, 1], never both pressed), with rolling resistance
  and aerodynamic drag.
- :class:`ControlCommand`: one step's output (steering-wheel angle in rad and deg,
  throttle, brake, predicted states), identical for both controllers.
- :class:`ReferencePath` and :func:`reference_from_waypoints`: the dense reference
  (geometry by arc length, speed by time) that a path of timed waypoints implies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator

STATE_NAMES = ("x", "y", "yaw", "v")  # units: m, m, rad, m/s
NX = 4  # state size
NU = 2  # control size: road-wheel angle (rad), acceleration (m/s²)


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class VehicleParams:
    """Geometry of the car (defaults: a mid-size saloon)."""

    wheelbase_m: float = 2.84  # mid-size car (e.g. a D-segment saloon), rear to front axle
    steering_ratio: float = 13.3  # steering-wheel angle / road-wheel angle, typical of such cars

    def __post_init__(self) -> None:
        if not (self.wheelbase_m > 0 and self.steering_ratio > 0):
            raise ValueError(
                f"VehicleParams needs a positive wheelbase and steering ratio, got "
                f"wheelbase_m={self.wheelbase_m}, steering_ratio={self.steering_ratio}"
            )


def bicycle_derivative(z: np.ndarray, u: np.ndarray, wheelbase_m: float) -> np.ndarray:
    """Time derivative of the kinematic bicycle.

    Args:
        z: states ``(..., 4)`` = [x m, y m, yaw rad, v m/s].
        u: controls ``(..., 2)`` = [road-wheel angle rad, acceleration m/s²].
        wheelbase_m: wheelbase L, m.

    Returns:
        ``(..., 4)`` derivatives [m/s, m/s, rad/s, m/s²].
    """
    yaw, v = z[..., 2], z[..., 3]
    delta, a = u[..., 0], u[..., 1]
    return np.stack(
        [v * np.cos(yaw), v * np.sin(yaw), v * np.tan(delta) / wheelbase_m, a], axis=-1
    )


def bicycle_step(z: np.ndarray, u: np.ndarray, dt: float, wheelbase_m: float) -> np.ndarray:
    """One RK4 step of the bicycle with ``u`` held over ``dt`` seconds; shapes as above."""
    k1 = bicycle_derivative(z, u, wheelbase_m)
    k2 = bicycle_derivative(z + 0.5 * dt * k1, u, wheelbase_m)
    k3 = bicycle_derivative(z + 0.5 * dt * k2, u, wheelbase_m)
    k4 = bicycle_derivative(z + dt * k3, u, wheelbase_m)
    return z + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(z0: np.ndarray, controls: np.ndarray, dt: float, wheelbase_m: float) -> np.ndarray:
    """States ``(H+1, 4)`` from ``z0`` ``(4,)`` under ``controls`` ``(H, 2)``, one RK4 step each.

    The same integration as :func:`bicycle_step`, written on Python floats because a
    rollout is sequential and short (a few dozen steps): 10x faster than numpy here.
    """
    out = np.empty((len(controls) + 1, NX))
    x, y, yaw, v = (float(c) for c in z0[:NX])
    out[0] = x, y, yaw, v
    h = dt
    for k, (delta, a) in enumerate(np.asarray(controls, dtype=float).tolist()):
        w = math.tan(delta) / wheelbase_m  # yaw rate per unit speed, 1/m
        # the four RK4 stages; the yaw and speed stages are explicit since a is constant
        v2, v4 = v + 0.5 * h * a, v + h * a
        yaw2 = yaw + 0.5 * h * v * w
        yaw3 = yaw + 0.5 * h * v2 * w
        yaw4 = yaw + h * v2 * w
        x += h / 6.0 * (v * math.cos(yaw) + 2 * v2 * math.cos(yaw2) + 2 * v2 * math.cos(yaw3)
                        + v4 * math.cos(yaw4))
        y += h / 6.0 * (v * math.sin(yaw) + 2 * v2 * math.sin(yaw2) + 2 * v2 * math.sin(yaw3)
                        + v4 * math.sin(yaw4))
        yaw += h / 6.0 * w * (v + 4 * v2 + v4)
        v = v4
        out[k + 1] = x, y, yaw, v
    return out


def check_state(state: np.ndarray) -> np.ndarray:
    """Return ``state`` as a float ``(4,)`` array; raise ``ValueError`` if it is not finite."""
    z = np.asarray(state, dtype=float).reshape(-1)
    if z.shape != (NX,):
        raise ValueError(f"state must have 4 entries [x m, y m, yaw rad, v m/s], got shape {z.shape}")
    if not np.all(np.isfinite(z)):
        bad = ", ".join(f"{n}={val}" for n, val in zip(STATE_NAMES, z, strict=True) if not np.isfinite(val))
        raise ValueError(
            f"vehicle state has non-finite entries ({bad}); the controller needs a finite "
            f"[x m, y m, yaw rad, v m/s] — check the localisation that produced it"
        )
    return z


# --------------------------------------------------------------------------- actuators


@dataclass(frozen=True)
class ActuatorLimits:
    """Limits on the applied commands; the MPC plans within them, both controllers clip to them."""

    steer_max_rad: float = 0.61  # road wheel, ≈35°: a mid-size car's lock (≈470° at the wheel / 13.3)
    steer_rate_max_radps: float = 0.4  # road wheel, ≈300°/s at the steering wheel: an EPS motor's pace
    accel_max_mps2: float = 2.5  # comfortable acceleration, below the powertrain's 3 m/s² (margin for drag)
    accel_min_mps2: float = -6.0  # firm braking, below the brakes' 8 m/s² (margin for wet roads)
    jerk_max_mps3: float = 5.0  # longitudinal jerk bound: firm but not violent pedal changes
    jerk_min_mps3: float = -5.0  # same bound when releasing throttle / applying brake

    def __post_init__(self) -> None:
        ok = (
            self.steer_max_rad > 0
            and self.steer_rate_max_radps > 0
            and self.accel_min_mps2 < 0 < self.accel_max_mps2
            and self.jerk_min_mps3 < 0 < self.jerk_max_mps3
        )
        if not ok:
            raise ValueError(
                f"ActuatorLimits need steer_max_rad > 0, steer_rate_max_radps > 0, "
                f"accel_min < 0 < accel_max and jerk_min < 0 < jerk_max; got {self}"
            )

    def clip_box(self, delta: float, accel: float) -> tuple[float, float]:
        """Clip a command to the steering and acceleration boxes."""
        return (
            min(max(float(delta), -self.steer_max_rad), self.steer_max_rad),
            min(max(float(accel), self.accel_min_mps2), self.accel_max_mps2),
        )


def clip_command(
    delta: float, accel: float, prev_delta: float, prev_accel: float, limits: ActuatorLimits, dt: float
) -> tuple[float, float]:
    """Project a desired command onto the limits given the previous applied command.

    The steering angle stays within ``±steer_max`` and within ``prev ± rate·dt``; the
    acceleration within ``[accel_min, accel_max]`` and ``prev + [jerk_min, jerk_max]·dt``.
    ``prev`` is first clipped into its box, so the two intervals always intersect.

    Returns:
        (road-wheel angle rad, acceleration m/s²).
    """
    pd, pa = limits.clip_box(prev_delta, prev_accel)
    lo = max(-limits.steer_max_rad, pd - limits.steer_rate_max_radps * dt)
    hi = min(limits.steer_max_rad, pd + limits.steer_rate_max_radps * dt)
    d = min(max(float(delta), lo), hi)
    lo = max(limits.accel_min_mps2, pa + limits.jerk_min_mps3 * dt)
    hi = min(limits.accel_max_mps2, pa + limits.jerk_max_mps3 * dt)
    a = min(max(float(accel), lo), hi)
    return d, a


@dataclass(frozen=True)
class Powertrain:
    """Pedal model: ``a = throttle·max_drive − brake·max_brake − resistance(v)``.

    ``resistance(v) = g·c_rr + c_drag·v²`` (m/s²) models rolling resistance and
    aerodynamic drag of the car (both on by default; set the coefficients to 0 for an
    ideal drivetrain). :meth:`pedals` inverts it: the throttle supplies the commanded
    acceleration plus the resistance; a command below ``−resistance`` is the brake's.
    So throttle and brake are in [0, 1] and never both positive.
    """

    max_drive_mps2: float = 3.0  # full throttle at low speed: a mid-size petrol car's 0-100 km/h in ≈9 s
    max_brake_mps2: float = 8.0  # full brake on dry asphalt (≈0.8 g)
    rolling_coeff: float = 0.015  # tyre rolling-resistance coefficient on asphalt
    drag_coeff_per_m: float = 2.8e-4  # ½·ρ·Cd·A/m = ½·1.2·0.7 m²/1500 kg, 1/m

    def resistance(self, v: float) -> float:
        """Deceleration from rolling resistance and drag at speed ``v`` (m/s), m/s² ≥ 0."""
        if v <= 0.0:
            return 0.0
        return 9.81 * self.rolling_coeff + self.drag_coeff_per_m * v * v

    def pedals(self, accel: float, v: float) -> tuple[float, float]:
        """(throttle, brake) in [0, 1] that produce net acceleration ``accel`` (m/s²) at ``v`` (m/s)."""
        need = accel + self.resistance(v)
        if need >= 0.0:
            return float(min(need / self.max_drive_mps2, 1.0)), 0.0
        return 0.0, float(min(-need / self.max_brake_mps2, 1.0))

    def acceleration(self, throttle: float, brake: float, v: float) -> float:
        """Net acceleration (m/s²) at speed ``v`` (m/s) from pedals in [0, 1] (the forward map)."""
        return throttle * self.max_drive_mps2 - brake * self.max_brake_mps2 - self.resistance(v)


@dataclass
class ControlCommand:
    """One control step's output, the same for the MPC and the pure-pursuit baseline.

    ``predicted`` is ``(H+1, 4)`` [x, y, yaw, v] in the frame of the state passed in;
    row 0 is the state the plan starts from (the MPC's is the state passed in predicted
    ``input_delay_s`` ahead); for pure pursuit it is the command held over the horizon.
    """

    road_wheel_rad: float  # road-wheel angle, rad, left positive
    steering_wheel_rad: float  # road-wheel angle × steering ratio, rad
    steering_wheel_deg: float  # the same in degrees
    accel_mps2: float  # commanded net acceleration, m/s²
    throttle: float  # in [0, 1]
    brake: float  # in [0, 1]; never > 0 together with throttle
    predicted: np.ndarray  # (H+1, 4) predicted states
    status: str = "solved"  # "solved", "fallback: <reason>", "pure_pursuit"
    solve_ms: float = 0.0  # wall time of the whole controller step, ms
    cpu_ms: float = 0.0  # CPU time of this thread in that step, ms (wall minus preemption)
    lateral_error_m: float = 0.0  # signed (left positive) offset of the rear axle from the path now
    heading_error_rad: float = 0.0  # yaw − path yaw now, wrapped to (−π, π]
    predicted_lateral_max_m: float = 0.0  # largest |lateral error| along the prediction
    saturated: bool = False  # the applied steering sits on its angle limit
    info: dict = field(default_factory=dict)  # controller-specific diagnostics

    @property
    def ok(self) -> bool:
        """True when the controller solved normally (no fallback)."""
        return not self.status.startswith("fallback")


def make_command(
    delta: float,
    accel: float,
    v: float,
    vehicle: VehicleParams,
    powertrain: Powertrain,
    limits: ActuatorLimits,
    predicted: np.ndarray,
    **extra,
) -> ControlCommand:
    """Build a :class:`ControlCommand` from a road-wheel angle (rad) and acceleration (m/s²)."""
    throttle, brake = powertrain.pedals(accel, v)
    sw = delta * vehicle.steering_ratio
    return ControlCommand(
        road_wheel_rad=float(delta),
        steering_wheel_rad=float(sw),
        steering_wheel_deg=float(math.degrees(sw)),
        accel_mps2=float(accel),
        throttle=throttle,
        brake=brake,
        predicted=predicted,
        saturated=bool(abs(delta) >= limits.steer_max_rad - 1e-9),
        **extra,
    )


# --------------------------------------------------------------------------- references


def wrap_angle(a):
    """Wrap angle(s) in rad to (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


@dataclass(frozen=True, eq=False)  # arrays: compare paths by identity
class ReferencePath:
    """A dense reference: geometry sampled by arc length, speed sampled by time.

    Geometry arrays have shape ``(M,)`` on a uniform arc-length grid ``s`` (m, from 0):
    ``x``, ``y`` (m), ``yaw`` (rad, continuous, not wrapped) and ``kappa`` (1/m, left
    positive). Timing arrays have shape ``(T,)`` on a uniform time grid ``t`` (s, from
    0): ``s_t`` (arc length reached, non-decreasing) and ``v_t`` (speed, m/s ≥ 0).

    The original path ends at ``end_s`` / ``end_t``; past that the path is extended by
    holding the last heading (straight, ``kappa = 0``) while the speed brakes to a stop
    (see :func:`extend_path`), so a horizon longer than the path always has a reference.
    Queries beyond the arrays hold the last value.
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    kappa: np.ndarray
    t: np.ndarray
    s_t: np.ndarray
    v_t: np.ndarray
    end_s: float
    end_t: float

    @property
    def ds(self) -> float:
        """Arc-length spacing of the geometry grid, m."""
        return float(self.s[1] - self.s[0])

    @property
    def v(self) -> np.ndarray:
        """Speed by arc length ``(M,)``, m/s: the timing's speed where the arc is first reached."""
        s_t, idx = np.unique(self.s_t, return_index=True)
        if len(s_t) < 2:
            return np.zeros_like(self.s)
        return np.interp(self.s, s_t, self.v_t[idx])

    def speed_at(self, t) -> np.ndarray:
        """Reference speed (m/s) at time(s) ``t`` (s)."""
        return np.interp(t, self.t, self.v_t)

    def arc_at(self, t) -> np.ndarray:
        """Reference arc length (m) reached at time(s) ``t`` (s)."""
        return np.interp(t, self.t, self.s_t)

    def pose_at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw, kappa) at arc length(s) ``s`` (m), linearly interpolated."""
        return (
            np.interp(s, self.s, self.x),
            np.interp(s, self.s, self.y),
            np.interp(s, self.s, self.yaw),
            np.interp(s, self.s, self.kappa),
        )

    def project(self, xy: np.ndarray, s_guess=None, window_m: float = 6.0) -> np.ndarray:
        """Arc length of the closest path point to each position.

        Args:
            xy: positions ``(K, 2)`` or ``(2,)``, m.
            s_guess: ``None`` (search the whole path) or arc lengths ``(K,)``/scalar, m:
                search only within ``±window_m`` of them, which keeps the answer on the
                right branch where a path passes near itself (loops, U-turns).
            window_m: half width of the search window, m.

        Returns:
            arc lengths ``(K,)`` (or a scalar for one position), m, refined on the segment;
            NaN where the guess is not finite.
        """
        pts = np.atleast_2d(np.asarray(xy, dtype=float))
        m = len(self.s)
        if s_guess is None:
            idx = np.arange(m)[None, :].repeat(len(pts), 0)
        else:
            w = max(1, int(math.ceil(window_m / self.ds)))
            guess = np.broadcast_to(np.asarray(s_guess, dtype=float), (len(pts),))
            centre = np.clip(np.rint(np.nan_to_num(guess) / self.ds).astype(int), 0, m - 1)
            idx = np.clip(centre[:, None] + np.arange(-w, w + 1)[None, :], 0, m - 1)
        d2 = (self.x[idx] - pts[:, :1]) ** 2 + (self.y[idx] - pts[:, 1:2]) ** 2
        j = idx[np.arange(len(pts)), np.argmin(d2, axis=1)]
        # refine on the segment towards the nearer neighbour: project onto [j-1, j+1]
        j0 = np.clip(j - 1, 0, m - 2)
        j1 = np.clip(j, 0, m - 2)
        best = self.s[j].astype(float)
        bestd = np.full(len(pts), np.inf)
        for a in (j0, j1):
            px, py = self.x[a], self.y[a]
            ex, ey = self.x[a + 1] - px, self.y[a + 1] - py
            L2 = np.maximum(ex * ex + ey * ey, 1e-12)
            u = np.clip(((pts[:, 0] - px) * ex + (pts[:, 1] - py) * ey) / L2, 0.0, 1.0)
            d = (px + u * ex - pts[:, 0]) ** 2 + (py + u * ey - pts[:, 1]) ** 2
            sel = d < bestd
            best = np.where(sel, self.s[a] + u * self.ds, best)
            bestd = np.where(sel, d, bestd)
        if s_guess is not None:
            best = np.where(np.isfinite(guess), best, np.nan)  # no guess, no answer
        return best if np.ndim(xy) > 1 else float(best[0])

    def errors(self, state: np.ndarray, s: float) -> tuple[float, float]:
        """(signed lateral error m, left positive; heading error rad) of ``state`` at arc ``s``."""
        x, y, yaw, _ = self.pose_at(s)
        e_lat = -math.sin(yaw) * (state[0] - x) + math.cos(yaw) * (state[1] - y)
        return float(e_lat), float(wrap_angle(state[2] - yaw))


def extend_path(
    s: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    kappa: np.ndarray,
    t: np.ndarray,
    s_t: np.ndarray,
    v_t: np.ndarray,
    stop_decel_mps2: float = 2.0,
    margin_m: float = 30.0,
    margin_s: float = 5.0,
) -> ReferencePath:
    """Assemble a :class:`ReferencePath`, extending it past its end.

    Geometry: the last heading is held (a straight line) for the stopping distance plus
    ``margin_m``. Timing: from the last speed the reference brakes at ``stop_decel_mps2``
    to a stop and then stands still for ``margin_s`` seconds. All inputs are on uniform
    grids (``s`` and ``t`` with constant spacing), shapes as in :class:`ReferencePath`.
    """
    ds = float(s[1] - s[0])
    dt = float(t[1] - t[0])
    v_end = float(v_t[-1])
    t_stop = v_end / stop_decel_mps2
    d_stop = v_end * t_stop - 0.5 * stop_decel_mps2 * t_stop**2
    # time extension
    nt = int(math.ceil((t_stop + margin_s) / dt))
    te = t[-1] + dt * np.arange(1, nt + 1)
    tau = np.minimum(te - t[-1], t_stop)
    ve = np.maximum(v_end - stop_decel_mps2 * (te - t[-1]), 0.0)
    se = s_t[-1] + v_end * tau - 0.5 * stop_decel_mps2 * tau**2
    # geometry extension
    ns = int(math.ceil((max(se[-1] - s[-1], 0.0) + d_stop + margin_m) / ds))
    ee = ds * np.arange(1, ns + 1)
    return ReferencePath(
        s=np.concatenate([s, s[-1] + ee]),
        x=np.concatenate([x, x[-1] + ee * math.cos(yaw[-1])]),
        y=np.concatenate([y, y[-1] + ee * math.sin(yaw[-1])]),
        yaw=np.concatenate([yaw, np.full(ns, yaw[-1])]),
        kappa=np.concatenate([kappa, np.zeros(ns)]),
        t=np.concatenate([t, te]),
        s_t=np.concatenate([s_t, se]),
        v_t=np.concatenate([v_t, ve]),
        end_s=float(s[-1]),
        end_t=float(t[-1]),
    )


def reference_from_waypoints(
    waypoints: np.ndarray,
    times: np.ndarray,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ds: float = 0.1,
    dt: float = 0.02,
    stop_decel_mps2: float = 2.0,
    min_move_m: float = 0.2,
    min_curve_m: float = 1.5,
) -> ReferencePath:
    """Dense reference implied by timed waypoints (e.g. DESIGN.md's 8 at t+0.5 … t+4 s).

    The vehicle is at ``start`` = (x m, y m, yaw rad) at time 0 (the ego-frame origin
    by default); waypoint ``i`` is where it is at ``times[i]``. Geometry: a cubic spline
    through start and waypoints, parameterised by chord length, leaving the start along
    ``start``'s yaw, resampled every ``ds`` metres of arc. Speed: the arc length at the
    waypoint times is interpolated with a monotone (PCHIP) spline, so the speed comes
    from the waypoints' spacing and is never negative (waypoints 2 m apart every 0.5 s
    give 4 m/s); a point closer than ``min_move_m`` to the last point kept for the
    geometry (a stopped car, or one whose position jitters) only adds time. The path is
    extended past its end by :func:`extend_path` (last heading held, braking to a stop
    at ``stop_decel_mps2``).

    Args:
        waypoints: ``(N, 2)`` positions, m, N ≥ 1.
        times: ``(N,)`` times after the start, s, strictly increasing and > 0.
        start: the pose at time 0.
        ds: arc-length spacing of the dense geometry, m.
        dt: time spacing of the dense speed profile, s.
        stop_decel_mps2: deceleration of the extension past the last waypoint, m/s².
        min_move_m: smallest move that adds a point to the geometry, m.
        min_curve_m: a path shorter than this (chord length, m) is taken as straight, from
            the start to its last point: the curvature of a spline through points a few
            centimetres apart (a car creeping or standing) is noise, and following it would
            wind the steering up while the car cannot move.

    Raises:
        ValueError: on empty, mis-shaped or non-finite input, or times not increasing.
    """
    wp = np.asarray(waypoints, dtype=float)
    tm = np.asarray(times, dtype=float).reshape(-1)
    if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 1:
        raise ValueError(f"waypoints must have shape (N >= 1, 2) in metres, got {wp.shape}")
    if tm.shape != (len(wp),):
        raise ValueError(f"times must have shape ({len(wp)},) to match the waypoints, got {tm.shape}")
    if not (np.all(np.isfinite(wp)) and np.all(np.isfinite(tm)) and np.all(np.isfinite(start))):
        raise ValueError("waypoints, times and start must be finite (found NaN or inf)")
    if tm[0] <= 0 or np.any(np.diff(tm) <= 0):
        raise ValueError(f"times must be > 0 and strictly increasing (seconds after the start), got {tm}")
    x0, y0, yaw0 = (float(v) for v in start)
    pts = np.vstack([[x0, y0], wp])
    tk = np.concatenate([[0.0], tm])
    chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    sk = np.concatenate([[0.0], np.cumsum(chord)])  # chord length reached at each knot

    # geometry: knots that moved from the last kept one (a stopped car repeats its position)
    keep = [0]
    for i in range(1, len(pts)):
        if math.hypot(*(pts[i] - pts[keep[-1]])) >= min_move_m:
            keep.append(i)
    if len(keep) > 2 and sk[keep[-1]] < min_curve_m:
        keep = [0, keep[-1]]
    gp, gs = pts[keep], sk[keep]
    if len(gp) >= 2:
        gs = gs - gs[0]
        if len(gp) > 2:  # leave the start along its heading; not-a-knot end
            fx = CubicSpline(gs, gp[:, 0], bc_type=((1, math.cos(yaw0)), "not-a-knot"))
            fy = CubicSpline(gs, gp[:, 1], bc_type=((1, math.sin(yaw0)), "not-a-knot"))
        else:  # one segment: a straight line
            fx = CubicSpline(gs, gp[:, 0], bc_type="natural")
            fy = CubicSpline(gs, gp[:, 1], bc_type="natural")
        u = np.linspace(0.0, gs[-1], max(int(gs[-1] / (0.25 * ds)) + 2, 8))
        dx, dy = fx(u, 1), fy(u, 1)
        speed = np.hypot(dx, dy)
        arc_u = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(u))])
        length = float(arc_u[-1])
        s = np.arange(0.0, length + 1e-9, ds)
        if len(s) < 2:
            s = np.array([0.0, ds])
        uu = np.interp(s, arc_u, u)
        x, y = fx(uu), fy(uu)
        d1x, d1y, d2x, d2y = fx(uu, 1), fy(uu, 1), fx(uu, 2), fy(uu, 2)
        yaw = np.unwrap(np.arctan2(d1y, d1x))
        kappa = (d1x * d2y - d1y * d2x) / np.maximum(np.hypot(d1x, d1y), 1e-9) ** 3
        chord_to_arc = np.interp(sk, u, arc_u)  # chord length of each knot → arc length
    else:  # the car never moves: a stand-still reference along the start heading
        s = np.array([0.0, ds])
        x, y = x0 + s * math.cos(yaw0), y0 + s * math.sin(yaw0)
        yaw, kappa = np.full(2, yaw0), np.zeros(2)
        chord_to_arc = np.zeros_like(sk)

    # timing: monotone interpolation of the arc length reached at the knot times
    t = dt * np.arange(int(math.ceil(tk[-1] / dt - 1e-9)) + 1)
    tc = np.minimum(t, tk[-1])
    f = PchipInterpolator(tk, chord_to_arc)
    s_t = np.maximum.accumulate(np.clip(f(tc), 0.0, s[-1]))
    v_t = np.maximum(f(tc, 1), 0.0)
    return extend_path(s, x, y, yaw, kappa, t, s_t, v_t, stop_decel_mps2=stop_decel_mps2)
