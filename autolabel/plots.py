"""Pictures of labels: bird's-eye views of trajectories (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def ground_basis(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origin, forward, left) of the ground plane of a (N, 4, 4) trajectory.

    The plane normal is the mean camera 'up' (-y of OpenCV cameras), which works for
    KITTI-style worlds (y down) and ENU worlds (z up) alike.
    """
    up = -poses[:, :3, 1].mean(0)
    up /= max(np.linalg.norm(up), 1e-12)
    fwd = poses[0, :3, 2] - up * (poses[0, :3, 2] @ up)
    if np.linalg.norm(fwd) < 1e-9:
        fwd = np.cross(up, [1.0, 0.0, 0.0])
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    return poses[0, :3, 3], fwd, left


def _xy(poses: np.ndarray, basis) -> np.ndarray:
    o, fwd, left = basis
    P = poses[:, :3, 3] - o
    return np.stack([P @ fwd, P @ left], 1)


def birdseye(out_png: Path, paths: dict[str, np.ndarray], title: str = "", flags: np.ndarray | None = None) -> Path:
    """Plot (N, 4, 4) or (N, 3, 4) trajectories seen from above, in the first one's ground frame.

    Pass estimates already aligned to the first (reference) path. ``flags``: per-frame
    quality flags of the reference's frames, non-zero ones are marked.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from autolabel.geometry import to44

    items = [(name, to44(p)) for name, p in paths.items()]
    basis = ground_basis(items[0][1])
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    for name, p in items:
        xy = _xy(p, basis)
        ax.plot(-xy[:, 1], xy[:, 0], label=name, lw=1.5)
    if flags is not None:
        xy = _xy(items[0][1], basis)
        bad = np.asarray(flags) != 0
        ax.scatter(-xy[bad, 1], xy[bad, 0], s=8, c="red", label="flagged frames", zorder=3)
    ax.set_xlabel("right [m]")
    ax.set_ylabel("forward [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png
