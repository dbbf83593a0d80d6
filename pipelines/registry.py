"""The registry: which recordings a build has, their fingerprints and their splits.

Fingerprint rule (of the content, so copying, moving or touching files re-runs nothing):

- file-backed sources: for every raw file the source reads (``Recording.files()``,
  sorted), hash its path relative to the recording folder, its size and the sha256 of
  its whole content (plus its mtime in ns only when ``build.fingerprint_mtime``). The
  content hash is computed once: :class:`HashMemo` remembers it by real path, size and
  mtime in ``<workdir>/cache/file_hashes.json``, so an unchanged tree is not re-read and
  a copied one is read once (``cp -a`` and plain ``cp -r`` give the same fingerprint);
  renaming the folder keeps the fingerprint, and the cache when the id is given;
- the synthetic source: the canonical JSON of its generator parameters and the
  generator version (the recording is a deterministic function of them, so it is not
  rendered to be fingerprinted).

Split rule: an id listed in ``splits.train/validation/test`` (or a recording entry's
own ``split``) goes there; any other id goes by ``u = int(sha256(id)[:8], 16) / 2**32``:
``u < test_fraction`` → test, ``u < test_fraction + validation_fraction`` →
validation, else train. A required split left empty is an error.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from pipelines.config import Config, stable_hash
from pipelines.contracts.errors import ConfigError, SpecError

log = logging.getLogger(__name__)

SPLITS = ("train", "validation", "test")
READ_BLOCK = 1 << 20
MEMO_FILE = "file_hashes.json"  # under <workdir>/cache/
MEMO_FORMAT = 1


@dataclass(frozen=True)
class RegistryEntry:
    id: str
    spec: str
    split: str
    fingerprint: str

    def to_dict(self) -> dict:
        return {"id": self.id, "spec": self.spec, "split": self.split, "fingerprint": self.fingerprint}


@dataclass(frozen=True)
class Registry:
    entries: tuple[RegistryEntry, ...]

    def __iter__(self):
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def ids(self) -> list[str]:
        return [e.id for e in self.entries]

    def get(self, rec_id: str) -> RegistryEntry:
        for e in self.entries:
            if e.id == rec_id:
                return e
        raise KeyError(rec_id)

    def split_ids(self, *splits: str) -> list[str]:
        return [e.id for e in self.entries if e.split in splits]

    def counts(self) -> dict[str, int]:
        return {s: len(self.split_ids(s)) for s in SPLITS}

    def to_list(self) -> list[dict]:
        return [e.to_dict() for e in self.entries]


class HashMemo:
    """sha256 of file contents, remembered by (real path, size, mtime in ns).

    ``path``: the JSON file (None: remember nothing). An entry whose size or mtime no
    longer match is recomputed; a corrupt memo file is ignored (with a warning) and
    rewritten. :meth:`save` replaces the file atomically.
    """

    def __init__(self, path: Path | None = None):
        self.path = None if path is None else Path(path)
        self._entries: dict[str, list] = {}
        self._dirty = False
        self.read_bytes = 0  # bytes hashed by this memo (0 when everything was remembered)
        if self.path is not None and self.path.is_file():
            try:
                data = json.loads(self.path.read_text())
                if data.get("format") == MEMO_FORMAT:
                    self._entries = dict(data.get("files", {}))
            except (OSError, json.JSONDecodeError, AttributeError):
                log.warning("%s is unreadable; file hashes are recomputed", self.path)

    def sha256(self, path: Path) -> str:
        """Hex sha256 of ``path``'s content (read only when not remembered)."""
        real = os.path.realpath(path)
        st = os.stat(real)
        hit = self._entries.get(real)
        if hit is not None and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        h = hashlib.sha256()
        with open(real, "rb") as f:
            while block := f.read(READ_BLOCK):
                h.update(block)
        self.read_bytes += st.st_size
        self._entries[real] = [st.st_size, st.st_mtime_ns, h.hexdigest()]
        self._dirty = True
        return h.hexdigest()

    def save(self) -> None:
        if self.path is None or not self._dirty:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}")
        tmp.write_text(json.dumps({"format": MEMO_FORMAT, "files": self._entries}, sort_keys=True))
        os.replace(tmp, self.path)
        self._dirty = False


def file_digest(path: Path, rel: str, use_mtime: bool, memo: HashMemo | None = None) -> bytes:
    """Digest of one raw file by the rule in the module docstring."""
    st = path.stat()
    h = hashlib.sha256()
    h.update(rel.encode())
    h.update(str(st.st_size).encode())
    if use_mtime:
        h.update(str(st.st_mtime_ns).encode())
    h.update((memo or HashMemo()).sha256(path).encode())
    return h.digest()


