"""A contact sheet of a synthetic recording, for a quick look at what was generated.

One row per sampled frame: RGB, ground-truth depth (colour-mapped, metres), semantic
classes and instance ids; a last panel with the bird's-eye view of the road, the ego
path and the agents' tracks (world x east, y north, metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.contracts.classes import CLASSES

# display colours of the d3nav classes (RGB 0-255)
CLASS_COLOURS = np.array([
    (0, 0, 0), (128, 64, 128), (244, 35, 232), (70, 70, 70), (107, 142, 35), (153, 153, 153),
    (0, 0, 142), (119, 11, 32), (220, 20, 60), (70, 130, 180),
], np.uint8)


def _instance_colours(ids: np.ndarray) -> np.ndarray:
    """A distinct, stable colour per instance id (black for 0)."""
    h = (ids.astype(np.uint32) * np.uint32(2654435761)) >> np.uint32(8)
    rgb = np.stack([(h >> np.uint32(s)) & np.uint32(255) for s in (0, 8, 16)], -1).astype(np.uint8)
    rgb = (rgb // 2 + 100).astype(np.uint8)
    rgb[ids == 0] = 0
    return rgb


def contact_sheet(rec, out_png: Path, n_frames: int = 4) -> Path:
    """Write a PNG contact sheet of ``rec`` (a :class:`SyntheticRecording`) to ``out_png``.

    Rows: ``n_frames`` frames spread over the recording (RGB, depth, semantic,
    instances) and a bird's-eye plot. Returns ``out_png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt = rec.ground_truth
    n = max(1, min(int(n_frames), len(rec)))
    idx = np.unique(np.linspace(0, len(rec) - 1, n).round().astype(int))
    fig = plt.figure(figsize=(16, 2.2 * len(idx) + 6), dpi=90)
    grid = fig.add_gridspec(len(idx) + 1, 4, height_ratios=[1] * len(idx) + [2.6])
    for row, i in enumerate(idx):
        depth = gt.depth(int(i))
        panels = [
            (rec.frame(int(i)), f"frame {i}  t={rec.timestamps_ns[i] / 1e9:.1f} s"),
            (np.ma.masked_equal(depth, 0), "depth (m)"),
            (CLASS_COLOURS[gt.semantic(int(i))], "semantic"),
            (_instance_colours(gt.instances(int(i))), "instances"),
        ]
        for col, (img, title) in enumerate(panels):
            ax = fig.add_subplot(grid[row, col])
            if col == 1:
                im = ax.imshow(img, cmap="turbo", vmin=0, vmax=max(float(depth.max()), 1.0))
                fig.colorbar(im, ax=ax, fraction=0.025)
            else:
                ax.imshow(img)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    ax = fig.add_subplot(grid[len(idx), :])
    road = gt.road()
    ax.plot(road["x"].to_numpy(), road["y"].to_numpy(), color="0.8", lw=6, label="road")
    poses = gt.poses()
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], "k-", lw=2, label="ego")
    ag = gt.agents()
    aid = ag["agent_id"].to_numpy()
    cls = ag["class_id"].to_numpy()
    act = ag["active"].to_numpy()
    cx, cy = ag["centre_x"].to_numpy(), ag["centre_y"].to_numpy()
    for a in np.unique(aid):
        m = (aid == a) & act
        if not m.any():
            continue
        c = CLASS_COLOURS[cls[m][0]] / 255.0
        ax.plot(cx[m], cy[m], "-", color=c, lw=1)
        ax.plot(cx[m][-1:], cy[m][-1:], "o", color=c, ms=3)
    for k in sorted(set(cls.tolist())):
        ax.plot([], [], "-", color=CLASS_COLOURS[k] / 255.0, label=CLASSES[k])
    pad = 60.0
    ax.set_xlim(poses[:, 0, 3].min() - pad, poses[:, 0, 3].max() + pad)
    ax.set_ylim(poses[:, 1, 3].min() - pad, poses[:, 1, 3].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(f"{rec.id}: bird's-eye view of the ego path and agents", fontsize=9)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)
    return out_png
