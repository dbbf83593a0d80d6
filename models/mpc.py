"""Linear time-varying MPC for the kinematic bicycle, solved as a QP with OSQP.

Each call of :meth:`MPC.step` plans ``H`` steps of ``dt`` seconds (default 30 × 0.1 s
= 3 s) and applies the first one:

1. Delay compensation: with ``input_delay_s > 0`` (an actuator that responds late, e.g.
   a steering motor's ≈0.1 s) plan from the state predicted that far ahead under the
   command already sent, with the reference clock advanced as much (as Autoware's MPC
   follower does). Everything is then expressed in that state's frame (origin at the
   rear axle, x along its heading), which keeps the QP's numbers small wherever the
   car is in the world.
2. Nominal controls = the previous plan shifted by one step (on the first call the path's
   curvature feed-forward); nominal states = an RK4 rollout of the bicycle under them.
3. Reference points: the path pose at the arc length onto which each nominal state
   projects (lateral and heading errors are measured there), and the speed the path's
   timing asks for at ``t + k·dt`` and the arc length it advances by from ``t`` (speed
   and along-track errors; along-track relative to where the car is, so a car that
   fell behind, e.g. after a stop, is not pushed to catch up).
4. Linearise the RK4 step around each nominal point (central differences, vectorised
   over the horizon): ``z[k+1] ≈ A_k z[k] + B_k u[k] + c_k``.
5. Update the OSQP problem in place (the sparsity pattern never changes, so only the
   values of ``P``, ``q``, ``A``, ``l``, ``u`` are replaced), warm start from the
   nominal, solve.
6. Clip the first control onto the actuator limits (it already satisfies them up to
   the solver's tolerance), map it to steering-wheel angle and pedals.

Decision vector ``X = [z_0 … z_H, u_0 … u_{H-1}]`` with ``z = [x, y, yaw, v]`` (m, m, rad,
m/s) and ``u = [delta, a]`` (road-wheel rad, m/s²; held over each step). Constraints:
``z_0`` = the (delay-compensated) measured state; the linearised dynamics; ``|delta| ≤ steer_max``,
``a ∈ [accel_min, accel_max]``; ``|Δdelta| ≤ steer_rate·dt`` and ``Δa ∈ [jerk_min,
jerk_max]·dt`` (the first step relative to the previously applied command); a hard cap
``v ≤ speed_max``. The speed has no lower bound (with jerk limits ``v ≥ 0`` can be
infeasible near a stop; the car's brakes hold it at 0, so a plan may show a slightly
negative speed there). Cost (per step, the last one ``terminal_factor`` times heavier)::

    w_lateral e_lat² + w_heading e_yaw² + w_along e_s² + w_speed (v − v_ref)²
    + w_steer (delta − atan(L κ))² + w_accel (a − a_ref)²
    + w_steer_rate (Δdelta/dt)² + w_jerk (Δa/dt)²

With the previous command clipped into its box the QP is always feasible (holding the
command is a solution) unless the speed cap is below what the car can brake to; any
status other than solved (or an exception, or non-finite data) makes the controller
log a warning and apply a safe fallback: hold the steering, brake at
``fallback_decel_mps2`` within the jerk limit.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from models.vehicle import (
    NU,
    NX,
    ActuatorLimits,
    ControlCommand,
    Powertrain,
    ReferencePath,
    VehicleParams,
    bicycle_step,
    check_state,
    clip_command,
    make_command,
    rollout,
    wrap_angle,
)

log = logging.getLogger(__name__)

INF = 1e30  # OSQP's infinity
_OK_STATUS = ("solved", "solved inaccurate")


@dataclass(frozen=True)
class MPCConfig:
    """Horizon, weights and solver settings of :class:`MPC` (weights per unit², see module doc)."""

    dt_s: float = 0.1  # step of the plan = control period: 10 Hz, the dataset's frame rate
    horizon_steps: int = 30  # 3 s ahead: enough to brake from 15 m/s at 5 m/s², within a 4 s path
    w_lateral: float = 100.0  # 1/m²: the quantity the targets are about
    w_heading: float = 60.0  # 1/rad²: damps the lateral loop (0.1 rad costs like 8 cm)
    w_along: float = 0.3  # 1/m²: keep the path's timing without fighting the speed term
    w_speed: float = 1.0  # s²/m²
    w_steer: float = 10.0  # 1/rad²: stay near the curvature's feed-forward angle
    w_accel: float = 0.2  # s⁴/m²: stay near the speed profile's acceleration
    w_steer_rate: float = 3.0  # s²/rad²: smooth steering without lagging the curvature
    w_jerk: float = 0.1  # s⁶/m²: smooth pedals
    terminal_factor: float = 3.0  # heavier last step: stands in for the cost beyond the horizon
    input_delay_s: float = 0.1  # actuator latency to compensate, s: an EPS motor's ≈0.1 s; keeps a stiff tune stable
    max_along_error_m: float = 5.0  # clip of the along-track target: catch up gently when late
    speed_max_mps: float = 36.0  # hard cap on the planned speed (130 km/h)
    fallback_decel_mps2: float = -4.0  # braking of the fallback command when the QP fails
    large_error_m: float = 1.0  # a plan deviating more than this is logged (debug) as not trackable
    project_window_m: float = 8.0  # half window of the path projection (keeps U-turns on their branch)
    eps_abs: float = 1e-4  # OSQP absolute tolerance
    eps_rel: float = 1e-4  # OSQP relative tolerance
    max_iter: int = 4000  # OSQP iteration cap; hitting it counts as a failure
    time_limit_s: float = 0.0  # OSQP time limit per solve, s (0 = none)
    warm_start: bool = True  # keep the OSQP object and warm start it; False sets it up afresh each step

    def __post_init__(self) -> None:
        if self.dt_s <= 0 or self.horizon_steps < 2:
            raise ValueError(f"MPCConfig needs dt_s > 0 and horizon_steps >= 2, got {self.dt_s}, {self.horizon_steps}")
        weights = [self.w_lateral, self.w_heading, self.w_along, self.w_speed, self.w_steer,
                   self.w_accel, self.w_steer_rate, self.w_jerk, self.terminal_factor]
        if min(weights) < 0:
            raise ValueError(f"MPCConfig weights must be >= 0, got {weights}")
        if self.speed_max_mps <= 0 or self.fallback_decel_mps2 >= 0:
            raise ValueError("MPCConfig needs speed_max_mps > 0 and fallback_decel_mps2 < 0")

    @property
    def horizon_s(self) -> float:
        """Length of the plan, s."""
        return self.dt_s * self.horizon_steps


class MPC:
    """LTV-MPC path tracker; one instance per vehicle (it keeps the previous plan and command).

    Example::

        mpc = MPC()
        ref = reference_from_waypoints(traj_future.reshape(8, 2), 0.5 * np.arange(1, 9))
        cmd = mpc.step(np.array([0.0, 0.0, 0.0, speed]), ref, t=0.0)
        cmd.steering_wheel_deg, cmd.throttle, cmd.brake
    """

    def __init__(
        self,
        vehicle: VehicleParams | None = None,
        limits: ActuatorLimits | None = None,
        powertrain: Powertrain | None = None,
        config: MPCConfig | None = None,
    ) -> None:
        self.vehicle = vehicle or VehicleParams()
        self.limits = limits or ActuatorLimits()
        self.powertrain = powertrain or Powertrain()
        self.config = config or MPCConfig()
        self._build_pattern()
        self._solver: osqp.OSQP | None = None
        self.reset()

    # ------------------------------------------------------------------ public

    def reset(self, delta: float = 0.0, accel: float = 0.0) -> None:
        """Forget the plan; set the previously applied command (road-wheel rad, m/s²)."""
        self.prev_delta, self.prev_accel = self.limits.clip_box(delta, accel)
        self._u_plan: np.ndarray | None = None  # (H, 2) last solved controls
        self._s_hint: float | None = None  # arc length of the vehicle on the last reference
        self._ref: ReferencePath | None = None  # that reference (held, so identity is reliable)

    def step(self, state: np.ndarray, ref: ReferencePath, t: float = 0.0) -> ControlCommand:
        """Plan and return the command for the next control period.

        Args:
            state: ``(4,)`` [x m, y m, yaw rad, v m/s] of the rear axle, in ``ref``'s frame.
            ref: the reference path (geometry by arc length, speed by time).
            t: time on ``ref``'s clock, s (0 for a path made now, e.g. the agent's 4 s path).

        Returns:
            The command; its ``predicted`` states are in ``ref``'s frame and, when solved,
            ``info["controls"]`` holds the planned ``(H, 2)`` [road-wheel rad, m/s²].

        Raises:
            ValueError: if ``state`` has NaN / inf entries or the wrong size.
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        z = check_state(state)
        cfg, H = self.config, self.config.horizon_steps
        if self._ref is not ref:  # a new path: search it whole once
            self._s_hint, self._ref = None, ref
        s0 = ref.project(z[:2], self._s_hint, cfg.project_window_m)
        self._s_hint = s0
        e_lat0, e_yaw0 = ref.errors(z, s0)
        zp, sp0, tp = z, s0, t
        if cfg.input_delay_s > 0:  # plan from where the car will be when this command acts
            zp = bicycle_step(z, np.array([self.prev_delta, self.prev_accel]), cfg.input_delay_s,
                              self.vehicle.wheelbase_m)
            sp0 = ref.project(zp[:2], s0, cfg.project_window_m)
            tp = t + cfg.input_delay_s

        data = self._problem_data(zp, ref, tp, sp0)
        sol, status = self._solve(data)
        if sol is None:
            cmd = self._fallback(z, status)
        else:
            zs = sol[: NX * (H + 1)].reshape(H + 1, NX)
            us = sol[NX * (H + 1):].reshape(H, NU)
            delta, accel = clip_command(us[0, 0], us[0, 1], self.prev_delta, self.prev_accel,
                                        self.limits, cfg.dt_s)
            self._u_plan = us
            pred_lat = np.abs(np.einsum("kj,kj->k", data["normal"], zs[1:, :2] - data["ref_xy"]))
            cmd = make_command(delta, accel, z[3], self.vehicle, self.powertrain, self.limits,
                               self._to_world(zs, zp), status="solved",
                               predicted_lateral_max_m=float(pred_lat.max()),
                               info={"osqp_status": status, "iterations": data.get("iter", 0),
                                     "controls": us})
            if cmd.predicted_lateral_max_m > cfg.large_error_m:
                log.debug("MPC plan deviates %.2f m from the path at t=%.2f s (beyond the steering limit?)",
                          cmd.predicted_lateral_max_m, t)
        self.prev_delta, self.prev_accel = cmd.road_wheel_rad, cmd.accel_mps2
        cmd.lateral_error_m, cmd.heading_error_rad = e_lat0, e_yaw0
        cmd.solve_ms = 1e3 * (time.perf_counter() - t0)
        cmd.cpu_ms = 1e3 * (time.thread_time() - c0)
        return cmd

    # ------------------------------------------------------------------ QP structure

    def _iz(self, k: int) -> int:
        return NX * k

    def _iu(self, k: int) -> int:
        return NX * (self.config.horizon_steps + 1) + NU * k

    def _build_pattern(self) -> None:
        """Fix the sparsity of P (upper triangle) and A and the map from our value order to CSC."""
        H = self.config.horizon_steps
        self.n = NX * (H + 1) + NU * H
        # ---- A: rows [z0 (4) | dynamics (4H) | input box (2H) | input rate (2H) | speed cap (H)]
        rows, cols, vals = [], [], []

        def add(r, c, v=1.0):
            rows.append(r)
            cols.append(c)
            vals.append(v)

        for i in range(NX):  # z_0 = measured
            add(i, self._iz(0) + i)
        r = NX
        for k in range(H):  # dynamics: A_k z_k + B_k u_k - z_{k+1} = -c_k (values set per step)
            for i in range(NX):
                for j in range(NX):
                    add(r + i, self._iz(k) + j, 0.0)
                for j in range(NU):
                    add(r + i, self._iu(k) + j, 0.0)
                add(r + i, self._iz(k + 1) + i, -1.0)
            r += NX
        self._n_dyn_entries = H * NX * (NX + NU + 1)
        self._row_box = r
        for k in range(H):  # u_k within its box
            for j in range(NU):
                add(r, self._iu(k) + j)
                r += 1
        self._row_rate = r
        for k in range(H):  # u_k - u_{k-1} within rate·dt (u_{-1}: the applied command, in l/u)
            for j in range(NU):
                add(r, self._iu(k) + j)
                if k > 0:
                    add(r, self._iu(k - 1) + j, -1.0)
                r += 1
        self._row_speed = r
        for k in range(1, H + 1):  # v_k <= speed cap
            add(r, self._iz(k) + 3)
            r += 1
        self.m = r
        self._A_perm, self._A_csc = _csc_pattern(np.array(rows), np.array(cols), (self.m, self.n))
        self._A_const = np.array(vals)  # COO order; the dynamics slice is overwritten per step
        # ---- P (upper triangle): per state step 5 entries, inputs tridiagonal per channel
        prow, pcol = [], []
        for k in range(1, H + 1):
            b = self._iz(k)
            for rr, cc in ((0, 0), (0, 1), (1, 1), (2, 2), (3, 3)):
                prow.append(b + rr)
                pcol.append(b + cc)
        for k in range(H):
            for j in range(NU):
                prow.append(self._iu(k) + j)
                pcol.append(self._iu(k) + j)
                if k > 0:
                    prow.append(self._iu(k - 1) + j)
                    pcol.append(self._iu(k) + j)
        self._P_perm, self._P_csc = _csc_pattern(np.array(prow), np.array(pcol), (self.n, self.n))
        # constant input part of P: Hessian of w (u - ff)² + w_rate (Δu/dt)²
        cfg, dt = self.config, self.config.dt_s
        w_in = (cfg.w_steer, cfg.w_accel)
        w_rate = (cfg.w_steer_rate / dt**2, cfg.w_jerk / dt**2)
        vals = []
        for k in range(H):
            for j in range(NU):
                n_terms = 2 if k < H - 1 else 1  # (u_k - u_{k-1}) and (u_{k+1} - u_k)
                vals.append(2 * w_in[j] + 2 * w_rate[j] * n_terms)
                if k > 0:
                    vals.append(-2 * w_rate[j])
        self._P_input = np.array(vals)
        self._w_rate = np.array(w_rate)

    # ------------------------------------------------------------------ per-step data

    def _problem_data(self, z: np.ndarray, ref: ReferencePath, t: float, s0: float) -> dict:
        """Nominal, reference and linearisation in the vehicle frame → P, q, A, l, u values."""
        cfg, H, dt, L = self.config, self.config.horizon_steps, self.config.dt_s, self.vehicle.wheelbase_m
        c0, s0n = math.cos(z[2]), math.sin(z[2])
        rot = np.array([[c0, s0n], [-s0n, c0]])  # world → vehicle frame
        tk = t + dt * np.arange(H + 1)
        v_ref = ref.speed_at(tk)
        a_ref = np.diff(v_ref) / dt
        s_ref = ref.arc_at(tk) - ref.arc_at(t) + s0  # along-track target relative to where we are

        # nominal controls and rollout (vehicle frame)
        if self._u_plan is None:
            _, _, _, kap = ref.pose_at(np.maximum.accumulate(s_ref[:-1]))
            u_nom = np.stack([np.arctan(L * kap), a_ref], axis=1)
        else:
            u_nom = np.vstack([self._u_plan[1:], self._u_plan[-1:]])
        u_nom[:, 0] = np.clip(u_nom[:, 0], -self.limits.steer_max_rad, self.limits.steer_max_rad)
        zl0 = np.array([0.0, 0.0, 0.0, z[3]])
        z_nom = rollout(zl0, u_nom, dt, L)

        # reference geometry at the projections of the nominal states
        xy_world = z[:2] + z_nom[1:, :2] @ rot  # (H, 2)
        travelled = np.cumsum(np.linalg.norm(np.diff(z_nom[:, :2], axis=0), axis=1))
        s_nom = ref.project(xy_world, s0 + travelled, cfg.project_window_m)
        s_nom = np.maximum.accumulate(np.maximum(s_nom, s0))
        xr, yr, yawr, kap = ref.pose_at(s_nom)
        ref_xy = (np.stack([xr, yr], axis=1) - z[:2]) @ rot.T
        yaw_l = z_nom[1:, 2] + wrap_angle(yawr - z[2] - z_nom[1:, 2])  # continuous with the nominal
        normal = np.stack([-np.sin(yaw_l), np.cos(yaw_l)], axis=1)
        tangent = np.stack([np.cos(yaw_l), np.sin(yaw_l)], axis=1)
        along_off = np.clip(s_ref[1:] - s_nom, -cfg.max_along_error_m, cfg.max_along_error_m)
        d_lat = np.einsum("kj,kj->k", normal, ref_xy)
        d_al = np.einsum("kj,kj->k", tangent, ref_xy) + along_off

        # cost
        f = np.ones(H)
        f[-1] = cfg.terminal_factor
        wl, wa = 2 * f * cfg.w_lateral, 2 * f * cfg.w_along
        pxx = wl * normal[:, 0] ** 2 + wa * tangent[:, 0] ** 2
        pxy = wl * normal[:, 0] * normal[:, 1] + wa * tangent[:, 0] * tangent[:, 1]
        pyy = wl * normal[:, 1] ** 2 + wa * tangent[:, 1] ** 2
        pyaw = 2 * f * cfg.w_heading
        pv = 2 * f * cfg.w_speed
        P_state = np.stack([pxx, pxy, pyy, pyaw, pv], axis=1).ravel()
        Px = np.concatenate([P_state, self._P_input])[self._P_perm]
        q = np.zeros(self.n)
        qs = q[: NX * (H + 1)].reshape(H + 1, NX)
        qs[1:, :2] = -(wl * d_lat)[:, None] * normal - (wa * d_al)[:, None] * tangent
        qs[1:, 2] = -pyaw * yaw_l
        qs[1:, 3] = -pv * v_ref[1:]
        qu = q[NX * (H + 1):].reshape(H, NU)
        delta_ff = np.arctan(L * kap)
        qu[:, 0] = -2 * cfg.w_steer * delta_ff
        qu[:, 1] = -2 * cfg.w_accel * a_ref
        qu[0] -= 2 * self._w_rate * np.array([self.prev_delta, self.prev_accel])

        # linearised dynamics
        Ad, Bd, fd = _linearise(z_nom[:-1], u_nom, dt, L)
        cvec = fd - np.einsum("kij,kj->ki", Ad, z_nom[:-1]) - np.einsum("kij,kj->ki", Bd, u_nom)
        blocks = np.empty((H, NX, NX + NU + 1))
        blocks[:, :, :NX] = Ad
        blocks[:, :, NX:NX + NU] = Bd
        blocks[:, :, -1] = -1.0
        Avals = self._A_const.copy()
        Avals[NX: NX + self._n_dyn_entries] = blocks.ravel()
        Ax = Avals[self._A_perm]

        lo = np.empty(self.m)
        hi = np.empty(self.m)
        lo[:NX] = hi[:NX] = zl0
        lo[NX:self._row_box] = hi[NX:self._row_box] = -cvec.ravel()
        lim = self.limits
        lo[self._row_box:self._row_rate] = np.tile([-lim.steer_max_rad, lim.accel_min_mps2], H)
        hi[self._row_box:self._row_rate] = np.tile([lim.steer_max_rad, lim.accel_max_mps2], H)
        rate_lo = np.tile([-lim.steer_rate_max_radps * dt, lim.jerk_min_mps3 * dt], H)
        rate_hi = np.tile([lim.steer_rate_max_radps * dt, lim.jerk_max_mps3 * dt], H)
        rate_lo[:NU] += [self.prev_delta, self.prev_accel]
        rate_hi[:NU] += [self.prev_delta, self.prev_accel]
        lo[self._row_rate:self._row_speed], hi[self._row_rate:self._row_speed] = rate_lo, rate_hi
        lo[self._row_speed:] = -INF
        hi[self._row_speed:] = cfg.speed_max_mps
        x0 = np.concatenate([z_nom.ravel(), u_nom.ravel()])
        return {"Px": Px, "q": q, "Ax": Ax, "l": lo, "u": hi, "x0": x0,
                "normal": normal, "ref_xy": ref_xy}

    def _solve(self, d: dict) -> tuple[np.ndarray | None, str]:
        """Update (or set up) OSQP with this step's values and solve; (solution or None, status)."""
        if not all(np.all(np.isfinite(d[k])) for k in ("Px", "q", "Ax", "x0")) or np.any(
            np.isnan(d["l"]) | np.isnan(d["u"])
        ):
            return None, "non-finite problem data"
        if np.any(d["l"] > d["u"]):
            return None, "inconsistent bounds (l > u)"
        try:
            if self._solver is None or not self.config.warm_start:
                self._setup(d)
            else:
                self._solver.update(q=d["q"], l=d["l"], u=d["u"], Px=d["Px"], Ax=d["Ax"])
                self._solver.warm_start(x=d["x0"])
            res = self._solver.solve(raise_error=False)
        except Exception as exc:  # noqa: BLE001 - any solver failure must end in the safe fallback
            self._solver = None
            return None, f"solver error: {exc!r}"
        d["iter"] = int(res.info.iter)
        status = str(res.info.status)
        if status not in _OK_STATUS or res.x is None or not np.all(np.isfinite(res.x)):
            return None, status
        return np.array(res.x), status

    def _setup(self, d: dict) -> None:
        cfg = self.config
        P = self._P_csc.copy()
        P.data = d["Px"].copy()
        A = self._A_csc.copy()
        A.data = d["Ax"].copy()
        settings = dict(verbose=False, warm_starting=cfg.warm_start, polishing=False, eps_abs=cfg.eps_abs,
                        eps_rel=cfg.eps_rel, max_iter=cfg.max_iter, check_termination=10)
        if cfg.time_limit_s > 0:
            settings["time_limit"] = cfg.time_limit_s
        solver = osqp.OSQP()
        solver.setup(P, d["q"], A, d["l"], d["u"], **settings)
        self._solver = solver

    def _fallback(self, z: np.ndarray, reason: str) -> ControlCommand:
        """Hold the steering; ramp the acceleration down to ``fallback_decel_mps2`` at the jerk limit.

        The command stays within every actuator limit, so from a positive acceleration the
        first fallback steps release the throttle before the brake engages.
        """
        cfg = self.config
        log.warning("MPC QP failed (%s) at v=%.2f m/s; applying fallback braking at %.1f m/s²",
                    reason, z[3], cfg.fallback_decel_mps2)
        delta, accel = clip_command(self.prev_delta, cfg.fallback_decel_mps2, self.prev_delta,
                                    self.prev_accel, self.limits, cfg.dt_s)
        self._u_plan = None
        H = cfg.horizon_steps
        u = np.tile([delta, accel], (H, 1))
        pred = rollout(z, u, cfg.dt_s, self.vehicle.wheelbase_m)
        pred[:, 3] = np.maximum(pred[:, 3], 0.0)
        return make_command(delta, accel, z[3], self.vehicle, self.powertrain, self.limits, pred,
                            status=f"fallback: {reason}", info={"osqp_status": reason})

    @staticmethod
    def _to_world(zl: np.ndarray, z: np.ndarray) -> np.ndarray:
        """States ``(K, 4)`` in the vehicle frame of ``z`` → the reference frame."""
        c, s = math.cos(z[2]), math.sin(z[2])
        out = zl.copy()
        out[:, 0] = z[0] + c * zl[:, 0] - s * zl[:, 1]
        out[:, 1] = z[1] + s * zl[:, 0] + c * zl[:, 1]
        out[:, 2] = zl[:, 2] + z[2]
        return out


