"""The windows of a dataset split with their ground truth, for the evaluation.

Windows are cut exactly as :class:`models.gpt_data.ShardWindows` cuts them (the same runs
of ``meta/windows.parquet``, the same order; a test checks the token sequences are equal)
but keep each window's float paths, so :class:`EvalWindows` is both the source of the
teacher-forced CE and the table of ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.gpt import WorldModelError
from models.gpt_data import DatasetError, ShardSchemaError, ShardWindows, full_sequence
from pipelines.contracts.schema import Vocab

# the frame-row columns the evaluation reads (models.gpt_data.SHARD_COLUMNS plus the float paths)
EVAL_COLUMNS = ("recording_id", "frame_index", "image_tokens", "traj_past_token", "traj_future_token",
                "traj_future", "traj_past", "traj_future_valid")


@dataclass
class EvalWindows:
    """The windows of one split, as arrays (W windows, F = n_in + n_out frames, N waypoints).

    ``tokens`` (W, L) int64 and ``components`` (W, L) int8: DESIGN.md layout of each
    window (unpadded, L = its own length); ``image_tokens`` (W, F, T); ``past_tokens``
    (W, F) past-trajectory templates per frame; ``future_token`` (W,) the last input
    frame's future template; ``future_path`` / ``past_path`` (W, N, 2) that frame's
    ``traj_future`` / ``traj_past`` in metres (ego frame at t, x forward, y left; past
    oldest first); ``recording`` (W,) ids and ``frame`` (W,) the last input frame's index;
    ``future_cause`` (W,) object: the causes the source's ground truth gives over that
    frame's future horizon (t, t + H], as a sorted ``"+"``-joined string (``"free"``,
    ``"bend+stop_pedestrian"``), ``None`` where the dataset has no ``cause`` column or
    the frames say nothing. Indexing gives ``(tokens, components)`` as the training
    sources do.
    """

    vocab: Vocab
    n_in: int
    n_out: int
    step: int  # frames between window frames
    waypoint_dt: float  # seconds between waypoints (horizon / N)
    tokens: np.ndarray
    components: np.ndarray
    image_tokens: np.ndarray
    past_tokens: np.ndarray
    future_token: np.ndarray
    future_path: np.ndarray
    past_path: np.ndarray
    recording: np.ndarray
    frame: np.ndarray
    future_cause: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.tokens[i], self.components[i]

    @property
    def seq_len(self) -> int:
        return int(self.tokens.shape[1])

    @property
    def context_len(self) -> int:
        """Tokens of the input frame blocks (up to and excluding BOS_TRAJ)."""
        return self.n_in * (2 + self.image_tokens.shape[2])

    def context(self, templates: np.ndarray | None = None, device="cpu"):
        """(W, P) torch prefixes: the input frame blocks, and with ``templates`` (W,) also
        ``BOS_TRAJ`` and that future-trajectory token (the prefix of the output frames)."""
        import torch

        ctx = self.tokens[:, :self.context_len]
        if not (self.tokens[:, self.context_len] == self.vocab.bos_traj).all():
            raise WorldModelError("window layout: BOS_TRAJ is not after the input frames (DESIGN.md layout)")
        if templates is not None:
            extra = np.stack([np.full(len(ctx), self.vocab.bos_traj),
                              np.asarray(templates, np.int64) + self.vocab.traj_offset], 1)
            ctx = np.concatenate([ctx, extra], 1)
        return torch.from_numpy(np.ascontiguousarray(ctx, dtype=np.int64)).to(device)

    def subset(self, idx: np.ndarray) -> EvalWindows:
        idx = np.asarray(idx, dtype=np.int64)
        arrays = {k: getattr(self, k)[idx] for k in ("tokens", "components", "image_tokens", "past_tokens",
                                                      "future_token", "future_path", "past_path", "recording",
                                                      "frame")}
        cause = None if self.future_cause is None else self.future_cause[idx]
        return EvalWindows(self.vocab, self.n_in, self.n_out, self.step, self.waypoint_dt, **arrays,
                           future_cause=cause)


def _fixed_list(col, width: int, dtype) -> np.ndarray:
    """A pyarrow fixed-size-list column → (rows, width) array."""
    flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, dtype=dtype).reshape(-1, width)


def load_windows(data_dir: str | Path, split: str = "test", n_in: int = 3, n_out: int = 3, stride_s: float = 0.5,
                 window_stride: int = 1, max_windows: int | None = None) -> EvalWindows:
    """Every window of ``split`` (``n_in`` + ``n_out`` frames ``stride_s`` seconds apart,
    starts ``window_stride`` frames apart) with its ground-truth paths.

    ``max_windows`` keeps that many, evenly spaced over the split (deterministic).
    Raises :class:`ShardSchemaError` naming the shard when a column is missing and
    :class:`DatasetError` when the split has no window.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    sw = ShardWindows(data_dir, split, n_in, n_out, stride_s, "full", window_stride=window_stride)
    info, vocab, t = sw.info, sw.vocab, sw.info.tokens_per_frame
    has_cause = True  # the optional cause column (older datasets lack it)
    for f in sw.files:
        names = set(pq.read_schema(f).names)
        has_cause &= "cause" in names
        missing = [c for c in EVAL_COLUMNS if c not in names]
        if missing:
            raise ShardSchemaError(f"{f}: missing column(s) {missing}; the evaluation reads {list(EVAL_COLUMNS)} "
                                   f"(pipelines.contracts.schema.frame_schema())")
    table = pa.concat_tables([pq.read_table(f, columns=list(EVAL_COLUMNS) + (["cause"] if has_cause else []))
                              for f in sw.files])
    width = table.schema.field("traj_future").type.list_size
    if width <= 0 or width % 2:
        raise ShardSchemaError(f"{sw.files[0]}: traj_future is not a fixed-size list of 2N floats (x1, y1, ...)")
    n_wp = width // 2
    horizon = float(info.info.get("horizon_s", 4.0))
    rid = np.asarray(table.column("recording_id").to_pylist(), dtype=object)
    cols = {
        "frame_index": table.column("frame_index").to_numpy().astype(np.int64),
        "image_tokens": _fixed_list(table.column("image_tokens"), t, np.int64),
        "traj_past_token": table.column("traj_past_token").to_numpy().astype(np.int64),
        "traj_future_token": table.column("traj_future_token").to_numpy().astype(np.int64),
        "traj_future": _fixed_list(table.column("traj_future"), width, np.float64).reshape(-1, n_wp, 2),
        "traj_past": _fixed_list(table.column("traj_past"), width, np.float64).reshape(-1, n_wp, 2),
        "traj_future_valid": np.asarray(table.column("traj_future_valid").to_numpy(zero_copy_only=False), bool),
        "cause": np.asarray(table.column("cause").to_pylist() if has_cause else [None] * table.num_rows,
                            dtype=object),
    }
    ahead = max(1, int(round(horizon * sw.info.fps)))  # frames in the future horizon

    out: dict[str, list] = {k: [] for k in ("tokens", "components", "image_tokens", "past_tokens", "future_token",
                                            "future_path", "past_path", "recording", "frame", "future_cause")}
    order = list(dict.fromkeys(rid.tolist()))  # recordings in shard order, as ShardWindows streams them
    for r in order:
        rows = np.flatnonzero(rid == r)
        rows = rows[np.argsort(cols["frame_index"][rows], kind="stable")]
        for loc in sw.window_rows(r, cols["frame_index"][rows]):
            idx = rows[loc]
            past, last = cols["traj_past_token"][idx], idx[n_in - 1]
            fut = int(cols["traj_future_token"][last])
            if past.min() < 0 or fut < 0 or not cols["traj_future_valid"][last]:
                if sw.runs is not None:
                    raise DatasetError(f"meta/windows.parquet lists frame {int(cols['frame_index'][idx[0]])} of "
                                       f"recording {r!r} as valid, but a trajectory of the window is invalid")
                continue
            img = cols["image_tokens"][idx]
            if img.min() < 0 or img.max() >= vocab.image_vocab:
                raise DatasetError(f"recording {r!r}: image tokens in [{img.min()}, {img.max()}] outside "
                                   f"[0, V_img={vocab.image_vocab})")
            seq, comp = full_sequence(vocab, img, past, fut, n_in, None)
            for k, v in (("tokens", seq), ("components", comp), ("image_tokens", img), ("past_tokens", past),
                         ("future_token", fut), ("future_path", cols["traj_future"][last]),
                         ("past_path", cols["traj_past"][last]), ("recording", r),
                         ("frame", int(cols["frame_index"][last])),
                         ("future_cause", _causes_ahead(cols, rows, loc[n_in - 1], ahead))):
                out[k].append(v)
    if not out["tokens"]:
        raise DatasetError(f"{sw.info.root}: the {split} split has no window of {n_in}+{n_out} frames "
                           f"{stride_s} s apart with valid trajectories")
    future_cause = np.asarray(out.pop("future_cause"), dtype=object)
    w = EvalWindows(vocab, n_in, n_out, sw.step, horizon / n_wp,
                    **{k: np.stack(v) if k in ("tokens", "components", "image_tokens", "past_tokens", "future_path",
                                               "past_path") else np.asarray(v) for k, v in out.items()},
                    future_cause=future_cause if any(c is not None for c in future_cause) else None)
    if max_windows is not None and max_windows < len(w):
        w = w.subset(np.unique(np.linspace(0, len(w) - 1, max(1, max_windows)).round().astype(np.int64)))
    return w


def _causes_ahead(cols: dict, rows: np.ndarray, at: int, ahead: int) -> str | None:
    """The causes of the frames after row ``rows[at]`` within ``ahead`` frames of it
    (rows: one recording's row indices in frame order), sorted and joined by "+"."""
    fi = cols["frame_index"]
    t = fi[rows[at]]
    nxt = rows[at + 1:at + 1 + ahead]
    names = {c for c in cols["cause"][nxt[(fi[nxt] > t) & (fi[nxt] <= t + ahead)]] if c}
    return "+".join(sorted(names)) if names else None


def batched(fn, x, batch_size: int):
    import torch

    return torch.cat([fn(x[a:a + batch_size]) for a in range(0, x.shape[0], batch_size)])
