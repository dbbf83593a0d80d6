"""Training windows for the GPT world model, from a token array or from dataset shards.

Two sources give the same items, ``(tokens (L,) int64, components (L,) int8)``, where
``components[i]`` says which loss component token ``i`` belongs to (0 image = input
frames' image tokens, 1 video = output frames' image tokens, 2 traj = trajectory
tokens, -1 none = BOS_FRAME / BOS_TRAJ / EOS / PAD, which the layout fixes):

- :class:`TokenArrayWindows`: an in-memory (N, T) array of image tokens of one
  continuous drive (commaVQ's ``tokens.npy``: (1200, 128), 20 Hz). No trajectories, so
  the *frames-only* layout ``for each frame: BOS_FRAME img[0..T)`` is used; its vocabulary
  is ``Vocab(V_img, K=0)``: the special ids follow the image codes directly.
- :class:`ShardWindows`: a dataset folder as DESIGN.md publishes it::

      DIR/meta/info.json          fps, T, V_img, K, token_ids
      DIR/data/<split>-*.parquet  frame rows (pipelines.contracts.schema.frame_schema())
      DIR/meta/windows.parquet    optional: split, recording_id, start_frame, n_frames

  streamed one row group at a time (one recording's rows are buffered until the next
  recording starts), so a split never has to fit in memory. Each ``windows.parquet``
  row is read as a *run*: frames ``[start_frame, start_frame + n_frames)`` of the
  recording are contiguous with valid trajectories; windows of this loader's length
  and stride are cut from inside runs (a row that is exactly one window gives one
  window). Without the file, runs are the recordings' contiguous stretches of
  ``frame_index`` and windows whose needed trajectory tokens are −1 are skipped.

A window has ``n_in`` input and ``n_out`` output frames ``stride_s`` seconds apart
(``round(stride_s * fps)`` frames; the stride must be a whole number of frames). The
``full`` layout is DESIGN.md's (:func:`pipelines.contracts.schema.build_sequence`, padded to the
block size); the ``frames`` layout drops the trajectory tokens (the pre-training phase).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from models.gpt import ContextTooLongError, WorldModelError
from pipelines.contracts.schema import Vocab, build_sequence, sequence_len

log = logging.getLogger(__name__)

NONE, IMAGE, VIDEO, TRAJ = -1, 0, 1, 2

# the frame-row columns the loader reads (a subset of pipelines.contracts.schema.frame_schema())
SHARD_COLUMNS = ("recording_id", "frame_index", "image_tokens", "traj_past_token", "traj_future_token")
INFO_KEYS = ("fps", "T", "V_img", "K", "token_ids")
WINDOW_COLUMNS = ("split", "recording_id", "start_frame", "n_frames")


class DatasetError(WorldModelError):
    """A dataset folder is incomplete or inconsistent (names the file)."""


class ShardSchemaError(DatasetError):
    """A shard lacks a column the loader needs (names the file, the missing and the expected columns)."""


class VocabMismatchError(WorldModelError):
    """A dataset's vocabulary differs from a model's (names both sides)."""


# ---------------------------------------------------------------- layouts


def frames_sequence(vocab: Vocab, image_tokens: np.ndarray, n_in: int, score_from: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frames-only layout: ``(F, T)`` image tokens → ``(F * (T + 1),)`` tokens and components.

    Frames ``< n_in`` are the image component, later ones the video component; frames
    ``< score_from`` carry no loss (context only, as in held-out evaluation).
    """
    img = np.asarray(image_tokens, dtype=np.int64)
    f, t = img.shape
    seq = np.concatenate([np.full((f, 1), vocab.bos_frame, dtype=np.int64), img], axis=1)
    comp = np.full((f, t + 1), NONE, dtype=np.int8)
    comp[:, 1:] = np.where(np.arange(f)[:, None] < n_in, IMAGE, VIDEO)
    comp[:score_from] = NONE
    return seq.reshape(-1), comp.reshape(-1)


def parse_frames_sequence(vocab: Vocab, seq: np.ndarray, tokens_per_frame: int) -> np.ndarray:
    """Inverse of :func:`frames_sequence`: (F * (T + 1),) → (F, T) image tokens."""
    seq = np.asarray(seq)
    b = tokens_per_frame + 1
    if seq.size % b:
        raise WorldModelError(f"frames-only sequence of {seq.size} tokens is not a whole number of {b}-token blocks")
    blocks = seq.reshape(-1, b)
    bad = np.flatnonzero(blocks[:, 0] != vocab.bos_frame)
    if bad.size:
        raise WorldModelError(f"expected BOS_FRAME at {bad[0] * b}, got {blocks[bad[0], 0]}")
    return blocks[:, 1:]


