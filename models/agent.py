"""The driving agent: past frames in, desired trajectory and steering / throttle / brake out.

Per frame of the dataset's rate (the recording is resampled to ``meta/info.json``'s
fps by the ingest rule), :meth:`DrivingAgent.step`:

1. **Causal odometry** (:class:`CausalOdometry`): KLT tracks on the source frame →
   :class:`autolabel.vo.MonoVO`'s *causal* pose (what is known at this frame, never the
   smoothed labels) → the body pose, integrated from the relative VO motions in the
   gravity-aligned frame of the first body pose, each step metric: with wheel speed its
   length is the mean wheel speed over the step times its duration (VO gives the
   direction and the rotation); without, the VO step times a causal scale, the median of
   the last ``2 * scale_half_window`` ratios of camera height to the road-plane height of
   the VO map. Its ``traj_past`` (DESIGN.md: 8
   waypoints at t − 4 s … t − 0.5 s in the ego frame) is quantised with the dataset's
   templates (mirrored, one codebook) into the past-trajectory token the world model was
   trained with.
2. **Tokenize** the 128x256 crop (the ingest crop of the source camera) with the VQ-VAE.
3. **GPT**: the last ``n_in`` frames ``stride_s`` apart, laid out as DESIGN.md's input
   blocks (``BOS_FRAME past_token image_tokens``), then ``BOS_TRAJ``; one KV-cached
   forward pass gives the future-trajectory template (greedy by default). Optionally
   ``future_frames`` frames are generated after it (the paper's Figure 4).
4. **Decode** the template to its path (8 waypoints at t + 0.5 … t + 4 s, metres).
5. **MPC** (:class:`models.mpc.MPC`): the reference implied by the waypoints' timing,
   planned from the current speed (wheel speed when the recording has it, else the
   odometry's), one command per frame: steering-wheel angle, throttle, brake.

Until the buffer holds ``n_in`` frames with valid past tokens (4 s of valid odometry
plus ``(n_in - 1) * stride_s``), a step has status ``warmup`` and no command; after a
gap in the odometry it warms up again. :func:`drive` runs a whole recording and writes
``controls.csv``, ``summary.json``, the Figure-3 video (predicted path projected on the
frame, bird's-eye inset) and, with ``future_frames``, Figure-4 grids (input frames,
predicted future frames, the frames that really came).

Frames/s and each part's share are measured per step (``timings_ms``: odometry,
tokenize, gpt, decode, mpc, frames = future-frame generation); reading the source and
drawing the video are timed separately and not counted in the agent's rate.
"""

from __future__ import annotations

import bisect
import csv
import json
import logging
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import D3navError

log = logging.getLogger(__name__)

PARTS = ("odometry", "tokenize", "gpt", "decode", "mpc", "frames")


class AgentError(D3navError, ValueError):
    """The agent cannot run on this input (too short, mismatched models, no calibration)."""


@dataclass(frozen=True)
class AgentConfig:
    n_in: int = 3  # input frames of the world model's window (models.gpt_train.GPTTrainConfig.n_in)
    stride_s: float = 0.5  # seconds between those frames (GPTTrainConfig.stride_s)
    temperature: float = 0.0  # trajectory token: 0 = most likely template
    top_k: int | None = None
    future_frames: int = 0  # frames to generate after the trajectory token (Figure 4); 0 = none
    future_every_s: float = 2.0  # ... at most once per this many seconds (generation is slow on a CPU)
    frame_temperature: float = 1.0  # sampling temperature of the future frames
    scale_half_window: int = 10  # causal scale: median of the last 2 * this many ratios
    camera_height_m: float | None = None  # override the recording's camera height (m)
    default_camera_height_m: float = 1.5  # used (with a warning) when the recording states none
    max_gap_s: float = 0.35  # largest step between valid odometry frames inside a past path (as the dataset)
    speed_window_s: float = 0.5  # odometry speed: displacement over this span
    use_wheel_speed: bool = True  # wheel speed (when the recording has it) for scale and current speed
    gyro_gate_deg: float = 0.5  # with an IMU: a VO step turning more than this away from the gyro takes the gyro's rotation (0 = off)
    threads: int = 1  # torch threads (one stream of batch-1 calls: 2 threads on a busy CPU were far slower)
    seed: int = 0  # sampling and RANSAC seed


@dataclass
class OdometryState:
    """One frame's causal ego-motion."""

    pose: np.ndarray  # (4, 4) body-to-world, metres, gravity-aligned frame of the first body pose
    valid: bool  # the pose is metric and from a valid VO estimate
    flag: str  # autolabel.vo flag name
    scale: float  # metres per VO unit used (NaN until known)
    scale_source: str  # "speed", "camera_height" or "none"
    speed_mps: float  # current speed estimate (NaN when unknown)