def _linearise(zn: np.ndarray, un: np.ndarray, dt: float, L: float, eps: float = 1e-6):
    """Jacobians of the RK4 step at ``H`` points by central differences.

    Args:
        zn: ``(H, 4)`` nominal states; un: ``(H, 2)`` nominal controls.

    Returns:
        ``A`` ``(H, 4, 4)``, ``B`` ``(H, 4, 2)``, ``f`` ``(H, 4)`` = the step at the nominal.
    """
    w = np.concatenate([zn, un], axis=1)  # (H, 6)
    pert = np.concatenate([np.eye(NX + NU), -np.eye(NX + NU)]) * eps  # (12, 6)
    wp = w[:, None, :] + pert[None]  # (H, 12, 6)
    allw = np.concatenate([w[:, None, :], wp], axis=1)  # (H, 13, 6)
    out = bicycle_step(allw[..., :NX], allw[..., NX:], dt, L)  # (H, 13, 4)
    n = NX + NU
    jac = (out[:, 1:1 + n] - out[:, 1 + n:]) / (2 * eps)  # (H, 6, 4): d out / d w_j
    jac = np.transpose(jac, (0, 2, 1))  # (H, 4, 6)
    return jac[:, :, :NX], jac[:, :, NX:], out[:, 0]


def _csc_pattern(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]):
    """CSC matrix of the pattern and the permutation from COO value order to CSC data order."""
    marks = np.arange(1, len(rows) + 1, dtype=float)
    mat = sp.coo_matrix((marks, (rows, cols)), shape=shape).tocsc()
    mat.sort_indices()
    if mat.nnz != len(rows):
        raise RuntimeError("duplicate entries in the QP sparsity pattern")
    perm = mat.data.astype(np.int64) - 1
    return perm, mat

