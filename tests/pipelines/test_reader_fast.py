"""The window reader's vectorised path against a plain reference built with ``build_sequence``.

The datasets here are written directly with pyarrow (the reader's columns of the
frame-row schema, ``meta/info.json``, ``meta/windows.parquet``), so that the layouts
the reader has to handle are all present at once: a recording split over two row
groups, two recordings sharing one row group (no single-recording statistics), rows
written out of frame order, two shard files, a split that must be skipped, and a
vocabulary too large for uint16 frame blocks. The reference walks the runs of
``meta/windows.parquet`` window by window with :func:`pipelines.contracts.schema.build_sequence`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.schema import Vocab, build_sequence, sequence_len

FPS = 10.0
T = 8
K = 16
T0_NS = 1_700_000_000_000_000_000

# recording -> (split, frames, runs (start, n) of valid trajectory tokens)
RECORDINGS = {
    "rec-a": ("train", 90, [(5, 60), (70, 15)]),
    "rec-b": ("train", 40, [(3, 30)]),
    "rec-c": ("train", 25, [(0, 25)]),
    "rec-d": ("train", 33, [(4, 20)]),
    "rec-e": ("train", 50, [(2, 45)]),
    "rec-v": ("validation", 30, [(0, 30)]),
}
# shard file -> row groups, each a list of (recording, row slice); rows of rec-e reversed
SHARDS = {
    "data/train-00000-of-00002.parquet": [[("rec-a", slice(0, 50))], [("rec-a", slice(50, 90))],
                                          [("rec-b", slice(0, 40))]],
    "data/train-00001-of-00002.parquet": [[("rec-c", slice(0, 25)), ("rec-d", slice(0, 33))],
                                          [("rec-e", slice(None, None, -1))]],
    "data/validation-00000-of-00001.parquet": [[("rec-v", slice(0, 30))]],
}


def _frames(rid: str, v_img: int) -> dict[str, np.ndarray]:
    """One recording's reader columns: tokens random, trajectory tokens -1 outside its runs."""
    _, n, runs = RECORDINGS[rid]
    rng = np.random.default_rng(sum(map(ord, rid)))
    valid = np.zeros(n, bool)
    for s, m in runs:
        valid[s:s + m] = True
    past = np.where(valid, rng.integers(0, K, n), -1).astype(np.int16)
    future = np.where(valid, rng.integers(0, K, n), -1).astype(np.int16)
    return {"frame_index": np.arange(n, dtype=np.int32),
            "timestamp_ns": T0_NS + np.arange(n, dtype=np.int64) * 100_000_000 + 1000 * len(rid),
            "image_tokens": rng.integers(0, v_img, (n, T)).astype(np.uint16),
            "traj_past_token": past, "traj_future_token": future}


