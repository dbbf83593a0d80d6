"""Closed-loop simulator and reference paths for testing and benchmarking the controllers.

:func:`simulate` drives a :class:`Plant` (the kinematic bicycle, optionally with
first-order actuator lag and a slightly different wheelbase / steering ratio than the
controller assumes) with a controller (:class:`models.mpc.MPC` or
:class:`models.pure_pursuit.PurePursuit`) along a :class:`~models.vehicle.ReferencePath`
at a fixed control period. The plant receives what a car's interface receives — the
steering-wheel angle, throttle and brake — and turns them back into a road-wheel angle
and an acceleration through its own steering ratio and :class:`~models.vehicle.Powertrain`;
its speed never goes below 0 (brakes do not reverse the car). Optional seeded noise:
on the state the controller observes and on the actuators.

Reference paths:

- :func:`synthetic_path`: a ground-truth-like drive from a seed — straights, turns and
  S-bends joined by clothoid (linear-curvature) transitions, target speeds drawn in a
  range (default 5-15 m/s), lateral acceleration limited on curves, and stops with a
  dwell.
- :func:`arc_templates` + :func:`template_sequence` + :func:`chain_templates`: a path
  built by chaining 4 s template paths ``(K, 8, 2)`` in the ego frame (DESIGN.md's
  N = 8 waypoints at 0.5 … 4 s). The real templates come from the dataset's K-means;
  :func:`arc_templates` makes plausible stand-ins (constant-curvature, constant
  acceleration arcs) for tests and benchmarks.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from models.vehicle import (
    ActuatorLimits,
    ControlCommand,
    Powertrain,
    ReferencePath,
    VehicleParams,
    extend_path,
    reference_from_waypoints,
)

log = logging.getLogger(__name__)

PROJECT_WINDOW_M = 8.0  # half window when tracking the car's arc length along the path, m


class Controller(Protocol):
    """What :func:`simulate` needs of a controller."""

    vehicle: VehicleParams
    limits: ActuatorLimits

    def reset(self, delta: float = 0.0, accel: float = 0.0) -> None: ...

    def step(self, state: np.ndarray, ref: ReferencePath, t: float = 0.0) -> ControlCommand: ...


# --------------------------------------------------------------------------- plant


@dataclass(frozen=True)
class PlantConfig:
    """The simulated car; defaults are an ideal copy of the controller's model."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)  # may differ from the controller's
    powertrain: Powertrain = field(default_factory=Powertrain)  # pedal → acceleration map
    steer_lag_s: float = 0.0  # first-order time constant of the steering actuator (0 = ideal)
    accel_lag_s: float = 0.0  # first-order time constant of the powertrain / brakes (0 = ideal)
    steer_limit_rad: float = 0.65  # mechanical lock of the road wheels, a bit beyond the controller's
    substeps: int = 10  # integration steps per control period (RK4 with lag states)


@dataclass(frozen=True)
class NoiseConfig:
    """Seeded Gaussian noise; all zero by default."""

    state_std: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # observed x m, y m, yaw rad, v m/s
    steer_std_rad: float = 0.0  # added to the road-wheel command at the plant
    accel_std_mps2: float = 0.0  # added to the acceleration the pedals produce