def fingerprint_files(files: list[Path], root: Path | None, use_mtime: bool, memo: HashMemo | None = None) -> str:
    """Fingerprint (32 hex) of a recording's raw ``files`` (paths relative to ``root``)."""
    memo = memo or HashMemo()
    h = hashlib.sha256()
    t0, before = time.perf_counter(), memo.read_bytes
    for p in sorted(Path(f) for f in files):
        try:
            rel = str(p.relative_to(root)) if root is not None else p.name
        except ValueError:
            rel = p.name
        h.update(file_digest(p, rel, use_mtime, memo))
    read = memo.read_bytes - before
    if read > (256 << 20):
        log.info("hashed %.1f GB of %d files in %.0f s (remembered for the next builds)", read / 1e9, len(files),
                 time.perf_counter() - t0)
    return h.hexdigest()[:32]


def _common_root(files: list[Path]) -> Path | None:
    if not files:
        return None
    return Path(os.path.commonpath([str(Path(f).parent) for f in files]))


def recording_identity(spec_text: str, rec_id: str | None, cfg: Config, base_dir: Path,
                       memo: HashMemo | None = None):
    """Return ``(id, fingerprint)`` of one recording spec."""
    from pipelines.sources.spec import clip_text, open_recording, parse_spec

    spec = parse_spec(spec_text)
    if spec.kind == "synthetic":
        from pipelines.sources.synthetic import WorldConfig, default_id, spec_identity

        params = dict(spec.params)
        world = WorldConfig.from_params(params)
        rid, fp = rec_id or spec.id or default_id(world), stable_hash({"synthetic": spec_identity(world)}, 32)
    else:
        rec = open_recording(spec, base_dir=base_dir, cache_dir=Path(cfg.build.workdir) / "sources")
        rid = rec_id or rec.id
        files = rec.files()
        if not files:
            raise SpecError(f"recording {spec_text!r} lists no raw files to fingerprint")
        fp = fingerprint_files(files, _common_root(files), cfg.build.fingerprint_mtime, memo)
    if spec.clip is None:
        return rid, fp
    # a clip is its own recording: its own id (unless given) and a fingerprint of the files and the clip
    if not (rec_id or spec.id):
        rid = f"{rid}-clip{clip_text(spec.clip)}"
    return rid, stable_hash({"files": fp, "clip": list(spec.clip)}, 32)


def hash_split(rec_id: str, validation_fraction: float, test_fraction: float) -> str:
    u = int(hashlib.sha256(rec_id.encode()).hexdigest()[:8], 16) / 2**32
    if u < test_fraction:
        return "test"
    if u < test_fraction + validation_fraction:
        return "validation"
    return "train"


def build_registry(cfg: Config, base_dir: Path | None = None) -> Registry:
    """Fingerprint every recording of ``cfg`` and assign it to a split."""
    base_dir = Path(base_dir or Path.cwd())
    if not cfg.recordings:
        raise ConfigError("recordings", "no recordings configured; add specs under 'recordings:'")
    sp = cfg.splits
    if sp.validation_fraction < 0 or sp.test_fraction < 0 or sp.validation_fraction + sp.test_fraction > 1:
        raise ConfigError("splits", "validation_fraction and test_fraction must be >= 0 and sum to <= 1")
    listed: dict[str, str] = {}
    for split in SPLITS:
        for rid in getattr(sp, split):
            if rid in listed and listed[rid] != split:
                raise ConfigError(f"splits.{split}", f"recording '{rid}' is also listed in '{listed[rid]}'")
            listed[rid] = split
    entries = []
    seen: set[str] = set()
    workdir = Path(cfg.build.workdir)
    memo = HashMemo((workdir if workdir.is_absolute() else base_dir / workdir) / "cache" / MEMO_FILE)
    for i, rec in enumerate(cfg.recordings):
        rid, fp = recording_identity(rec.spec, rec.id, cfg, base_dir, memo)
        memo.save()  # after each recording: an interrupted registry keeps what it hashed
        if rid in seen:
            raise ConfigError(f"recordings[{i}]", f"duplicate recording id '{rid}'; give one an id=")
        seen.add(rid)
        split = rec.split or listed.get(rid) or hash_split(rid, sp.validation_fraction, sp.test_fraction)
        if rec.split and rid in listed and listed[rid] != rec.split:
            raise ConfigError(f"recordings[{i}].split", f"'{rec.split}' disagrees with splits.{listed[rid]}")
        entries.append(RegistryEntry(id=rid, spec=rec.spec, split=split, fingerprint=fp))
    unknown = sorted(set(listed) - seen)
    if unknown:
        raise ConfigError("splits", f"lists recordings that are not configured: {', '.join(unknown)}")
    entries.sort(key=lambda e: e.id)
    reg = Registry(tuple(entries))
    for split in sp.required:
        if not reg.split_ids(split):
            raise ConfigError(
                f"splits.{split}",
                f"split '{split}' has no recordings (counts: {reg.counts()}); list ids under "
                f"splits.{split} or drop it from splits.required",
            )
    log.info("registry: %d recordings %s", len(reg), reg.counts())
    return reg
