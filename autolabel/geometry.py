"""Pose utilities and trajectory metrics (ATE, RPE, scale drift).

Poses are camera-to-world: ``(N, 3, 4)`` or ``(N, 4, 4)`` float64, metres. KITTI text
format: one row-major 3x4 matrix per line (12 numbers).

Metrics:
- ATE: RMSE of camera positions after aligning the estimate to the reference with
  Umeyama's method, either SE(3) (rotation + translation, for metric estimates) or
  Sim(3) (plus one global scale, for scale-free monocular estimates). Always reported
  with the alignment it used.
- RPE: relative pose error over a fixed frame gap (translation in % of the reference
  segment length, rotation in degrees per segment), after the same alignment.
- Scale drift: the spread of per-segment scale ratios ``|dt_est| / |dt_ref|`` along
  the path after Sim(3) alignment (max/min ratio of segment scales).
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def to44(p: np.ndarray) -> np.ndarray:
    """(N, 3, 4) or (N, 4, 4) → (N, 4, 4)."""
    p = np.asarray(p, dtype=np.float64)
    if p.shape[-2:] == (4, 4):
        return p
    out = np.tile(np.eye(4), (p.shape[0], 1, 1))
    out[:, :3, :] = p
    return out


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", np.swapaxes(R, -1, -2), t)
    out[..., 3, 3] = 1.0
    return out


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI pose file (one line of 12 numbers, a row-major 3x4 pose, per frame) → (N, 4, 4).

    Raises :class:`~pipelines.contracts.errors.MissingFileError` / :class:`~pipelines.contracts.errors.CorruptFileError`
    naming the file."""
    from pipelines.contracts.errors import CorruptFileError, MissingFileError

    path = Path(path)
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "not found"
        raise MissingFileError(path, f"{what}; expected a KITTI pose file (12 numbers per line)")
    text = path.read_text(errors="replace")
    if not text.strip():
        raise CorruptFileError(path, "no poses; expected one line of 12 numbers per frame")
    try:
        rows = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise CorruptFileError(path, f"not a KITTI pose file ({e}); expected 12 numbers per line") from None
    if rows.size == 0:
        raise CorruptFileError(path, "no poses; expected one line of 12 numbers per frame")
    if rows.shape[1] != 12:
        raise CorruptFileError(path, f"expected 12 numbers per line, got {rows.shape[1]}")
    return to44(rows.reshape(-1, 3, 4))


def write_kitti_poses(path: Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) or (N, 3, 4) camera-to-world poses as a KITTI pose file (12 numbers a line)."""
    P = to44(poses)[:, :3, :].reshape(-1, 12)
    Path(path).write_text("".join(" ".join(f"{x:.9e}" for x in row) + "\n" for row in P))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) in radians of (..., 3, 3) matrices.

    atan2 of the skew and trace parts: exact near 0 (arccos of the trace is not, and a pose
    file's rotations, written to 9 digits, are orthonormal only to ~1e-9)."""
    R = np.asarray(R, np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(w, axis=-1) / 2.0, c)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares (s, R, t) with dst ≈ s R src + t; src, dst (N, 3)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def align(est: np.ndarray, ref: np.ndarray, mode: str) -> tuple[np.ndarray, float]:
    """Align estimated poses to reference poses; mode 'se3' or 'sim3'. Returns (aligned (N,4,4), scale)."""
    if mode not in ("se3", "sim3"):
        raise ValueError(f"alignment must be 'se3' or 'sim3', got {mode!r}")
    E, G = to44(est), to44(ref)
    s, R, t = umeyama(E[:, :3, 3], G[:, :3, 3], with_scale=mode == "sim3")
    out = E.copy()
    out[:, :3, :3] = R @ E[:, :3, :3]
    out[:, :3, 3] = (s * (R @ E[:, :3, 3].T)).T + t
    return out, s


@dataclass
class OdometryMetrics:
    ate_se3_m: float
    ate_sim3_m: float
    sim3_scale: float
    path_length_m: float
    rpe_trans_pct: float  # per `rpe_gap` frames, % of segment length (Sim(3)-aligned)
    rpe_rot_deg: float  # per `rpe_gap` frames
    rpe_trans_pct_per_s: float | None
    rpe_rot_deg_per_s: float | None
    scale_drift: float  # max/min of per-segment scale ratios (1 = none)
    frames: int

    def to_dict(self) -> dict:
        return {k: (None if v is None else float(v)) for k, v in self.__dict__.items()}

    @property
    def ate_sim3_pct(self) -> float:
        return 100.0 * self.ate_sim3_m / max(self.path_length_m, 1e-9)

    @property
    def ate_se3_pct(self) -> float:
        return 100.0 * self.ate_se3_m / max(self.path_length_m, 1e-9)