@dataclass(frozen=True)
class SimConfig:
    """One closed-loop run."""

    dt_s: float = 0.1  # control period, s (the MPC's step)
    duration_s: float | None = None  # None: the reference's duration (its end time)
    plant: PlantConfig = field(default_factory=PlantConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    seed: int = 0  # seeds all noise
    ego_paths: bool = False  # True: each period the controller gets a fresh ego-frame path (see ego_path)
    ego_waypoints: int = 8  # N of those paths (DESIGN.md's traj_future)
    ego_horizon_s: float = 4.0  # H of those paths, s

    @classmethod
    def realistic(cls, seed: int = 0, duration_s: float | None = None) -> SimConfig:
        """A plant unlike the controller's model, as a real car is, with localisation noise.

        Wheelbase and steering ratio 2 % off the defaults, a steering actuator with a
        0.1 s and a powertrain with a 0.3 s time constant, observed position σ 2 cm,
        yaw σ 0.002 rad, speed σ 0.05 m/s (a good GNSS-INS), actuator noise σ 0.002 rad
        and 0.05 m/s².
        """
        plant = PlantConfig(vehicle=VehicleParams(wheelbase_m=2.90, steering_ratio=13.6),
                            steer_lag_s=0.1, accel_lag_s=0.3)
        noise = NoiseConfig(state_std=(0.02, 0.02, 0.002, 0.05), steer_std_rad=0.002, accel_std_mps2=0.05)
        return cls(duration_s=duration_s, plant=plant, noise=noise, seed=seed)


class Plant:
    """Bicycle with lagged actuators. State ``[x, y, yaw, v, delta, a]`` (m, m, rad, m/s, rad, m/s²)."""

    def __init__(self, cfg: PlantConfig, state: np.ndarray, delta: float = 0.0, accel: float = 0.0):
        self.cfg = cfg
        self.x = np.array([*np.asarray(state, dtype=float)[:4], delta, accel])

    @property
    def state(self) -> np.ndarray:
        """``(4,)`` [x, y, yaw, v] of the rear axle."""
        return self.x[:4].copy()

    def advance(self, steering_wheel_rad: float, throttle: float, brake: float, dt: float,
                steer_noise: float = 0.0, accel_noise: float = 0.0) -> None:
        """Integrate ``dt`` seconds with the pedal and steering-wheel inputs held."""
        cfg = self.cfg
        L = cfg.vehicle.wheelbase_m
        h = dt / cfg.substeps
        for lag in (cfg.steer_lag_s, cfg.accel_lag_s):
            if 0 < lag < 0.5 * h:
                raise ValueError(f"actuator lag {lag} s is below half the integration step {h} s; "
                                 f"use 0 (ideal) or raise PlantConfig.substeps")
        d_cmd = steering_wheel_rad / cfg.vehicle.steering_ratio + steer_noise
        d_cmd = min(max(d_cmd, -cfg.steer_limit_rad), cfg.steer_limit_rad)
        throttle, brake = min(max(throttle, 0.0), 1.0), min(max(brake, 0.0), 1.0)

        def deriv(s):
            x, y, yaw, v, d, a = s
            a_cmd = cfg.powertrain.acceleration(throttle, brake, v) + accel_noise
            dd = (d_cmd - d) / cfg.steer_lag_s if cfg.steer_lag_s > 0 else 0.0
            da = (a_cmd - a) / cfg.accel_lag_s if cfg.accel_lag_s > 0 else 0.0
            a_eff = a if cfg.accel_lag_s > 0 else a_cmd
            if v <= 0.0 and a_eff < 0.0:
                a_eff = 0.0  # brakes hold the car, they do not reverse it
            d_eff = d if cfg.steer_lag_s > 0 else d_cmd
            return np.array([v * math.cos(yaw), v * math.sin(yaw), v * math.tan(d_eff) / L, a_eff, dd, da])

        s = self.x
        if cfg.steer_lag_s <= 0:
            s[4] = d_cmd
        for _ in range(cfg.substeps):
            k1 = deriv(s)
            k2 = deriv(s + 0.5 * h * k1)
            k3 = deriv(s + 0.5 * h * k2)
            k4 = deriv(s + h * k3)
            s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            s[3] = max(s[3], 0.0)
        if cfg.accel_lag_s <= 0:
            s[5] = cfg.powertrain.acceleration(throttle, brake, s[3]) + accel_noise
        self.x = s


# --------------------------------------------------------------------------- closed loop


@dataclass
class SimResult:
    """A closed-loop run. ``T`` control steps; arrays indexed by step.

    ``lateral_error`` / ``heading_error`` are of the true (not observed) rear axle
    against the reference, measured before each command. ``in_path`` marks the steps
    whose reference time is within the original path (before its extension).
    """

    t: np.ndarray  # (T,) s
    states: np.ndarray  # (T+1, 4) true states
    delta: np.ndarray  # (T,) applied road-wheel angle, rad
    accel: np.ndarray  # (T,) applied commanded acceleration, m/s²
    throttle: np.ndarray  # (T,) in [0, 1]
    brake: np.ndarray  # (T,) in [0, 1]
    steering_wheel_deg: np.ndarray  # (T,)
    lateral_error: np.ndarray  # (T,) m, left positive
    heading_error: np.ndarray  # (T,) rad
    solve_ms: np.ndarray  # (T,) controller wall time per step, ms
    cpu_ms: np.ndarray  # (T,) controller CPU time per step, ms
    fallback: np.ndarray  # (T,) bool: the controller used its fallback
    saturated: np.ndarray  # (T,) bool: steering on its angle limit
    in_path: np.ndarray  # (T,) bool
    delta0: float  # applied command before the first step (for the rate checks)
    accel0: float
    dt: float
    commands: list[ControlCommand] = field(default_factory=list)  # (T,) the controller's outputs

    @property
    def lateral_rms(self) -> float:
        """RMS lateral error over the original path, m."""
        e = self.lateral_error[self.in_path]
        return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")

    @property
    def lateral_max(self) -> float:
        """Largest |lateral error| over the original path, m."""
        e = self.lateral_error[self.in_path]
        return float(np.max(np.abs(e))) if len(e) else float("nan")

    def violations(self, limits: ActuatorLimits) -> dict[str, float]:
        """Largest excess of each limit over the applied commands (0 where respected).

        Keys: ``steer`` (rad), ``steer_rate`` (rad/s), ``accel`` (m/s²), ``jerk`` (m/s³),
        ``pedals`` (excess outside [0, 1] or both pressed).
        """
        d = np.concatenate([[self.delta0], self.delta])
        a = np.concatenate([[self.accel0], self.accel])
        rate = np.diff(d) / self.dt
        jerk = np.diff(a) / self.dt
        both = np.minimum(self.throttle, self.brake)
        pedal = max(0.0, float(np.max(both)), float(np.max(-self.throttle)), float(np.max(-self.brake)),
                    float(np.max(self.throttle - 1)), float(np.max(self.brake - 1)))
        return {
            "steer": max(0.0, float(np.max(np.abs(self.delta))) - limits.steer_max_rad),
            "steer_rate": max(0.0, float(np.max(np.abs(rate))) - limits.steer_rate_max_radps),
            "accel": max(0.0, float(np.max(self.accel)) - limits.accel_max_mps2,
                         limits.accel_min_mps2 - float(np.min(self.accel))),
            "jerk": max(0.0, float(np.max(jerk)) - limits.jerk_max_mps3,
                        limits.jerk_min_mps3 - float(np.min(jerk))),
            "pedals": pedal,
        }


def initial_state(ref: ReferencePath) -> np.ndarray:
    """``(4,)`` state on the path at its time 0: the pose at ``arc_at(0)`` and ``speed_at(0)``."""
    s = float(ref.arc_at(0.0))
    x, y, yaw, _ = ref.pose_at(s)
    return np.array([float(x), float(y), float(yaw), float(ref.speed_at(0.0))])


def simulate(controller: Controller, ref: ReferencePath, cfg: SimConfig | None = None,
             state0: np.ndarray | None = None) -> SimResult:
    """Run ``controller`` in closed loop on ``ref``.

    The plant starts at ``state0`` (default :func:`initial_state`) with its steering on
    the path's curvature there and zero acceleration; the controller is reset to the
    same command. Each period: observe (true state + noise), command, integrate. With
    ``cfg.ego_paths`` the controller does not see ``ref`` itself but, as the driving
    agent will, a fresh ``N``-waypoint path in its ego frame each period
    (:func:`ego_path` from the observed pose) and the state ``[0, 0, 0, v]``.
    """
    cfg = cfg or SimConfig()
    ctrl_dt = getattr(getattr(controller, "config", None), "dt_s", cfg.dt_s)
    if abs(ctrl_dt - cfg.dt_s) > 1e-12:
        raise ValueError(f"the controller plans with dt_s={ctrl_dt} s but the simulator steps "
                         f"{cfg.dt_s} s; its rate limits assume its own period, so make them equal")
    rng = np.random.default_rng(cfg.seed)
    z0 = initial_state(ref) if state0 is None else np.asarray(state0, dtype=float)
    _, _, _, k0 = ref.pose_at(ref.project(z0[:2]))
    delta0 = float(np.clip(math.atan(controller.vehicle.wheelbase_m * float(k0)),
                           -controller.limits.steer_max_rad, controller.limits.steer_max_rad))
    controller.reset(delta0, 0.0)
    plant = Plant(cfg.plant, z0, delta=delta0, accel=0.0)
    duration = ref.end_t if cfg.duration_s is None else cfg.duration_s
    n = int(round(duration / cfg.dt_s))
    std = np.asarray(cfg.noise.state_std, dtype=float)
    cols = {k: np.zeros(n) for k in ("delta", "accel", "throttle", "brake", "sw", "lat", "head", "ms", "cpu")}
    fallback, saturated = np.zeros(n, bool), np.zeros(n, bool)
    states = np.zeros((n + 1, 4))
    states[0] = plant.state
    s_hint = None
    commands = []
    for i in range(n):
        t = i * cfg.dt_s
        true = plant.state
        s_hint = ref.project(true[:2], s_hint, PROJECT_WINDOW_M)
        cols["lat"][i], cols["head"][i] = ref.errors(true, s_hint)
        obs = true + (rng.normal(0.0, std) if np.any(std > 0) else 0.0)
        if cfg.ego_paths:
            s_obs = ref.project(obs[:2], s_hint, PROJECT_WINDOW_M)
            local = ego_path(ref, obs, s_obs, t, cfg.ego_waypoints, cfg.ego_horizon_s)
            cmd = controller.step(np.array([0.0, 0.0, 0.0, obs[3]]), local, 0.0)
        else:
            cmd = controller.step(obs, ref, t)
        commands.append(cmd)
        cols["delta"][i], cols["accel"][i] = cmd.road_wheel_rad, cmd.accel_mps2
        cols["throttle"][i], cols["brake"][i] = cmd.throttle, cmd.brake
        cols["sw"][i], cols["ms"][i], cols["cpu"][i] = cmd.steering_wheel_deg, cmd.solve_ms, cmd.cpu_ms
        fallback[i], saturated[i] = not cmd.ok, cmd.saturated
        sn = rng.normal(0.0, cfg.noise.steer_std_rad) if cfg.noise.steer_std_rad > 0 else 0.0
        an = rng.normal(0.0, cfg.noise.accel_std_mps2) if cfg.noise.accel_std_mps2 > 0 else 0.0
        plant.advance(cmd.steering_wheel_rad, cmd.throttle, cmd.brake, cfg.dt_s, sn, an)
        states[i + 1] = plant.state
    t = cfg.dt_s * np.arange(n)
    return SimResult(
        t=t, states=states, delta=cols["delta"], accel=cols["accel"], throttle=cols["throttle"],
        brake=cols["brake"], steering_wheel_deg=cols["sw"], lateral_error=cols["lat"],
        heading_error=cols["head"], solve_ms=cols["ms"], cpu_ms=cols["cpu"], fallback=fallback, saturated=saturated,
        in_path=t <= ref.end_t, delta0=delta0, accel0=0.0, dt=cfg.dt_s, commands=commands,
    )


def ego_path(ref: ReferencePath, pose: np.ndarray, s: float, t: float, n: int = 8,
             horizon_s: float = 4.0) -> ReferencePath:
    """The path a perfect planner hands the controller at time ``t`` (DESIGN.md's ``traj_future``).

    ``n`` waypoints at ``horizon/n … horizon`` seconds: along ``ref`` ahead of arc ``s``
    (m, the car's projection) by as much as ``ref``'s timing advances from ``t`` (s),
    expressed in the ego frame of ``pose`` = [x, y, yaw, …] (x forward, y left), then
    densified by :func:`~models.vehicle.reference_from_waypoints` from the ego origin.
    """
    dt = horizon_s / n
    tk = t + dt * np.arange(1, n + 1)
    x, y, _, _ = ref.pose_at(s + ref.arc_at(tk) - ref.arc_at(t))
    c, sn = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = x - pose[0], y - pose[1]
    wp = np.stack([c * dx + sn * dy, -sn * dx + c * dy], axis=1)
    return reference_from_waypoints(wp, dt * np.arange(1, n + 1))


# --------------------------------------------------------------------------- synthetic paths


@dataclass(frozen=True)
class SyntheticPathConfig:
    """A seeded, ground-truth-like drive (see :func:`synthetic_path`)."""

    length_m: float = 600.0  # path length before the final stop
    speed_min_mps: float = 5.0  # target speeds are drawn per segment in [min, max]
    speed_max_mps: float = 15.0
    lat_accel_max_mps2: float = 3.0  # curves are no tighter than v²/this (brisk urban driving)
    radius_min_m: float = 10.0  # tightest turn (an urban corner)
    transition_s: float = 1.0  # curvature ramps (clothoids) take this long at the segment's speed
    accel_mps2: float = 1.2  # speed changes up ...
    decel_mps2: float = 1.8  # ... and down (calm driving)
    stop_prob: float = 0.25  # chance that a straight ends in a stop
    stop_dwell_s: tuple[float, float] = (1.5, 4.0)  # how long a stop lasts
    ds_m: float = 0.1  # geometry resolution
    dt_s: float = 0.02  # timing resolution


def synthetic_path(seed: int, cfg: SyntheticPathConfig | None = None) -> ReferencePath:
    """A curvy road from ``seed``: straights, turns, S-bends, speed changes and stops.

    The curvature is piecewise linear in arc length (clothoid transitions taking ``transition_s``
    at the segment's speed), so the path is drivable by a car with finite steering rate.
    Speeds obey ``v ≤ sqrt(lat_accel_max / |κ|)`` and the accel / decel limits; a stop
    brings the speed to 0 and dwells. Starts at the origin heading along x.
    """
    cfg = cfg or SyntheticPathConfig()
    rng = np.random.default_rng(seed)
    ds = cfg.ds_m
    kap_parts, vt_parts, stops = [], [], []
    total = 0.0

    def ramp(k_from, k_to, length, v):
        n = max(int(length / ds), 1)
        kap_parts.append(np.linspace(k_from, k_to, n, endpoint=False))
        vt_parts.append(np.full(n, v))
        return n * ds

    def hold(k, length, v):
        n = max(int(length / ds), 1)
        kap_parts.append(np.full(n, k))
        vt_parts.append(np.full(n, v))
        return n * ds

    total += hold(0.0, 25.0, rng.uniform(cfg.speed_min_mps, cfg.speed_max_mps))
    while total < cfg.length_m:
        v = rng.uniform(cfg.speed_min_mps, cfg.speed_max_mps)
        kind = rng.choice(["straight", "turn", "s_bend"], p=[0.35, 0.4, 0.25])
        if kind == "straight":
            total += hold(0.0, rng.uniform(20.0, 70.0), v)
            if rng.uniform() < cfg.stop_prob:
                stops.append((sum(len(p) for p in kap_parts), rng.uniform(*cfg.stop_dwell_s)))
                total += hold(0.0, 15.0, v)
            continue
        k_max = min(1.0 / cfg.radius_min_m, cfg.lat_accel_max_mps2 / v**2)
        trans = max(cfg.transition_s * v, 4.0)
        arcs = [rng.uniform(0.4, 1.0) * k_max * rng.choice([-1, 1])]
        if kind == "s_bend":
            arcs.append(-arcs[0] * rng.uniform(0.7, 1.0))
        angle = np.deg2rad(rng.uniform(25.0, 90.0) if kind == "turn" else rng.uniform(15.0, 40.0))
        k_prev = 0.0
        for k in arcs:
            total += ramp(k_prev, k, trans, v)
            total += hold(k, max(angle / abs(k) - trans, 2.0), v)
            k_prev = k
        total += ramp(k_prev, 0.0, trans, v)
    total += hold(0.0, 10.0, cfg.speed_min_mps)
    kappa = np.concatenate(kap_parts)
    v_target = np.concatenate(vt_parts)
    v_target = np.minimum(v_target, np.sqrt(cfg.lat_accel_max_mps2 / np.maximum(np.abs(kappa), 1e-6)))
    return path_from_curvature(kappa, v_target, ds, dict(stops), cfg.accel_mps2, cfg.decel_mps2, cfg.dt_s)


def path_from_curvature(
    kappa: np.ndarray,
    v_target: np.ndarray,
    ds: float = 0.1,
    stops: dict[int, float] | None = None,
    accel_mps2: float = 1.2,
    decel_mps2: float = 1.8,
    dt: float = 0.02,
) -> ReferencePath:
    """Reference from a curvature profile and target speeds, both ``(M,)`` every ``ds`` metres.

    The path starts at the origin heading along x; yaw and position are integrated
    (trapezoid) from ``kappa`` (1/m). The speed is the largest profile under
    ``v_target`` (m/s) that the accel / decel limits (m/s²) allow; ``stops`` maps a
    sample index to a dwell (s) where the speed is 0. Extended by
    :func:`~models.vehicle.extend_path` (braking at ``decel_mps2``).
    """
    kappa = np.asarray(kappa, dtype=float)
    v_target = np.asarray(v_target, dtype=float).copy()
    stops = stops or {}
    for idx in stops:
        v_target[idx] = 0.0
    s = ds * np.arange(len(kappa))
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(yaw[1:]) + np.cos(yaw[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(yaw[1:]) + np.sin(yaw[:-1])) * ds)])
    v = _speed_profile(v_target, ds, accel_mps2, decel_mps2)
    t, s_t, v_t = _timing(s, v, stops, dt)
    return extend_path(s, x, y, yaw, kappa, t, s_t, v_t, stop_decel_mps2=decel_mps2)