class CausalOdometry:
    """Frame-by-frame causal VO with a causal metric scale (see the module docstring).

    ``camera``: the source frames' :class:`pipelines.contracts.camera.CameraModel`;
    ``height_m`` / ``pitch_rad``: camera height over the road (m) and pitch (rad, 0 when
    unknown) that relate the camera to the body frame (:func:`autolabel.scale.body_from_camera`).
    """

    def __init__(self, camera, height_m: float, pitch_rad: float | None, cfg: AgentConfig,
                 horizon_s: float, n_waypoints: int):
        import cv2

        from autolabel.scale import body_from_camera
        from autolabel.tracking import KLTTracker, TrackerConfig
        from autolabel.vo import MonoVO
        from autolabel.vo_config import VOConfig, vo_settings

        cv2.setRNGSeed(cfg.seed)
        self.cfg, self.horizon_s, self.n_waypoints = cfg, horizon_s, n_waypoints
        self.height_m, self.pitch = float(height_m), float(pitch_rad or 0.0)
        self.tracker = KLTTracker(TrackerConfig())
        self.vo = MonoVO(camera.K, np.asarray(camera.dist), *vo_settings(VOConfig(), pitch_rad))
        self.B = body_from_camera(self.height_m, self.pitch)
        self.B_inv = np.linalg.inv(self.B)
        self.k = 0
        self.t: list[float] = []  # s
        self.P: list[np.ndarray] = []  # body positions (3,)
        self.valid: list[bool] = []
        self.poses: list[np.ndarray] = []
        self.ratios: list[float] = []  # metres per VO unit, one per measurement
        self.last_causal: np.ndarray | None = None
        self.last_valid_k: int | None = None  # last frame with a metric pose
        self.last_vo_k: int | None = None  # last frame with a valid VO pose
        self.last_wheel_speed: float | None = None  # m/s at the previous frame (when the scale is from it)
        self.gyro_overrides = 0  # VO rotations replaced by the gyro's

    def _scale(self, vo_step: float, dt: float, flag_ok: bool, wheel_speed: float | None) -> tuple[float, str]:
        cfg = self.cfg
        if wheel_speed is not None and math.isfinite(wheel_speed) and cfg.use_wheel_speed:
            ref = wheel_speed * dt
            if flag_ok and vo_step > 1e-6 and ref > 0.05:
                self.ratios.append(ref / vo_step)
            src = "speed"
        else:
            h = self.vo.road_heights[-1] if self.vo.road_heights else float("nan")
            if flag_ok and math.isfinite(h) and h > 0:
                self.ratios.append(self.height_m / h)
            src = "camera_height"
        if not self.ratios:
            return float("nan"), "none"
        return float(np.median(self.ratios[-2 * cfg.scale_half_window:])), src

    def step(self, frame: np.ndarray, t_ns: int, wheel_speed: float | None = None,
             gyro_rotation: np.ndarray | None = None) -> OdometryState:
        """Process one source frame (H, W, 3) RGB uint8 at ``t_ns``; returns its causal state.

        ``wheel_speed``: m/s at this frame (causal sample), None without a speed stream;
        ``gyro_rotation``: 3x3 body rotation since the previous frame integrated from the
        gyro (None without an IMU). A VO step whose rotation differs from it by more than
        ``AgentConfig.gyro_gate_deg`` takes the gyro's rotation (as the pose graph does)."""
        from autolabel.geometry import inv
        from autolabel.vo import FLAG_NAMES, STATIONARY, VALID_FLAGS

        ids, pts = self.tracker.step(frame)
        self.vo.process(self.k, ids, pts)
        rec = self.vo.frames[-1]
        flag, C = int(rec["flag"]), rec["causal"]
        t = t_ns / 1e9
        ok = flag in VALID_FLAGS
        prev_t = self.t[-1] if self.t else t
        step = 0.0
        rel = np.eye(4)
        if self.last_causal is not None:
            rel = inv(self.last_causal) @ C
            step = float(np.linalg.norm(rel[:3, 3]))
        scale, src = self._scale(step, t - prev_t, ok and flag != STATIONARY and self.last_vo_k == self.k - 1,
                                 wheel_speed)
        pose = self.poses[-1].copy() if self.poses else np.eye(4)
        metric = ok and math.isfinite(scale)
        if metric and self.last_valid_k == self.k - 1:  # chain from the previous valid frame
            r = rel.copy()
            v_prev = self.last_wheel_speed
            if src == "speed" and v_prev is not None and step > 1e-9:
                # wheel speed measures the step length directly; VO gives its direction
                r[:3, 3] *= 0.5 * (wheel_speed + v_prev) * (t - prev_t) / step
            elif src == "speed" and flag == STATIONARY:
                r[:3, 3] = 0.0
            else:
                r[:3, 3] *= scale
            body_rel = self.B @ r @ self.B_inv
            if gyro_rotation is not None and self.cfg.gyro_gate_deg > 0:
                c = (np.trace(gyro_rotation.T @ body_rel[:3, :3]) - 1.0) / 2.0
                if math.degrees(math.acos(min(1.0, max(-1.0, c)))) > self.cfg.gyro_gate_deg:
                    body_rel[:3, :3] = gyro_rotation
                    self.gyro_overrides += 1
            pose = pose @ body_rel
        elif metric and self.last_valid_k is not None:  # after a gap: the VO map changed, restart the chain here
            log.debug("odometry gap before frame %d: chain restarted", self.k)
        self.last_causal = C.copy()
        self.last_wheel_speed = wheel_speed if src == "speed" else None
        if ok:
            self.last_vo_k = self.k
        if metric:
            self.last_valid_k = self.k
        self.t.append(t)
        self.P.append(pose[:3, 3].copy())
        self.valid.append(bool(metric))
        self.poses.append(pose)
        self.k += 1
        return OdometryState(pose=pose, valid=bool(metric), flag=FLAG_NAMES[flag], scale=scale, scale_source=src,
                             speed_mps=self.speed(wheel_speed))

    def speed(self, wheel_speed: float | None = None) -> float:
        """Current speed, m/s: the wheel speed when given, else the odometry's over ``speed_window_s``."""
        if wheel_speed is not None and math.isfinite(wheel_speed) and self.cfg.use_wheel_speed:
            return float(wheel_speed)
        if len(self.t) < 2 or not self.valid[-1]:
            return float("nan")
        t = np.asarray(self.t)
        j = int(np.searchsorted(t, t[-1] - self.cfg.speed_window_s))
        j = min(j, len(t) - 2)
        if not all(self.valid[j:]):
            return float("nan")
        return float(np.linalg.norm(self.P[-1][:2] - self.P[j][:2]) / max(t[-1] - t[j], 1e-9))

    def past_path(self) -> np.ndarray | None:
        """DESIGN.md's ``traj_past`` of the latest frame: (2N,) float32 [x1, y1, …], metres,
        oldest first, in the current ego frame; None when the last ``horizon_s`` are not
        covered by valid odometry."""
        from autolabel.trajectory import ego_path, span_ok

        if not self.t or not self.valid[-1]:
            return None
        # only the frames the horizon can reach (one before it for the interpolation): O(window) per frame
        a = max(0, bisect.bisect_left(self.t, self.t[-1] - self.horizon_s - 1e-6) - 1)
        t = np.asarray(self.t[a:])
        step = self.horizon_s / self.n_waypoints
        offs = -self.horizon_s + step * np.arange(self.n_waypoints)
        if not span_ok(t, np.asarray(self.valid[a:]), t[-1] + offs.min(), t[-1], self.cfg.max_gap_s):
            return None
        return ego_path(np.asarray(self.P[a:]), t, self.poses[-1], t[-1] + offs).reshape(-1)


