"""Recording specs: one line of text that names a recording and how to read it.

Accepted forms (``kind:PATH?key=value&key=value``)::

    bdd:recordings/blr_0001?calib=calib.yaml
    video:drive.mp4?calib=phone.yaml&csv=sensors.csv&fps=10
    kitti:sequences/06
    cityscapes:data/cityscapes?split=val&city=frankfurt
    synthetic:seed=3,frames=300          (no path; also synthetic:?seed=3&frames=300)

Every kind also takes ``id=NAME`` (the recording id; default: the reader's choice,
e.g. the folder or file name) and ``clip=START-END`` (only the frames START to END seconds
after the first; ``d3nav build drive.mp4`` makes its validation and test splits of such
time blocks). Percent escapes (``%3F`` for ``?``, ``%26`` for ``&``,
``%25`` for ``%``) are decoded in paths and values, so any path can be written;
:meth:`RecordingSpec.to_text` writes them where needed and round-trips.

Each kind's parameters, form and opener come from its reader's declaration
(:mod:`pipelines.sources.kinds`); containment of path parameters is
:mod:`pipelines.sources.paths`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

from pipelines.contracts.errors import SpecError
from pipelines.sources.base import FALSE_WORDS, TRUE_WORDS
from pipelines.sources.kinds import KINDS, source_kind
from pipelines.sources.sensors_csv import DEFAULT_COLUMNS

_FORMS_TEXT = (
    "accepted forms: "
    + "; ".join(kind.form for kind in KINDS.values())
    + "; every kind also takes id=NAME and clip=START-END (seconds)"
)
# Kinds whose sensor CSV column mapping can be given as ``col.<logical>=<header>``.
_COLUMN_KINDS = tuple(name for name, kind in KINDS.items() if kind.columns)

_KIND_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*):(.*)$", re.S)
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*$")
# Ids become file and folder names: no path separators or control characters, not "." / "..".
_ID_BAD = re.compile(r"[/\\\x00-\x1f\x7f]")


def _escape(s: str, chars: str) -> str:
    s = s.replace("%", "%25")
    for c in chars:
        s = s.replace(c, f"%{ord(c):02X}")
    return s


@dataclass(frozen=True)
class RecordingSpec:
    """A parsed recording spec.

    ``params`` is a tuple of ``(key, value)`` string pairs sorted by key (a dict is
    accepted and sorted); ``id`` is the optional recording id (not in ``params``).
    """

    kind: str
    path: str | None = None
    params: tuple[tuple[str, str], ...] = ()
    id: str | None = None
    # ``clip=START-END``: only the source frames START <= t - t_first < END seconds (any kind;
    # the ingest stage applies it). One recording in several splits is several clips.
    clip: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        items = self.params.items() if isinstance(self.params, Mapping) else self.params
        object.__setattr__(self, "params", tuple(sorted((str(k), str(v)) for k, v in items)))

    def get(self, key: str, default: str | None = None) -> str | None:
        """The value of parameter ``key`` (a string), or ``default``."""
        for k, v in self.params:
            if k == key:
                return v
        return default

    @property
    def params_dict(self) -> dict[str, str]:
        return dict(self.params)

    def to_text(self) -> str:
        """The spec as text; ``parse_spec(spec.to_text()) == spec``."""
        items = list(self.params) + ([("id", self.id)] if self.id is not None else []) \
            + ([("clip", clip_text(self.clip))] if self.clip is not None else [])
        items.sort()
        q = [f"{_escape(k, '')}={_escape(v, '&=,?#')}" for k, v in items]
        kind = KINDS.get(self.kind)
        if kind is not None and not kind.path:
            return f"{self.kind}:" + ",".join(q)
        text = f"{self.kind}:{_escape(self.path or '', '?#')}"
        return text + ("?" + "&".join(q) if q else "")


def clip_text(clip: tuple[float, float]) -> str:
    return f"{clip[0]:g}-{clip[1]:g}"


def parse_clip(value: str) -> tuple[float, float]:
    """``"START-END"`` (seconds from the recording's first frame) as ``(start, end)``; ValueError
    unless 0 <= START < END."""
    a, sep, b = value.partition("-")
    start, end = float(a), float(b)
    if not sep or not (0 <= start < end) or end == float("inf"):
        raise ValueError(value)
    return start, end


def _fail(text: str, why: str) -> SpecError:
    return SpecError(f"bad recording spec {text!r}: {why}; {_FORMS_TEXT}")


def _check_value(text: str, kind: str, key: str, value: str) -> None:
    schema = KINDS[kind].params
    if key.startswith("col."):
        if kind not in _COLUMN_KINDS:
            raise _fail(
                text,
                f"'{key}': column mappings (col.NAME=HEADER) apply to "
                f"{' and '.join(_COLUMN_KINDS)} only",
            )
        logical = key[4:]
        if logical not in DEFAULT_COLUMNS:
            raise _fail(
                text,
                f"'{key}': unknown logical column '{logical}' "
                f"(known: {', '.join(DEFAULT_COLUMNS)})",
            )
        return
    if schema is None:
        return
    if key not in schema:
        accepted = ", ".join(
            sorted(schema) + ["id"] + (["col.NAME"] if kind in _COLUMN_KINDS else [])
        )
        raise _fail(text, f"unknown parameter '{key}' for {kind} (accepted: {accepted})")
    typ = schema[key]
    if typ in ("positive", "float"):
        try:
            x = float(value)
        except ValueError:
            raise _fail(text, f"'{key}={value}' must be a number") from None
        if typ == "positive" and not x > 0:
            raise _fail(text, f"'{key}={value}' must be a positive number")
    elif typ == "bool" and value.lower() not in TRUE_WORDS + FALSE_WORDS:
        raise _fail(text, f"'{key}={value}' must be true or false")


def parse_spec(text: str) -> RecordingSpec:
    """Parse ``kind:PATH?key=value&...`` (see the module docstring). Raises :class:`SpecError`."""
    if not isinstance(text, str) or not text.strip():
        raise SpecError(f"empty recording spec; {_FORMS_TEXT}")
    text = text.strip()
    m = _KIND_RE.match(text)
    if m is None:
        raise _fail(text, "expected 'kind:' in front")
    kind, rest = m.group(1).lower(), m.group(2)
    if kind not in KINDS:
        raise SpecError(
            f"unknown recording kind '{kind}' in {text!r}; known kinds: "
            f"{', '.join(sorted(KINDS))}; {_FORMS_TEXT}"
        )
    if not KINDS[kind].path:
        if rest.startswith("?"):
            query, seps = rest[1:], "&"
        elif "?" in rest:
            raise _fail(text, f"{kind} takes no path, only parameters")
        else:
            query, seps = rest, ",&"
        path = None
    else:
        raw_path, _, query = rest.partition("?")
        seps = "&"
        path = unquote(raw_path.strip())
        if not path:
            raise _fail(text, f"{kind} needs a path before '?'")
    params: dict[str, str] = {}
    rec_id: str | None = None
    clip: tuple[float, float] | None = None
    for item in re.split(f"[{re.escape(seps)}]", query) if query.strip() else []:
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise _fail(text, f"parameter '{item}' is not key=value")
        k, v = (unquote(x.strip()) for x in item.split("=", 1))
        if not _KEY_RE.match(k):
            raise _fail(text, f"bad parameter name '{k}'")
        if not v:
            raise _fail(text, f"parameter '{k}' has an empty value")
        if k in params or (k == "id" and rec_id is not None) or (k == "clip" and clip is not None):
            raise _fail(text, f"parameter '{k}' given twice")
        if k == "clip":
            try:
                clip = parse_clip(v)
            except ValueError:
                raise _fail(text, f"clip '{v}' must be START-END in seconds with 0 <= START < END, e.g. "
                                  "clip=0-60") from None
            continue
        if k == "id":
            if _ID_BAD.search(v) or v in (".", "..") or len(v) > 200:
                raise _fail(
                    text,
                    f"id '{v}' must be a file name: no '/', '\\' or control "
                    "characters, not '.' or '..', at most 200 characters",
                )
            rec_id = v
            continue
        _check_value(text, kind, k, v)
        params[k] = v
    for k in KINDS[kind].required:
        if k not in params:
            raise _fail(text, f"{kind} needs the parameter '{k}='")
    return RecordingSpec(kind=kind, path=path, params=tuple(sorted(params.items())), id=rec_id, clip=clip)


def open_recording(
    spec: RecordingSpec | str,
    *,
    base_dir: Path | str | None = None,
    cache_dir: Path | str | None = None,
):
    """Open the recording a spec names.

    Args:
        spec: a :class:`RecordingSpec` or its text.
        base_dir: folder relative spec paths are resolved against (default: the
            current working directory).
        cache_dir: where generated recordings are written (``synthetic``); default
            ``<base_dir>/.d3nav_cache``.

    Returns:
        a :class:`pipelines.sources.base.Recording`.

    Raises:
        SpecError: malformed spec, unknown kind, or a parameter path escaping its folder.
        SourceError (and subclasses): the reader could not read the recording.
    """
    if isinstance(spec, str):
        spec = parse_spec(spec)
    elif isinstance(spec, RecordingSpec):
        # The same validation as for text; a spec that does not survive it (a path on a
        # synthetic spec, a bad id) is refused rather than silently changed.
        if parse_spec(spec.to_text()) != spec:
            raise SpecError(
                f"inconsistent RecordingSpec {spec!r}: it reads back as "
                f"{parse_spec(spec.to_text())!r}; {_FORMS_TEXT}"
            )
    else:
        raise SpecError(f"expected a RecordingSpec or spec text, got {type(spec).__name__}")
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    path: Path | None = None
    if spec.path is not None:
        path = Path(spec.path).expanduser()
        if not path.is_absolute():
            path = base / path
    kind = source_kind(spec.kind)
    if path is None and kind.path:
        raise SpecError(f"spec {spec.to_text()!r} needs a path; {_FORMS_TEXT}")
    cache = Path(cache_dir) if cache_dir is not None else base / ".d3nav_cache"
    return kind.open(spec, path, cache)
