"""Training windows of the world model, streamed from a dataset folder.

Reads a dataset as the ``shards`` stage writes it (or a published copy of it)::

    DIR/meta/info.json        fps, T, V_img, K, token_ids, files
    DIR/meta/windows.parquet  runs: split, recording_id, start_frame, n_frames
    DIR/data/<split>-*.parquet  frame rows (pipelines.contracts.schema.frame_schema)

A window is ``n_in`` input and ``n_out`` output frames ``stride_s`` seconds apart
(``step = stride_s · fps`` frames, a whole number), laid out by
:func:`pipelines.contracts.schema.build_sequence`. Windows are cut from the runs of
``meta/windows.parquet`` (every frame of a run is contiguous in time with valid
trajectory tokens), ``hop`` frames apart, while the last frame stays inside the run.

Streaming: a shard is read row group by row group, only the columns a window needs.
The shards stage writes one recording per row group, so the row groups' ``recording_id``
statistics say which recording a group holds and that column is not read; the decoded
batches go straight into one frame-block array per recording. A split is never loaded
whole: the largest piece in memory is one recording's frame blocks plus the ``prefetch``
recordings a worker thread decodes ahead (pyarrow releases the GIL while decoding);
order and content do not depend on it.

Why a thread and a cache: decoding Parquet's fixed-size token lists costs more per frame
than assembling the windows from a memmap, so an uncached reader runs at a fraction of
a memmap's speed; the thread overlaps the decoding when a core is free, and the cache
below removes it (figures: ``tests/bench/RESULTS.md``, group ``dataset``). The windows are gathered with vectorised
numpy from per-frame blocks and equal ``build_sequence``'s exactly
(tests/pipelines/test_reader_fast.py).

Decoded-token cache (``cache_dir``, off by default): the first pass over a shard writes
the frame blocks it decoded to memmappable files that later passes read instead of the
Parquet rows (:mod:`pipelines.dataset.token_cache`).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.schema import SPLITS, Vocab, sequence_len
from pipelines.dataset.layout import INFO_FILE, WINDOW_COLUMNS, WINDOWS_FILE
from pipelines.dataset.token_cache import TokenCache, file_sig

log = logging.getLogger(__name__)

READ_COLUMNS = ("recording_id", "frame_index", "timestamp_ns", "image_tokens", "traj_past_token",
                "traj_future_token")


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
    path = Path(root) / INFO_FILE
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
    ``prefetch``: pieces (recordings, see the module docstring) a worker thread decodes
    ahead (0: decode inline); ``batch_tokens``: image tokens pyarrow decodes per batch
    (rows = batch_tokens // T; 64 Ki tokens = 512 frames of T = 128: batches of 200-600
    frames decoded fastest).
    ``cache_dir``: folder of the decoded-token cache (module docstring; None: decode the
    Parquet rows on every pass). Arrays from the cache are read-only memmaps.
    ``len()`` is the number of windows, known from ``meta/windows.parquet`` alone.
    """

    def __init__(self, root: str | Path, split: str = "train", n_in: int = 6, n_out: int = 6,
                 stride_s: float | None = None, hop: int = 1, block_size: int | None = None,
                 prefetch: int = 2, batch_tokens: int = 1 << 16, cache_dir: str | Path | None = None):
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
        if batch_tokens < 1:
            raise DatasetError(f"batch_tokens={batch_tokens}: must be >= 1")
        self.batch_rows = max(1, int(batch_tokens) // self.T)
        self._layout: list | None = None
        self._layout_sigs: list | None = None
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._cache = None if cache_dir is None else TokenCache(self.cache_dir, self.T, self.vocab,
                                                                self.token_dtype, split)
        self.files = self._shard_files()
        self._runs: dict[str, list[tuple[int, int]]] | None = None

    @property
    def runs(self) -> dict[str, list[tuple[int, int]]]:
        """Valid runs of the split from ``meta/windows.parquet`` (read when first needed:
        :meth:`recordings` works without the file)."""
        if self._runs is None:
            self._runs = self._read_runs()
        return self._runs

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

        path = self.root / WINDOWS_FILE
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
    def _file_layout(self) -> list[tuple[Path, object, list[tuple[int, str | None]]]]:
        """``(path, FileMetaData, [(rows, recording id or None) per non-empty row group])`` per shard.

        Read once per reader (footers only) and kept while the files' sizes, mtimes and inodes
        stay (a shard rewritten between passes is read again). The id is known without reading
        when the row group's ``recording_id`` statistics say it holds one recording (the
        shards stage writes one recording per row group). Image tokens are checked against
        ``V_img`` here, from the column statistics.
        """
        try:
            sigs = [file_sig(f) for f in self.files]
        except OSError as e:
            raise DatasetError(f"a shard of the {self.split} split cannot be read ({e})") from e
        if self._layout is not None and sigs == self._layout_sigs:
            return self._layout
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
            groups = []
            for g in range(md.num_row_groups):
                n = md.row_group(g).num_rows
                if not n:
                    continue
                st = md.row_group(g).column(rid_leaf).statistics if rid_leaf is not None else None
                single = None
                if st is not None and st.has_min_max and st.min == st.max:
                    single = st.min if isinstance(st.min, str) else st.min.decode()
                groups.append((n, single))
            out.append((path, md, groups))
        self._layout, self._layout_sigs = out, sigs
        return out

    def _pieces(self) -> Iterator[tuple[Path, np.ndarray, list[str], dict[str, np.ndarray]]]:
        """Decoded rows in file order: ``(path, recording codes (n,), names, columns)`` (columns:
        ``frame_index``, ``timestamp_ns``, ``past``, ``future`` (n,), ``blocks`` (n, T + 2)).

        Each shard is read by one pyarrow batch iterator over all its row groups, ``batch_rows``
        rows at a time (cheaper than one read per row group, which costs ~70 µs more each: ~15 %
        of the decoding of a 600-row group). Where every row group's statistics name its one recording (the
        shards stage's layout), the ``recording_id`` column is not read at all and the pieces
        are whole recordings: the frame blocks of the batches are written straight into one
        (n, T + 2) array per recording, sized from the footer. Otherwise a piece is one batch,
        its rows coded by ``recording_id``.

        With ``cache_dir``, a shard whose decoded-token cache is valid is one piece of
        read-only memmaps (all its rows, coded by recording), and a shard without one is
        decoded and written to the cache as it streams.
        """
        for path, md, groups in self._file_layout():
            if not groups:
                continue
            cache = self._cache
            if cache is None:
                yield from self._decode_shard(path, md, groups)
                continue
            rows = sum(n for n, _ in groups)
            key = cache.key(path)
            piece = cache.piece(path, key, rows)
            if piece is not None:
                yield piece
                continue
            writer = cache.writer(path, rows)
            try:
                for piece in self._decode_shard(path, md, groups):
                    if writer is not None:
                        try:
                            writer.add(*piece[1:])
                        except OSError as e:
                            cache.failed(f"writing {writer.tmp} failed ({e})")
                            writer.abort()
                            writer = None
                    yield piece
                if writer is not None:
                    try:
                        cache.commit(path, key, rows, writer)
                        writer = None
                    except OSError as e:
                        cache.failed(f"writing {writer.tmp} failed ({e})")
            finally:
                if writer is not None:  # abandoned or failed mid-shard: nothing half-written stays
                    writer.abort()

    def _decode_shard(self, path: Path, md, groups: list[tuple[int, str | None]]):
        """The pieces of one shard, decoded from its Parquet rows (see :meth:`_pieces`)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        singles = all(s is not None for _, s in groups)
        columns = list(READ_COLUMNS[1:] if singles else READ_COLUMNS)
        try:
            src = pa.OSFile(str(path))
            batches = pq.ParquetFile(src, metadata=md).iter_batches(
                batch_size=self.batch_rows, columns=columns, use_threads=False)
        except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a broken file
            raise DatasetError(f"{path}: cannot be read as Parquet ({e}); run `d3nav validate`") from e
        with src:
            if singles:
                yield from self._recording_pieces(path, batches, groups)
            else:
                yield from self._batch_pieces(path, batches, sum(n for n, _ in groups))

    def _batches(self, path: Path, batches) -> Iterator:
        """The shard's pyarrow RecordBatches, a broken page raised as :class:`DatasetError` naming the shard."""
        off = 0
        while True:
            try:
                rb = next(batches, None)
            except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a broken page
                raise DatasetError(f"{path}: rows from {off} on cannot be read ({e}); run `d3nav validate`") from e
            if rb is None:
                return
            yield rb
            off += rb.num_rows

    def _recording_pieces(self, path: Path, batches, groups: list[tuple[int, str]]):
        """One piece per recording (consecutive row groups of one id), blocks written in place."""
        spans: list[list] = []  # [recording id, rows]
        for n, rid in groups:
            if spans and spans[-1][0] == rid:
                spans[-1][1] += n
            else:
                spans.append([rid, n])
        it = iter(spans)
        rid, rows = next(it)
        blocks = np.empty((rows, self.T + 2), dtype=self.token_dtype)
        small: list[dict[str, np.ndarray]] = []
        pos = 0
        for rb in self._batches(path, batches):
            img, cols = self._columns(path, rb)
            n, j = rb.num_rows, 0
            while j < n:
                if rid is None:
                    raise DatasetError(f"{path}: more rows than its footer's row groups hold; run `d3nav validate`")
                m = min(n - j, rows - pos)
                self.frame_blocks(img[j:j + m], cols["past"][j:j + m], out=blocks[pos:pos + m])
                small.append(cols if m == n else {k: v[j:j + m] for k, v in cols.items()})
                pos, j = pos + m, j + m
                if pos == rows:
                    out = small[0] if len(small) == 1 else {k: np.concatenate([s[k] for s in small]) for k in small[0]}
                    yield path, np.zeros(rows, np.int64), [rid], {**out, "blocks": blocks}
                    rid, rows = next(it, (None, 0))
                    blocks = np.empty((rows, self.T + 2), dtype=self.token_dtype)
                    small, pos = [], 0
        if rid is not None:
            raise DatasetError(f"{path}: fewer rows than its footer's row groups hold; run `d3nav validate`")

    def _batch_pieces(self, path: Path, batches, total: int):
        """One piece per batch, its rows coded by the ``recording_id`` column."""
        seen = 0
        for rb in self._batches(path, batches):
            img, cols = self._columns(path, rb)
            enc = rb.column("recording_id").dictionary_encode()
            cols["blocks"] = self.frame_blocks(img, cols["past"])
            seen += rb.num_rows
            yield path, enc.indices.to_numpy(), enc.dictionary.to_pylist(), cols
        if seen != total:
            raise DatasetError(f"{path}: {seen} rows read, its footer says {total}; run `d3nav validate`")

    def _columns(self, path: Path, rb) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """``(image tokens (n, T) uint16, {frame_index, timestamp_ns (n,) int64, past, future (n,)})``
        of a pyarrow RecordBatch of frame rows; the image tokens are a view of pyarrow's buffer."""
        n = rb.num_rows
        img = rb.column("image_tokens").flatten().to_numpy(zero_copy_only=False)
        if img.size != n * self.T:
            raise DatasetError(f"{path}: image_tokens has {img.size // max(n, 1)} tokens per frame, "
                               f"meta/info.json says T={self.T}")
        return img.reshape(n, self.T), {
            "frame_index": rb.column("frame_index").to_numpy(zero_copy_only=False).astype(np.int64),
            "timestamp_ns": rb.column("timestamp_ns").to_numpy(zero_copy_only=False),
            "past": rb.column("traj_past_token").to_numpy(zero_copy_only=False),
            "future": rb.column("traj_future_token").to_numpy(zero_copy_only=False),
        }

    def _decoded(self) -> Iterator[tuple[Path, np.ndarray, list[str], dict[str, np.ndarray]]]:
        """:meth:`_pieces`, decoded ``prefetch`` pieces ahead by a worker thread when ``prefetch`` > 0
        (pyarrow's decoding releases the GIL, so it overlaps the window assembly)."""
        if self.prefetch <= 0 or (self._cache is not None and self._cache.warm(self._file_layout())):  # a warm cache has nothing to decode ahead
            yield from self._pieces()
            return
        import contextlib
        import queue
        import threading

        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        end = object()

        def work() -> None:
            try:
                with contextlib.closing(self._pieces()) as pieces:  # closed here: a cache half written is removed
                    for piece in pieces:
                        if stop.is_set():
                            return
                        q.put(piece)
                q.put(end)
            except BaseException as e:  # noqa: BLE001 - handed to the consumer, raised there
                q.put(e)

        th = threading.Thread(target=work, name="d3nav-reader", daemon=True)
        th.start()
        try:
            while True:
                item = q.get()
                if item is end:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while th.is_alive():  # unblock a put waiting on a full queue
                try:
                    q.get_nowait()
                except queue.Empty:
                    th.join(0.01)

    # ------------------------------------------------------------ decoded-token cache

    def recordings(self) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        """One recording at a time: ``(id, {frame_index, timestamp_ns, image_tokens (n, T), past, future,
        blocks (n, T + 2)})``, rows sorted by frame index; ``image_tokens`` is a view of ``blocks``."""
        cur: str | None = None
        parts: list[dict[str, np.ndarray]] = []
        done: set[str] = set()

        def flush() -> tuple[str, dict[str, np.ndarray]]:
            cols = parts[0] if len(parts) == 1 else {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            if len(cols["frame_index"]) > 1 and np.any(np.diff(cols["frame_index"]) <= 0):
                order = np.argsort(cols["frame_index"], kind="stable")
                cols = {k: v[order] for k, v in cols.items()}
            return cur, {**cols, "image_tokens": cols["blocks"][:, 2:]}

        for path, codes, names, cols in self._decoded():
            n = len(codes)
            if len(names) == 1:
                bounds = [(0, n)]
            else:
                cuts = (np.flatnonzero(codes[1:] != codes[:-1]) + 1).tolist()
                bounds = list(zip([0, *cuts], [*cuts, n], strict=True))
            for a, b in bounds:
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

    @property
    def token_dtype(self) -> np.dtype:
        """dtype of the frame blocks: uint16 when every token id fits (V_img + K + 4 <= 65536), else int64."""
        return np.dtype(np.uint16 if self.vocab.size <= 1 << 16 else np.int64)

    def frame_blocks(self, image_tokens: np.ndarray, past: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Per-frame blocks (n, T + 2) of :attr:`token_dtype`: ``BOS_FRAME, past trajectory token, T image tokens``.

        ``image_tokens``: (n, T) ints in [0, V_img); ``past``: (n,) template ids; ``out``: an
        (n, T + 2) array to write them into (allocated when None). Frames without a past token
        (-1) get ``traj_offset - 1`` there; windows never use them.
        """
        v = self.vocab
        n = len(image_tokens)
        blocks = np.empty((n, self.T + 2), dtype=self.token_dtype) if out is None else out
        blocks[:, 0] = v.bos_frame
        blocks[:, 1] = np.asarray(past, dtype=np.int64) + v.traj_offset
        blocks[:, 2:] = image_tokens
        return blocks

    def _assemble(self, blocks: np.ndarray, future: np.ndarray, rows: np.ndarray,
                  out: np.ndarray | None = None) -> np.ndarray:
        """Windows (W, F) of frame rows → (W, block_size) int64 sequences (DESIGN.md layout).

        ``blocks``: (n, T + 2) frame blocks (:meth:`frame_blocks`, or any integer array of
        the same layout, e.g. a memmap); ``future``: (n,) future template ids. The frame
        blocks of the input and the output frames are gathered (``np.take`` along the
        rows, in the blocks' dtype) and widened to int64 into (W, frames, T + 2) views of
        ``out`` (allocated when None).
        """
        v = self.vocab
        w, fb = len(rows), self.T + 2
        if out is None:
            out = np.empty((w, self.block_size), dtype=np.int64)
        a = self.n_in * fb
        b = a + 2 + self.n_out * fb
        out[:, :a].reshape(w, self.n_in, fb)[...] = np.take(blocks, rows[:, : self.n_in], axis=0)
        out[:, a] = v.bos_traj
        np.add(future[rows[:, self.n_in - 1]], np.int64(v.traj_offset), out=out[:, a + 1])
        if self.n_out:
            out[:, a + 2:b].reshape(w, self.n_out, fb)[...] = np.take(blocks, rows[:, self.n_in:], axis=0)
        out[:, b] = v.eos
        if b + 1 < self.block_size:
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

        Windows are assembled straight into the batch array (a fresh one per batch); the
        ``BatchMeta`` arrays of a batch within one recording are views of that recording's.
        """
        if batch_size < 1:
            raise DatasetError(f"batch_size={batch_size}: must be >= 1")
        buf = np.empty((batch_size, self.block_size), dtype=np.int64)
        ids: list[str] = []
        fis: list[np.ndarray] = []
        tss: list[np.ndarray] = []
        fill = 0

        def emit(n: int) -> tuple[np.ndarray, BatchMeta]:
            cat = (lambda x: x[0]) if len(fis) == 1 else np.concatenate
            return buf[:n], BatchMeta(self.split, ids, cat(fis), cat(tss))

        for rid, cols in self.recordings():
            rows = self._window_rows(rid, cols)
            blocks, future = cols["blocks"], cols["future"]
            fi, ts = cols["frame_index"][rows], cols["timestamp_ns"][rows]  # (W, F), once per recording
            j, n = 0, len(rows)
            while j < n:
                take = min(batch_size - fill, n - j)
                self._assemble(blocks, future, rows[j:j + take], buf[fill:fill + take])
                ids += [rid] * take
                fis.append(fi[j:j + take])
                tss.append(ts[j:j + take])
                fill += take
                j += take
                if fill == batch_size:
                    yield emit(fill)
                    buf = np.empty((batch_size, self.block_size), dtype=np.int64)
                    ids, fis, tss, fill = [], [], [], 0
        if fill:
            yield emit(fill)