def write_dataset(root: Path, v_img: int) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([
        pa.field("recording_id", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("image_tokens", pa.list_(pa.uint16(), T), nullable=False),
        pa.field("traj_future_token", pa.int16(), nullable=False),
        pa.field("traj_past_token", pa.int16(), nullable=False),
    ])
    frames = {rid: _frames(rid, v_img) for rid in RECORDINGS}
    (root / "data").mkdir(parents=True)
    (root / "meta").mkdir()
    for name, groups in SHARDS.items():
        with pq.ParquetWriter(root / name, schema) as w:
            for group in groups:
                parts = []
                for rid, sl in group:
                    c = {k: v[sl] for k, v in frames[rid].items()}
                    n = len(c["frame_index"])
                    parts.append(pa.table({
                        "recording_id": pa.array([rid] * n), "frame_index": pa.array(c["frame_index"]),
                        "timestamp_ns": pa.array(c["timestamp_ns"]),
                        "image_tokens": pa.FixedSizeListArray.from_arrays(pa.array(c["image_tokens"].ravel()), T),
                        "traj_future_token": pa.array(c["traj_future_token"]),
                        "traj_past_token": pa.array(c["traj_past_token"])}, schema=schema))
                table = pa.concat_tables(parts)
                w.write_table(table, row_group_size=table.num_rows)
    runs = [(sp, rid, s, m) for rid, (sp, _, rr) in RECORDINGS.items() for s, m in rr]
    pq.write_table(pa.table({"split": [r[0] for r in runs], "recording_id": [r[1] for r in runs],
                             "start_frame": pa.array([r[2] for r in runs], pa.int32()),
                             "n_frames": pa.array([r[3] for r in runs], pa.int32())}),
                   root / "meta" / "windows.parquet")
    v = Vocab(v_img, K)
    (root / "meta" / "info.json").write_text(json.dumps({
        "fps": FPS, "T": T, "V_img": v_img, "K": K, "token_ids": {"BOS_FRAME": v.bos_frame, "PAD": v.pad},
        "files": {name: {} for name in SHARDS}}))
    return root


def reference(root: Path, split: str, n_in: int, n_out: int, step: int, hop: int, block_size: int | None):
    """Every window, one at a time: (recording, frame indices, timestamps, build_sequence(...))."""
    import pyarrow.parquet as pq

    info = json.loads((root / "meta" / "info.json").read_text())
    vocab = Vocab.from_info(info)
    rows = []
    for f in sorted((root / "data").glob(f"{split}-*.parquet")):
        rows += pq.read_table(f).to_pylist()
    by = {(r["recording_id"], r["frame_index"]): r for r in rows}
    runs: dict[str, list[tuple[int, int]]] = {}
    for r in pq.read_table(root / "meta" / "windows.parquet").to_pylist():
        if r["split"] == split:
            runs.setdefault(r["recording_id"], []).append((r["start_frame"], r["n_frames"]))
    out = []
    frames = n_in + n_out
    for rid in dict.fromkeys(r["recording_id"] for r in rows):
        for start, n in runs.get(rid, []):
            s = start
            while s + (frames - 1) * step <= start + n - 1:
                fr = [by[(rid, s + j * step)] for j in range(frames)]
                seq = build_sequence(vocab, np.array([x["image_tokens"] for x in fr]),
                                     np.array([x["traj_past_token"] for x in fr]),
                                     fr[n_in - 1]["traj_future_token"], n_in, block_size)
                out.append((rid, [x["frame_index"] for x in fr], [x["timestamp_ns"] for x in fr], seq))
                s += hop
    return out


@pytest.fixture(scope="module", params=[64, 65530], ids=["uint16-blocks", "int64-blocks"])
def dataset(request, tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp(f"ds{request.param}"), request.param), request.param


WINDOWS = [(6, 6, 0.1, 1, None), (2, 3, 0.2, 2, 64), (1, 0, 0.1, 1, None), (3, 1, 0.3, 3, None)]


@pytest.mark.parametrize("n_in,n_out,stride_s,hop,block_size", WINDOWS)
def test_reader_yields_exactly_the_reference_windows(dataset, n_in, n_out, stride_s, hop, block_size):
    from pipelines.dataset.reader import DatasetReader

    root, v_img = dataset
    step = round(stride_s * FPS)
    want = reference(root, "train", n_in, n_out, step, hop, block_size)
    assert len(want) > 40
    L = block_size or sequence_len(n_in, n_out, T)
    want_seq = np.stack([w[3] for w in want])
    assert want_seq.shape == (len(want), L)
    for prefetch, batch_tokens in ((0, 1 << 16), (2, 1 << 16), (2, 3 * T), (0, 7 * T)):
        rd = DatasetReader(root, "train", n_in=n_in, n_out=n_out, stride_s=stride_s, hop=hop,
                           block_size=block_size, prefetch=prefetch, batch_tokens=batch_tokens)
        assert rd.token_dtype == (np.uint16 if v_img == 64 else np.int64)
        assert len(rd) == len(want)
        for bs in (1, 5, 1000):
            got, ids, fis, tss = [], [], [], []
            for seqs, meta in rd.batches(bs):
                assert seqs.dtype == np.int64 and seqs.shape[1] == L and 1 <= len(seqs) <= bs
                assert len(meta) == len(seqs)
                got.append(seqs)
                ids += meta.recording_id
                fis.append(meta.frame_index)
                tss.append(meta.timestamp_ns)
            assert np.array_equal(np.concatenate(got), want_seq), (prefetch, batch_tokens, bs)
            assert ids == [w[0] for w in want]
            assert np.array_equal(np.concatenate(fis), np.array([w[1] for w in want]))
            assert np.array_equal(np.concatenate(tss), np.array([w[2] for w in want]))
    # one window at a time gives the same
    for (seq, meta), w in zip(DatasetReader(root, "train", n_in=n_in, n_out=n_out, stride_s=stride_s, hop=hop,
                                            block_size=block_size), want, strict=True):
        assert meta.recording_id == w[0] and meta.start_frame == w[1][0]
        assert np.array_equal(seq, w[3])


def test_validation_split_and_pieces_in_memory(dataset):
    from pipelines.dataset.reader import DatasetReader

    root, _ = dataset
    rd = DatasetReader(root, "validation", n_in=2, n_out=2, batch_tokens=4 * T)
    want = reference(root, "validation", 2, 2, 1, 1, None)
    assert np.array_equal(np.concatenate([b for b, _ in rd.batches(8)]), np.stack([w[3] for w in want]))
    # pieces in memory: one recording where the row groups' statistics name one recording each
    # (shard 0: rec-a over two row groups, rec-b), else batch_tokens // T rows (shard 1)
    assert [len(codes) for _, codes, _, _ in rd._pieces()] == [30]
    pieces = [(p.name, len(codes), names) for p, codes, names, _ in
              DatasetReader(root, "train", batch_tokens=4 * T)._pieces()]
    assert pieces[:2] == [("train-00000-of-00002.parquet", 90, ["rec-a"]),
                          ("train-00000-of-00002.parquet", 40, ["rec-b"])]
    rest = pieces[2:]
    assert {p[0] for p in rest} == {"train-00001-of-00002.parquet"} and max(p[1] for p in rest) == 4
    assert sum(p[1] for p in rest) == 25 + 33 + 50
    # recordings come whole and sorted by frame index, rec-e's reversed rows included, whether
    # or not a piece ends at a row group (7 rows: rows 84-90 span rec-a's last row group and rec-b's)
    for rows in (5, 7, 1000):
        train = DatasetReader(root, "train", batch_tokens=rows * T)
        recs = list(train.recordings())
        assert [r for r, _ in recs] == ["rec-a", "rec-b", "rec-c", "rec-d", "rec-e"]
        for rid, cols in recs:
            n = RECORDINGS[rid][1]
            assert np.array_equal(cols["frame_index"], np.arange(n)), (rows, rid)
            assert np.array_equal(cols["image_tokens"], _frames(rid, train.vocab.image_vocab)["image_tokens"])
            assert cols["blocks"].shape == (n, T + 2)


def test_abandoned_iteration_and_errors_in_the_decoding_thread(dataset, tmp_path):
    import shutil
    import threading

    import pyarrow.parquet as pq

    from pipelines.dataset.reader import DatasetReader

    root, _ = dataset
    rd = DatasetReader(root, "train", prefetch=2, batch_tokens=2 * T)
    it = rd.batches(3)
    first = next(it)[0]
    it.close()  # stops and joins the worker thread, which may be blocked on a full queue
    assert not any(t.name == "d3nav-reader" for t in threading.enumerate())
    assert np.array_equal(next(rd.batches(3))[0], first)

    # a page header overwritten after writing: the worker's error reaches the consumer, naming the shard
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    f = bad / "data/train-00001-of-00002.parquet"
    md = pq.read_metadata(f)
    leaf = [md.schema.column(i).path for i in range(md.num_columns)].index("image_tokens.list.element")
    col = md.row_group(1).column(leaf)
    off = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
    blob = bytearray(f.read_bytes())
    blob[off:off + 32] = b"\xff" * 32
    f.write_bytes(bytes(blob))
    for prefetch in (0, 2):
        with pytest.raises(DatasetError, match="train-00001-of-00002.parquet"):
            for _ in DatasetReader(bad, "train", prefetch=prefetch).batches(16):
                pass
    assert not any(t.name == "d3nav-reader" for t in threading.enumerate())


# ------------------------------------------------------------ decoded-token cache

def _windows(rd, bs: int = 5):
    """Every window of a reader: (sequences (W, L), recording ids, frame indices (W, F), timestamps (W, F))."""
    seqs, ids, fis, tss = [], [], [], []
    for s, m in rd.batches(bs):
        seqs.append(s)
        ids += m.recording_id
        fis.append(m.frame_index)
        tss.append(m.timestamp_ns)
    return np.concatenate(seqs), ids, np.concatenate(fis), np.concatenate(tss)


def _assert_same(got, want) -> None:
    assert np.array_equal(got[0], want[0]) and got[0].dtype == want[0].dtype == np.int64
    assert got[1] == want[1]
    assert np.array_equal(got[2], want[2]) and np.array_equal(got[3], want[3])


def _no_parquet_decoding(mp) -> None:
    import pyarrow.parquet as pq

    def boom(*a, **k):
        raise AssertionError("Parquet rows decoded although the cache is warm")

    mp.setattr(pq.ParquetFile, "iter_batches", boom)


@pytest.mark.parametrize("n_in,n_out,stride_s,hop,block_size", WINDOWS[:2])
def test_cached_reader_gives_the_uncached_windows_cold_and_warm(dataset, tmp_path, monkeypatch, n_in, n_out,
                                                                stride_s, hop, block_size):
    import threading

    from pipelines.dataset.reader import DatasetReader

    root, v_img = dataset
    kw = dict(n_in=n_in, n_out=n_out, stride_s=stride_s, hop=hop, block_size=block_size)
    want = _windows(DatasetReader(root, "train", **kw))
    want_1000 = _windows(DatasetReader(root, "train", **kw), 1000)
    assert len(want[0]) > 40
    plain = {rid: cols for rid, cols in DatasetReader(root, "train").recordings()}
    for prefetch in (0, 2):
        cache = tmp_path / f"cache-{prefetch}"
        # cold: decoded (shard 1 in batches of 3 rows, its rows coded by recording_id) and written
        rd = DatasetReader(root, "train", prefetch=prefetch, batch_tokens=3 * T, cache_dir=cache, **kw)
        _assert_same(_windows(rd), want)
        folders = sorted(cache.iterdir())
        assert [f.name[:20] for f in folders] == ["train-00000-of-00002", "train-00001-of-00002"]
        for f, recs in zip(folders, (["rec-a", "rec-b"], ["rec-c", "rec-d", "rec-e"]), strict=True):
            assert sorted(p.name for p in f.iterdir()) == ["blocks.npy", "manifest.json", "rows.npy"]
            manifest = json.loads((f / "manifest.json").read_text())
            assert manifest["names"] == recs
            # the file holds the frame blocks in file order (rec-e's rows reversed, as written)
            blocks = np.load(f / "blocks.npy")
            want_blocks = np.concatenate([plain[r]["blocks"][::-1 if r == "rec-e" else 1] for r in recs])
            assert blocks.dtype == rd.token_dtype and np.array_equal(blocks, want_blocks)
        # warm: the same reader again, and a new one (which checks the files' sha256), without decoding
        with monkeypatch.context() as mp:
            _no_parquet_decoding(mp)
            it = rd.batches(5)
            next(it)
            assert not any(t.name == "d3nav-reader" for t in threading.enumerate())  # nothing to decode ahead
            it.close()
            _assert_same(_windows(rd), want)
            fresh = DatasetReader(root, "train", prefetch=prefetch, cache_dir=cache, **kw)
            _assert_same(_windows(fresh), want)
            _assert_same(_windows(fresh, 1000), want_1000)
            for rid, cols in fresh.recordings():
                for k, v in plain[rid].items():
                    assert np.array_equal(cols[k], v) and cols[k].dtype == v.dtype, (rid, k)
                # a read-only map of the cache file (rec-e's rows, out of order in its shard, are sorted copies)
                assert cols["blocks"].flags.writeable == (rid == "rec-e")
        assert sorted(cache.iterdir()) == folders  # nothing added on warm passes


def _rewrite_image_tokens(f: Path, fn) -> None:
    """Rewrite shard ``f`` with ``fn(image tokens (n, T))`` in place of its image tokens, row groups kept."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(f)
    tables = [pf.read_row_group(g) for g in range(pf.num_row_groups)]
    schema = pf.schema_arrow
    i = schema.get_field_index("image_tokens")
    with pq.ParquetWriter(f, schema) as w:
        for t in tables:
            img = t.column(i).combine_chunks().flatten().to_numpy().reshape(t.num_rows, T)
            new = pa.FixedSizeListArray.from_arrays(pa.array(fn(img).ravel().astype(np.uint16)), T)
            w.write_table(t.set_column(i, schema.field(i), new), row_group_size=t.num_rows)


def test_stale_cache_after_the_shard_is_rewritten_is_rebuilt(tmp_path, caplog):
    import logging

    from pipelines.dataset.reader import DatasetReader

    root = write_dataset(tmp_path / "ds", 64)
    cache = tmp_path / "cache"
    rd = DatasetReader(root, "train", n_in=2, n_out=2, cache_dir=cache)
    before = _windows(rd)
    _rewrite_image_tokens(root / "data/train-00000-of-00002.parquet", lambda x: 5 + x % 50)
    want = reference(root, "train", 2, 2, 1, 1, None)
    assert not np.array_equal(np.stack([w[3] for w in want]), before[0])
    for reader in (rd, DatasetReader(root, "train", n_in=2, n_out=2, cache_dir=cache)):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="pipelines.dataset.reader"):
            got = _windows(reader)
        assert np.array_equal(got[0], np.stack([w[3] for w in want]))
        if reader is rd:  # the first reader to see the rewritten shard rebuilds its cache
            assert "train-00000-of-00002" in caplog.text and "stale" in caplog.text
        else:
            assert not caplog.records
    assert len(list(cache.iterdir())) == 2  # rebuilt in place, the old folder gone


@pytest.mark.parametrize("damage", ["truncated", "same-size-corrupt", "manifest-missing"])
def test_damaged_cache_is_detected_and_rebuilt_with_a_warning(tmp_path, caplog, damage):
    import logging

    from pipelines.dataset.reader import DatasetReader

    root = write_dataset(tmp_path / "ds", 64)
    cache = tmp_path / "cache"
    want = _windows(DatasetReader(root, "train", n_in=3, n_out=1))
    rd = DatasetReader(root, "train", n_in=3, n_out=1, cache_dir=cache)
    _assert_same(_windows(rd), want)  # cold: cache written
    folder = next(cache.glob("train-00001-of-00002-*"))
    blocks = folder / "blocks.npy"
    good = blocks.read_bytes()
    if damage == "truncated":
        with open(blocks, "r+b") as f:
            f.truncate(len(good) - 2 * (T + 2) - 1)
        expect = "truncated"
    elif damage == "same-size-corrupt":
        blocks.write_bytes(good[:-6] + bytes(6))
        expect = "sha256"
    else:
        (folder / "manifest.json").unlink()
        expect = "no manifest.json"
    # a new reader, and the reader that wrote the cache (which sees its files changed), both rebuild it
    for reader in (DatasetReader(root, "train", n_in=3, n_out=1, cache_dir=cache), rd):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="pipelines.dataset.reader"):
            _assert_same(_windows(reader), want)
        if reader is not rd:
            assert expect in caplog.text and "train-00001-of-00002" in caplog.text, caplog.text
            assert blocks.read_bytes() == good  # rebuilt, byte for byte
            if damage == "truncated":  # damage it again for the first reader
                with open(blocks, "r+b") as f:
                    f.truncate(len(good) - 1)
        else:
            assert damage != "truncated" or "truncated" in caplog.text
    assert blocks.read_bytes() == good
    assert sorted(p.name for p in cache.iterdir() if p.name.startswith(".")) == []


@pytest.mark.parametrize("prefetch", [0, 2])
def test_unwritable_cache_dir_falls_back_to_decoding_with_one_warning(tmp_path, caplog, prefetch):
    import logging

    from pipelines.dataset.reader import DatasetReader

    root = write_dataset(tmp_path / "ds", 64)
    want = _windows(DatasetReader(root, "train", n_in=2, n_out=3))
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")  # (tests run as root here, so permissions would not stop a write)
    rd = DatasetReader(root, "train", n_in=2, n_out=3, prefetch=prefetch, cache_dir=blocker / "cache")
    with caplog.at_level(logging.WARNING, logger="pipelines.dataset.reader"):
        _assert_same(_windows(rd), want)
        _assert_same(_windows(rd), want)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "cache off" in warnings[0].getMessage()
    assert str(blocker / "cache") in warnings[0].getMessage()


def test_abandoned_cold_pass_leaves_no_partial_cache(tmp_path):
    from pipelines.dataset.reader import DatasetReader

    root = write_dataset(tmp_path / "ds", 64)
    want = _windows(DatasetReader(root, "train", n_in=2, n_out=2))
    for prefetch in (0, 2):
        cache = tmp_path / f"cache-{prefetch}"
        rd = DatasetReader(root, "train", n_in=2, n_out=2, prefetch=prefetch, batch_tokens=2 * T, cache_dir=cache)
        it = rd.batches(3)
        next(it)
        it.close()
        left = sorted(p.name for p in cache.iterdir())
        assert not [n for n in left if n.startswith(".")], left  # no temporary folder stays
        if prefetch == 0:  # stopped inside the first shard: nothing committed
            assert left == []
        # whatever was committed is complete and valid: the next passes equal the uncached reader
        _assert_same(_windows(rd), want)
        _assert_same(_windows(DatasetReader(root, "train", n_in=2, n_out=2, cache_dir=cache)), want)
        assert len(list(cache.iterdir())) == 2