def _speed_profile(v_target: np.ndarray, ds: float, acc: float, dec: float) -> np.ndarray:
    """Speeds ``(M,)`` under ``v_target`` reachable with accel ``acc`` and decel ``dec`` (forward-backward)."""
    v = v_target.copy()
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * acc * ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * dec * ds))
    return v


def _timing(s: np.ndarray, v: np.ndarray, dwell: dict[int, float], dt: float):
    """Uniform-time ``(t, s_t, v_t)`` of a speed-by-arc profile with dwells at stop indices."""
    seg_t = np.diff(s) / np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
    knots_t, knots_s = [0.0], [s[0]]
    tt = 0.0
    for i, dti in enumerate(seg_t):
        if i in dwell:
            tt += dwell[i]
            knots_t.append(tt)
            knots_s.append(s[i])
        tt += dti
        knots_t.append(tt)
        knots_s.append(s[i + 1])
    knots_t, knots_s = np.array(knots_t), np.array(knots_s)
    t = dt * np.arange(int(knots_t[-1] / dt) + 1)
    s_t = np.interp(t, knots_t, knots_s)
    v_t = np.maximum(np.gradient(s_t, dt), 0.0)
    return t, s_t, v_t


# --------------------------------------------------------------------------- template chains


def arc_templates(
    speeds=(5.0, 7.5, 10.0, 12.5, 15.0),
    lat_accels=(-2.0, -1.0, -0.4, 0.0, 0.4, 1.0, 2.0),
    accels=(-1.0, 0.0, 1.0),
    n: int = 8,
    horizon_s: float = 4.0,
) -> np.ndarray:
    """Stand-in trajectory templates ``(K, n, 2)`` in the ego frame, m (K = product of the grids).

    Each is a constant-curvature arc at constant acceleration starting at the origin
    along x at speed ``v0``, sampled at ``horizon/n … horizon`` seconds: curvature =
    lateral accel / v0² (so curves are as tight as a driver takes them at that speed),
    speed ``v0 + a·t`` (kept ≥ 1 m/s). The dataset's K-means templates replace them.
    """
    t = horizon_s / n * np.arange(1, n + 1)
    tf = np.linspace(0.0, horizon_s, 401)
    out = []
    for v0 in speeds:
        for lat in lat_accels:
            for a in accels:
                k = lat / v0**2
                vv = np.maximum(v0 + a * tf, 1.0)
                sv = np.concatenate([[0.0], np.cumsum(0.5 * (vv[1:] + vv[:-1]) * np.diff(tf))])
                sk = np.interp(t, tf, sv)
                if abs(k) < 1e-9:
                    out.append(np.stack([sk, np.zeros_like(sk)], axis=1))
                else:
                    out.append(np.stack([np.sin(k * sk) / k, (1 - np.cos(k * sk)) / k], axis=1))
    return np.array(out)


