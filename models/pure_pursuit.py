"""Pure-pursuit steering + PID speed control: the baseline the MPC is compared with.

Steering (rear-axle pure pursuit): pick the path point ``l_d`` metres of arc ahead of
the vehicle's projection, with ``l_d = clip(lookahead_base + lookahead_gain·v, min, max)``;
with ``alpha`` its bearing in the vehicle frame and ``d`` its distance, steer
``delta = atan(2 L sin(alpha) / d)``. Speed: ``a = a_ref + kp·e + ki·∫e + kd·ė`` with
``e = v_ref(t + preview) − v`` and ``a_ref`` the reference's own acceleration; the
integral is clamped (anti-windup). The command is then projected onto the same
:class:`~models.vehicle.ActuatorLimits` as the MPC's (angle, rate, acceleration, jerk)
and returned as the same :class:`~models.vehicle.ControlCommand`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from models.vehicle import (
    ActuatorLimits,
    ControlCommand,
    Powertrain,
    ReferencePath,
    VehicleParams,
    check_state,
    clip_command,
    make_command,
    rollout,
)


@dataclass(frozen=True)
class PurePursuitConfig:
    """Gains of :class:`PurePursuit`."""

    dt_s: float = 0.1  # control period, s (same as the MPC's)
    lookahead_base_m: float = 2.0  # look-ahead at standstill
    lookahead_gain_s: float = 0.45  # look-ahead grows with speed (≈0.45 s of travel), standard tuning
    lookahead_min_m: float = 3.0  # shorter look-aheads oscillate at the steering-rate limit
    lookahead_max_m: float = 15.0  # longer ones cut corners badly
    kp: float = 1.0  # 1/s: speed error → acceleration
    ki: float = 0.1  # 1/s²
    kd: float = 0.0  # no derivative term: the speed measurement is noisy
    integral_max: float = 5.0  # anti-windup clamp of ∫e, m
    speed_preview_s: float = 0.3  # track the speed slightly ahead: covers the powertrain's lag
    horizon_steps: int = 30  # length of the reported prediction (command held), steps
    project_window_m: float = 8.0  # half window of the path projection, as the MPC's


class PurePursuit:
    """Pure pursuit + PID with the MPC's interface (``reset``, ``step``) and command format."""

    def __init__(
        self,
        vehicle: VehicleParams | None = None,
        limits: ActuatorLimits | None = None,
        powertrain: Powertrain | None = None,
        config: PurePursuitConfig | None = None,
    ) -> None:
        self.vehicle = vehicle or VehicleParams()
        self.limits = limits or ActuatorLimits()
        self.powertrain = powertrain or Powertrain()
        self.config = config or PurePursuitConfig()
        self.reset()

    def reset(self, delta: float = 0.0, accel: float = 0.0) -> None:
        """Clear the PID state; set the previously applied command (road-wheel rad, m/s²)."""
        self.prev_delta, self.prev_accel = self.limits.clip_box(delta, accel)
        self._integral = 0.0
        self._prev_err: float | None = None
        self._s_hint: float | None = None
        self._ref: ReferencePath | None = None

    def step(self, state: np.ndarray, ref: ReferencePath, t: float = 0.0) -> ControlCommand:
        """Command for the next period; arguments and result as :meth:`models.mpc.MPC.step`."""
        t0, c0 = time.perf_counter(), time.thread_time()
        z = check_state(state)
        cfg, L = self.config, self.vehicle.wheelbase_m
        if self._ref is not ref:  # a new path: search it whole once
            self._s_hint, self._ref = None, ref
        s0 = ref.project(z[:2], self._s_hint, cfg.project_window_m)
        self._s_hint = s0
        e_lat, e_yaw = ref.errors(z, s0)

        ld = float(np.clip(cfg.lookahead_base_m + cfg.lookahead_gain_s * z[3],
                           cfg.lookahead_min_m, cfg.lookahead_max_m))
        gx, gy, _, _ = ref.pose_at(s0 + ld)
        dx, dy = float(gx) - z[0], float(gy) - z[1]
        alpha = math.atan2(dy, dx) - z[2]
        dist = max(math.hypot(dx, dy), 1e-3)
        delta = math.atan2(2.0 * L * math.sin(alpha), dist)

        v_ref = float(ref.speed_at(t + cfg.speed_preview_s))
        a_ref = float((ref.speed_at(t + cfg.dt_s) - ref.speed_at(t)) / cfg.dt_s)
        err = v_ref - z[3]
        self._integral = float(np.clip(self._integral + err * cfg.dt_s, -cfg.integral_max, cfg.integral_max))
        derr = 0.0 if self._prev_err is None else (err - self._prev_err) / cfg.dt_s
        self._prev_err = err
        accel = a_ref + cfg.kp * err + cfg.ki * self._integral + cfg.kd * derr

        delta, accel = clip_command(delta, accel, self.prev_delta, self.prev_accel, self.limits, cfg.dt_s)
        self.prev_delta, self.prev_accel = delta, accel
        pred = rollout(z, np.tile([delta, accel], (cfg.horizon_steps, 1)), cfg.dt_s, L)
        pred[:, 3] = np.maximum(pred[:, 3], 0.0)
        cmd = make_command(delta, accel, z[3], self.vehicle, self.powertrain, self.limits, pred,
                           status="pure_pursuit", lateral_error_m=e_lat, heading_error_rad=e_yaw,
                           info={"lookahead_m": ld})
        cmd.solve_ms = 1e3 * (time.perf_counter() - t0)
        cmd.cpu_ms = 1e3 * (time.thread_time() - c0)
        return cmd
