"""The package layout rule, read from the imports (AST): contracts at the bottom, the
algorithms in ``autolabel/`` and ``models/`` below the DAG.

``pipelines/contracts/`` (errors, schema and token ids, file helpers, camera and sensor
streams, classes) imports nothing else of the project. ``autolabel/`` and ``models/``
import each other and the packages in :data:`ALGORITHMS_MAY_IMPORT` (the contracts, the
dataset format, through which models read datasets, and ``pipelines.progress``, the one way
long work reports itself, which imports nothing of the project), never the engine, runner,
stages, manifest, cache or sources, not even through the dataset modules they use.
Function-level imports count too: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROJECT = ("autolabel", "models", "pipelines", "dataset_cards")

# The one written-down allowance: what the algorithm packages may import of pipelines/.
ALGORITHMS_MAY_IMPORT = ("pipelines.contracts", "pipelines.dataset", "pipelines.progress")


def project_files() -> list[Path]:
    return sorted(p for pkg in PROJECT for p in (REPO / pkg).rglob("*.py"))


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, imported module, names taken from it) of every import in ``path`` naming a project
    package; relative imports resolved against the file's package."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else module_name(path)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((node.lineno, mod, [a.name for a in node.names]))
    return [(ln, m, names) for ln, m, names in out if m.split(".")[0] in PROJECT]


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import in ``path`` that names a project package."""
    return [(ln, m) for ln, m, _names in _imports(path)]


def _explicit_graph() -> dict[str, set[str]]:
    """module -> project modules it names in an import: ``from pkg import submodule`` depends
    on the submodule, any other name on ``pkg`` itself (no implicit parent packages)."""
    files = {module_name(p): p for p in project_files()}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps = set()
        for _ln, m, names in _imports(path):
            subs = {f"{m}.{n}" for n in names} & files.keys()
            if m in files and (not names or len(subs) < len(names)):
                deps.add(m)
            deps |= subs
        graph[mod] = deps - {mod}
    return graph


def _within(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def test_contracts_import_nothing_else_of_the_project():
    bad = [f"{p.relative_to(REPO)}:{ln} imports {m}"
           for p in (REPO / "pipelines" / "contracts").rglob("*.py")
           for ln, m in imports_of(p) if not _within(m, "pipelines.contracts") and m != "pipelines"]
    assert not bad, "pipelines/contracts must stay at the bottom:\n" + "\n".join(bad)


def test_algorithms_import_only_contracts_of_the_dag():
    allowed = ("autolabel", "models", *ALGORITHMS_MAY_IMPORT)
    bad = [f"{p.relative_to(REPO)}:{ln} imports {m}"
           for pkg in ("autolabel", "models") for p in (REPO / pkg).rglob("*.py")
           for ln, m in imports_of(p) if not any(_within(m, a) for a in allowed)]
    assert not bad, ("autolabel/ and models/ may import only " + ", ".join(allowed) + ":\n" + "\n".join(bad))


def _graph() -> dict[str, set[str]]:
    """:func:`_explicit_graph` plus each module's parent packages, whose ``__init__`` runs first
    when it is imported."""
    graph = _explicit_graph()
    for mod, deps in graph.items():
        parts = mod.split(".")
        deps |= {".".join(parts[:i]) for i in range(1, len(parts))} & graph.keys()
    return graph


def test_nothing_the_algorithms_reach_is_dag():
    graph = _graph()
    allowed = ("autolabel", "models", "dataset_cards", *ALGORITHMS_MAY_IMPORT)
    bad = []
    for start in sorted(m for m in graph if m.split(".")[0] in ("autolabel", "models")):
        seen, todo, via = {start}, [start], {start: None}
        while todo:
            m = todo.pop()
            for d in sorted(graph[m]):
                if d not in seen:
                    seen.add(d)
                    via[d] = m
                    todo.append(d)
        for m in sorted(seen):
            if m != "pipelines" and not any(_within(m, a) for a in allowed):  # pipelines/__init__ is the version
                chain, x = [], m
                while x is not None:
                    chain.append(x)
                    x = via[x]
                bad.append(" <- ".join(chain))
    assert not bad, "autolabel/ and models/ reach the DAG through:\n" + "\n".join(sorted(set(bad)))


def test_no_import_circles_between_project_files():
    graph = _explicit_graph()
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in circles)


MAX_MODULE_LINES = 700


def test_no_project_module_over_700_lines():
    long = [f"{p.relative_to(REPO)}: {n} lines" for p in project_files()
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them by concern):\n" + "\n".join(long)
