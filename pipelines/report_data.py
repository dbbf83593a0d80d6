"""What ``d3nav report`` shows, gathered: the build's stage outputs in its cache
(:class:`BuildOutputs`), the dataset's token histograms and sample frames, label rows and
the tokenizer's decoder (:class:`TokenDecoder`). Whatever is missing is noted, not fatal.

The dataset does not store RGB frames or labels at full rate: they come from the
build's cache, ``<workdir>/cache/<stage>/<key>/<output>/`` with the keys of the
manifest (``frames/frames.npy``, ``depth/depth_128x256.npy``,
``segmentation/semantic_128x256.npy``, ``importance/importance.npy``), falling back to
the dataset's ``labels`` config for labels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.contracts.schema import SPLITS
from pipelines.stages.ingest import INDEX_FILE
from pipelines.stages.tokenizer import CHECKPOINT_FILE


class BuildOutputs:
    """Folders of the stage outputs of a build in its cache: ``get(name, recording)``."""

    def __init__(self, build: dict | None, notes: list[str]):
        self.by: dict[tuple[str | None, str], Path] = {}
        self.notes = notes
        self.workdir = None
        if build is None:
            return
        wd = (build.get("config") or {}).get("build", {}).get("workdir")
        if not wd:
            notes.append("the build record names no workdir, so no cached stage output can be shown")
            return
        self.workdir = Path(wd)
        cache = self.workdir / "cache"
        missing = 0
        for st in build.get("stages", []):
            for run in st.get("runs", []):
                d = cache / st["name"] / str(run.get("key"))
                if not d.is_dir():
                    missing += 1
                    continue
                for sub in sorted(d.iterdir()):
                    if sub.is_dir():
                        self.by[(run.get("recording"), sub.name)] = sub
        if missing:
            notes.append(f"{missing} stage run(s) of the manifest are no longer in {cache} (cleaned or another "
                         "machine); their outputs cannot be shown")

    def get(self, name: str, recording: str | None = None) -> Path | None:
        return self.by.get((recording, name)) or self.by.get((None, name))


def frame_position(frames_dir: Path, frame_index: int) -> int | None:
    import pyarrow.parquet as pq

    p = frames_dir / INDEX_FILE
    if not p.is_file():
        return None
    fi = pq.read_table(p, columns=["frame_index"]).column("frame_index").to_numpy()
    hit = np.flatnonzero(fi == frame_index)
    return int(hit[0]) if len(hit) else None


def array_row(path: Path, k: int, shape: tuple[int, ...]) -> np.ndarray | None:
    if not path.is_file():
        return None
    a = np.load(path, mmap_mode="r")
    if a.ndim != len(shape) + 1 or a.shape[1:] != shape or k >= len(a):
        return None
    return np.asarray(a[k])


def fixed_column(col, width: int, dtype) -> np.ndarray:
    c = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    return np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype=dtype).reshape(len(c), width)


def split_shards(root: Path, folder: str, split: str) -> list[Path]:
    return sorted((root / folder).glob(f"{split}-*.parquet"))


def histograms(root: Path, info: dict, max_rows: int) -> tuple[np.ndarray, dict, int]:
    """Image-code histogram (over at most ``max_rows`` rows) and template counts per split."""
    import pyarrow.parquet as pq

    V, K, T = int(info["V_img"]), int(info["K"]), int(info["T"])
    img = np.zeros(V, np.int64)
    rows = 0
    tmpl: dict[str, dict[str, np.ndarray]] = {}
    for s in SPLITS:
        files = split_shards(root, "data", s)
        if not files:
            continue
        tmpl[s] = {"future": np.zeros(K, np.int64), "past": np.zeros(K, np.int64)}
        for f in files:
            pf = pq.ParquetFile(f)
            for g in range(pf.num_row_groups):
                cols = ["traj_future_token", "traj_past_token"] + (["image_tokens"] if rows < max_rows else [])
                t = pf.read_row_group(g, columns=cols)
                for kind in ("future", "past"):
                    v = t.column(f"traj_{kind}_token").to_numpy().astype(np.int64)
                    tmpl[s][kind] += np.bincount(v[v >= 0], minlength=K)[:K]
                if "image_tokens" in cols:
                    tok = fixed_column(t.column("image_tokens"), T, np.int64)
                    img += np.bincount(tok.ravel(), minlength=V)[:V]
                    rows += t.num_rows
    return img, tmpl, rows


def pick_samples(root: Path, n: int) -> list[dict]:
    """Up to ``n`` rows: one per split first (first recording with valid paths), then more."""
    import pyarrow.parquet as pq

    cands: dict[str, list[tuple[str, int]]] = {}
    for s in SPLITS:
        for f in split_shards(root, "data", s):
            t = pq.read_table(f, columns=["recording_id", "frame_index", "traj_future", "traj_future_valid",
                                          "traj_past_valid"])
            rid = np.asarray(t.column("recording_id").to_pylist())
            fi = t.column("frame_index").to_numpy()
            ok = t.column("traj_future_valid").to_numpy(zero_copy_only=False) & \
                t.column("traj_past_valid").to_numpy(zero_copy_only=False)
            fut = fixed_column(t.column("traj_future"), t.schema.field("traj_future").type.list_size, np.float64)
            reach = np.linalg.norm(fut[:, -2:], axis=1) if len(fut) else np.zeros(0)
            for r in sorted(set(rid.tolist())):
                m = (rid == r) & ok
                if m.any():  # the farthest-reaching valid future path: the overlay shows it best
                    pick = int(fi[m][np.argmax(reach[m])])
                else:
                    sel = fi[rid == r]
                    pick = int(sel[len(sel) // 2])
                cands.setdefault(s, []).append((r, pick))
    order: list[tuple[str, str, int]] = []
    depth = 0
    while len(order) < n and any(depth < len(v) for v in cands.values()):
        for s in SPLITS:
            if s in cands and depth < len(cands[s]) and len(order) < n:
                order.append((s, *cands[s][depth]))
        depth += 1
    out = []
    for s, rid, fi in order:
        for f in split_shards(root, "data", s):
            t = pq.read_table(f, filters=[("recording_id", "=", rid), ("frame_index", "=", fi)])
            if t.num_rows:
                out.append({"split": s, "recording_id": rid, "frame_index": fi, "row": t.slice(0, 1).to_pylist()[0]})
                break
    return out


def labels_row(root: Path, split: str, rid: str, fi: int) -> dict | None:
    import pyarrow.parquet as pq

    for f in split_shards(root, "labels", split):
        t = pq.read_table(f, filters=[("recording_id", "=", rid), ("frame_index", "=", fi)])
        if t.num_rows:
            return t.slice(0, 1).to_pylist()[0]
    return None


def decode_png(blob: bytes | None) -> np.ndarray | None:
    import cv2

    if blob is None:
        return None
    return cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)


class TokenDecoder:
    """The tokenizer's decoder, when :mod:`models.vqvae` imports and the checkpoint is in the cache."""

    def __init__(self, outputs: BuildOutputs, info: dict, build: dict | None):
        self.model = None
        sha = (info.get("tokenizer") or {}).get("sha256")
        in_manifest = build is not None and any(
            (r.get("models") or {}).get("tokenizer") == sha for s in build.get("stages", []) for r in s["runs"])
        tdir = outputs.get("tokenizer")
        ck = tdir / CHECKPOINT_FILE if tdir is not None else None
        if not sha:
            self.note = "the dataset names no tokenizer checkpoint"
        elif not in_manifest:
            self.note = f"the manifest does not list the tokenizer checkpoint {sha[:12]}..."
        elif ck is None or not ck.is_file():
            self.note = (f"no decoder: the tokenizer {sha[:12]}... of the manifest has no checkpoint.pt in the cache "
                         "(a stand-in tokenizer, or the cache was cleaned)")
        else:
            try:
                from models.vqvae import load_checkpoint
            except Exception as e:  # noqa: BLE001 - the module is optional for the report
                self.note = f"no decoder: models.vqvae is not importable ({type(e).__name__}: {e})"
                return
            try:
                self.model, _ = load_checkpoint(ck, sha)
                self.note = ""
            except Exception as e:  # noqa: BLE001 - a checkpoint that does not load is reported, not fatal
                self.note = f"no decoder: {ck} does not load ({type(e).__name__}: {e})"

    def __call__(self, tokens) -> np.ndarray | None:
        if self.model is None:
            return None
        import torch

        from models.vqvae import to_frames

        t = torch.as_tensor(np.asarray(tokens, np.int64)[None])
        with torch.no_grad():
            return to_frames(self.model.decode_indices(t))[0]

