"""``d3nav publish DIR --to TARGET``: copy a built dataset to the Hugging Face Hub or a folder.

Targets (:func:`parse_target`):

``hf://datasets/OWNER/NAME``   a dataset repo on the Hugging Face Hub (the URL form of
                               ``huggingface_hub``'s file system); ``hub:OWNER/NAME`` is
                               accepted as a short alias
``PATH`` or ``file://PATH``    a local folder
``PROTOCOL://...``             any other fsspec file system (``memory://``, ``s3://`` ...)

What is published: every file of the dataset folder (names starting with ``.`` are
skipped) with ``README.md`` re-rendered for the target (:func:`pipelines.dataset.card_render.render_card`:
the load snippet opens the target) and checked (:func:`pipelines.dataset.card_check.check_card`,
licence declared). A dataset that fails :func:`pipelines.dataset.validate.validate_dataset` is
refused, and so is a target that already holds other files unless ``overwrite``; a
target that already holds exactly these files (same paths, sizes, sha256) is left
alone (status ``unchanged``). ``dry_run`` lists the files (paths, bytes, sha256) and
touches nothing.

Nothing partial ever looks complete:

- Hub: the repo is created when missing, then every file goes in **one commit**
  (``HfApi.create_commit`` with ``CommitOperationAdd`` s, plus ``CommitOperationDelete``
  of stale files when overwriting); the Hub applies a commit as a whole, so a failure
  half way leaves the repo as it was. The token is read from the environment
  (``HF_TOKEN`` by default), passed to the API calls and never logged, stored or put in
  an error message (messages are scrubbed of it).
- folder: written to a temporary sibling ``.tmp-<name>-<nonce>``, fsynced, verified,
  then renamed into place (the old copy, when overwriting, is renamed aside first);
- other fsspec file systems: written to a temporary sibling, verified, then moved file
  by file with ``meta/info.json`` and ``README.md`` last, so an interrupted move leaves
  no folder that reads as a dataset.

After the upload the target is verified: file list and sizes, sha256 of LFS files from
the Hub's ``list_repo_tree`` and the git blob id of the others; sha256 of every file
read back from a folder or file system. Testing: ``api=`` takes any object with the
methods ``repo_exists``, ``create_repo``, ``list_repo_tree`` and ``create_commit`` of
``huggingface_hub.HfApi`` (the tests use a local stand-in).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.fsutil import fsync_tree, replace_dir
from pipelines.contracts.fsutil import sha256_file as _sha256_file
from pipelines.dataset.build_record import NOT_RECORDED, dataset_root
from pipelines.dataset.card_check import check_card
from pipelines.dataset.card_render import card_record, record_bytes, render_card
from pipelines.dataset.layout import BUILD_FILE, CARD_FILE, INFO_FILE

log = logging.getLogger(__name__)

HUB_URL = "hf://datasets/"
HUB_ALIAS = "hub:"
REPO_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}/[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")
LAST = (INFO_FILE, CARD_FILE)  # what makes a folder read as a complete dataset: written last


@dataclass(frozen=True)
class Target:
    """Where to publish: ``kind`` "hub" (location = repo id), "folder" (absolute path) or "fsspec" (URL)."""

    kind: str
    location: str
    text: str


def redact_url(url: str, keep_user: bool = True) -> str:
    """``url`` with its password replaced by ``***`` (or, ``keep_user=False``, without any
    ``user:password@`` part): for logs, results and the card, never for writing."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url)
    if parts.username is None and parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port:
        host += f":{parts.port}"
    if keep_user:
        user = parts.username or ""
        host = f"{user}{':***' if parts.password is not None else ''}@{host}"
    return urlunsplit((parts.scheme, host, parts.path, parts.query, parts.fragment))


def _hide(text: str, url: str) -> str:
    """``text`` with the password of ``url`` (if any) replaced by ``***``."""
    from urllib.parse import urlsplit

    pw = urlsplit(url).password
    return text.replace(pw, "***") if pw else text