def template_kinematics(templates: np.ndarray, horizon_s: float = 4.0) -> dict[str, np.ndarray]:
    """Start / end speed (m/s) and yaw rate (rad/s) of templates ``(K, n, 2)`` from their spacing."""
    K, n, _ = templates.shape
    dt = horizon_s / n
    p = np.concatenate([np.zeros((K, 1, 2)), templates], axis=1)
    seg = np.diff(p, axis=1)
    speed = np.linalg.norm(seg, axis=2) / dt
    head = np.unwrap(np.arctan2(seg[..., 1], seg[..., 0]), axis=1)
    rate = np.diff(head, axis=1) / dt
    return {"v_start": speed[:, 0], "v_end": speed[:, -1], "w_start": rate[:, 0], "w_end": rate[:, -1],
            "yaw_end": head[:, -1] + 0.5 * rate[:, -1] * dt}


def template_sequence(templates: np.ndarray, length: int, seed: int, speed_range=(5.0, 15.0),
                      speed_tol: float = 1.5, yaw_rate_tol: float = 0.15) -> np.ndarray:
    """A seeded chain of ``length`` template indices that a car can drive one after another.

    The next template starts within ``speed_tol`` m/s of the previous one's end speed and
    within ``yaw_rate_tol`` rad/s of its end yaw rate, and ends within ``speed_range``.
    """
    kin = template_kinematics(templates)
    rng = np.random.default_rng(seed)
    lo, hi = speed_range
    ok_end = (kin["v_end"] >= lo - 1e-6) & (kin["v_end"] <= hi + 1e-6)
    cur = int(rng.choice(np.flatnonzero(ok_end & (np.abs(kin["w_start"]) < 0.05))))
    seq = [cur]
    for _ in range(length - 1):
        cand = np.flatnonzero(ok_end & (np.abs(kin["v_start"] - kin["v_end"][cur]) <= speed_tol)
                              & (np.abs(kin["w_start"] - kin["w_end"][cur]) <= yaw_rate_tol))
        if len(cand) == 0:  # no smooth continuation: take the closest in speed
            gap = np.abs(kin["v_start"] - kin["v_end"][cur]) + np.where(ok_end, 0.0, 1e3)
            cand = np.array([int(np.argmin(gap))])
        cur = int(rng.choice(cand))
        seq.append(cur)
    return np.array(seq)


