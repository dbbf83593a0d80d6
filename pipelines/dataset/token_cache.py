"""The reader's decoded-token cache (``DatasetReader(cache_dir=...)``, off by default).

As Hugging Face ``datasets``
memory-maps its Arrow cache, the first pass over a shard writes the rows it decoded,
in file order, to ``cache_dir/<shard stem>-<hash of its path>/``::

    blocks.npy     (N, T + 2) frame blocks, token_dtype (the arrays the reader builds anyway)
    rows.npy       (N,) records: frame_index, timestamp_ns (int64), code (int32: index into
                   the manifest's recording ids), past, future (the shard's dtypes)
    manifest.json  format version, key, recording ids, per file: bytes, shape, dtype, sha256

written as it streams (one piece in memory at a time) into a temporary folder that is
renamed into place once complete, so an interrupted pass leaves nothing that looks
valid (and a file is never rewritten in place, so a reader still mapping an older
one is safe). Later passes ``np.load(mmap_mode="r")`` the two files instead of decoding the
Parquet rows: still streaming (the pages are the operating system's page cache, not
the process's memory), and the window assembly then costs about what it costs from a
flat uint16 memmap. The key is the sha256 of the cache format version, the shard's
resolved path, size, mtime and the sha256 of its Parquet footer, and the vocabulary
and T the blocks were built with; a cache whose manifest names another key (the shard
was rewritten), a file of the wrong size, shape or dtype (truncated), or, checked the
first time a reader opens it, of the wrong sha256, is rebuilt with a warning, never
used. A cache folder that cannot be written is reported once (a warning) and the
reader decodes as without a cache. The shards themselves are unchanged: the cache is
a private, rebuildable copy, not a format.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import uuid
from collections import OrderedDict
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import DatasetError

log = logging.getLogger(__name__)

CACHE_FORMAT = 1  # version of the decoded-token cache's layout: a cache of another version is stale
CACHE_FILES = ("blocks.npy", "rows.npy")
_MAX_OPEN = 32  # shards whose cache memmaps a reader keeps open between passes (each holds 2 descriptors)


class _NpyOut:
    """One ``.npy`` file written front to back: the header for ``shape``, then rows appended in order
    (sha256 of the whole file kept as it goes)."""

    def __init__(self, path: Path, shape: tuple[int, ...], dtype: np.dtype):
        self.path, self.shape, self.dtype = path, tuple(int(x) for x in shape), np.dtype(dtype)
        hdr = io.BytesIO()
        np.lib.format.write_array_header_1_0(hdr, {"descr": np.lib.format.dtype_to_descr(self.dtype),
                                                   "fortran_order": False, "shape": self.shape})
        self.sha = hashlib.sha256()
        self.rows = 0
        self.f = open(path, "wb")  # noqa: SIM115 - closed by close() / abort()
        self._write(hdr.getvalue())

    def _write(self, buf) -> None:
        self.f.write(buf)
        self.sha.update(buf)

    def append(self, a: np.ndarray) -> None:
        if self.rows + len(a) > self.shape[0]:
            raise DatasetError(f"{self.path}: more than the {self.shape[0]} rows it was sized for")
        self._write(np.ascontiguousarray(a, dtype=self.dtype).reshape(-1).view(np.uint8))
        self.rows += len(a)

    def close(self) -> dict:
        """Close; ``{bytes, shape, descr, sha256}`` of the file (error when rows are missing)."""
        self.f.close()
        if self.rows != self.shape[0]:
            raise DatasetError(f"{self.path}: {self.rows} rows written, {self.shape[0]} expected")
        return {"bytes": self.path.stat().st_size, "shape": list(self.shape),
                "descr": np.lib.format.dtype_to_descr(self.dtype), "sha256": self.sha.hexdigest()}


class CacheWriter:
    """The decoded pieces of one shard streamed into ``tmp`` (:data:`CACHE_FILES` + manifest);
    :meth:`commit` renames the folder to ``final``, :meth:`abort` removes it."""

    def __init__(self, tmp: Path, rows: int, width: int, token_dtype: np.dtype):
        self.tmp, self.n, self.width, self.token_dtype = tmp, rows, width, token_dtype
        self.names: dict[str, int] = {}
        self.out: dict[str, _NpyOut] = {}
        self.files: dict[str, dict] = {}  # manifest entries, once committed
        tmp.mkdir(parents=True)

    def add(self, codes: np.ndarray, names: list[str], cols: dict[str, np.ndarray]) -> None:
        if not self.out:  # the record layout follows the first piece's dtypes
            fields = [("frame_index", np.int64), ("timestamp_ns", np.int64), ("code", np.int32),
                      ("past", cols["past"].dtype), ("future", cols["future"].dtype)]
            fields.sort(key=lambda f: -np.dtype(f[1]).itemsize)  # keeps each field aligned
            self.out = {"blocks.npy": _NpyOut(self.tmp / "blocks.npy", (self.n, self.width), self.token_dtype),
                        "rows.npy": _NpyOut(self.tmp / "rows.npy", (self.n,), np.dtype(fields))}
        remap = np.array([self.names.setdefault(r, len(self.names)) for r in names], np.int32)
        rec = np.empty(len(codes), self.out["rows.npy"].dtype)
        rec["code"] = remap[codes]
        for k in ("frame_index", "timestamp_ns", "past", "future"):
            rec[k] = cols[k]
        self.out["rows.npy"].append(rec)
        self.out["blocks.npy"].append(cols["blocks"])

    def commit(self, final: Path, key: str, shard: Path) -> None:
        import shutil

        if not self.out:
            raise DatasetError(f"{shard}: no rows were decoded for its cache")
        self.files = files = {name: o.close() for name, o in self.out.items()}
        manifest = {"format": CACHE_FORMAT, "key": key, "shard": str(shard), "rows": self.n,
                    "names": list(self.names), "files": files}
        (self.tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        old = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(final, old)
        except FileNotFoundError:
            old = None
        try:
            os.rename(self.tmp, final)
        except OSError:  # another reader committed the same shard meanwhile: keep theirs
            shutil.rmtree(self.tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        import shutil

        for o in self.out.values():
            o.f.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


def file_sig(path: Path) -> tuple[int, int, int]:
    """``(size, mtime ns, inode)`` of a file: what tells a rewritten file from the one seen before."""
    st = os.stat(path)
    return st.st_size, st.st_mtime_ns, st.st_ino


def footer_sha256(path: Path) -> str:
    """sha256 of a Parquet file's footer (its metadata block and the 8 bytes after it)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size < 12:
            raise DatasetError(f"{path}: {size} bytes, too short for a Parquet file; run `d3nav validate`")
        f.seek(size - 8)
        tail = f.read(8)
        n = int.from_bytes(tail[:4], "little")
        if tail[4:] != b"PAR1" or n + 8 > size:
            raise DatasetError(f"{path}: no Parquet footer at its end; run `d3nav validate`")
        f.seek(size - 8 - n)
        return hashlib.sha256(f.read(n) + tail).hexdigest()


