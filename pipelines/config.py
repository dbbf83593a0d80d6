"""Typed configuration: YAML files plus dotted command-line overrides, validated.

A build config is a YAML mapping with three fixed sections and one section per stage::

    build:        # BuildConfig: name, workdir, output, seed, workers, executor, ...
    recordings:   # list of recording specs (strings, or {spec, id, split})
    splits:       # SplitConfig: explicit id lists and/or the hash rule
    ingest:       # one section per stage name, fields of that stage's Config dataclass
    ...

Every section maps onto a frozen dataclass. Unknown keys and wrong types raise
:class:`~pipelines.contracts.errors.ConfigError` naming the dotted key (``ingest.widht``).
Overrides are ``KEY=VALUE`` strings whose value is parsed as YAML
(``--set build.workers=2 --set depth.backend=sgbm``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

from pipelines.contracts.errors import ConfigError

# Whole-word secret key names (``hf_token``, ``api-key``, ``password``), not ``tokenizer``.
SECRET_KEY = re.compile(r"(^|[_\-.])(token|secret|password|passwd|api_?key|credentials?)$")


@dataclass(frozen=True)
class BuildConfig:
    """Build-wide settings."""

    name: str = "bengaluru-synthetic"
    # Folder holding the content-addressed cache, manifests and generated sources.
    workdir: str = "work"
    # Where the finished dataset is placed (None = <workdir>/dataset).
    output: str | None = None
    # Base seed; per-(recording, stage) seeds are derived from it.
    seed: int = 0
    executor: Literal["local", "ray"] = "local"
    # Processes for per-recording stages (1 = run in this process).
    workers: int = 2
    # Threads each worker may use (torch, OpenCV, BLAS); fixed for determinism.
    threads_per_worker: int = 1
    # Also hash file mtimes into raw-file fingerprints (off: the content decides, so copied
    # or touched recordings stay cached; see registry.py).
    fingerprint_mtime: bool = False
    # Address of an existing Ray cluster ("auto", "ray://host:10001"); None = start local.
    ray_address: str | None = None


@dataclass(frozen=True)
class RecordingEntry:
    """One recording of the build: a spec string (see pipelines.sources.spec)."""

    spec: str
    id: str | None = None
    split: Literal["train", "validation", "test"] | None = None


@dataclass(frozen=True)
class SplitConfig:
    """Split assignment: explicit id lists win; the rest go by a hash of their id."""

    train: tuple[str, ...] = ()
    validation: tuple[str, ...] = ()
    test: tuple[str, ...] = ()
    # Hash rule for recordings not listed: u = sha256(id) mapped to [0, 1);
    # u < test_fraction -> test, u < test_fraction + validation_fraction -> validation.
    validation_fraction: float = 0.15
    test_fraction: float = 0.15
    # Splits that must not be empty (an empty one is an error at registry time).
    required: tuple[Literal["train", "validation", "test"], ...] = ("train", "validation", "test")


@dataclass(frozen=True)
class Config:
    """A resolved build configuration."""

    build: BuildConfig = field(default_factory=BuildConfig)
    recordings: tuple[RecordingEntry, ...] = ()
    splits: SplitConfig = field(default_factory=SplitConfig)
    stages: dict[str, Any] = field(default_factory=dict)

    def stage(self, name: str) -> Any:
        return self.stages[name]

    def to_dict(self, redact: bool = True) -> dict:
        d = {
            "build": to_plain(self.build),
            "recordings": [to_plain(r) for r in self.recordings],
            "splits": to_plain(self.splits),
        }
        for name in sorted(self.stages):
            d[name] = to_plain(self.stages[name])
        return redact_secrets(d) if redact else d


# ---------------------------------------------------------------------------- conversion


def to_plain(obj: Any) -> Any:
    """Dataclasses / tuples / paths -> JSON-able plain values (stable for hashing)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def stable_hash(obj: Any, n: int = 16) -> str:
    """Hex sha256 of the canonical JSON of ``obj`` (first ``n`` characters)."""
    blob = json.dumps(to_plain(obj), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


def redact_command(command: str) -> str:
    """A command line with the values of secret-looking ``KEY=VALUE`` arguments replaced by '***'."""
    out = []
    for word in command.split():
        if "=" in word:
            k, _ = word.split("=", 1)
            if SECRET_KEY.search(k.lower().lstrip("-")):
                word = f"{k}=***"
        out.append(word)
    return " ".join(out)


def redact_secrets(d: Any) -> Any:
    """Replace values of keys that look like secrets by '***'."""
    if isinstance(d, dict):
        return {
            k: ("***" if SECRET_KEY.search(str(k).lower()) and v else redact_secrets(v))
            for k, v in d.items()
        }
    if isinstance(d, list):
        return [redact_secrets(v) for v in d]
    return d


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def coerce(tp: Any, value: Any, key: str) -> Any:
    """Check ``value`` against type ``tp`` (converting lists to tuples, ints to floats)."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(a, value, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(key, f"expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(key, f"expected one of {list(get_args(tp))}, got {value!r}")
        return value
    if origin in (tuple, list):
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(key, f"expected {len(args)} items, got {len(value)}")
            return tuple(coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
        inner = args[0] if args else Any
        items = [coerce(inner, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {coerce(kt, k, key): coerce(vt, v, f"{key}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_dict(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise ConfigError(key, f"expected {_type_name(tp)}, got {value!r}")
        return value
    return value


def from_dict(cls: type, data: Any, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and wrong types."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(prefix or cls.__name__, f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            dotted = f"{prefix}.{k}" if prefix else str(k)
            raise ConfigError(dotted, f"unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            dotted = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = coerce(hints[f.name], data[f.name], dotted)
    try:
        return cls(**kwargs)
    except ValueError as e:  # a range check of the dataclass (its __post_init__)
        raise ConfigError(prefix or cls.__name__, str(e)) from None


# ---------------------------------------------------------------------------- loading


def read_yaml(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError("--config", f"file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError("--config", f"{path} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError("--config", f"{path}: expected a mapping at the top level")
    return data


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML) to a nested dict copy."""
    data = json.loads(json.dumps(data, default=str))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(item, "override must look like KEY=VALUE, e.g. build.workers=2")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise ConfigError(item, "override key is empty or malformed")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as e:
            raise ConfigError(key, f"cannot parse value {raw!r}: {e}") from e
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(key, f"'{part}' is not a section")
            node = nxt
        node[parts[-1]] = value
    return data


def _recording_entries(raw: Any) -> tuple[RecordingEntry, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ConfigError("recordings", f"expected a list of specs, got {raw!r}")
    out = []
    for i, item in enumerate(raw):
        if isinstance(item, str):
            out.append(RecordingEntry(spec=item))
        else:
            out.append(from_dict(RecordingEntry, item, f"recordings[{i}]"))
    return tuple(out)


def resolve(data: dict, stage_configs: dict[str, type]) -> Config:
    """Validate a raw mapping against the build sections and the stages' config classes."""
    known = {"build", "recordings", "splits", *stage_configs}
    for k in data:
        if k not in known:
            raise ConfigError(str(k), f"unknown section (known: {', '.join(sorted(known))})")
    stages = {name: from_dict(cls, data.get(name), name) for name, cls in stage_configs.items()}
    return Config(
        build=from_dict(BuildConfig, data.get("build"), "build"),
        recordings=_recording_entries(data.get("recordings")),
        splits=from_dict(SplitConfig, data.get("splits"), "splits"),
        stages=stages,
    )


def load_config(
    path: Path | None, overrides: list[str] | None, stage_configs: dict[str, type]
) -> Config:
    """Read ``path`` (or nothing), apply overrides, validate."""
    data = read_yaml(path) if path is not None else {}
    data = apply_overrides(data, list(overrides or []))
    return resolve(data, stage_configs)


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)