@dataclass
class AgentStep:
    """What the agent did at one frame."""

    frame_index: int
    timestamp_ns: int
    status: str  # "ok", "warmup: <why>", "fallback: <why>" (the MPC's safe braking)
    odometry: OdometryState
    crop: np.ndarray  # (128, 256, 3) uint8 tokenizer frame
    past_path: np.ndarray | None  # (N, 2) metres, oldest first, or None
    past_token: int  # template id, -1 when the past path is unknown
    traj_token: int = -1  # predicted future template, -1 in warm-up
    path: np.ndarray | None = None  # (N, 2) decoded future path, metres (t + H/N … t + H)
    command: object | None = None  # models.vehicle.ControlCommand
    future: np.ndarray | None = None  # (F, 128, 256, 3) uint8 generated future frames
    timings_ms: dict = field(default_factory=dict)


class DrivingAgent:
    """World model + decoder + MPC around a :class:`CausalOdometry` (module docstring).

    ``gpt``: a fine-tuned :class:`models.gpt.GPT` (``traj_slots``); ``tokenizer``: the
    :class:`models.vqvae.VQVAE` the dataset was encoded with; ``quantizer``: the dataset's
    :class:`models.trajectory_quantizer.TrajectoryQuantizer`; ``fps``, ``horizon_s``: the
    dataset's rate and trajectory horizon; ``camera`` / ``plan``: the source camera and its
    128x256 crop plan (:func:`autolabel.frames.crop_plan`).
    """

    def __init__(self, gpt, tokenizer, quantizer, fps: float, horizon_s: float, camera, plan,
                 height_m: float, pitch_rad: float | None, cfg: AgentConfig = AgentConfig(), mpc=None):
        import torch

        from models.gpt import WorldModelError
        from models.mpc import MPC

        if not gpt.cfg.traj_slots:
            raise AgentError("the GPT checkpoint has no trajectory slots (a pre-training checkpoint?): "
                             "use the fine-tuned one, e.g. <out>/finetune/best.pt")
        if gpt.cfg.traj_vocab != quantizer.K:
            raise AgentError(f"the GPT has K={gpt.cfg.traj_vocab} trajectory tokens, the templates K={quantizer.K}")
        if gpt.cfg.tokens_per_frame != tokenizer.cfg.tokens or gpt.cfg.image_vocab != tokenizer.cfg.codebook_size:
            raise AgentError(f"the GPT expects T={gpt.cfg.tokens_per_frame}, V_img={gpt.cfg.image_vocab}; the "
                             f"tokenizer makes T={tokenizer.cfg.tokens}, V_img={tokenizer.cfg.codebook_size}")
        self.frame_step = int(round(cfg.stride_s * fps))
        if self.frame_step < 1 or abs(self.frame_step - cfg.stride_s * fps) > 1e-6:
            raise AgentError(f"stride {cfg.stride_s} s is not a whole number of frames at {fps} Hz")
        if not 1 <= cfg.n_in <= gpt.cfg.max_frames:
            raise AgentError(f"n_in={cfg.n_in} outside [1, {gpt.cfg.max_frames}] (the model's frame embeddings)")
        need = cfg.n_in * gpt.cfg.frame_block + 2 + cfg.future_frames * gpt.cfg.frame_block
        if need > gpt.cfg.block_size:
            raise WorldModelError(f"{cfg.n_in} input + {cfg.future_frames} future frames need {need} tokens, "
                                  f"the model's block size is {gpt.cfg.block_size}")
        torch.set_num_threads(cfg.threads)
        self.gpt, self.tokenizer, self.quantizer = gpt.eval(), tokenizer.eval(), quantizer
        self.fps, self.horizon_s, self.cfg, self.plan, self.camera = fps, horizon_s, cfg, plan, camera
        self.vocab = gpt.cfg.vocab
        self.odometry = CausalOdometry(camera, height_m, pitch_rad, cfg, horizon_s, quantizer.waypoints)
        self.mpc = mpc or MPC()
        self.buffer: deque = deque(maxlen=(cfg.n_in - 1) * self.frame_step + 1)  # (tokens, past token, crop)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.k = 0
        self.last_future_t: float | None = None

    @property
    def min_frames(self) -> int:
        """Frames before the first possible prediction: the past horizon plus the window."""
        return int(math.ceil(self.horizon_s * self.fps)) + (self.cfg.n_in - 1) * self.frame_step + 1

    def waypoint_times(self) -> np.ndarray:
        """(N,) s after now of the path's waypoints."""
        n = self.quantizer.waypoints
        return self.horizon_s / n * np.arange(1, n + 1)

    def step(self, frame: np.ndarray, t_ns: int, wheel_speed: float | None = None,
             gyro_rotation: np.ndarray | None = None) -> AgentStep:
        """One source frame (H, W, 3) RGB uint8 at ``t_ns`` ns → :class:`AgentStep`
        (``wheel_speed`` m/s and ``gyro_rotation`` 3x3 since the last frame: see :class:`CausalOdometry`)."""
        import torch

        from autolabel.frames import apply_crop
        from models.gpt_sample import sample_frames, sample_trajectory
        from models.vehicle import reference_from_waypoints
        from models.vqvae import to_frames, to_model
        from pipelines.contracts.schema import build_context

        tm: dict[str, float] = dict.fromkeys(PARTS, 0.0)
        t0 = time.perf_counter()
        odo = self.odometry.step(frame, t_ns, wheel_speed, gyro_rotation)
        past = self.odometry.past_path()
        past_tok = int(self.quantizer.encode_past(past[None])[0]) if past is not None else -1
        t1 = time.perf_counter()
        tm["odometry"] = 1e3 * (t1 - t0)

        crop = apply_crop(frame, self.plan)
        with torch.no_grad():
            tokens = self.tokenizer.encode_indices(to_model(crop[None]))[0].numpy()
        t2 = time.perf_counter()
        tm["tokenize"] = 1e3 * (t2 - t1)
        if past_tok < 0:
            self.buffer.clear()  # a window never spans frames without a past token (as in training)
        else:
            self.buffer.append((tokens, past_tok, crop))
        st = AgentStep(self.k, int(t_ns), "ok", odo, crop, None if past is None else past.reshape(-1, 2), past_tok,
                       timings_ms=tm)
        self.k += 1
        if len(self.buffer) < self.buffer.maxlen:
            why = ("no past trajectory yet (odometry covers less than "
                   f"{self.horizon_s:g} s)" if past_tok < 0 else
                   f"{len(self.buffer)} of {self.buffer.maxlen} buffered frames")
            st.status = f"warmup: {why}"
            return st

        picks = [self.buffer[i] for i in range(0, self.buffer.maxlen, self.frame_step)]
        ctx = build_context(self.vocab, np.stack([p[0] for p in picks]), np.array([p[1] for p in picks]))
        ctx_t = torch.from_numpy(ctx)[None]
        st.traj_token = int(sample_trajectory(self.gpt, ctx_t, self.cfg.temperature, self.cfg.top_k,
                                              generator=self.generator)[0])
        t3 = time.perf_counter()
        tm["gpt"] = 1e3 * (t3 - t2)

        path = self.quantizer.decode(np.array([st.traj_token]))[0].reshape(-1, 2).astype(np.float64)
        st.path = path
        ref = reference_from_waypoints(path, self.waypoint_times())
        t4 = time.perf_counter()
        tm["decode"] = 1e3 * (t4 - t3)

        v = odo.speed_mps if math.isfinite(odo.speed_mps) else float(np.linalg.norm(path[0]) / self.waypoint_times()[0])
        st.command = self.mpc.step(np.array([0.0, 0.0, 0.0, max(v, 0.0)]), ref, t=0.0)
        if not st.command.ok:
            st.status = st.command.status
            log.warning("frame %d: MPC %s", st.frame_index, st.command.status)
        t5 = time.perf_counter()
        tm["mpc"] = 1e3 * (t5 - t4)

        t_s = t_ns / 1e9
        if self.cfg.future_frames > 0 and (self.last_future_t is None or
                                           t_s - self.last_future_t >= self.cfg.future_every_s - 1e-9):
            self.last_future_t = t_s
            prefix = torch.cat([ctx_t, torch.tensor([[self.vocab.bos_traj, self.vocab.traj_token(st.traj_token)]])], dim=1)
            gen = sample_frames(self.gpt, prefix, self.cfg.future_frames, temperature=self.cfg.frame_temperature,
                                top_k=self.cfg.top_k, generator=self.generator)
            with torch.no_grad():
                st.future = to_frames(self.tokenizer.decode_indices(gen[0]))
            tm["frames"] = 1e3 * (time.perf_counter() - t5)
        return st