class TokenCache:
    """The cache folders of one reader's shards: keys, validity checks, writing and the memmaps
    kept open between passes (``T``, ``vocab`` and ``token_dtype``: the reader's blocks)."""

    def __init__(self, cache_dir: Path, T: int, vocab, token_dtype: np.dtype, split: str):
        self.cache_dir, self.T, self.vocab, self.token_dtype, self.split = Path(cache_dir), T, vocab, token_dtype, split
        self.off: str | None = None  # why the cache cannot be written (warned once)
        self._keys: dict[Path, tuple] = {}  # shard -> (file signature, cache key)
        self._folders: dict[Path, Path] = {}  # shard -> its cache folder
        self._opened: OrderedDict[Path, tuple] = OrderedDict()  # shard -> (key, cache file signatures, piece)

    def folder(self, path: Path) -> Path:
        """``cache_dir/<shard stem>-<sha256 of its resolved path, 12 hex digits>``."""
        folder = self._folders.get(path)
        if folder is None:
            digest = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]
            folder = self._folders[path] = self.cache_dir / f"{path.stem}-{digest}"
        return folder

    def key(self, path: Path) -> str:
        """sha256 naming what a shard's cache was built from (module docstring); recomputed when the
        shard's size, mtime or inode change."""
        sig = file_sig(path)
        memo = self._keys.get(path)
        if memo is not None and memo[0] == sig:
            return memo[1]
        v = self.vocab
        material = {"format": CACHE_FORMAT, "shard": str(path.resolve()), "bytes": sig[0], "mtime_ns": sig[1],
                    "footer_sha256": footer_sha256(path), "T": self.T, "token_dtype": self.token_dtype.str,
                    "vocab": [v.image_vocab, v.traj_vocab, v.bos_frame, v.traj_offset]}
        key = hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()
        self._keys[path] = (sig, key)
        return key

    @staticmethod
    def _sigs(folder: Path) -> tuple | None:
        try:
            return tuple(file_sig(folder / n) for n in ("manifest.json", *CACHE_FILES))
        except OSError:
            return None

    def memo(self, path: Path, key: str):
        """The piece opened on an earlier pass, while neither the shard nor its cache files changed."""
        memo = self._opened.get(path)
        if memo is None or memo[0] != key or memo[1] != self._sigs(self.folder(path)):
            return None
        self._opened.move_to_end(path)
        return memo[2]

    def warm(self, layout) -> bool:
        """Every non-empty shard of ``layout`` (the reader's shards) has a cache opened on an earlier
        pass and still valid (nothing to decode)."""
        return all(not groups or self.memo(path, self.key(path)) is not None
                   for path, _, groups in layout)

    def piece(self, path: Path, key: str, rows: int):
        """The shard as one piece of memmaps from a valid cache, or None (none yet, or a bad one: warned)."""
        piece = self.memo(path, key)
        if piece is not None:
            return piece
        self._opened.pop(path, None)
        folder = self.folder(path)
        if not folder.exists():
            return None
        sigs = self._sigs(folder)
        piece, problem = self.open(path, folder, key, rows)
        if piece is None:
            log.warning("%s: decoded-token cache %s %s; decoding the shard and rebuilding the cache",
                        path, folder, problem)
            return None
        if sigs is not None and sigs == self._sigs(folder):
            self._remember(path, key, sigs, piece)
        return piece

    def _remember(self, path: Path, key: str, sigs: tuple, piece) -> None:
        self._opened[path] = (key, sigs, piece)
        while len(self._opened) > _MAX_OPEN:
            self._opened.popitem(last=False)

    def open(self, path: Path, folder: Path, key: str, rows: int, trusted: dict | None = None):
        """``(piece, None)`` from a cache folder that matches ``key`` and ``rows``, else ``(None, what is wrong)``.

        Checks the manifest (format, key), each file's size, shape and dtype, and its sha256 (skipped
        when the manifest's file entries equal ``trusted``, those this reader just wrote).
        """
        try:
            m = json.loads((folder / "manifest.json").read_text())
        except FileNotFoundError:
            return None, "has no manifest.json (an interrupted write?)"
        except (OSError, ValueError) as e:
            return None, f"has an unreadable manifest.json ({e})"
        if not isinstance(m, dict) or m.get("format") != CACHE_FORMAT:
            return None, f"is of format {m.get('format') if isinstance(m, dict) else None!r}, not {CACHE_FORMAT}"
        if m.get("key") != key:
            return None, ("is stale: written for another version of the shard (its size, mtime or footer "
                          "differ) or another vocabulary")
        arrays = {}
        try:
            if m["rows"] != rows:
                return None, f"holds {m['rows']} rows, the shard's footer {rows}"
            for name in CACHE_FILES:
                spec, f = m["files"][name], folder / name
                size = f.stat().st_size
                if size != spec["bytes"]:
                    return None, f"has {name} of {size} bytes, its manifest says {spec['bytes']} (truncated?)"
                a = np.load(f, mmap_mode="r")
                descr = json.loads(json.dumps(np.lib.format.dtype_to_descr(a.dtype)))
                if list(a.shape) != spec["shape"] or descr != spec["descr"] or a.offset + a.nbytes != size:
                    return None, f"has {name} of shape {a.shape} {a.dtype}, its manifest says {spec['shape']} " \
                                 f"{spec['descr']}"
                if trusted is None or trusted.get(name) != spec:
                    with open(f, "rb") as fh:
                        sha = hashlib.file_digest(fh, "sha256").hexdigest()
                    if sha != spec["sha256"]:
                        return None, f"has {name} with sha256 {sha[:12]}…, its manifest says {spec['sha256'][:12]}…"
                arrays[name] = a
            names = [str(x) for x in m["names"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            return None, f"cannot be read ({type(e).__name__}: {e})"
        blocks, rec = arrays["blocks.npy"], arrays["rows.npy"]
        fields = ("frame_index", "timestamp_ns", "code", "past", "future")
        if (blocks.shape != (rows, self.T + 2) or blocks.dtype != self.token_dtype or rec.shape != (rows,)
                or rec.dtype.names is None or set(rec.dtype.names) != set(fields)):
            return None, f"holds blocks {blocks.shape} {blocks.dtype} and rows {rec.dtype}, not this reader's layout"
        # plain ndarray views of the memmaps: the same mapped pages, without np.memmap's per-slice overhead
        rec, blocks = rec.view(np.ndarray), blocks.view(np.ndarray)
        codes = rec["code"]
        if rows and trusted is None and not (0 <= codes.min() and codes.max() < len(names)):
            return None, f"codes rows with recording numbers outside its {len(names)} recording ids"
        cols = {k: rec[k] for k in ("frame_index", "timestamp_ns", "past", "future")}
        return (path, codes, names, {**cols, "blocks": blocks}), None

    def writer(self, path: Path, rows: int) -> CacheWriter | None:
        """A writer into a fresh temporary folder next to the shard's cache folder, or None (cannot write)."""
        if self.off is not None:
            return None
        folder = self.folder(path)
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            return CacheWriter(folder.with_name(f".tmp-{folder.name}-{uuid.uuid4().hex[:8]}"), rows, self.T + 2,
                                self.token_dtype)
        except OSError as e:
            self.failed(f"cannot write to {self.cache_dir} ({e})")
            return None

    def commit(self, path: Path, key: str, rows: int, writer: CacheWriter) -> None:
        """Rename the written folder into place and keep it open for the next pass."""
        folder = self.folder(path)
        writer.commit(folder, key, path)
        log.info("%s: decoded-token cache written to %s", path, folder)
        sigs = self._sigs(folder)
        piece, problem = self.open(path, folder, key, rows, trusted=writer.files)
        if piece is None:
            log.warning("%s: decoded-token cache %s %s right after writing it", path, folder, problem)
        elif sigs is not None and sigs == self._sigs(folder):
            self._remember(path, key, sigs, piece)

    def failed(self, reason: str) -> None:
        if self.off is None:
            log.warning("decoded-token cache off for this reader (%s): the %s shards are decoded on every pass",
                        reason, self.split)
        self.off = reason
