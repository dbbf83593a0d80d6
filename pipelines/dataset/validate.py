"""``d3nav validate DIR``: check a built (or published) dataset folder.

:func:`validate_dataset` returns a list of problems (empty = valid), each naming the
file, and where it applies the recording and frame; :func:`check_dataset` raises
:class:`~pipelines.contracts.errors.DatasetError` with all of them; :func:`main` is the command
(exit 0 when valid, 1 with the problems on stderr, 2 for a folder that is no dataset).

Checks, streaming one row group at a time:

- ``meta/info.json`` parses and has the keys the layout promises; its token ids equal
  :class:`pipelines.contracts.schema.Vocab` of its ``V_img`` and ``K``;
- every file listed in ``files`` exists with its size and sha256 (a shard truncated
  or corrupted after writing fails here), no unlisted shard lies in ``data/`` or
  ``labels/``, shard names follow ``<split>-NNNNN-of-NNNNN.parquet``; Parquet page
  checksums are verified while reading;
- shard schemas equal :func:`pipelines.contracts.schema.frame_schema` (``labels_schema``),
  dtypes and fixed-list shapes included;
- image tokens in ``[0, V_img)``, trajectory tokens in ``[-1, K)`` and ``-1`` exactly
  where the path is invalid; no NaN/inf in poses, speed, yaw rate, valid paths;
  frame indices and timestamps strictly increasing within a recording;
- splits disjoint by recording, every recording in ``meta/recordings.parquet`` once,
  with its split and frame count; row and recording counts equal ``meta/info.json``;
- ``meta/trajectory_templates.parquet`` holds K templates whose sha256 is the one in
  ``meta/info.json``, and the token of every valid future path (mirrored past path) is
  its nearest template (ties within 1e-6 relative accepted);
- ``meta/windows.parquet`` equals the runs recomputed from the rows (contiguous in
  time, valid trajectories, at least ``windows.min_frames``);
- ``labels`` shards (when configured) match the frame rows and hold PNGs of 128x256
  (depth uint16, semantic and importance uint8).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.schema import SPLITS, Vocab, frame_schema, labels_schema
from pipelines.dataset.layout import (
    CARD_FILE,
    DATA_FOLDER,
    INFO_FILE,
    LABELS_FOLDER,
    RECORDINGS_FILE,
    STATS_FILE,
    TEMPLATES_FILE,
    WINDOWS_FILE,
)
from pipelines.dataset.windows import runs

INFO_KEYS = ("fps", "T", "V_img", "K", "N_waypoints", "token_ids", "splits", "files", "trajectory_templates",
             "windows")
SHARD_RE = re.compile(r"^(?P<split>[a-z]+)-(?P<i>\d{5})-of-(?P<n>\d{5})\.parquet$")
MAX_PER_CHECK = 5  # messages per kind of problem; the rest are counted


class _Problems:
    def __init__(self):
        self.items: list[str] = []
        self._counts: dict[str, int] = {}

    def add(self, kind: str, msg: str) -> None:
        c = self._counts.get(kind, 0) + 1
        self._counts[kind] = c
        if c <= MAX_PER_CHECK:
            self.items.append(msg)

    def finish(self) -> list[str]:
        out = list(self.items)
        for kind, c in sorted(self._counts.items()):
            if c > MAX_PER_CHECK:
                out.append(f"... and {c - MAX_PER_CHECK} more problem(s) of kind '{kind}'")
        return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _schema_diff(actual, expected) -> str | None:
    if actual.equals(expected, check_metadata=False):
        return None
    a = {f.name: f for f in actual}
    e = {f.name: f for f in expected}
    parts = []
    if list(a) != list(e):
        parts.append(f"columns {list(a)}, expected {list(e)}")
    for name in e:
        if name in a and (a[name].type != e[name].type or a[name].nullable != e[name].nullable):
            parts.append(f"{name}: {a[name].type}{'' if a[name].nullable else ' not null'}, expected "
                         f"{e[name].type}{'' if e[name].nullable else ' not null'}")
    return "; ".join(parts) or "schema differs"


def _fixed(col, width: int, dtype) -> np.ndarray:
    c = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    return np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype=dtype).reshape(len(c), width)


def validate_dataset(root: str | Path) -> list[str]:
    """Problems of the dataset folder ``root`` (empty list: valid). See the module docstring."""
    import pyarrow.parquet as pq

    from models.trajectory_quantizer import TrajectoryQuantizer

    root = Path(root)
    pr = _Problems()
    info_path = root / INFO_FILE
    if not info_path.is_file():
        return [f"{info_path}: missing; {root} is not a d3nav dataset folder"]
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        return [f"{info_path}: not valid JSON ({e})"]
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        return [f"{info_path}: missing keys {missing}"]
    T, V, K, N = int(info["T"]), int(info["V_img"]), int(info["K"]), int(info["N_waypoints"])
    vocab = Vocab(image_vocab=V, traj_vocab=K)
    if info["token_ids"] != vocab.to_dict():
        pr.add("info", f"{info_path}: token_ids {info['token_ids']} differ from Vocab(V_img={V}, K={K}) "
                       f"{vocab.to_dict()}")
    fps = float(info["fps"])
    if not fps > 0:
        pr.add("info", f"{info_path}: fps={fps}, expected > 0")

    # ---- files: listed, present, intact
    listed: dict = info["files"]
    on_disk = sorted(str(p.relative_to(root)) for d in (DATA_FOLDER, LABELS_FOLDER) for p in (root / d).glob("*.parquet"))
    for f in on_disk:
        if f not in listed:
            pr.add("files", f"{root / f}: shard not listed in meta/info.json files")
    intact: set[str] = set()
    for f, meta in sorted(listed.items()):
        p = root / f
        if not p.is_file():
            pr.add("files", f"{p}: listed in meta/info.json but missing")
            continue
        size = p.stat().st_size
        if size != meta.get("bytes"):
            pr.add("files", f"{p}: {size} bytes, meta/info.json says {meta.get('bytes')} (truncated or rewritten)")
            continue
        if _sha256(p) != meta.get("sha256"):
            pr.add("files", f"{p}: sha256 differs from meta/info.json (corrupted after writing)")
            continue
        intact.add(f)
    by_split: dict[str, list[str]] = {s: [] for s in SPLITS}
    label_split: dict[str, list[str]] = {s: [] for s in SPLITS}
    for f in sorted(listed):
        folder, name = f.split("/", 1) if "/" in f else ("", f)
        m = SHARD_RE.match(name)
        if folder not in (DATA_FOLDER, LABELS_FOLDER) or not m or m.group("split") not in SPLITS:
            pr.add("names", f"{root / f}: not named <data|labels>/<split>-NNNNN-of-NNNNN.parquet")
            continue
        (by_split if folder == DATA_FOLDER else label_split)[m.group("split")].append(f)
    for group in (by_split, label_split):
        for split, fs in group.items():
            for i, f in enumerate(fs):
                m = SHARD_RE.match(f.split("/", 1)[1])
                if int(m.group("i")) != i or int(m.group("n")) != len(fs):
                    pr.add("names", f"{root / f}: shard {int(m.group('i'))} of {int(m.group('n'))}, but "
                                    f"{split} has {len(fs)} shards (expected index {i})")

    # ---- templates
    q = None
    tpath = root / TEMPLATES_FILE
    try:
        tt = pq.read_table(tpath)
        tmpl = _fixed(tt.column("path"), 2 * N, np.float32)
        q = TrajectoryQuantizer(tmpl)
        if len(tmpl) != K:
            pr.add("templates", f"{tpath}: {len(tmpl)} templates, meta/info.json says K={K}")
        if q.sha256 != info["trajectory_templates"].get("sha256"):
            pr.add("templates", f"{tpath}: templates sha256 {q.sha256}, meta/info.json says "
                                f"{info['trajectory_templates'].get('sha256')}")
    except Exception as e:  # noqa: BLE001 - any failure to read is the problem reported
        pr.add("templates", f"{tpath}: cannot read the templates ({type(e).__name__}: {e})")

    # ---- recordings table
    recs: dict[str, dict] = {}
    rpath = root / RECORDINGS_FILE
    try:
        rt = pq.read_table(rpath).to_pylist()
        for r in rt:
            if r["recording_id"] in recs:
                pr.add("recordings", f"{rpath}: recording {r['recording_id']!r} listed twice")
            if r["split"] not in SPLITS:
                pr.add("recordings", f"{rpath}: recording {r['recording_id']!r} has split {r['split']!r}")
            recs[r["recording_id"]] = r
    except Exception as e:  # noqa: BLE001
        pr.add("recordings", f"{rpath}: cannot read ({type(e).__name__}: {e})")

    # ---- frame rows
    schema = frame_schema(T, N)
    seen_split: dict[str, str] = {}
    per_rec: dict[str, dict] = {}
    counts = {s: {"rows": 0, "recordings": set()} for s in SPLITS}
    checked: set[str] = set()  # data files whose every row group was read and checked
    for split in SPLITS:
        for f in by_split[split]:
            path = root / f
            if f not in intact:
                continue
            try:
                pf = pq.ParquetFile(path, page_checksum_verification=True)
            except Exception as e:  # noqa: BLE001
                pr.add("read", f"{path}: cannot be opened as Parquet ({type(e).__name__}: {e})")
                continue
            diff = _schema_diff(pf.schema_arrow, schema)
            if diff:
                pr.add("schema", f"{path}: schema differs from pipelines.contracts.schema.frame_schema(T={T}, N={N}): {diff}")
                continue
            rows_here, complete = 0, True
            for g in range(pf.num_row_groups):
                try:
                    tab = pf.read_row_group(g)
                except Exception as e:  # noqa: BLE001
                    pr.add("read", f"{path}: row group {g} cannot be read ({type(e).__name__}: {e})")
                    complete = False
                    continue
                rows_here += tab.num_rows
                _check_rows(pr, path, g, tab, split, T, N, V, K, q, seen_split, per_rec, counts)
            if complete:
                checked.add(f)
            if rows_here != listed[f].get("rows"):
                pr.add("counts", f"{path}: {rows_here} rows, meta/info.json says {listed[f].get('rows')}")

    # ---- counts, recordings, splits (counts only when every shard could be read: no cascades)
    all_read = all(f in checked for fs in by_split.values() for f in fs)
    for split in SPLITS if all_read else ():
        want = info["splits"].get(split, {})
        got_rows, got_recs = counts[split]["rows"], len(counts[split]["recordings"])
        if want.get("rows") != got_rows:
            pr.add("counts", f"split '{split}': {got_rows} rows in data/{split}-*, meta/info.json says "
                             f"{want.get('rows')}")
        if want.get("recordings") != got_recs:
            pr.add("counts", f"split '{split}': {got_recs} recordings in data/{split}-*, meta/info.json says "
                             f"{want.get('recordings')}")
    for rid, st in per_rec.items():
        r = recs.get(rid)
        n_rows = sum(len(a) for a in st["frame_index"])
        if r is None:
            pr.add("recordings", f"{rpath}: recording {rid!r} of the shards is not listed")
        elif r["split"] != st["split"] or r["frames"] != n_rows:
            pr.add("recordings", f"{rpath}: recording {rid!r} listed as {r['split']} with {r['frames']} frames; "
                                 f"the shards hold it in {st['split']} with {n_rows} frames")
    for rid in recs:
        if rid not in per_rec and all_read:
            pr.add("recordings", f"{rpath}: recording {rid!r} has no rows in the shards")

    # ---- windows (of the recordings whose rows could be read)
    _check_windows(pr, root, info, per_rec, fps, all_read)

    # ---- labels
    if label_split and any(label_split.values()):
        _check_labels(pr, root, label_split, intact, per_rec)

    # ---- stats and card
    spath = root / STATS_FILE
    try:
        json.loads(spath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        pr.add("meta", f"{spath}: missing or not valid JSON ({e})")
    card = root / CARD_FILE
    if not card.is_file() or not card.read_text().startswith("---\n"):
        pr.add("meta", f"{card}: missing or without YAML front matter (configs/data_files)")
    return pr.finish()


def _check_rows(pr, path, g, tab, split, T, N, V, K, q, seen_split, per_rec, counts) -> None:
    from models.trajectory_quantizer import mirror

    n = tab.num_rows
    where = f"{path} row group {g}"
    rid_col = tab.column("recording_id").to_pylist()
    fi = tab.column("frame_index").to_numpy().astype(np.int64)
    ts = tab.column("timestamp_ns").to_numpy().astype(np.int64)
    img = _fixed(tab.column("image_tokens"), T, np.int64)
    fut = _fixed(tab.column("traj_future"), 2 * N, np.float64)
    past = _fixed(tab.column("traj_past"), 2 * N, np.float64)
    fv = tab.column("traj_future_valid").to_numpy(zero_copy_only=False).astype(bool)
    pv = tab.column("traj_past_valid").to_numpy(zero_copy_only=False).astype(bool)
    ft = tab.column("traj_future_token").to_numpy().astype(np.int64)
    pt = tab.column("traj_past_token").to_numpy().astype(np.int64)
    pose = _fixed(tab.column("pose"), 12, np.float64)
    speed = tab.column("speed_mps").to_numpy(zero_copy_only=False).astype(np.float64)
    yaw = tab.column("yaw_rate").to_numpy(zero_copy_only=False).astype(np.float64)

    def frames(mask) -> str:
        bad = np.flatnonzero(mask)
        return f"{len(bad)} row(s), first: recording {rid_col[bad[0]]!r} frame {int(fi[bad[0]])}"

    if n and (img.max() >= V or img.min() < 0):
        pr.add("tokens", f"{where}: image tokens outside [0, V_img={V}): {frames((img >= V).any(1) | (img < 0).any(1))}")
    for name, tok, valid in (("traj_future_token", ft, fv), ("traj_past_token", pt, pv)):
        out = (tok < -1) | (tok >= K)
        if out.any():
            pr.add("tokens", f"{where}: {name} outside [-1, K={K}): {frames(out)}")
        wrong = (tok >= 0) != valid
        if wrong.any():
            pr.add("tokens", f"{where}: {name} is -1 exactly where the path is invalid, violated in {frames(wrong)}")
    for name, arr in (("pose", pose), ("speed_mps", speed[:, None]), ("yaw_rate", yaw[:, None])):
        bad = ~np.isfinite(arr).all(1)
        if bad.any():
            pr.add("finite", f"{where}: {name} not finite in {frames(bad)}")
    for name, arr, valid in (("traj_future", fut, fv), ("traj_past", past, pv)):
        bad = valid & ~np.isfinite(arr).all(1)
        if bad.any():
            pr.add("finite", f"{where}: valid {name} not finite in {frames(bad)}")
    if q is not None and q.waypoints == N:
        for name, paths, tok, valid in (("future", fut, ft, fv), ("past", mirror(past), pt, pv)):
            ok = valid & np.isfinite(paths).all(1) & (tok >= 0) & (tok < K)
            if not ok.any():
                continue
            want = q.encode(paths[ok]).astype(np.int64)
            mis = np.flatnonzero(want != tok[ok])
            if len(mis):
                d = q.distances(paths[ok][mis])
                dt = d[np.arange(len(mis)), tok[ok][mis]]
                dmin = d.min(1)
                real = dt > dmin + 1e-6 * (1.0 + dmin)
                if real.any():
                    rows = np.flatnonzero(ok)[mis[real]]
                    i = rows[0]
                    pr.add("templates", f"{where}: {real.sum()} {name} token(s) are not the nearest template, first: "
                                        f"recording {rid_col[i]!r} frame {int(fi[i])} has {int(tok[i])}, nearest "
                                        f"is {int(want[mis[real][0]])}")
    # recordings: contiguous, one split, increasing frames
    if n:
        cuts = [0] + [i for i in range(1, n) if rid_col[i] != rid_col[i - 1]] + [n]
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            rid = rid_col[a]
            other = seen_split.get(rid)
            if other is not None and other != split:
                pr.add("splits", f"{where}: recording {rid!r} is in split '{split}' and in split '{other}'")
            seen_split[rid] = split
            st = per_rec.setdefault(rid, {"split": split, "frame_index": [], "timestamp_ns": [], "good": []})
            st["frame_index"].append(fi[a:b])
            st["timestamp_ns"].append(ts[a:b])
            st["good"].append(fv[a:b] & pv[a:b] & (ft[a:b] >= 0) & (pt[a:b] >= 0))
            counts[split]["recordings"].add(rid)
    counts[split]["rows"] += n


def _check_windows(pr, root: Path, info: dict, per_rec: dict, fps: float, all_read: bool) -> None:
    import pyarrow.parquet as pq

    wpath = root / WINDOWS_FILE
    try:
        wt = pq.read_table(wpath)
    except Exception as e:  # noqa: BLE001
        pr.add("windows", f"{wpath}: cannot read ({type(e).__name__}: {e})")
        return
    cols = ("split", "recording_id", "start_frame", "n_frames")
    miss = [c for c in cols if c not in wt.column_names]
    if miss:
        pr.add("windows", f"{wpath}: missing column(s) {miss}")
        return
    listed = set(zip(*(wt.column(c).to_pylist() for c in cols), strict=True))
    w = info["windows"]
    min_len, tol = int(w.get("min_frames", 1)), float(w.get("gap_tolerance", 0.25))
    expected = set()
    for rid, st in per_rec.items():
        fi = np.concatenate(st["frame_index"])
        ts = np.concatenate(st["timestamp_ns"])
        good = np.concatenate(st["good"])
        if len(fi) > 1 and (np.any(np.diff(fi) <= 0) or np.any(np.diff(ts) <= 0)):
            pr.add("order", f"recording {rid!r}: frame_index / timestamp_ns not strictly increasing in the shards")
            continue
        for a, n in runs(ts, good, 1e9 / fps if fps > 0 else 1.0, tol, min_len):
            expected.add((st["split"], rid, int(fi[a]), int(n)))
    if not all_read:  # shards that could not be read: compare the recordings that could
        listed = {r for r in listed if r[1] in per_rec}
    for row in sorted(listed - expected):
        pr.add("windows", f"{wpath}: run {row} (split, recording, start_frame, n_frames) is not a maximal "
                          "contiguous valid run of the shards' rows")
    for row in sorted(expected - listed):
        pr.add("windows", f"{wpath}: missing the run {row} the shards' rows hold")
    for split in SPLITS:
        n_rows = sum(1 for r in listed if r[0] == split)
        want = info["splits"].get(split, {}).get("windows")
        if all_read and want is not None and want != n_rows:
            pr.add("counts", f"{wpath}: {n_rows} {split} runs, meta/info.json says {want}")


def _check_labels(pr, root: Path, label_split: dict, intact: set, per_rec: dict) -> None:
    import cv2
    import pyarrow.parquet as pq

    lschema = labels_schema()
    kinds = {"depth_png": np.uint16, "semantic_png": np.uint8, "importance_png": np.uint8}
    seen: dict[str, list[np.ndarray]] = {}
    for split, fs in label_split.items():
        for f in fs:
            if f not in intact:
                continue
            path = root / f
            try:
                pf = pq.ParquetFile(path, page_checksum_verification=True)
            except Exception as e:  # noqa: BLE001
                pr.add("read", f"{path}: cannot be opened as Parquet ({type(e).__name__}: {e})")
                continue
            diff = _schema_diff(pf.schema_arrow, lschema)
            if diff:
                pr.add("schema", f"{path}: schema differs from pipelines.contracts.schema.labels_schema(): {diff}")
                continue
            for g in range(pf.num_row_groups):
                tab = pf.read_row_group(g)
                rids = tab.column("recording_id").to_pylist()
                fi = tab.column("frame_index").to_numpy().astype(np.int64)
                for rid, k in zip(rids, fi, strict=True):
                    seen.setdefault(rid, []).append(k)
                    if rid in per_rec and per_rec[rid]["split"] != split:
                        pr.add("labels", f"{path}: recording {rid!r} labels in split '{split}', rows in "
                                         f"'{per_rec[rid]['split']}'")
                for col, dtype in kinds.items():
                    for i, blob in enumerate(tab.column(col).to_pylist()):
                        if blob is None:
                            continue
                        im = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
                        if im is None or im.shape != (128, 256) or im.dtype != dtype:
                            got = "undecodable" if im is None else f"{im.dtype} {im.shape}"
                            pr.add("labels", f"{path}: {col} of recording {rids[i]!r} frame {int(fi[i])} is {got}, "
                                             f"expected {np.dtype(dtype).name} (128, 256)")
    for rid, st in per_rec.items():
        want = np.concatenate(st["frame_index"])
        got = np.asarray(seen.get(rid, []), dtype=np.int64)
        if not np.array_equal(np.sort(got), want):
            g, w = set(got.tolist()), set(want.tolist())
            extra, missing = sorted(g - w), sorted(w - g)
            dup = len(got) - len(g)
            detail = "; ".join(x for x in (
                f"{dup} duplicated" if dup else "",
                f"{len(missing)} frame(s) without labels (first {missing[:3]})" if missing else "",
                f"{len(extra)} label row(s) for frames not in data/ (first {extra[:3]})" if extra else "") if x)
            pr.add("labels", f"labels/: recording {rid!r} has {len(got)} label rows for its {len(want)} frames: "
                             f"{detail}; expected one label row per frame row")


def check_dataset(root: str | Path) -> None:
    """Raise :class:`DatasetError` listing every problem of the dataset at ``root``."""
    problems = validate_dataset(root)
    if problems:
        raise DatasetError(f"{root}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))


def main(argv: list[str] | None = None) -> int:
    """``python -m pipelines.dataset.validate DIR`` (and ``d3nav validate DIR``): 0 valid, 1 problems, 2 no dataset."""
    ap = argparse.ArgumentParser(prog="d3nav validate", description="Check a d3nav dataset folder.")
    ap.add_argument("dir", type=Path, help="dataset folder (holds meta/info.json and data/)")
    args = ap.parse_args(argv)
    if not (args.dir / INFO_FILE).is_file():
        print(f"error: {args.dir}: not a d3nav dataset folder (no meta/info.json)", file=sys.stderr)
        return 2
    problems = validate_dataset(args.dir)
    if problems:
        print(f"{args.dir}: {len(problems)} problem(s)", file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    print(f"{args.dir}: valid")
    return 0


if __name__ == "__main__":
    sys.exit(main())
