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

import math

import numpy as np

from pipelines.contracts.schema import GPT_WINDOW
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


def shortfall(split: str, *, rows: int, recordings: int, longest_recording: int, good: int, longest_run: int,
              n_runs: int, window_frames: int, horizon_s: float, fps: float) -> str | None:
    """Why ``split`` has no window for the trainer, with the numbers and what to change
    (None when it has some): no run of ``window_frames`` frames (``meta/windows.parquet`` is
    empty for it), or no run as long as the world model's default window (:data:`GPT_WINDOW`).
    ``good``: frames with a valid past and future path; ``longest_run``: the longest
    contiguous stretch of them (frames); ``horizon_s``: the past and the future path's length."""
    if not rows:
        return None
    n_in, n_out, stride_s = GPT_WINDOW
    gpt_span = (n_in + n_out - 1) * max(1, round(stride_s * fps)) + 1 if fps else 0
    edge = math.ceil(horizon_s * fps) if fps else 0
    numbers = (f"{rows} frames in {recordings} recording(s) (the longest {longest_recording} frames), {good} with a "
               f"valid past and future path, the longest stretch of those {longest_run} frames")
    if not n_runs:
        need = 2 * edge + window_frames
        return (f"split '{split}' has no training window: {numbers}, and a window needs {window_frames} "
                f"(shards.window_frames). A frame's path needs {horizon_s:g} s of recording before and after it, so "
                f"a recording needs at least {need} frames ({need / fps:.1f} s at {fps:g} fps). Use longer "
                f"recordings, or shorten trajectories.horizon_s or shards.window_frames")
    if longest_run < gpt_span:
        return (f"split '{split}': {numbers}: shorter than the world model's default window of {n_in} + {n_out} "
                f"frames {stride_s:g} s apart ({gpt_span} frames), so d3nav train-gpt finds no window in it. Use "
                f"longer recordings, or train with a shorter --stride / fewer --n-in, --n-out frames")
    return None
