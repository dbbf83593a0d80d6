"""Valid training windows (``meta/windows.parquet``, columns ``split``, ``recording_id``,
``start_frame`` int32, ``n_frames`` int32).

Each row is a **run**, a maximal stretch of frames of one recording that are contiguous
in time (consecutive timestamps one period apart, within ``gap_tolerance`` of a period:
ingest leaves out grid times without a source frame, and a run never spans such a gap)
and have valid past *and* future trajectories with tokens on every frame; only runs of at
least ``window_frames`` frames are listed. Any window of frames inside a run is valid,
whatever its split into input and output frames (see :mod:`pipelines.dataset.reader`).
"""

from __future__ import annotations

import numpy as np

from pipelines.dataset.layout import WINDOW_COLUMNS

DEFINITION = ("maximal stretches of frames of one recording, contiguous in time and with "
              "valid past and future trajectory tokens on every frame, of at least "
              "min_frames frames; every window inside a run is valid")


def runs(ts: np.ndarray, good: np.ndarray, period_ns: float, tol: float, min_len: int) -> list[tuple[int, int]]:
    """Maximal stretches (start row, length) of ``good`` rows without timestamp gaps, ≥ ``min_len``."""
    n = len(ts)
    if not n:
        return []
    contiguous = np.abs(np.diff(ts).astype(np.float64) - period_ns) <= tol * period_ns  # (n-1,)
    out, start = [], None
    for i in range(n):
        if good[i] and (start is None or not contiguous[i - 1]):
            if start is not None and i - start >= min_len:
                out.append((start, i - start))
            start = i
        elif not good[i]:
            if start is not None and i - start >= min_len:
                out.append((start, i - start))
            start = None
    if start is not None and n - start >= min_len:
        out.append((start, n - start))
    return out


def windows_table(rows: list[tuple]):
    """The runs ``(split, recording_id, start_frame, n_frames)`` as the ``meta/windows.parquet`` table."""
    import pyarrow as pa

    return pa.table({c: pa.array([w[i] for w in rows], type=pa.string() if i < 2 else pa.int32())
                     for i, c in enumerate(WINDOW_COLUMNS)})
