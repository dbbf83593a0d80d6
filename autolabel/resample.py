"""Putting a recording's frames on a fixed-rate time grid (the ``ingest`` stage and the
driving agent use the same rule, so the agent sees frames as the dataset did)."""

from __future__ import annotations

import numpy as np


def resample_indices(t_ns: np.ndarray, fps: float, tolerance: float = 0.5):
    """Grid ``t0 + k/fps``; returns (grid times ns, source indices, gaps).

    ``t_ns`` must be strictly increasing int64 ns. Each grid time takes its nearest
    source frame when within ``tolerance / fps`` s; a source frame is used once.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    period = int(round(1e9 / fps))
    n_grid = int((t[-1] - t[0]) // period) + 1
    grid = t[0] + period * np.arange(n_grid, dtype=np.int64)
    pos = np.searchsorted(t, grid)
    lo = np.clip(pos - 1, 0, len(t) - 1)
    hi = np.clip(pos, 0, len(t) - 1)
    nearest = np.where(np.abs(t[hi] - grid) < np.abs(grid - t[lo]), hi, lo)
    ok = np.abs(t[nearest] - grid) <= tolerance * period
    # a source frame serves one grid time only (the first)
    _, first = np.unique(nearest, return_index=True)
    once = np.zeros_like(ok)
    once[first] = True
    ok &= once
    return grid[ok], nearest[ok], int((~ok).sum())