def full_components(vocab: Vocab, seq: np.ndarray, n_in: int, n_out: int, tokens_per_frame: int) -> np.ndarray:
    """Components of a DESIGN.md-layout sequence from :func:`pipelines.contracts.schema.build_sequence`."""
    t = tokens_per_frame
    comp = np.full(np.asarray(seq).shape, NONE, dtype=np.int8)
    pos = 0
    for j in range(n_in + n_out):
        if j == n_in:
            comp[pos + 1] = TRAJ  # BOS_TRAJ, future trajectory
            pos += 2
        comp[pos + 1] = TRAJ  # past trajectory of frame j
        comp[pos + 2: pos + 2 + t] = IMAGE if j < n_in else VIDEO
        pos += 2 + t
    return comp


def dataset_quantizer(data_dir: str | Path, traj_vocab: int):
    """The dataset's :class:`models.trajectory_quantizer.TrajectoryQuantizer`
    (``meta/trajectory_templates.parquet``), checked to hold ``traj_vocab`` (meta/info.json's
    K) templates: a :class:`DatasetError` when it is missing or unreadable, a
    :class:`VocabMismatchError` when K differs."""
    from models.trajectory_quantizer import TemplateError, TrajectoryQuantizer

    try:
        quant = TrajectoryQuantizer.from_dataset(data_dir)
    except TemplateError as e:
        raise DatasetError(str(e)) from e
    if quant.K != traj_vocab:
        raise VocabMismatchError(f"{data_dir}/meta/trajectory_templates.parquet holds {quant.K} templates, "
                                 f"meta/info.json says K={traj_vocab}")
    return quant


def full_sequence(vocab: Vocab, image_tokens: np.ndarray, past_templates: np.ndarray, future_template: int,
                  n_in: int, block_size: int | None) -> tuple[np.ndarray, np.ndarray]:
    """DESIGN.md layout (padded to ``block_size``) and its components."""
    try:
        seq = build_sequence(vocab, image_tokens, past_templates, future_template, n_in, block_size)
    except ValueError as e:
        if "exceeds the block size" in str(e):
            raise ContextTooLongError(str(e)) from e
        raise
    comp = full_components(vocab, seq, n_in, len(image_tokens) - n_in, np.asarray(image_tokens).shape[1])
    return seq, comp


def layout_len(layout: str, n_in: int, n_out: int, tokens_per_frame: int) -> int:
    if layout == "frames":
        return (n_in + n_out) * (tokens_per_frame + 1)
    if layout == "full":
        return sequence_len(n_in, n_out, tokens_per_frame)
    raise WorldModelError(f"unknown layout {layout!r}; known: 'full', 'frames'")


def check_window_shape(n_in: int, n_out: int, lo: int = 3, hi: int = 6) -> None:
    for name, n in (("n_in", n_in), ("n_out", n_out)):
        if not lo <= n <= hi:
            raise WorldModelError(f"{name}={n} outside [{lo}, {hi}] frames")


def frame_step(stride_s: float, fps: float) -> int:
    """Stride in seconds → whole frames at ``fps``."""
    step = stride_s * fps
    if step < 1 - 1e-6 or abs(step - round(step)) > 1e-6:
        raise WorldModelError(f"stride {stride_s} s is not a whole positive number of frames at {fps} Hz ({step:g})")
    return int(round(step))


# ---------------------------------------------------------------- token array (commaVQ)


