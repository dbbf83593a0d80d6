"""The window reader's vectorised path against a plain reference built with ``build_sequence``.

The datasets here are written directly with pyarrow (the reader's columns of the
frame-row schema, ``meta/info.json``, ``meta/windows.parquet``), so that the layouts
the reader has to handle are all present at once: a recording split over two row
groups, two recordings sharing one row group (no single-recording statistics), rows
written out of frame order, two shard files, a split that must be skipped, and a
vocabulary too large for uint16 frame blocks. The reference walks the runs of
``meta/windows.parquet`` window by window with :func:`pipelines.schema.build_sequence`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipelines.errors import DatasetError
from pipelines.schema import Vocab, build_sequence, sequence_len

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
    from pipelines.dataset_reader import DatasetReader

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
    from pipelines.dataset_reader import DatasetReader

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

    from pipelines.dataset_reader import DatasetReader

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
