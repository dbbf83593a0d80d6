"""The registry: which recordings a build has, their fingerprints and their splits.

Fingerprint rule (documented, cheap for large videos):

- file-backed sources: for every raw file the source reads (``Recording.files()``,
  sorted), hash its path relative to the recording folder, its size, its mtime in ns
  (when ``build.fingerprint_mtime``; turn it off when copying data without preserving
  mtimes), and its content: the whole file when it is at most 4 MiB, else 16 blocks of
  64 KiB at evenly spaced offsets (first and last block included);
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
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from pipelines.config import Config, stable_hash
from pipelines.contracts.errors import ConfigError, SpecError

log = logging.getLogger(__name__)

SPLITS = ("train", "validation", "test")
FULL_HASH_LIMIT = 4 << 20
BLOCK = 64 << 10
N_BLOCKS = 16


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


def file_digest(path: Path, rel: str, use_mtime: bool) -> bytes:
    """Digest of one raw file by the rule in the module docstring."""
    st = path.stat()
    h = hashlib.sha256()
    h.update(rel.encode())
    h.update(str(st.st_size).encode())
    if use_mtime:
        h.update(str(st.st_mtime_ns).encode())
    with open(path, "rb") as f:
        if st.st_size <= FULL_HASH_LIMIT:
            h.update(f.read())
        else:
            span = st.st_size - BLOCK
            for k in range(N_BLOCKS):
                f.seek(span * k // (N_BLOCKS - 1))
                h.update(f.read(BLOCK))
    return h.digest()


def fingerprint_files(files: list[Path], root: Path | None, use_mtime: bool) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(f) for f in files):
        try:
            rel = str(p.relative_to(root)) if root is not None else p.name
        except ValueError:
            rel = p.name
        h.update(file_digest(p, rel, use_mtime))
    return h.hexdigest()[:32]


def _common_root(files: list[Path]) -> Path | None:
    if not files:
        return None
    return Path(os.path.commonpath([str(Path(f).parent) for f in files]))


def recording_identity(spec_text: str, rec_id: str | None, cfg: Config, base_dir: Path):
    """Return ``(id, fingerprint)`` of one recording spec."""
    from pipelines.sources.spec import open_recording, parse_spec

    spec = parse_spec(spec_text)
    if spec.kind == "synthetic":
        from pipelines.sources.synthetic import WorldConfig, default_id, spec_identity

        params = dict(spec.params)
        world = WorldConfig.from_params(params)
        rid = rec_id or spec.id or default_id(world)
        return rid, stable_hash({"synthetic": spec_identity(world)}, 32)
    rec = open_recording(spec, base_dir=base_dir, cache_dir=Path(cfg.build.workdir) / "sources")
    rid = rec_id or rec.id
    files = rec.files()
    if not files:
        raise SpecError(f"recording {spec_text!r} lists no raw files to fingerprint")
    return rid, fingerprint_files(files, _common_root(files), cfg.build.fingerprint_mtime)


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
    for i, rec in enumerate(cfg.recordings):
        rid, fp = recording_identity(rec.spec, rec.id, cfg, base_dir)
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