class TokenArrayWindows(torch.utils.data.Dataset):
    """Frames-only windows from one continuous (N, T) token array.

    A window is ``n_frames`` frames ``step`` frames apart. Training
    (``last_only=False``): every frame of the window lies in ``[start, stop)`` and all
    carry loss (the first ``n_in`` frames are the image component, the rest the video
    component). Evaluation (``last_only=True``): one window ends at every frame of
    ``[start, stop)`` and only that last frame is scored, so each frame is scored once
    with the same ``n_frames - 1`` frames of context, which may come from before
    ``start`` (as a deployed model would have them).
    """

    def __init__(self, tokens: np.ndarray, vocab: Vocab, n_frames: int, start: int = 0, stop: int | None = None,
                 step: int = 1, n_in: int = 1, last_only: bool = False):
        tokens = np.asarray(tokens)
        if tokens.ndim != 2:
            raise WorldModelError(f"token array must be (N, T), got shape {tokens.shape}")
        if tokens.min() < 0 or tokens.max() >= vocab.image_vocab:
            raise VocabMismatchError(f"token array values in [{tokens.min()}, {tokens.max()}] but the vocabulary has "
                                     f"V_img={vocab.image_vocab}")
        self.tokens, self.vocab = tokens.astype(np.int64), vocab
        self.n_frames, self.step, self.n_in, self.last_only = n_frames, step, n_in, last_only
        stop = len(tokens) if stop is None else min(stop, len(tokens))
        span = (n_frames - 1) * step
        if last_only:
            ends = np.arange(max(start, span), stop)
            self.starts = ends - span
        else:
            self.starts = np.arange(start, stop - span)
        if self.starts.size == 0:
            raise WorldModelError(f"no window of {n_frames} frames (step {step}) fits in frames [{start}, {stop}) "
                                  f"of an array of {len(tokens)}")

    @property
    def seq_len(self) -> int:
        return self.n_frames * (self.tokens.shape[1] + 1)

    def __len__(self) -> int:
        return int(self.starts.size)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        s = int(self.starts[i])
        img = self.tokens[s: s + self.n_frames * self.step: self.step]
        return frames_sequence(self.vocab, img, self.n_in, self.n_frames - 1 if self.last_only else 0)


# ---------------------------------------------------------------- dataset shards


@dataclass(frozen=True)
class DatasetInfo:
    root: Path
    fps: float
    tokens_per_frame: int
    vocab: Vocab
    info: dict


def read_info(data_dir: str | Path) -> DatasetInfo:
    """``DIR/meta/info.json`` → :class:`DatasetInfo` (checks keys and token ids)."""
    root = Path(data_dir)
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing (a dataset folder holds meta/info.json and data/<split>-*.parquet)")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing}; expected {list(INFO_KEYS)}")
    try:
        vocab = Vocab.from_info(info)
    except ValueError as e:
        raise DatasetError(f"{path}: {e}") from e
    return DatasetInfo(root=root, fps=float(info["fps"]), tokens_per_frame=int(info["T"]), vocab=vocab, info=info)


def check_vocab(data_vocab: Vocab, tokens_per_frame: int, model_cfg, data_name: str, model_name: str) -> None:
    """Raise :class:`VocabMismatchError` naming both sides when a dataset and a model disagree."""
    ours = (data_vocab.image_vocab, data_vocab.traj_vocab, tokens_per_frame)
    theirs = (model_cfg.image_vocab, model_cfg.traj_vocab, model_cfg.tokens_per_frame)
    if ours != theirs:
        raise VocabMismatchError(
            f"{data_name} has V_img={ours[0]}, K={ours[1]}, T={ours[2]} (vocab {data_vocab.size}) but {model_name} "
            f"has V_img={theirs[0]}, K={theirs[1]}, T={theirs[2]} (vocab {model_cfg.vocab_size})")


