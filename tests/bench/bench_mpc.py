"""MPC vs pure pursuit in closed loop; MPC step time.

Every run drives the same reference with both controllers on the same plant and noise
(``SimConfig.realistic``: wheelbase and steering ratio 2 % off the controllers' model,
0.1 s steering and 0.3 s powertrain lag, localisation noise σ 2 cm / 0.002 rad /
0.05 m/s, actuator noise). References:

- synthetic ground-truth-like drives (:func:`models.sim.synthetic_path`): curvy roads
  with turns, S-bends and clothoid transitions, speeds 5-15 m/s with stops, and three
  drives at a constant 5, 10 and 15 m/s;
- template-chained drives: chains of 4 s template paths. The dataset's K-means
  templates do not exist yet, so the templates here are stand-ins made by
  :func:`models.sim.arc_templates` (constant-curvature, constant-acceleration arcs at
  5-15 m/s and up to ±2 m/s² lateral acceleration), chained by
  :func:`models.sim.template_sequence` (speed and yaw-rate continuity).

A third set gives the controllers, every period, a fresh 8-waypoint 4 s path in the
ego frame (``SimConfig.ego_paths``), as the driving agent will.

Lateral errors are pooled over all steps of all runs (RMS of the true rear axle's
offset from the path, before the path's stopping extension). Step times are the wall
time of a whole controller step (linearisation, QP update and solve); the baseline of
the solve-time figures is the same MPC with OSQP set up afresh at every step (no warm
start), on one of the drives.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from models.mpc import MPC, MPCConfig
from models.pure_pursuit import PurePursuit
from models.sim import (
    SimConfig,
    SyntheticPathConfig,
    arc_templates,
    chain_templates,
    simulate,
    synthetic_path,
    template_sequence,
)
from models.vehicle import ActuatorLimits
from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)

TOL = 1e-9  # applied commands are clipped onto the limits


def _references(quick: bool) -> dict[str, list]:
    """Named groups of reference paths; quick mode uses fewer and shorter ones."""
    n_mixed, length, fixed_s, n_chains, chain_len = (2, 300.0, 20.0, 1, 8) if quick else (6, 800.0, 60.0, 4, 20)
    synthetic = [synthetic_path(seed, SyntheticPathConfig(length_m=length)) for seed in range(n_mixed)]
    for i, v in enumerate((5.0, 10.0, 15.0)):
        cfg = SyntheticPathConfig(length_m=fixed_s * v, speed_min_mps=v, speed_max_mps=v, stop_prob=0.0)
        synthetic.append(synthetic_path(100 + i, cfg))
    templates = arc_templates()
    chained = [chain_templates(templates, template_sequence(templates, chain_len, seed=200 + i))
               for i in range(n_chains)]
    return {"synthetic": synthetic, "templates": chained}


def _violating_steps(res, limits: ActuatorLimits) -> int:
    """Steps whose applied command exceeds a limit (angle, rate, accel, jerk, pedals)."""
    d = np.concatenate([[res.delta0], res.delta])
    a = np.concatenate([[res.accel0], res.accel])
    rate, jerk = np.diff(d) / res.dt, np.diff(a) / res.dt
    bad = (
        (np.abs(res.delta) > limits.steer_max_rad + TOL)
        | (np.abs(rate) > limits.steer_rate_max_radps + TOL)
        | (res.accel > limits.accel_max_mps2 + TOL) | (res.accel < limits.accel_min_mps2 - TOL)
        | (jerk > limits.jerk_max_mps3 + TOL) | (jerk < limits.jerk_min_mps3 - TOL)
        | ((res.throttle > 0) & (res.brake > 0))
        | (res.throttle < 0) | (res.throttle > 1) | (res.brake < 0) | (res.brake > 1)
    )
    return int(bad.sum())


def _rms(errors: list[np.ndarray]) -> float:
    e = np.concatenate(errors)
    return float(np.sqrt(np.mean(e**2)))


@register("mpc", figures=[
    "mpc.lateral_rms_m", "mpc.pure_pursuit_lateral_rms_m", "mpc.lateral_rms_synthetic_m", "mpc.lateral_rms_templates_m",
    "mpc.lateral_rms_ego_paths_m", "mpc.lateral_max_m", "mpc.limit_violation_steps", "mpc.fallback_steps",
    "mpc.solve_ms_p50", "mpc.solve_ms_p95"],
    sources=["models/mpc.py", "models/pure_pursuit.py", "models/sim.py", "models/vehicle.py"])
def bench_mpc(quick: bool) -> list[Figure]:
    refs = _references(quick)
    limits = ActuatorLimits()
    err = {(c, g): [] for c in ("mpc", "pp") for g in refs}
    worst = {"mpc": 0.0, "pp": 0.0}
    bad = {"mpc": 0, "pp": 0}
    fallbacks = 0
    wall, cpu = [], []
    run = 0
    for group, paths in refs.items():
        for ref in paths:
            cfg = SimConfig.realistic(seed=run)
            run += 1
            for name, ctrl in (("mpc", MPC()), ("pp", PurePursuit())):
                res = simulate(ctrl, ref, cfg)
                err[(name, group)].append(res.lateral_error[res.in_path])
                worst[name] = max(worst[name], res.lateral_max)
                bad[name] += _violating_steps(res, limits)
                if name == "mpc":
                    fallbacks += int(res.fallback.sum())
                    wall.append(res.solve_ms)
                    cpu.append(res.cpu_ms)
                log.info("%s %s run %d: lateral RMS %.4f m, max %.3f m", group, name, run, res.lateral_rms,
                         res.lateral_max)
    # the agent's use: a fresh 8-waypoint ego-frame path every period, on the mixed-speed drives
    ego_err = {"mpc": [], "pp": []}
    for i, ref in enumerate(refs["synthetic"][: 1 if quick else 2]):
        cfg = dataclasses.replace(SimConfig.realistic(seed=300 + i), ego_paths=True)
        for name, ctrl in (("mpc", MPC()), ("pp", PurePursuit())):
            res = simulate(ctrl, ref, cfg)
            ego_err[name].append(res.lateral_error[res.in_path])
            bad[name] += _violating_steps(res, limits)
    # baseline of the step time: OSQP set up from scratch each step, on the first synthetic drive
    cold = simulate(MPC(config=MPCConfig(warm_start=False)), refs["synthetic"][0], SimConfig.realistic(seed=0))
    wall_ms, cpu_ms = np.concatenate(wall), np.concatenate(cpu)
    rms = {(c, g): _rms(err[(c, g)]) for c in ("mpc", "pp") for g in refs}
    rms_all = {c: _rms([e for g in refs for e in err[(c, g)]]) for c in ("mpc", "pp")}
    n_steps = len(wall_ms)
    common = f"{run} drives, {n_steps} steps, realistic plant (lag, 2 % model error, noise)"
    figs = [
        Figure("mpc.lateral_rms_m", rms_all["mpc"], "m", baselines={"pure_pursuit": rms_all["pp"]}, better="lower",
               target=0.2, target_op="<=", note=f"all drives pooled; {common}"),
        Figure("mpc.pure_pursuit_lateral_rms_m", rms_all["pp"], "m",
               note="pure pursuit + PID on the same drives, plant and noise"),
        Figure("mpc.lateral_rms_synthetic_m", rms[("mpc", "synthetic")], "m", baselines={"pure_pursuit": rms[("pp", "synthetic")]}, better="lower", target=0.2,
               note="synthetic ground-truth-like drives, 5-15 m/s with stops, and constant 5/10/15 m/s"),
        Figure("mpc.lateral_rms_templates_m", rms[("mpc", "templates")], "m", baselines={"pure_pursuit": rms[("pp", "templates")]}, better="lower", target=0.2,
               note="chains of stand-in arc templates (the dataset's K-means templates come later)"),
        Figure("mpc.lateral_rms_ego_paths_m", _rms(ego_err["mpc"]), "m", baselines={"pure_pursuit": _rms(ego_err["pp"])}, better="lower", target=0.2,
               note="as the agent drives: a fresh 8-waypoint 4 s ego-frame path each period"),
        Figure("mpc.lateral_max_m", worst["mpc"], "m", baselines={"pure_pursuit": worst["pp"]}, better="lower",
               note="largest |lateral error| of any step"),
        Figure("mpc.limit_violation_steps", bad["mpc"], "steps", baseline=bad["pp"], baseline_name="pure_pursuit",
               target=0, target_op="<=",
               note="applied commands beyond steering angle/rate, accel/jerk or pedal limits"),
        Figure("mpc.fallback_steps", fallbacks, "steps", target=0, target_op="<=",
               note="steps where the QP failed and the safe braking command was applied"),
        Figure("mpc.solve_ms_p50", float(np.percentile(wall_ms, 50)), "ms",
               baseline=float(np.percentile(cold.solve_ms, 50)), baseline_name="osqp_setup_every_step",
               target=10.0, note=f"wall time of a whole MPC step; CPU time p50 {np.percentile(cpu_ms, 50):.2f} ms"),
        Figure("mpc.solve_ms_p95", float(np.percentile(wall_ms, 95)), "ms",
               baseline=float(np.percentile(cold.solve_ms, 95)), baseline_name="osqp_setup_every_step",
               target=10.0, note=f"wall time of a whole MPC step; CPU time p95 {np.percentile(cpu_ms, 95):.2f} ms "
               "(wall − CPU = preemption on a shared machine)"),
    ]
    return figs