def chain_templates(templates: np.ndarray, sequence, horizon_s: float = 4.0,
                    start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ReferencePath:
    """Reference built by driving ``templates[sequence[0]]``, then ``[1]``, … end to end.

    Each template ``(n, 2)`` is placed in the frame of the pose where the previous one
    ended (its last waypoint; heading from its last segment, advanced by half a step of
    its yaw rate); all waypoints with their times (``horizon/n`` apart) then go through
    :func:`~models.vehicle.reference_from_waypoints`.
    """
    templates = np.asarray(templates, dtype=float)
    if templates.ndim != 3 or templates.shape[2] != 2:
        raise ValueError(f"templates must have shape (K, n, 2) in metres, got {templates.shape}")
    kin = template_kinematics(templates, horizon_s)
    n = templates.shape[1]
    dt = horizon_s / n
    x, y, yaw = start
    pts, times = [], []
    tt = 0.0
    for idx in sequence:
        tpl = templates[int(idx)]
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.stack([x + c * tpl[:, 0] - s * tpl[:, 1], y + s * tpl[:, 0] + c * tpl[:, 1]], axis=1)
        pts.append(world)
        times.append(tt + dt * np.arange(1, n + 1))
        tt += horizon_s
        x, y = world[-1]
        if np.linalg.norm(tpl[-1] - tpl[-2]) > 1e-3:
            yaw = yaw + float(kin["yaw_end"][int(idx)])
    return reference_from_waypoints(np.concatenate(pts), np.concatenate(times), start=start)