# ---------------------------------------------------------------- drawing


def project_ground(points_xy: np.ndarray, T_body_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Road points (M, 2) [x forward, y left] metres in the body frame → pixels (M, 2) of a
    camera with intrinsics ``K`` (3x3) and ``T_body_cam``; also (M,) bool: in front (z > 0.5 m)."""
    p = np.c_[points_xy, np.zeros(len(points_xy)), np.ones(len(points_xy))]
    c = (np.linalg.inv(T_body_cam) @ p.T).T[:, :3]
    front = c[:, 2] > 0.5
    uv = (K @ c.T).T
    return uv[:, :2] / np.maximum(uv[:, 2:3], 1e-6), front


def _polyline(img, pts: np.ndarray, color, thickness: int) -> None:
    import cv2

    if len(pts) >= 2:
        cv2.polylines(img, [np.round(pts).astype(np.int32).reshape(-1, 1, 2)], False, color, thickness, cv2.LINE_AA)


def draw_step(frame: np.ndarray, st: AgentStep, T_body_cam: np.ndarray, K: np.ndarray,
              inset_px: int = 180, range_m: float = 40.0) -> np.ndarray:
    """Figure 3: the source frame (H, W, 3) RGB with the predicted path (green) and the MPC's
    plan (yellow) projected on the road, a bird's-eye inset (past path blue, predicted
    green, plan yellow, 5 m grid) and the command as text. Returns a new RGB image."""
    import cv2

    img = np.ascontiguousarray(frame.copy())
    h, w = img.shape[:2]
    plan = st.command.predicted[:, :2] if st.command is not None else None
    if st.path is not None:
        dense = np.vstack([[0.0, 0.0], st.path])
        uv, front = project_ground(dense, T_body_cam, K)
        _polyline(img, uv[front], (40, 220, 40), max(2, w // 300))
    if plan is not None:
        uv, front = project_ground(plan, T_body_cam, K)
        _polyline(img, uv[front], (240, 220, 0), max(1, w // 600))
    # bird's-eye inset, top-right: x forward = up, y left = left
    s = min(inset_px, h - 4, w // 3)
    bev = np.full((s, s, 3), 30, np.uint8)
    px = s / range_m

    def to_bev(xy: np.ndarray) -> np.ndarray:
        return np.c_[s / 2 - xy[:, 1] * px, s * 0.8 - xy[:, 0] * px]

    for g in np.arange(-range_m, range_m + 1e-9, 5.0):
        a = to_bev(np.array([[g, -range_m], [g, range_m]]))
        b = to_bev(np.array([[-range_m, g], [range_m, g]]))
        _polyline(bev, a, (60, 60, 60), 1)
        _polyline(bev, b, (60, 60, 60), 1)
    if st.past_path is not None:
        _polyline(bev, to_bev(np.vstack([st.past_path, [0.0, 0.0]])), (80, 140, 255), 2)
    if st.path is not None:
        _polyline(bev, to_bev(np.vstack([[0.0, 0.0], st.path])), (40, 220, 40), 2)
    if plan is not None:
        _polyline(bev, to_bev(plan), (240, 220, 0), 1)
    c = to_bev(np.array([[0.0, 0.0]]))[0]
    cv2.rectangle(bev, (int(c[0] - 3), int(c[1] - 6)), (int(c[0] + 3), int(c[1] + 3)), (255, 255, 255), -1)
    img[2:2 + s, w - s - 2:w - 2] = bev
    cmd = st.command
    text = [f"frame {st.frame_index}  {st.status[:40]}"]
    if cmd is not None:
        text.append(f"steer {cmd.steering_wheel_deg:+6.1f} deg  thr {cmd.throttle:.2f}  brk {cmd.brake:.2f}")
    v = st.odometry.speed_mps
    text.append(f"v {v:5.2f} m/s  traj token {st.traj_token}" if math.isfinite(v) else f"traj token {st.traj_token}")
    scale = max(0.35, h / 700)
    for i, line in enumerate(text):
        y = int(18 * scale * 1.6 * (i + 1))
        cv2.putText(img, line, (6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, line, (6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def future_grid(inputs: list[np.ndarray], predicted: np.ndarray, actual: list[np.ndarray | None]) -> np.ndarray:
    """Figure 4: rows = input frames, predicted future frames, the real future frames
    (black where the recording ended); (128, 256, 3) uint8 tiles, 2 px gaps."""
    h, w = predicted.shape[1:3]
    cols = max(len(inputs), len(predicted))
    grid = np.full((3 * h + 4, cols * w + 2 * (cols - 1), 3), 255, np.uint8)
    for r, row in enumerate((inputs, list(predicted), actual)):
        for c, tile in enumerate(row):
            y, x = r * (h + 2), c * (w + 2)
            grid[y:y + h, x:x + w] = 0 if tile is None else tile
    return grid


# ---------------------------------------------------------------- a whole recording


CSV_FIELDS = ["frame_index", "timestamp_ns", "status", "vo_flag", "scale_source", "speed_mps", "past_token",
              "traj_token", "steering_wheel_deg", "road_wheel_rad", "accel_mps2", "throttle", "brake",
              "mpc_status", "solve_ms"]


def _speed_before(speed, t_ns: int) -> float | None:
    """The last wheel-speed sample at or before ``t_ns`` (causal), m/s; None without a stream."""
    if speed is None or not len(speed):
        return None
    i = int(np.searchsorted(speed.t_ns, t_ns, side="right")) - 1
    return float(speed.speed[i]) if i >= 0 and np.isfinite(speed.speed[i]) else None


def drive(recording, gpt, tokenizer, quantizer, fps: float, horizon_s: float, out_dir: str | Path,
          cfg: AgentConfig = AgentConfig(), max_frames: int | None = None, video: bool = True,
          progress: bool = False) -> dict:
    """Run the agent over ``recording`` (:class:`pipelines.sources.base.Recording`) and write
    ``out_dir/controls.csv`` (one row per frame: :data:`CSV_FIELDS`, then the path's
    ``path_x1, path_y1, …`` metres and ``t_<part>_ms``), ``summary.json`` (frames, predictions,
    agent frames/s and each part's share, statuses), ``drive.mp4`` (Figure 3, when
    ``video``) and ``future-<frame>.png`` grids (Figure 4, when ``cfg.future_frames``).

    Raises :class:`AgentError` when the recording has fewer frames than the agent needs
    before its first prediction (:attr:`DrivingAgent.min_frames`).
    """
    import cv2

    from autolabel.frames import crop_plan, resample_indices
    from autolabel.pose_graph import clean_imu, integrate_gyro
    from autolabel.scale import body_from_camera

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cam = recording.camera
    height = cfg.camera_height_m or recording.camera_height_m
    if height is None:
        height = cfg.default_camera_height_m
        log.warning("%s states no camera height: assuming %.2f m (set AgentConfig.camera_height_m)",
                    recording.describe().get("id", "recording"), height)
    pitch = recording.camera_pitch_rad
    plan = crop_plan(cam.width, cam.height, cam.fy, cam.cy, pitch)
    agent = DrivingAgent(gpt, tokenizer, quantizer, fps, horizon_s, cam, plan, height, pitch, cfg)
    grid_t, src_idx, gaps = resample_indices(recording.timestamps_ns, fps)
    if max_frames is not None:
        grid_t, src_idx = grid_t[:max_frames], src_idx[:max_frames]
    if len(src_idx) < agent.min_frames:
        raise AgentError(f"recording has {len(src_idx)} frames at {fps:g} Hz; the agent needs at least "
                         f"{agent.min_frames} ({horizon_s:g} s of past trajectory + {cfg.n_in} frames "
                         f"{cfg.stride_s:g} s apart) before its first prediction")
    speed = recording.speed() if cfg.use_wheel_speed else None
    imu = recording.imu() if cfg.gyro_gate_deg > 0 else None
    if imu is not None and len(imu):
        imu = clean_imu(imu, {})
    else:
        imu = None
    T_bc = body_from_camera(height, pitch or 0.0)
    n_wp = quantizer.waypoints
    fields = CSV_FIELDS + [f"path_{a}{i}" for i in range(1, n_wp + 1) for a in "xy"] + [f"t_{p}_ms" for p in PARTS]
    totals = dict.fromkeys(PARTS, 0.0)
    statuses: dict[str, int] = {}
    n_pred, first_pred, t_read, t_draw, pred_ms = 0, None, 0.0, 0.0, 0.0
    writer = None
    pending: dict[int, dict] = {}  # Figure-4 grids waiting for their real future frames
    crops: deque = deque(maxlen=agent.buffer.maxlen)
    csv_path = out / "controls.csv"
    bar = None
    if progress:
        from pipelines.progress import progress_bar

        bar = progress_bar(len(src_idx), "drive", "frame")
    with open(csv_path, "w", newline="") as fh:
        wcsv = csv.DictWriter(fh, fieldnames=fields)
        wcsv.writeheader()
        tr = time.perf_counter()
        for k, (_i, img) in enumerate(recording.frames([int(i) for i in src_idx])):
            t_read += time.perf_counter() - tr
            gyro = integrate_gyro(imu, int(grid_t[k - 1]), int(grid_t[k]))[0] if imu is not None and k else None
            st = agent.step(img, int(grid_t[k]), _speed_before(speed, int(grid_t[k])), gyro)
            crops.append(st.crop)
            for p in PARTS:
                totals[p] += st.timings_ms[p]
            if st.command is not None:
                pred_ms += sum(st.timings_ms.values())
            key = st.status.split(":")[0]
            statuses[key] = statuses.get(key, 0) + 1
            cmd = st.command
            row = {"frame_index": k, "timestamp_ns": int(grid_t[k]), "status": st.status, "vo_flag": st.odometry.flag,
                   "scale_source": st.odometry.scale_source, "speed_mps": _fmt(st.odometry.speed_mps),
                   "past_token": st.past_token, "traj_token": st.traj_token}
            if cmd is not None:
                n_pred += 1
                first_pred = k if first_pred is None else first_pred
                row.update(steering_wheel_deg=_fmt(cmd.steering_wheel_deg), road_wheel_rad=_fmt(cmd.road_wheel_rad),
                           accel_mps2=_fmt(cmd.accel_mps2), throttle=_fmt(cmd.throttle), brake=_fmt(cmd.brake),
                           mpc_status=cmd.status, solve_ms=_fmt(cmd.solve_ms))
                for i, (x, y) in enumerate(st.path, start=1):
                    row[f"path_x{i}"], row[f"path_y{i}"] = _fmt(x), _fmt(y)
            for p in PARTS:
                row[f"t_{p}_ms"] = _fmt(st.timings_ms[p])
            wcsv.writerow(row)

            td = time.perf_counter()
            if video:
                pic = draw_step(img, st, T_bc, cam.K)
                if writer is None:
                    writer = cv2.VideoWriter(str(out / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                             (pic.shape[1], pic.shape[0]))
                    if not writer.isOpened():
                        raise AgentError(f"{out / 'drive.mp4'}: OpenCV cannot write an mp4v video here")
                writer.write(cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
            if st.future is not None:
                inputs = [crops[i] for i in range(0, len(crops), agent.frame_step)]
                pending[k] = {"inputs": inputs, "pred": st.future, "actual": [None] * len(st.future)}
            for k0, g in list(pending.items()):
                j = (k - k0) // agent.frame_step - 1
                if (k - k0) % agent.frame_step == 0 and 0 <= j < len(g["actual"]):
                    g["actual"][j] = st.crop
                if j >= len(g["actual"]) - 1:
                    _write_grid(out, k0, g)
                    del pending[k0]
            t_draw += time.perf_counter() - td
            if bar is not None:
                bar.update(1)
            tr = time.perf_counter()
    for k0, g in pending.items():
        _write_grid(out, k0, g)
    if writer is not None:
        writer.release()
    if bar is not None:
        bar.close()
    n = len(src_idx)
    total_ms = sum(totals.values())
    summary = {
        "frames": n, "fps_grid": fps, "gaps": int(gaps), "predictions": n_pred, "first_prediction_frame": first_pred,
        "min_frames": agent.min_frames, "statuses": statuses,
        "agent_fps": 1e3 * n / total_ms if total_ms > 0 else None,
        "agent_fps_predicting": 1e3 * n_pred / pred_ms if pred_ms > 0 else None,
        "part_ms_total": totals, "part_share": {p: totals[p] / total_ms if total_ms else 0.0 for p in PARTS},
        "read_s": t_read, "draw_s": t_draw, "camera_height_m": height, "camera_pitch_rad": pitch,
        "gyro_overrides": agent.odometry.gyro_overrides,
        "config": asdict(cfg), "outputs": sorted(p.name for p in out.iterdir()),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    log.info("drive: %d frames, %d predictions, %.2f agent frames/s -> %s", n, n_pred, summary["agent_fps"] or 0, out)
    return summary


def _write_grid(out: Path, k0: int, g: dict) -> None:
    import cv2

    img = future_grid(g["inputs"], g["pred"], g["actual"])
    cv2.imwrite(str(out / f"future-{k0:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def _fmt(x) -> str:
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{float(x):.6g}"


# ---------------------------------------------------------------- loading from files


def load_models(gpt_ckpt: str | Path, data_dir: str | Path, tokenizer_ckpt: str | Path | None = None):
    """(gpt, tokenizer, quantizer, fps, horizon_s) for :func:`drive`, checked against each other.

    ``data_dir``: the dataset the GPT was trained on (its ``meta/info.json`` gives the
    vocabulary, fps, horizon and the tokenizer's sha256; its templates decode the
    trajectory token). ``tokenizer_ckpt``: the VQ-VAE the dataset was encoded with (checked
    by sha256; :func:`pipelines.manifest.dataset_tokenizer` finds it in the build's cache).
    """
    from models.gpt_checkpoint import load_model
    from models.gpt_data import check_vocab, read_info
    from models.trajectory_quantizer import TrajectoryQuantizer
    from models.vqvae import load_checkpoint

    info = read_info(data_dir)
    gpt_ckpt = Path(gpt_ckpt)
    if not gpt_ckpt.is_file():
        raise AgentError(f"{gpt_ckpt}: GPT checkpoint not found (train one with `d3nav train-gpt`)")
    gpt = load_model(gpt_ckpt)
    check_vocab(info.vocab, info.tokens_per_frame, gpt.cfg, f"dataset {info.root}/meta/info.json",
                f"checkpoint {gpt_ckpt}")
    want = (info.info.get("tokenizer") or {}).get("sha256")
    if tokenizer_ckpt is None:
        raise AgentError(f"no tokenizer checkpoint given for {data_dir} (its meta/info.json names sha256 {want}); "
                         "`d3nav drive` finds the build's own")
    tokenizer, _ = load_checkpoint(tokenizer_ckpt, want)
    quantizer = TrajectoryQuantizer.from_dataset(data_dir)
    horizon = float(info.info.get("horizon_s", 4.0))
    return gpt, tokenizer, quantizer, info.fps, horizon
