"""Where a benchmark record comes from, and whether the code it measured has changed since.

A record carries the commit it ran on (``commit``, 40 hex) and whether the tree had
uncommitted changes to tracked files then (``dirty``). A group lists the modules it
measures (``register(..., sources=...)``); the files a group depends on are those
modules, the group's own bench module, and every ``autolabel/`` and ``models/`` module
they import (followed through the imports, function-level ones included, read from the
source with :mod:`ast`).
A record is *stale* when any of those files differs between its commit and the working
tree, or when its commit is not in this repository's history.

The result files themselves (``tests/bench/results.json`` / ``RESULTS.md``) are outputs,
not code: changing them does not make a tree dirty.
"""

from __future__ import annotations

import ast
import subprocess
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
# the project's own top-level packages: imports of anything else are third-party
PROJECT_PACKAGES = ("autolabel", "models", "pipelines", "dataset_cards", "tests")
# imports are followed into the algorithm packages only: the DAG's engine, sources and
# stages (pipelines/) and test helpers count where a group lists them. Following them too
# would make every group depend on nearly every file (the sources import each other).
FOLLOWED = ("autolabel", "models")
OUTPUTS = ("tests/bench/results.json", "tests/bench/RESULTS.md")


class ProvenanceError(RuntimeError):
    """git is unavailable or the repository cannot be read."""


def _git(*args: str, repo: Path = REPO) -> str:
    try:
        r = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=False)
    except FileNotFoundError as e:
        raise ProvenanceError("git is not installed: benchmark records need the commit they ran on") from e
    if r.returncode != 0:
        raise ProvenanceError(f"`git {' '.join(args)}` in {repo} failed: {r.stderr.strip()}")
    return r.stdout


def head_commit(repo: Path = REPO) -> str:
    """The 40-hex commit checked out in ``repo``."""
    return _git("rev-parse", "HEAD", repo=repo).strip()


def dirty_files(repo: Path = REPO) -> list[str]:
    """Tracked files with uncommitted changes (staged or not), the result files excepted."""
    out = _git("status", "--porcelain", "--untracked-files=no", repo=repo)
    files = [line[3:].split(" -> ")[-1].strip() for line in out.splitlines() if line.strip()]
    return [f for f in files if f not in OUTPUTS]


def is_dirty(repo: Path = REPO) -> bool:
    return bool(dirty_files(repo))


def commit_known(commit: str, repo: Path = REPO) -> bool:
    """True when ``commit`` is a commit of this repository."""
    r = subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=repo, capture_output=True)
    return r.returncode == 0


def changed_since(commit: str, files: list[str], repo: Path = REPO) -> list[str]:
    """Those of ``files`` (repo-relative) that differ between ``commit`` and the working tree."""
    if not files:
        return []
    out = _git("diff", "--name-only", commit, "--", *files, repo=repo)
    return sorted(set(out.split()))


def module_file(name: str, repo: Path = REPO) -> Path | None:
    """The file of project module ``name`` (dotted), None when it is not the project's."""
    if name.split(".")[0] not in PROJECT_PACKAGES:
        return None
    base = repo.joinpath(*name.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _imports(path: Path, repo: Path) -> set[Path]:
    """Project files ``path`` imports (any depth in the file, relative imports resolved),
    with the ``__init__.py`` of every package on the way."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(repo).with_suffix("")
    package = rel.parts[:-1]  # the package a relative import starts from (for __init__ too)
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1] if node.level > 1 else package
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    out: set[Path] = set()
    for n in names:
        parts = n.split(".")
        for i in range(1, len(parts) + 1):
            f = module_file(".".join(parts[:i]), repo)
            if f is not None:
                out.add(f)
    return out


@cache
def _closure(roots: tuple[str, ...], repo: Path) -> tuple[str, ...]:
    todo: list[Path] = []
    for r in roots:
        p = repo / r
        if p.is_dir():
            todo += sorted(p.rglob("*.py"))
        elif p.is_file():
            todo.append(p)
        else:
            raise ProvenanceError(f"benchmark source {r} does not exist in {repo}")
    seen: set[Path] = set()
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        if f.suffix == ".py":
            todo += [g for g in _imports(f, repo)
                     if g not in seen and g.relative_to(repo).parts[0] in FOLLOWED]
    return tuple(sorted(str(p.relative_to(repo)) for p in seen))


def dependency_files(roots: list[str] | tuple[str, ...], repo: Path = REPO) -> list[str]:
    """Repo-relative files ``roots`` (files or folders) are made of, with everything they import."""
    return list(_closure(tuple(roots), repo))


def staleness(commit: str | None, files: list[str], repo: Path = REPO) -> str | None:
    """Why a record made at ``commit`` no longer describes the code in ``files`` (None: it does)."""
    if not commit:
        return "no commit recorded"
    if not commit_known(commit, repo):
        return f"commit {commit[:10]} is not in this repository's history"
    changed = changed_since(commit, files, repo)
    if changed:
        more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
        return f"changed since {commit[:10]}: {', '.join(changed[:3])}{more}"
    return None


def code_fingerprint(group: str, repo: Path = REPO) -> str:
    """sha256 (hex, 16 digits) of the contents of every file ``group`` depends on.

    A benchmark that caches a trained model between runs keys or tags it with this, so a
    refresh after a code change trains afresh instead of reusing a model the old code
    made (the record would carry the new commit yet measure the old code)."""
    import hashlib

    from tests.bench.harness import GROUPS

    h = hashlib.sha256()
    for f in dependency_files(GROUPS[group].sources, repo):
        h.update(f.encode() + b"\0" + (repo / f).read_bytes() + b"\0")
    return h.hexdigest()[:16]