class ShardWindows(torch.utils.data.IterableDataset):
    """Windows of one split of a dataset folder, streamed one recording at a time through the
    dataset's reader (:class:`pipelines.dataset.reader.DatasetReader`; ``cache_dir`` = its
    decoded-token cache, which ``train_gpt`` keeps in ``<out>/token_cache``).

    Iterating yields ``(tokens (L,), components (L,))`` in shard order (recordings in
    the order the shards hold them, windows by start frame). ``layout='full'`` pads to
    ``block_size`` (default: the window's own length); ``'frames'`` never pads. With
    ``fold_of`` ({recording id: fold}, set by the trainer for a cross-fitted trajectory
    prior) each item has a third element, the window's fold (int64 scalar).
    """

    def __init__(self, data_dir: str | Path, split: str, n_in: int, n_out: int, stride_s: float,
                 layout: str = "full", block_size: int | None = None, window_stride: int = 1,
                 cache_dir: str | Path | None = None, recordings: list[str] | None = None):
        self.info = read_info(data_dir)
        self.cache_dir = cache_dir  # the reader's decoded-token cache (None: decode the shards on every pass)
        check_window_shape(n_in, n_out)
        self.split, self.n_in, self.n_out, self.layout = split, n_in, n_out, layout
        self.step = frame_step(stride_s, self.info.fps)
        self.window_stride = window_stride
        own = layout_len(layout, n_in, n_out, self.info.tokens_per_frame)
        self.block_size = own if block_size is None else block_size
        if own > self.block_size:
            raise ContextTooLongError(f"a window of {n_in}+{n_out} frames of T={self.info.tokens_per_frame} is {own} "
                                      f"tokens, longer than the block size {self.block_size}")
        self.files = sorted((self.info.root / "data").glob(f"{split}-*.parquet"))
        if not self.files:
            raise DatasetError(f"{self.info.root / 'data'}: no shards named {split}-*.parquet")
        for f in self.files:
            self._check_columns(f)
        self.runs = self._read_runs()
        self.fold_of: dict[str, int] | None = None  # recording id -> cross-fitting fold (class doc)
        # only these recordings of the split (None = all): a data-scaling run's share of the drives
        self.recordings = None if recordings is None else set(recordings)
        if self.recordings is not None:
            have = set(self.frames_by_recording())
            unknown = sorted(self.recordings - have)
            if unknown or not self.recordings:
                raise DatasetError(f"{self.info.root / 'data'}: the {split} shards hold no recording(s) "
                                   f"{unknown or '(an empty list was given)'}; they hold {sorted(have)}")

    @property
    def vocab(self) -> Vocab:
        return self.info.vocab

    @property
    def seq_len(self) -> int:
        return self.block_size if self.layout == "full" else layout_len("frames", self.n_in, self.n_out,
                                                                          self.info.tokens_per_frame)

    def _check_columns(self, path: Path) -> None:
        import pyarrow.parquet as pq

        from pipelines.contracts.schema import require_readable_parquet

        require_readable_parquet([path], DatasetError)
        names = set(pq.read_schema(path).names)
        missing = [c for c in SHARD_COLUMNS if c not in names]
        if missing:
            raise ShardSchemaError(f"{path}: missing column(s) {missing}; the loader reads {list(SHARD_COLUMNS)} "
                                   f"(pipelines.contracts.schema.frame_schema())")

    def _read_runs(self) -> dict[str, list[tuple[int, int]]] | None:
        import pyarrow.parquet as pq

        from pipelines.contracts.schema import require_readable_parquet

        path = self.info.root / "meta" / "windows.parquet"
        if not path.is_file():
            return None
        require_readable_parquet([path], DatasetError)
        t = pq.read_table(path)
        missing = [c for c in WINDOW_COLUMNS if c not in t.column_names]
        if missing:
            raise ShardSchemaError(f"{path}: missing column(s) {missing}; expected {list(WINDOW_COLUMNS)}")
        runs: dict[str, list[tuple[int, int]]] = {}
        for sp, rid, s, n in zip(*(t.column(c).to_pylist() for c in WINDOW_COLUMNS), strict=True):
            if sp == self.split:
                runs.setdefault(rid, []).append((int(s), int(n)))
        return runs

    def _recordings(self) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        """One recording at a time: (id, {column: array sorted by frame_index}), decoded by the
        dataset's reader (:class:`pipelines.dataset.reader.DatasetReader`, with its
        decoded-token cache when ``cache_dir`` is set)."""
        from pipelines.contracts.errors import DatasetError as ReaderError
        from pipelines.dataset.reader import DatasetReader

        reader = DatasetReader(self.info.root, self.split, n_in=1, n_out=0, prefetch=0, cache_dir=self.cache_dir)
        try:
            for rid, cols in reader.recordings():
                if self.recordings is not None and rid not in self.recordings:
                    continue
                if cols["image_tokens"].shape[1] != self.info.tokens_per_frame:
                    raise ShardSchemaError(f"{self.info.root / 'data'}: recording {rid!r} has "
                                           f"{cols['image_tokens'].shape[1]} tokens per frame, meta/info.json says "
                                           f"T={self.info.tokens_per_frame}")
                yield rid, {"frame_index": np.asarray(cols["frame_index"], np.int64),
                            "image_tokens": cols["image_tokens"],
                            "traj_past_token": np.asarray(cols["past"], np.int64),
                            "traj_future_token": np.asarray(cols["future"], np.int64)}
        except ReaderError as e:
            raise DatasetError(str(e)) from e

    def _runs_of(self, rid: str, frames: np.ndarray) -> list[tuple[int, int]]:
        if self.runs is not None:
            return self.runs.get(rid, [])
        cuts = np.flatnonzero(np.diff(frames) != 1) + 1
        return [(int(frames[a]), int(b - a)) for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(frames)], strict=True)]

    def window_rows(self, rid: str, frames: np.ndarray) -> Iterator[np.ndarray]:
        """Row indices (into ``frames``: the recording's ``frame_index``, sorted) of every window
        whose frames are all present, in order; (F_in + F_out,) int each. A window that
        ``meta/windows.parquet`` lists but the shards lack is a :class:`DatasetError`."""
        f_total = self.n_in + self.n_out
        span = (f_total - 1) * self.step
        where = {int(f): i for i, f in enumerate(frames)}
        for start, n in self._runs_of(rid, frames):
            for s in range(start, start + n - span, self.window_stride):
                idx = [where.get(s + k * self.step) for k in range(f_total)]
                if any(i is None for i in idx):
                    if self.runs is not None:
                        raise DatasetError(f"meta/windows.parquet lists frames {start}..{start + n - 1} of "
                                           f"recording {rid!r}, but the {self.split} shards lack frame "
                                           f"{s + idx.index(None) * self.step}")
                    continue
                yield np.asarray(idx)

    def count(self) -> int:
        """How many windows a pass yields, from the shards' frame indices alone (no tokens are
        decoded). Exact with ``meta/windows.parquet``; without it, an upper bound (a window
        whose trajectory token is -1 is counted but skipped by iteration)."""
        return sum(sum(1 for _ in self.window_rows(r, fi)) for r, fi in self.frames_by_recording().items()
                   if self.recordings is None or r in self.recordings)

    def frames_by_recording(self) -> dict[str, np.ndarray]:
        """{recording id: its sorted frame indices} from the shards' two index columns."""
        import pyarrow.parquet as pq

        frames: dict[str, list[np.ndarray]] = {}
        for f in self.files:
            t = pq.read_table(f, columns=["recording_id", "frame_index"])
            rid = np.asarray(t.column("recording_id").to_pylist(), dtype=object)
            fi = np.asarray(t.column("frame_index").to_numpy(), np.int64)
            for r in np.unique(rid):
                frames.setdefault(str(r), []).append(fi[rid == r])
        return {r: np.sort(np.concatenate(parts)) for r, parts in frames.items()}

    def trajectory_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """(past (W,), future (W,)) int64 template indices in [0, K) of every window a pass
        yields (``full`` layout), in order: the last input frame's past and future templates
        (what the future-trajectory token is predicted from and is)."""
        past, fut, _ = self.trajectory_pairs_by_recording()
        return past, fut

    def trajectory_pairs_by_recording(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`trajectory_pairs` and the recording id of each pair ((W,) object array)."""
        past, fut, rids = [], [], []
        for rid, cols in self._recordings():
            for idx in self.window_rows(rid, cols["frame_index"]):
                tokens = self._trajectory_tokens(rid, cols, idx)
                if tokens is not None:
                    past.append(int(tokens[0][self.n_in - 1]))
                    fut.append(tokens[1])
                    rids.append(rid)
        return np.asarray(past, np.int64), np.asarray(fut, np.int64), np.asarray(rids, dtype=object)

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        skipped = 0
        for rid, cols in self._recordings():
            for idx in self.window_rows(rid, cols["frame_index"]):
                item = self._window(rid, cols, idx)
                if item is None:
                    skipped += 1
                    continue
                yield item if self.fold_of is None else (*item, np.int64(self.fold_of[rid]))
        if skipped:
            log.debug("%s: skipped %d windows with invalid trajectory tokens", self.split, skipped)

    def _window(self, rid: str, cols: dict[str, np.ndarray], idx: np.ndarray):
        img = cols["image_tokens"][idx]
        if img.min() < 0 or img.max() >= self.vocab.image_vocab:
            raise DatasetError(f"recording {rid!r}: image tokens in [{img.min()}, {img.max()}] outside "
                               f"[0, V_img={self.vocab.image_vocab})")
        if self.layout == "frames":
            return frames_sequence(self.vocab, img, self.n_in)
        tokens = self._trajectory_tokens(rid, cols, idx)
        return None if tokens is None else full_sequence(self.vocab, img, *tokens, self.n_in, self.block_size)

    def _trajectory_tokens(self, rid: str, cols: dict[str, np.ndarray], idx: np.ndarray):
        """(past template of every frame (len(idx),), future template of the last input frame)
        of the window at rows ``idx``; None where one is -1 (no valid path there), which only
        a dataset without ``meta/windows.parquet`` may hold: a listed window must be whole."""
        past = cols["traj_past_token"][idx]
        fut = int(cols["traj_future_token"][idx[self.n_in - 1]])
        if past.min() >= 0 and fut >= 0:
            return past, fut
        if self.runs is not None:
            raise DatasetError(f"meta/windows.parquet lists frame {int(cols['frame_index'][idx[0]])} of recording "
                               f"{rid!r} as valid, but a trajectory token of the window is -1")
        return None


# ---------------------------------------------------------------- batching


def is_map_style(source) -> bool:
    """Indexable sources (:class:`TokenArrayWindows`) vs streamed ones (:class:`ShardWindows`)."""
    return not isinstance(source, torch.utils.data.IterableDataset) and hasattr(source, "__len__")


class WindowSampler:
    """Seeded, resumable batches from either kind of window source.

    Map-style sources (``__len__``/``__getitem__``) are read in a fresh permutation
    per epoch; iterable ones through a shuffle buffer of ``shuffle_buffer`` windows.
    Rank ``r`` of ``world`` takes every ``world``-th window, so DDP ranks see disjoint
    data. The state (epoch, windows consumed in it) is saved in checkpoints, so a
    resumed run draws exactly the batches the uninterrupted run would have drawn.
    """

    def __init__(self, source, batch_size: int, seed: int = 0, rank: int = 0, world: int = 1,
                 shuffle: bool = True, shuffle_buffer: int = 4096):
        self.source, self.batch_size, self.seed = source, batch_size, seed
        self.rank, self.world, self.shuffle, self.shuffle_buffer = rank, world, shuffle, shuffle_buffer
        self.epoch, self.offset = 0, 0
        self._it: Iterator | None = None

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "offset": self.offset}

    def load_state_dict(self, d: dict) -> None:
        self.epoch, self.offset, self._it = int(d["epoch"]), int(d["offset"]), None

    def _epoch_items(self, epoch: int) -> Iterator:
        rng = np.random.default_rng([self.seed, epoch, self.rank])
        if is_map_style(self.source):
            n = len(self.source)
            order = np.random.default_rng([self.seed, epoch]).permutation(n) if self.shuffle else np.arange(n)
            for i in order[self.rank::self.world]:
                yield self.source[int(i)]
            return
        buf: list = []
        for k, item in enumerate(self.source):
            if k % self.world != self.rank:
                continue
            if not self.shuffle:
                yield item
                continue
            buf.append(item)
            if len(buf) >= self.shuffle_buffer:
                j = int(rng.integers(len(buf)))
                buf[j], buf[-1] = buf[-1], buf[j]
                yield buf.pop()
        order = rng.permutation(len(buf)) if self.shuffle else range(len(buf))
        for j in order:
            yield buf[int(j)]

    def _next_item(self):
        while True:
            if self._it is None:
                self._it = self._epoch_items(self.epoch)
                for _ in range(self.offset):  # resume inside an epoch
                    if next(self._it, None) is None:
                        break
            item = next(self._it, None)
            if item is not None:
                self.offset += 1
                return item
            if self.offset == 0:
                raise DatasetError(f"window source {type(self.source).__name__} yields no windows for rank "
                                   f"{self.rank} of {self.world}")
            self.epoch, self.offset, self._it = self.epoch + 1, 0, None

    def next_batch(self) -> tuple[torch.Tensor, ...]:
        """(tokens (B, L) int64, components (B, L) int8), and the windows' folds (B,) int64
        when the source yields them (:class:`ShardWindows` ``fold_of``)."""
        items = [self._next_item() for _ in range(self.batch_size)]
        return tuple(torch.from_numpy(np.stack(part)) for part in zip(*items, strict=True))


def iterate_batches(source, batch_size: int, max_batches: int | None = None) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Every window of ``source`` once, in order, in batches (evaluation): (tokens, components);
    a cross-fitting fold an item may carry is not used here."""
    items: list = []
    count = 0
    it = (source[i] for i in range(len(source))) if is_map_style(source) else iter(source)
    for item in it:
        items.append(item)
        if len(items) == batch_size:
            yield torch.from_numpy(np.stack([it[0] for it in items])), torch.from_numpy(np.stack([it[1] for it in items]))
            items, count = [], count + 1
            if max_batches is not None and count >= max_batches:
                return
    if items:
        yield torch.from_numpy(np.stack([it[0] for it in items])), torch.from_numpy(np.stack([it[1] for it in items]))

