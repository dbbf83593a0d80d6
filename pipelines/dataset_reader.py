"""Training windows of the world model, streamed from a dataset folder.

Reads a dataset as the ``shards`` stage writes it (or a published copy of it)::

    DIR/meta/info.json        fps, T, V_img, K, token_ids, files
    DIR/meta/windows.parquet  runs: split, recording_id, start_frame, n_frames
    DIR/data/<split>-*.parquet  frame rows (pipelines.schema.frame_schema)

A window is ``n_in`` input and ``n_out`` output frames ``stride_s`` seconds apart
(``step = stride_s · fps`` frames, a whole number), laid out by
:func:`pipelines.schema.build_sequence` (DESIGN.md: per input frame ``BOS_FRAME
past_traj img[0..T)``, then ``BOS_TRAJ future_traj`` of the last input frame, then the
output frames, ``EOS``, ``PAD`` to ``block_size``). Windows are cut from the runs of
``meta/windows.parquet`` (every frame of a run is contiguous in time with valid
trajectory tokens): start frames ``start_frame, start_frame + hop, …`` while the last
frame ``start + (n_in + n_out - 1)·step`` stays inside the run.

Streaming: the shards are read one Parquet row group at a time (only the columns a
window needs; the shards stage writes one recording per row group), one recording's
rows at a time; a split is never loaded whole, the largest piece in memory is one
recording's tokens (T · 2 bytes per frame, plus its (n, T + 2) int64 frame blocks).
A worker thread decodes ``prefetch`` row groups ahead (pyarrow and numpy release the
GIL), so with a free core the decoding overlaps the window assembly; order and
content do not depend on it. Cost model: decoding the fixed-size list of T uint16 is
~8 ns per token in pyarrow 26 whatever the codec or encoding (dictionary, plain,
delta, byte-stream-split; snappy, zstd, none measured), i.e. ~1 µs per 128-token
frame, about as much as assembling one 6 + 6-frame window (12.5 kB of int64).

Each window is gathered with vectorised numpy from per-frame blocks (``BOS_FRAME,
past token, T image tokens``), which gives exactly the sequence ``build_sequence``
gives (tested).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.errors import DatasetError
from pipelines.schema import SPLITS, Vocab, sequence_len

log = logging.getLogger(__name__)

READ_COLUMNS = ("recording_id", "frame_index", "timestamp_ns", "image_tokens", "traj_past_token",
                "traj_future_token")
WINDOW_COLUMNS = ("split", "recording_id", "start_frame", "n_frames")


@dataclass(frozen=True)
class WindowMeta:
    """Where a window comes from: its split, recording and frames (``frame_index`` / ns)."""

    split: str
    recording_id: str
    start_frame: int
    frame_index: np.ndarray  # (n_in + n_out,) int64
    timestamp_ns: np.ndarray  # (n_in + n_out,) int64


@dataclass(frozen=True)
class BatchMeta:
    """Where the B windows of a batch come from (arrays, so a batch costs no per-window objects)."""

    split: str
    recording_id: list[str]  # (B,)
    frame_index: np.ndarray  # (B, n_in + n_out) int64
    timestamp_ns: np.ndarray  # (B, n_in + n_out) int64

    def __len__(self) -> int:
        return len(self.recording_id)

    def window(self, i: int) -> WindowMeta:
        return WindowMeta(self.split, self.recording_id[i], int(self.frame_index[i, 0]), self.frame_index[i],
                          self.timestamp_ns[i])


def read_info(root: Path) -> dict:
    """``meta/info.json`` of a dataset folder (checked for the keys a reader needs)."""
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a dataset folder holds meta/info.json, meta/windows.parquet and "
                           "data/<split>-*.parquet")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    missing = [k for k in ("fps", "T", "V_img", "K", "token_ids") if k not in info]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing}")
    return info


def frame_step(stride_s: float, fps: float) -> int:
    """Stride in seconds → whole frames at ``fps`` (error when it is not a whole number ≥ 1)."""
    step = stride_s * fps
    if step < 1 - 1e-6 or abs(step - round(step)) > 1e-6:
        raise DatasetError(f"stride {stride_s} s is {step:g} frames at {fps:g} Hz; it must be a whole number of "
                           "frames >= 1")
    return int(round(step))


class DatasetReader:
    """Windows of one split: iterate for ``(sequence (L,) int64, WindowMeta)``.

    ``hop``: frames between consecutive start frames (default 1: every window);
    ``block_size``: pad to this length (default: the window's own length, no PAD).
    ``prefetch``: row groups a worker thread decodes ahead (0: decode inline).
    ``len()`` is the number of windows, known from ``meta/windows.parquet`` alone.
    """

    def __init__(self, root: str | Path, split: str = "train", n_in: int = 6, n_out: int = 6,
                 stride_s: float | None = None, hop: int = 1, block_size: int | None = None,
                 prefetch: int = 2):
        self.root = Path(root)
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; known: {list(SPLITS)}")
        if n_in < 1 or n_out < 0:
            raise DatasetError(f"n_in={n_in}, n_out={n_out}: need n_in >= 1 and n_out >= 0")
        if hop < 1:
            raise DatasetError(f"hop={hop}: must be >= 1 frame")
        self.info = read_info(self.root)
        try:
            self.vocab = Vocab.from_info(self.info)
        except ValueError as e:
            raise DatasetError(f"{self.root / 'meta' / 'info.json'}: {e}") from e
        self.split, self.n_in, self.n_out, self.hop = split, n_in, n_out, hop
        self.fps = float(self.info["fps"])
        self.T = int(self.info["T"])
        self.step = frame_step(stride_s if stride_s is not None else 1.0 / self.fps, self.fps)
        self.n_frames = n_in + n_out
        self.span = (self.n_frames - 1) * self.step + 1  # frames a window covers
        own = sequence_len(n_in, n_out, self.T)
        self.block_size = own if block_size is None else int(block_size)
        if own > self.block_size:
            raise DatasetError(f"a window of {n_in}+{n_out} frames of T={self.T} is {own} tokens, longer than "
                               f"block_size={self.block_size}")
        self.prefetch = int(prefetch)
        self.files = self._shard_files()
        self.runs = self._read_runs()

    # ------------------------------------------------------------ files
    def _shard_files(self) -> list[Path]:
        listed = sorted(f for f in self.info.get("files", {}) if f.startswith(f"data/{self.split}-"))
        files = [self.root / f for f in listed] if listed else sorted((self.root / "data").glob(f"{self.split}-*.parquet"))
        for f in files:
            if not f.is_file():
                raise DatasetError(f"{f}: listed in meta/info.json but missing")
        return files

    def _read_runs(self) -> dict[str, list[tuple[int, int]]]:
        import pyarrow.parquet as pq

        path = self.root / "meta" / "windows.parquet"
        if not path.is_file():
            raise DatasetError(f"{path}: missing (the shards stage writes the valid runs there)")
        t = pq.read_table(path)
        missing = [c for c in WINDOW_COLUMNS if c not in t.column_names]
        if missing:
            raise DatasetError(f"{path}: missing column(s) {missing}; expected {list(WINDOW_COLUMNS)}")
        runs: dict[str, list[tuple[int, int]]] = {}
        cols = [t.column(c).to_pylist() for c in WINDOW_COLUMNS]
        for sp, rid, s, n in zip(*cols, strict=True):
            if sp == self.split:
                runs.setdefault(rid, []).append((int(s), int(n)))
        return runs

    # ------------------------------------------------------------ sizes
    def _starts(self, n: int) -> int:
        return max(0, (n - self.span) // self.hop + 1) if n >= self.span else 0

    def __len__(self) -> int:
        return sum(self._starts(n) for runs in self.runs.values() for _, n in runs)

    @property
    def seq_len(self) -> int:
        return self.block_size

    # ------------------------------------------------------------ streaming
    def _row_groups(self) -> list[tuple]:
        """``(path, ParquetFile, row group, rows, recording id or None)`` of every non-empty row group.

        The id is known without reading when the row group's ``recording_id`` statistics
        say it holds one recording (the shards stage writes one recording per row group).
        """
        import pyarrow.parquet as pq

        out = []
        for path in self.files:
            try:
                pf = pq.ParquetFile(path)
            except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a broken file
                raise DatasetError(f"{path}: cannot be read as Parquet ({e}); run `d3nav validate`") from e
            self._check_token_range(path, pf)
            md = pf.metadata
            names = md.schema.names
            rid_leaf = names.index("recording_id") if "recording_id" in names else None
            for g in range(md.num_row_groups):
                n = md.row_group(g).num_rows
                if not n:
                    continue
                st = md.row_group(g).column(rid_leaf).statistics if rid_leaf is not None else None
                single = None
                if st is not None and st.has_min_max and st.min == st.max:
                    single = st.min if isinstance(st.min, str) else st.min.decode()
                out.append((path, pf, g, n, single))
        return out

    def _decode(self, task: tuple) -> tuple[np.ndarray, list[str], dict[str, np.ndarray]]:
        """Read and decode one row group: (recording codes (n,), names, columns incl. frame blocks)."""
        path, pf, g, n, single = task
        try:
            tab = pf.read_row_group(g, columns=list(READ_COLUMNS[1:] if single else READ_COLUMNS),
                                    use_threads=False)
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{path}: row group {g} cannot be read ({e}); run `d3nav validate`") from e
        if single is not None:
            codes, names = np.zeros(n, np.int64), [single]
        else:
            enc = tab.column("recording_id").combine_chunks().dictionary_encode()
            codes, names = enc.indices.to_numpy(), enc.dictionary.to_pylist()
        img = tab.column("image_tokens").combine_chunks().flatten().to_numpy(zero_copy_only=False)
        if img.size != n * self.T:
            raise DatasetError(f"{path}: image_tokens has {img.size // n} tokens per frame, "
                               f"meta/info.json says T={self.T}")
        img = img.reshape(n, self.T)
        past = tab.column("traj_past_token").to_numpy()
        cols = {
            "frame_index": tab.column("frame_index").to_numpy().astype(np.int64),
            "timestamp_ns": tab.column("timestamp_ns").to_numpy(),
            "image_tokens": img,
            "past": past,
            "future": tab.column("traj_future_token").to_numpy(),
            "blocks": self.frame_blocks(img, past),
        }
        return codes, names, cols

    def _decoded(self) -> Iterator[tuple[str, np.ndarray, list[str], dict[str, np.ndarray]]]:
        """Decoded row groups in file order; with ``prefetch`` > 0 a worker thread decodes ahead
        (pyarrow and numpy release the GIL, so decoding overlaps the window assembly)."""
        tasks = self._row_groups()
        if self.prefetch <= 0:
            for t in tasks:
                yield (t[0], *self._decode(t))
            return
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="d3nav-reader") as ex:
            queue = deque((t, ex.submit(self._decode, t)) for t in tasks[: self.prefetch])
            nxt = len(queue)
            try:
                while queue:
                    task, fut = queue.popleft()
                    if nxt < len(tasks):
                        queue.append((tasks[nxt], ex.submit(self._decode, tasks[nxt])))
                        nxt += 1
                    yield (task[0], *fut.result())
            finally:
                for _, f in queue:
                    f.cancel()

    def recordings(self) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        """One recording at a time: ``(id, {frame_index, timestamp_ns, image_tokens (n, T), past, future,
        blocks (n, T + 2)})``, rows sorted by frame index."""
        cur: str | None = None
        parts: list[dict[str, np.ndarray]] = []
        done: set[str] = set()

        def flush() -> tuple[str, dict[str, np.ndarray]]:
            cols = parts[0] if len(parts) == 1 else {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            if len(cols["frame_index"]) > 1 and np.any(np.diff(cols["frame_index"]) <= 0):
                order = np.argsort(cols["frame_index"], kind="stable")
                cols = {k: v[order] for k, v in cols.items()}
            return cur, cols

        for path, codes, names, cols in self._decoded():
            n = len(codes)
            cuts = np.flatnonzero(codes[1:] != codes[:-1]) + 1
            for a, b in zip(np.r_[0, cuts], np.r_[cuts, n], strict=True):
                rid = names[codes[a]]
                if rid != cur:
                    if parts:
                        yield flush()
                        done.add(cur)
                    if rid in done:
                        raise DatasetError(f"{path}: rows of recording {rid!r} are not contiguous in the "
                                           f"{self.split} shards")
                    cur, parts = rid, []
                parts.append(cols if (a == 0 and b == n) else {k: v[a:b] for k, v in cols.items()})
        if parts:
            yield flush()

    def _check_token_range(self, path: Path, pf) -> None:
        """Image tokens < V_img, from the row groups' column statistics (a scan where they are absent)."""
        md = pf.metadata
        leaf = next(i for i in range(md.num_columns) if md.schema.column(i).path.startswith("image_tokens"))
        for g in range(md.num_row_groups):
            st = md.row_group(g).column(leaf).statistics
            if st is not None and st.has_min_max:
                hi = int(st.max)
            else:
                col = pf.read_row_group(g, columns=["image_tokens"]).column(0).combine_chunks()
                hi = int(col.flatten().to_numpy().max(initial=0))
            if hi >= self.vocab.image_vocab:
                raise DatasetError(f"{path}: row group {g} holds image token {hi} >= V_img={self.vocab.image_vocab}")

    def frame_blocks(self, image_tokens: np.ndarray, past: np.ndarray) -> np.ndarray:
        """Per-frame blocks (n, T + 2) int64: ``BOS_FRAME, past trajectory token, T image tokens``.

        Frames without a past token get ``traj_offset - 1`` there; windows never use them.
        """
        v = self.vocab
        n = len(image_tokens)
        blocks = np.empty((n, self.T + 2), dtype=np.int64)
        blocks[:, 0] = v.bos_frame
        blocks[:, 1] = past
        blocks[:, 1] += v.traj_offset
        blocks[:, 2:] = image_tokens
        return blocks

    def _assemble(self, blocks: np.ndarray, future: np.ndarray, rows: np.ndarray,
                  out: np.ndarray | None = None) -> np.ndarray:
        """Windows (W, F) of frame rows → (W, block_size) int64 sequences (DESIGN.md layout).

        ``blocks``: (n, T + 2) frame blocks (:meth:`frame_blocks`, or any integer array of
        the same layout); ``future``: (n,) future template ids. The frame blocks are
        gathered straight into ``out`` (allocated when None) through (W, frames, T + 2)
        views of its two frame regions.
        """
        v = self.vocab
        w, fb = len(rows), self.T + 2
        if out is None:
            out = np.empty((w, self.block_size), dtype=np.int64)
        a = self.n_in * fb
        b = a + 2 + self.n_out * fb
        for lo, hi, sel in ((0, a, rows[:, : self.n_in]), (a + 2, b, rows[:, self.n_in:])):
            view = out[:, lo:hi].reshape(w, -1, fb)
            if blocks.dtype == np.int64:
                np.take(blocks, sel, axis=0, out=view, mode="clip")
            else:
                view[...] = blocks[sel]
        out[:, a] = v.bos_traj
        out[:, a + 1] = future[rows[:, self.n_in - 1]]
        out[:, a + 1] += v.traj_offset
        out[:, b] = v.eos
        out[:, b + 1:] = v.pad
        return out

    def _window_rows(self, rid: str, cols: dict[str, np.ndarray]) -> np.ndarray:
        """Row indices (W, F) of every window of one recording's runs, in start order."""
        fi = cols["frame_index"]
        offs = np.arange(self.n_frames) * self.step
        out = []
        for start, n in self.runs.get(rid, []):
            k = self._starts(n)
            if not k:
                continue
            r0 = int(np.searchsorted(fi, start))
            seg = fi[r0:r0 + n]
            if len(seg) != n or seg[0] != start or seg[-1] != start + n - 1:
                raise DatasetError(f"meta/windows.parquet lists frames {start}..{start + n - 1} of recording "
                                   f"{rid!r}, which the {self.split} shards do not hold")
            if cols["past"][r0:r0 + n].min() < 0 or cols["future"][r0:r0 + n].min() < 0:
                raise DatasetError(f"meta/windows.parquet lists frames {start}..{start + n - 1} of recording "
                                   f"{rid!r} as valid, but a trajectory token there is -1; run `d3nav validate`")
            out.append(r0 + (np.arange(k) * self.hop)[:, None] + offs[None, :])
        return np.concatenate(out) if out else np.zeros((0, self.n_frames), np.int64)

    def __iter__(self) -> Iterator[tuple[np.ndarray, WindowMeta]]:
        for seqs, meta in self.batches(64):
            for i in range(len(seqs)):
                yield seqs[i], meta.window(i)

    def batches(self, batch_size: int) -> Iterator[tuple[np.ndarray, BatchMeta]]:
        """Consecutive windows stacked: ``(sequences (B, L) int64, BatchMeta)``; the last batch may be short.

        Windows are assembled straight into the batch array (a fresh one per batch).
        """
        if batch_size < 1:
            raise DatasetError(f"batch_size={batch_size}: must be >= 1")
        buf = np.empty((batch_size, self.block_size), dtype=np.int64)
        ids: list[str] = []
        fis: list[np.ndarray] = []
        tss: list[np.ndarray] = []
        fill = 0

        def emit(n: int):
            return buf[:n], BatchMeta(self.split, ids, np.concatenate(fis), np.concatenate(tss))

        for rid, cols in self.recordings():
            rows = self._window_rows(rid, cols)
            if not len(rows):
                continue
            j = 0
            while j < len(rows):
                take = min(batch_size - fill, len(rows) - j)
                r = rows[j:j + take]
                self._assemble(cols["blocks"], cols["future"], r, buf[fill:fill + take])
                ids += [rid] * take
                fis.append(cols["frame_index"][r])
                tss.append(cols["timestamp_ns"][r])
                fill += take
                j += take
                if fill == batch_size:
                    yield emit(fill)
                    buf = np.empty((batch_size, self.block_size), dtype=np.int64)
                    ids, fis, tss, fill = [], [], [], 0
        if fill:
            yield emit(fill)