def parse_target(text: str) -> Target:
    """The target of ``--to`` (see the module docstring)."""
    t = str(text).strip()
    if not t:
        raise DatasetError("publish: empty target; use hf://datasets/OWNER/NAME or a folder")
    if t.startswith(HUB_URL) or t.startswith(HUB_ALIAS):
        repo = t[len(HUB_URL):] if t.startswith(HUB_URL) else t[len(HUB_ALIAS):]
        repo = repo.strip("/")
        if not REPO_ID_RE.match(repo) or "--" in repo or ".." in repo or repo.endswith(".git"):
            raise DatasetError(f"publish: {t!r}: expected hf://datasets/OWNER/NAME (letters, digits, '-', '_', '.'; "
                               "no '--' or '..')")
        return Target("hub", repo, t)
    if t.startswith("hf://"):
        raise DatasetError(f"publish: {t!r}: a dataset is published to a dataset repo, hf://datasets/OWNER/NAME")
    if t.startswith("file://"):
        return Target("folder", str(Path(t[len("file://"):]).expanduser().absolute()), t)
    m = re.match(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://", t)
    if m:
        import fsspec

        try:
            fsspec.get_filesystem_class(m.group(1))
        except (ImportError, ValueError) as e:
            raise DatasetError(f"publish: {t!r}: fsspec has no usable file system for '{m.group(1)}://' ({e})") from e
        return Target("fsspec", t.rstrip("/"), redact_url(t))  # text: never the password
    return Target("folder", str(Path(t).expanduser().absolute()), t)


@dataclass
class PlannedFile:
    """One file to publish: its path in the target, size, sha256, and where its bytes come from."""

    path: str
    size: int
    sha256: str
    source: Path | None = None  # a file of the dataset folder ...
    data: bytes | None = None  # ... or bytes made for the target (README.md)

    def read(self) -> bytes:
        return self.data if self.data is not None else Path(self.source).read_bytes()

    def row(self) -> dict:
        return {"path": self.path, "bytes": self.size, "sha256": self.sha256}


def git_blob_id(data: bytes) -> str:
    """The git object id of a file's bytes (what the Hub reports as ``blob_id`` of a non-LFS file)."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def plan_files(root: Path, card: str, made: dict[str, bytes] | None = None) -> list[PlannedFile]:
    """Every file to publish, sorted, with :data:`LAST` at the end.

    README.md is ``card``; ``made``: other files whose bytes are made for the target
    (``meta/build.json``), replacing the folder's copy.
    """
    made = {CARD_FILE: card.encode("utf-8"), **(made or {})}
    out: list[PlannedFile] = []
    for p in sorted(Path(root).rglob("*")):
        rel = p.relative_to(root)
        if any(part.startswith(".") or part == "__pycache__" for part in rel.parts) or not p.is_file():
            continue
        if p.is_symlink():
            raise DatasetError(f"{p}: symbolic links are not published; replace it by the file")
        r = rel.as_posix()
        if r not in made:
            out.append(PlannedFile(r, p.stat().st_size, _sha256_file(p), source=p))
    for r, data in made.items():
        out.append(PlannedFile(r, len(data), hashlib.sha256(data).hexdigest(), data=data))
    return sorted(out, key=lambda f: (f.path in LAST, LAST.index(f.path) if f.path in LAST else 0, f.path))


class _Scrub:
    """Removes a secret from text (error messages may echo request headers)."""

    def __init__(self, secret: str | None):
        self.secret = secret

    def __call__(self, text: str) -> str:
        text = str(text)
        if self.secret:
            text = text.replace(self.secret, "***")
        return text


def _human(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} B"  # pragma: no cover


def format_result(result: dict) -> str:
    """The listing ``d3nav publish`` prints: one line per file, totals, what happened."""
    lines = [f"{f['bytes']:>14,}  {f['path']}" for f in result["files"]]
    lines.append(f"{result['total_bytes']:>14,}  total, {len(result['files'])} files ({_human(result['total_bytes'])})")
    if result.get("deleted"):
        lines.append(f"deleted from the target: {', '.join(result['deleted'])}")
    where = result["target"]
    status = result["status"]
    if status == "dry-run":
        lines.append(f"dry run: nothing was written to {where}")
    elif status == "unchanged":
        lines.append(f"{where} already holds exactly these files; nothing to do")
    else:
        v = result.get("verified") or {}
        extra = f", commit {result['commit']['url']}" if result.get("commit") else ""
        lines.append(f"published to {where}{extra}; verified {v.get('files', 0)} files "
                     f"({v.get('sha256', 0)} by sha256, {v.get('git_blob_id', 0)} by git blob id)")
    return "\n".join(lines)


# ================================================================ entry point


def publish(dir: str | Path, target: str, dry_run: bool = False, overwrite: bool = False,
            token_env: str = "HF_TOKEN", api=None, *, licences: dict | None = None,
            manifest: str | Path | None = None, private: bool | None = None) -> dict:
    """Publish the dataset folder ``dir`` to ``target``; returns what was done.

    Returns ``{target, kind, location, status ("dry-run" | "uploaded" | "unchanged"),
    files: [{path, bytes, sha256}], total_bytes, deleted, commit ({oid, url} on the Hub),
    verified ({files, sha256, git_blob_id})}``. ``licences``: ``{source kind: licence id}``
    for the builder's own recordings (see :mod:`pipelines.dataset.licences`); ``manifest``: the
    build's manifest when the dataset has no ``meta/build.json`` and no manifest beside
    it; ``private``: visibility of a Hub repo created here. Raises
    :class:`~pipelines.contracts.errors.DatasetError` with a message saying what to do.
    """
    from pipelines.dataset.validate import validate_dataset
    from pipelines.stages import default_stages

    root = dataset_root(dir)
    tgt = parse_target(target)
    problems = validate_dataset(root)
    if problems:
        raise DatasetError(f"refusing to publish {root}: it fails validation ({len(problems)} problem(s); "
                           "`d3nav validate` lists them):\n  " + "\n  ".join(problems))
    try:
        record = card_record(root, manifest, licences)
        card = render_card(root, repo=redact_url(tgt.location, keep_user=False) if tgt.kind == "fsspec"
                           else tgt.location, hub=tgt.kind == "hub", build=record,
                           stage_words={s.name: s.description for s in default_stages()})
    except DatasetError as e:
        raise DatasetError(f"refusing to publish {root}: its card cannot be rendered: {e}") from e
    card_problems = check_card(card, root, for_publish=True)
    if card_problems:
        raise DatasetError(f"refusing to publish {root}: the card fails its checks:\n  " + "\n  ".join(card_problems))
    if NOT_RECORDED in card:
        log.warning("the card of %s says some values are '%s': the build's manifest redacted them", root,
                    NOT_RECORDED)
    files = plan_files(root, card, {BUILD_FILE: record_bytes(record)})
    result = {"target": tgt.text, "kind": tgt.kind,
              "location": redact_url(tgt.location) if tgt.kind == "fsspec" else tgt.location, "dataset": str(root),
              "status": "dry-run", "files": [f.row() for f in files], "total_bytes": sum(f.size for f in files),
              "deleted": [], "commit": None, "verified": None}
    log.info("publish %s -> %s: %d files, %s%s", root, tgt.text, len(files), _human(result["total_bytes"]),
             " (dry run)" if dry_run else "")
    if dry_run:
        for f in files:
            log.info("  %12d  %s", f.size, f.path)
        return result
    if tgt.kind == "hub":
        _publish_hub(tgt, files, overwrite, token_env, api, private, card, result)
    elif tgt.kind == "folder":
        _publish_folder(Path(tgt.location), files, overwrite, result)
    else:
        _publish_fsspec(tgt.location, files, overwrite, result)
    log.info("publish: %s %s", result["status"], tgt.text)
    return result


# ================================================================ the Hub


def _remote_files(api, repo: str, token, revision: str | None = None) -> dict:
    kw = {"recursive": True, "repo_type": "dataset", "token": token}
    if revision is not None:
        kw["revision"] = revision
    # RepoFile entries (path, size, blob_id, lfs); RepoFolder entries have no size
    return {e.path: e for e in api.list_repo_tree(repo, **kw) if getattr(e, "size", None) is not None}


def _check_remote(files: list[PlannedFile], remote: dict, absent=()) -> tuple[list[str], dict]:
    """Problems of the remote listing against the planned files, and how many were checked how."""
    problems, n_sha, n_blob = [], 0, 0
    for f in files:
        r = remote.get(f.path)
        if r is None:
            problems.append(f"{f.path}: missing")
            continue
        if int(r.size) != f.size:
            problems.append(f"{f.path}: {r.size} bytes, expected {f.size}")
            continue
        lfs = getattr(r, "lfs", None)
        if lfs is not None:
            sha = lfs.get("sha256") if isinstance(lfs, dict) else getattr(lfs, "sha256", None)
            if sha != f.sha256:
                problems.append(f"{f.path}: sha256 {sha}, expected {f.sha256}")
                continue
            n_sha += 1
        elif getattr(r, "blob_id", None):
            if r.blob_id != git_blob_id(f.read()):
                problems.append(f"{f.path}: git blob id {r.blob_id} differs from the local file's")
                continue
            n_blob += 1
    for p in absent:
        if p in remote:
            problems.append(f"{p}: should have been deleted")
    return problems, {"files": len(files) - len(problems), "sha256": n_sha, "git_blob_id": n_blob}


def _publish_hub(tgt: Target, files, overwrite: bool, token_env: str, api, private, card: str, result: dict) -> None:
    from huggingface_hub import CommitOperationAdd, CommitOperationDelete, DatasetCard, HfApi

    token = os.environ.get(token_env) or None
    scrub = _Scrub(token)
    if api is None:
        if not token:
            raise DatasetError(f"publishing to {tgt.text} needs a Hugging Face write token in the environment "
                               f"variable {token_env} (https://huggingface.co/settings/tokens); it is read from "
                               "the environment only, never stored or printed")
        api = HfApi()
    repo = tgt.location
    if isinstance(api, HfApi):  # the real Hub: its YAML validator has the last word on the card
        try:
            DatasetCard(card).validate(repo_type="dataset")
        except ValueError as e:
            raise DatasetError(scrub(f"the Hub rejects the card of {repo}: {e}")) from None
        except Exception as e:  # noqa: BLE001 - network trouble: the upload itself will tell
            log.warning("could not validate the card with the Hub's API (%s); uploading anyway", type(e).__name__)
    try:
        exists = bool(api.repo_exists(repo, repo_type="dataset", token=token))
        remote = _remote_files(api, repo, token) if exists else {}
    except Exception as e:  # noqa: BLE001 - reported with the target, scrubbed of the token
        raise DatasetError(scrub(f"cannot read {tgt.text} on the Hub: {type(e).__name__}: {e}")) from None
    content = {p: r for p, r in remote.items() if p != ".gitattributes"}
    if content:
        problems, checked = _check_remote(files, remote)
        if not problems and set(content) <= {f.path for f in files}:
            result.update(status="unchanged", verified=checked)
            return
        if not overwrite:
            raise DatasetError(f"{tgt.text} already holds {len(content)} file(s) that differ from this dataset "
                               f"({', '.join(sorted(content)[:5])}{', ...' if len(content) > 5 else ''}); pass "
                               "overwrite=True (--overwrite) to replace them in one commit")
    if not exists:
        try:
            api.create_repo(repo, repo_type="dataset", private=private, exist_ok=True, token=token)
        except Exception as e:  # noqa: BLE001
            raise DatasetError(scrub(f"cannot create the dataset repo {repo}: {type(e).__name__}: {e}")) from None
        log.info("created dataset repo %s", repo)
    deletes = sorted(set(content) - {f.path for f in files})
    ops = [CommitOperationAdd(path_in_repo=f.path, path_or_fileobj=f.data if f.data is not None else str(f.source))
           for f in files]
    ops += [CommitOperationDelete(path_in_repo=p) for p in deletes]
    info_path = next(f for f in files if f.path == "meta/info.json")
    try:
        commit = api.create_commit(
            repo, operations=ops, repo_type="dataset", token=token,
            commit_message=f"d3nav: publish dataset {Path(result['dataset']).name} ({len(files)} files)",
            commit_description=f"meta/info.json sha256 {info_path.sha256}; {result['total_bytes']} bytes; "
                               + (f"replaces {len(content)} files" if content else "first upload"))
    except Exception as e:  # noqa: BLE001 - any failure: the commit was not applied
        log.debug("create_commit failed: %s", scrub(repr(e)))
        state = f"still holds its previous {len(content)} file(s)" if content else "holds no dataset files"
        raise DatasetError(scrub(
            f"upload to {tgt.text} failed: {type(e).__name__}: {e}. Nothing of this upload is visible: the Hub "
            f"applies a commit as a whole, so {repo} {state}. Run the same command again to retry")) from None
    try:
        after = _remote_files(api, repo, token, revision=getattr(commit, "oid", None))
    except Exception as e:  # noqa: BLE001
        raise DatasetError(scrub(f"uploaded to {tgt.text} (commit {getattr(commit, 'oid', '?')}) but cannot list it "
                                 f"to verify: {type(e).__name__}: {e}")) from None
    problems, checked = _check_remote(files, after, absent=deletes)
    if problems:
        raise DatasetError(f"uploaded to {tgt.text} (commit {getattr(commit, 'oid', '?')}) but verification "
                           "failed:\n  " + "\n  ".join(problems))
    result.update(status="uploaded", deleted=deletes, verified=checked,
                  commit={"oid": getattr(commit, "oid", None), "url": getattr(commit, "commit_url", None)})


# ================================================================ a local folder


def _listing(dest: Path) -> dict[str, Path]:
    return {p.relative_to(dest).as_posix(): p for p in sorted(dest.rglob("*")) if p.is_file()}


def _check_local(files: list[PlannedFile], folder: Path, exact: bool = True) -> list[str]:
    problems = []
    have = _listing(folder)
    for f in files:
        p = have.get(f.path)
        if p is None:
            problems.append(f"{folder / f.path}: missing")
        elif p.stat().st_size != f.size:
            problems.append(f"{p}: {p.stat().st_size} bytes, expected {f.size}")
        elif _sha256_file(p) != f.sha256:
            problems.append(f"{p}: sha256 differs from the source")
    if exact:
        extra = sorted(set(have) - {f.path for f in files})
        problems += [f"{folder / x}: not part of the dataset" for x in extra]
    return problems


def _publish_folder(dest: Path, files: list[PlannedFile], overwrite: bool, result: dict) -> None:
    old = False
    # overwrite replaces a d3nav dataset (a previous publish), never a file or a folder of
    # other things: a mistyped target must not delete someone's files
    if dest.is_symlink() or (dest.exists() and not dest.is_dir()):
        raise DatasetError(f"{dest} exists and is not a folder; refusing to replace it (choose another target)")
    elif dest.is_dir() and any(dest.iterdir()):
        if not _check_local(files, dest):
            result.update(status="unchanged", verified={"files": len(files), "sha256": len(files), "git_blob_id": 0})
            return
        if not (dest / INFO_FILE).is_file():
            raise DatasetError(f"{dest} is not empty and holds no d3nav dataset; refusing to replace it, even with "
                               "--overwrite (empty it yourself, or choose another target)")
        if not overwrite:
            raise DatasetError(f"{dest} already exists and holds other files; pass overwrite=True (--overwrite) "
                               "to replace it, or choose another target")
        old = True
    dest.parent.mkdir(parents=True, exist_ok=True)
    nonce = uuid.uuid4().hex[:8]
    tmp = dest.with_name(f".tmp-{dest.name}-{nonce}")
    done = 0
    try:
        tmp.mkdir()
        for f in files:
            out = tmp / f.path
            out.parent.mkdir(parents=True, exist_ok=True)
            if f.data is not None:
                out.write_bytes(f.data)
            else:
                shutil.copyfile(f.source, out)
            done += 1
        fsync_tree(tmp)
        problems = _check_local(files, tmp)
        if problems:
            raise DatasetError("the copy differs from the source: " + "; ".join(problems[:5]))
        replace_dir(tmp, dest, nonce)
    except Exception as e:
        shutil.rmtree(tmp, ignore_errors=True)
        state = "it still holds the previous content" if old else "it was not created"
        raise DatasetError(f"publishing to {dest} failed after {done} of {len(files)} files: {type(e).__name__}: "
                           f"{e}. Nothing partial was placed at {dest} ({state}); the temporary copy was removed. "
                           "Run the same command again to retry") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    problems = _check_local(files, dest)
    if problems:
        raise DatasetError(f"published to {dest} but verification failed:\n  " + "\n  ".join(problems))
    result.update(status="uploaded", verified={"files": len(files), "sha256": len(files), "git_blob_id": 0})


# ================================================================ other fsspec file systems


def _fs_listing(fs, path: str) -> dict[str, int]:
    if not fs.exists(path):
        return {}
    out = {}
    for p, d in fs.find(path, detail=True).items():
        if d.get("type", "file") == "file":
            rel = p[len(path.rstrip("/")):].lstrip("/")
            out[rel] = int(d.get("size") or 0)
    return out


def _fs_check(fs, path: str, files: list[PlannedFile]) -> list[str]:
    have = _fs_listing(fs, path)
    problems = []
    for f in files:
        if f.path not in have:
            problems.append(f"{path}/{f.path}: missing")
        elif have[f.path] != f.size:
            problems.append(f"{path}/{f.path}: {have[f.path]} bytes, expected {f.size}")
        elif hashlib.sha256(fs.cat_file(f"{path}/{f.path}")).hexdigest() != f.sha256:
            problems.append(f"{path}/{f.path}: sha256 differs from the source")
    problems += [f"{path}/{x}: not part of the dataset" for x in sorted(set(have) - {f.path for f in files})]
    return problems


def _publish_fsspec(url: str, files: list[PlannedFile], overwrite: bool, result: dict) -> None:
    import fsspec

    fs, path = fsspec.core.url_to_fs(url)
    path = path.rstrip("/")
    proto = url.split("://", 1)[0]
    shown = redact_url(url)
    existing = _fs_listing(fs, path)
    if existing:
        if not _fs_check(fs, path, files):
            result.update(status="unchanged", verified={"files": len(files), "sha256": len(files), "git_blob_id": 0})
            return
        if not overwrite:
            raise DatasetError(f"{shown} already holds {len(existing)} file(s); pass overwrite=True (--overwrite) to "
                               "replace them, or choose another target")
    parent, _, name = path.rpartition("/")
    nonce = uuid.uuid4().hex[:8]
    tmp = f"{parent}/.tmp-{name}-{nonce}"
    aside = f"{parent}/.old-{name}-{nonce}"
    done, moved = 0, []
    try:
        for f in files:
            target = f"{tmp}/{f.path}"
            fs.makedirs(target.rpartition("/")[0], exist_ok=True)
            if f.data is not None:
                fs.pipe_file(target, f.data)
            else:
                fs.put_file(str(f.source), target)
            done += 1
        problems = _fs_check(fs, tmp, files)
        if problems:
            raise DatasetError("the copy differs from the source: " + "; ".join(problems[:5]))
        if existing:
            fs.mv(path, aside, recursive=True)
        for f in files:  # LAST (meta/info.json, README.md) come at the end of the plan
            dst = f"{path}/{f.path}"
            fs.makedirs(dst.rpartition("/")[0], exist_ok=True)
            fs.mv(f"{tmp}/{f.path}", dst)
            moved.append(dst)
    except Exception as e:
        for dst in reversed(moved):
            try:
                fs.rm(dst)
            except Exception:  # noqa: BLE001 - best effort clean-up of a failed move
                pass
        if existing and fs.exists(aside):
            try:
                fs.mv(aside, path, recursive=True)
            except Exception:  # noqa: BLE001
                log.error("could not move the previous copy %s://%s back to %s", proto, aside, shown)
        try:
            fs.rm(tmp, recursive=True)
        except Exception:  # noqa: BLE001
            pass
        raise DatasetError(_hide(f"publishing to {shown} failed after {done} of {len(files)} files: "
                                 f"{type(e).__name__}: {e}. ", url) +
                           f"Nothing that reads as a dataset was placed at {shown} (meta/info.json and README.md are "
                           "moved last); run the same command again to retry") from e
    for p in (tmp, aside):
        try:
            if fs.exists(p):
                fs.rm(p, recursive=True)
        except Exception:  # noqa: BLE001
            log.warning("could not remove %s://%s", proto, p)
    problems = _fs_check(fs, path, files)
    if problems:
        raise DatasetError(_hide(f"published to {shown} but verification failed:\n  " + "\n  ".join(problems), url))
    result.update(status="uploaded", verified={"files": len(files), "sha256": len(files), "git_blob_id": 0})
