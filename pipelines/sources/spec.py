"""Recording specs: one line of text that names a recording and how to read it.

Accepted forms (``kind:PATH?key=value&key=value``)::

    bdd:recordings/blr_0001?calib=calib.yaml
    video:drive.mp4?calib=phone.yaml&csv=sensors.csv&fps=10
    kitti:sequences/06
    cityscapes:data/cityscapes?split=val&city=frankfurt
    synthetic:seed=3,frames=300          (no path; also synthetic:?seed=3&frames=300)

Every kind also takes ``id=NAME`` (the recording id; default: the reader's choice,
e.g. the folder or file name). Percent escapes (``%3F`` for ``?``, ``%26`` for ``&``,
``%25`` for ``%``) are decoded in paths and values, so any path can be written;
:meth:`RecordingSpec.to_text` writes them where needed and round-trips.

Containment: a spec cannot reach outside the folder it names. Path parameters
(``calib``, ``csv``) given as *relative* paths are resolved against the recording
folder (for ``video``: the video's folder) and must stay inside it after following
symlinks, else :class:`SpecError` naming the parameter. An *absolute* parameter path
is the user's explicit choice and is used as given. Readers apply the same rule to
the files they discover by listing a folder (:func:`resolve_inside`): a file inside
the recording folder that is a symlink to somewhere outside it is refused with a
:class:`SourceError`.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

from pipelines.contracts.errors import SourceError, SpecError

log = logging.getLogger(__name__)

# kind -> one-line description, for the CLI's help.
SOURCES: dict[str, str] = {
    "bdd": "Bengaluru Driving Dataset folder: rgb_img/<ms>.png, <id>.csv, calibration YAML "
    "(bdd:DIR?calib=calib.yaml)",
    "video": "any video OpenCV decodes + ORB-SLAM calibration YAML + optional sensor CSV "
    "(video:FILE?calib=cam.yaml&csv=sensors.csv&fps=10)",
    "kitti": "KITTI odometry sequence: image_0/ or image_l/, calib.txt, times.txt, "
    "optional poses.txt (kitti:DIR)",
    "cityscapes": "Cityscapes / IDD tree: leftImg8bit/<split>/<city>/, gtFine/ labels "
    "(cityscapes:DIR?split=val)",
    "synthetic": "the built-in procedural unstructured-traffic world (synthetic:seed=3,frames=300)",
}

FORMS = (
    "bdd:DIR[?calib=YAML]",
    "video:FILE?calib=YAML[&csv=CSV][&fps=10]",
    "kitti:DIR[?camera=image_0]",
    "cityscapes:DIR[?split=val][&city=NAME]",
    "synthetic:seed=3,frames=300  (or synthetic:?seed=3&frames=300)",
)
_FORMS_TEXT = "accepted forms: " + "; ".join(FORMS) + "; every kind also takes id=NAME"

# Accepted parameters per kind and their types. ``None``: free-form (validated by the reader).
_PARAMS: dict[str, dict[str, str] | None] = {
    "bdd": {"calib": "path"},
    "video": {
        "calib": "path",
        "csv": "path",
        "fps": "positive",
        "source_fps": "positive",
        "offset_ms": "float",
        "strict": "bool",
    },
    "kitti": {"camera": "str"},
    "cityscapes": {"split": "str", "city": "str", "labels": "str"},
    "synthetic": None,
}
_REQUIRED: dict[str, tuple[str, ...]] = {"video": ("calib",)}
# Kinds whose sensor CSV column mapping can be given as ``col.<logical>=<header>``.
_COLUMN_KINDS = ("bdd", "video")

_KIND_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*):(.*)$", re.S)
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*$")
# Ids become file and folder names: no path separators or control characters, not "." / "..".
_ID_BAD = re.compile(r"[/\\\x00-\x1f\x7f]")
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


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
        items = list(self.params) + ([("id", self.id)] if self.id is not None else [])
        items.sort()
        q = [f"{_escape(k, '')}={_escape(v, '&=,?#')}" for k, v in items]
        if self.kind == "synthetic":
            return "synthetic:" + ",".join(q)
        text = f"{self.kind}:{_escape(self.path or '', '?#')}"
        return text + ("?" + "&".join(q) if q else "")


def _fail(text: str, why: str) -> SpecError:
    return SpecError(f"bad recording spec {text!r}: {why}; {_FORMS_TEXT}")


def _check_value(text: str, kind: str, key: str, value: str) -> None:
    schema = _PARAMS[kind]
    if key.startswith("col."):
        if kind not in _COLUMN_KINDS:
            raise _fail(
                text,
                f"'{key}': column mappings (col.NAME=HEADER) apply to "
                f"{' and '.join(_COLUMN_KINDS)} only",
            )
        from pipelines.sources.sensors_csv import DEFAULT_COLUMNS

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
    elif typ == "bool" and value.lower() not in _TRUE + _FALSE:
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
    if kind not in SOURCES:
        raise SpecError(
            f"unknown recording kind '{kind}' in {text!r}; known kinds: "
            f"{', '.join(sorted(SOURCES))}; {_FORMS_TEXT}"
        )
    if kind == "synthetic":
        if rest.startswith("?"):
            query, seps = rest[1:], "&"
        elif "?" in rest:
            raise _fail(text, "synthetic takes no path, only parameters")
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
        if k in params or (k == "id" and rec_id is not None):
            raise _fail(text, f"parameter '{k}' given twice")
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
    for k in _REQUIRED.get(kind, ()):
        if k not in params:
            raise _fail(text, f"{kind} needs the parameter '{k}='")
    return RecordingSpec(kind=kind, path=path, params=tuple(sorted(params.items())), id=rec_id)


# --- containment ---------------------------------------------------------------------------


def _is_inside(real: Path, root_real: Path) -> bool:
    return real == root_real or root_real in real.parents


def resolve_inside(path: Path | str, root: Path | str, what: str = "file") -> Path:
    """Resolve ``path`` (symlinks followed) and check it lies inside ``root``.

    Returns the resolved path. Raises :class:`SourceError` naming the file when it
    escapes ``root`` (e.g. a symlink inside the recording folder pointing outside it).
    """
    path, root = Path(path), Path(root)
    real, root_real = path.resolve(), root.resolve()
    if not _is_inside(real, root_real):
        raise SourceError(
            path,
            f"{what} resolves to {real}, outside the recording folder "
            f"{root_real}; copy it into the folder instead of linking to it",
        )
    return real


def list_inside(
    folder: Path, root: Path, suffixes: tuple[str, ...], what: str = "file"
) -> list[Path]:
    """Files in ``folder`` whose name ends with one of ``suffixes``, sorted by name.

    ``folder`` itself and every symlinked entry must resolve inside ``root``
    (:func:`resolve_inside`); entries that are not files are skipped.
    """
    resolve_inside(folder, root, what=f"folder of {what}s")
    out: list[Path] = []
    with os.scandir(folder) as it:
        for e in it:
            if not e.name.endswith(suffixes):
                continue
            if e.is_symlink():
                resolve_inside(e.path, root, what=what)
            if e.is_file():
                out.append(Path(e.path))
    out.sort(key=lambda p: p.name)
    return out


def _param_path(spec: RecordingSpec, key: str, folder: Path) -> Path | None:
    """Parameter ``key`` as a path: relative ones resolved in ``folder`` and kept inside it."""
    value = spec.get(key)
    if value is None:
        return None
    p = Path(value).expanduser()
    if p.is_absolute():
        log.info(
            "spec %s: parameter %s=%s is an absolute path, used as given", spec.kind, key, value
        )
        return p
    real, root_real = (folder / p).resolve(), folder.resolve()
    if not _is_inside(real, root_real):
        raise SpecError(
            f"parameter '{key}={value}' of spec {spec.to_text()!r} resolves to {real}, outside the "
            f"recording folder {root_real}; a relative path must stay inside that folder "
            "(give an absolute path to use a file elsewhere)"
        )
    return real


def _columns(spec: RecordingSpec) -> dict[str, str] | None:
    cols = {k[4:]: v for k, v in spec.params if k.startswith("col.")}
    return cols or None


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
    if path is None and spec.kind != "synthetic":
        raise SpecError(f"spec {spec.to_text()!r} needs a path; {_FORMS_TEXT}")

    if spec.kind == "video":
        from pipelines.sources.video import VideoRecording

        strict = spec.get("strict")
        offset = spec.get("offset_ms")
        return VideoRecording(
            path,
            calib=_param_path(spec, "calib", path.parent),
            sensors_csv=_param_path(spec, "csv", path.parent),
            fps=None if spec.get("fps") is None else float(spec.get("fps")),
            columns=_columns(spec),
            rec_id=spec.id,
            source_fps=None if spec.get("source_fps") is None else float(spec.get("source_fps")),
            sensor_offset_ms=None if offset is None else float(offset),
            strict=True if strict is None else strict.lower() in _TRUE,
        )
    if spec.kind == "kitti":
        from pipelines.sources.kitti import KittiRecording

        return KittiRecording(path, rec_id=spec.id, camera=spec.get("camera", "auto"))
    if spec.kind == "cityscapes":
        from pipelines.sources.cityscapes import CityscapesRecording

        return CityscapesRecording(
            path,
            split=spec.get("split"),
            city=spec.get("city"),
            rec_id=spec.id,
            label_set=spec.get("labels", "auto"),
        )
    if spec.kind == "bdd":
        from pipelines.sources.bdd import BddRecording

        return BddRecording(
            path, calib=_param_path(spec, "calib", path), columns=_columns(spec), rec_id=spec.id
        )
    if spec.kind == "synthetic":
        from pipelines.sources.synthetic import open_synthetic

        cache = Path(cache_dir) if cache_dir is not None else base / ".d3nav_cache"
        # Values stay strings: WorldConfig.from_params coerces and validates them (the
        # registry builds its identity from the same dict).
        return open_synthetic(dict(spec.params), cache, rec_id=spec.id)
    raise SpecError(
        f"unknown recording kind '{spec.kind}'; known kinds: {', '.join(sorted(SOURCES))}"
    )