def path_length(poses: np.ndarray) -> float:
    """Length (pose units, metres for metric poses) of the path through the (N, 4, 4) poses' centres."""
    p = to44(poses)[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def ate(est: np.ndarray, ref: np.ndarray, mode: str) -> float:
    """Absolute trajectory error: RMSE (``ref`` units, m) of the (N, 4, 4) poses' centres after
    aligning ``est`` to ``ref`` by ``mode`` 'se3' (rotation + translation) or 'sim3' (+ scale)."""
    return _rmse(align(est, ref, mode)[0], ref)


def _rmse(aligned: np.ndarray, ref: np.ndarray) -> float:
    d = aligned[:, :3, 3] - to44(ref)[:, :3, 3]
    return float(np.sqrt((d ** 2).sum(1).mean()))


def rpe(est: np.ndarray, ref: np.ndarray, gap: int) -> tuple[float, float]:
    """Mean translational (% of segment length) and rotational (deg) error over ``gap`` frames."""
    E, G = to44(est), to44(ref)
    if len(E) <= gap:
        return float("nan"), float("nan")
    dE = inv(E[:-gap]) @ E[gap:]
    dG = inv(G[:-gap]) @ G[gap:]
    err = inv(dG) @ dE
    seg = np.linalg.norm(dG[:, :3, 3], axis=1)
    ok = seg > 1e-3
    t_err = np.linalg.norm(err[:, :3, 3], axis=1)
    t_pct = float(100.0 * np.mean(t_err[ok] / seg[ok])) if ok.any() else float("nan")
    r_deg = float(np.degrees(rotation_angle(err[:, :3, :3])).mean())
    return t_pct, r_deg


def scale_drift(est: np.ndarray, ref: np.ndarray, gap: int = 10) -> float:
    """Largest over smallest ratio of estimated to reference distance travelled in ``gap``-frame
    chunks (over 0.5 m), after Sim(3) alignment: 1.0 = no scale drift."""
    a, _ = align(est, ref, "sim3")
    pa, pg = a[:, :3, 3], to44(ref)[:, :3, 3]
    ratios = []
    for i in range(0, len(pa) - gap, gap):
        dg = np.linalg.norm(pg[i + gap] - pg[i])
        if dg > 0.5:
            ratios.append(np.linalg.norm(pa[i + gap] - pa[i]) / dg)
    if len(ratios) < 2:
        return 1.0
    return float(max(ratios) / max(min(ratios), 1e-9))


def evaluate(est: np.ndarray, ref: np.ndarray, fps: float | None = None, rpe_gap: int = 1) -> OdometryMetrics:
    """All odometry metrics of ``est`` against ``ref`` (same length, frame-aligned).

    Frames whose estimated or reference pose is not finite (a reference with gaps) are left
    out, with a warning; the RPE then steps between the remaining frames. Fewer than 3
    finite frames raise :class:`~pipelines.contracts.errors.PoseError`."""
    from pipelines.contracts.errors import PoseError

    est, ref = to44(est), to44(ref)
    if est.shape != ref.shape:
        raise PoseError(f"estimate has {len(est)} poses, reference {len(ref)}; expected one of each per frame")
    finite = np.isfinite(est).all((1, 2)) & np.isfinite(ref).all((1, 2))
    if finite.sum() < 3:
        raise PoseError(f"only {int(finite.sum())} of {len(est)} frames have finite estimated and reference "
                        "poses; at least 3 are needed")
    if not finite.all():
        log.warning("%d of %d frames have non-finite poses (estimate or reference): evaluated on the other %d",
                    int((~finite).sum()), len(est), int(finite.sum()))
        est, ref = est[finite], ref[finite]
    a_sim, s = align(est, ref, "sim3")
    # RPE after Sim(3) alignment so scale-free estimates are comparable
    t_pct, r_deg = rpe(a_sim, ref, rpe_gap)
    t_s = r_s = None
    if fps:
        g = max(1, int(round(fps)))
        t_s, r_s = rpe(a_sim, ref, g)
    return OdometryMetrics(
        ate_se3_m=ate(est, ref, "se3"), ate_sim3_m=_rmse(a_sim, ref), sim3_scale=s,
        path_length_m=path_length(ref), rpe_trans_pct=t_pct, rpe_rot_deg=r_deg,
        rpe_trans_pct_per_s=t_s, rpe_rot_deg_per_s=r_s,
        scale_drift=scale_drift(est, ref, gap=max(2, int(round(fps or 10)))), frames=len(est),
    )


# ---------------------------------------------------------------- rotations


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def exp_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
