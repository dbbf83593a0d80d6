"""The offline check of a card (``huggingface_hub.DatasetCard.validate`` needs the Hub's web
API): the card parses with ``huggingface_hub.DatasetCard``; required fields exist with the
right types; configs match the files; split sizes and features match the shards; every
required section has content; no placeholder text; the load snippet parses; the citation
names the paper and its authors.
"""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.licence import LICENCE_ID_RE
from pipelines.contracts.schema import SPLITS
from pipelines.dataset.build_record import dataset_root
from pipelines.dataset.card_sections import SIZE_BINS, config_info
from pipelines.dataset.layout import INFO_FILE

REQUIRED_SECTIONS = (
    "Dataset summary", "How it was made", "Dataset structure", "How to load", "Intended uses",
    "Limitations and biases", "Licence", "Citation",
)
PLACEHOLDERS = (
    r"\[More Information Needed\]", r"\bTODO\b", r"\bTBD\b", r"\bFIXME\b", r"\bXXX\b", r"lorem ipsum",
    r"\{\{", r"\}\}", r"\*\*\*", r"<fill", r"\bplaceholder\b", r"\bN/A\b",
)
CITATION_AUTHORS = ("Aditya NG", "Dhruval PB", "Jehan Shalabi", "Shubhankar Jape", "Xueji Wang", "Zubin Jacob")
PAPER_TITLE = "Data-Driven Driving Agents for Autonomous Vehicles in Unstructured Traffic"
HF_TASK_CATEGORIES = frozenset({
    "robotics", "time-series-forecasting", "depth-estimation", "image-segmentation", "image-to-image",
    "video-classification", "reinforcement-learning", "image-feature-extraction", "other",
})


def _front_and_body(text: str) -> tuple[dict | None, str, str | None]:
    import yaml

    if not text.startswith("---\n"):
        return None, text, "the card does not start with YAML front matter (---)"
    end = text.find("\n---\n", 4)
    if end < 0:
        return None, text, "the YAML front matter is not closed by a --- line"
    try:
        front = yaml.safe_load(text[4:end])
    except yaml.YAMLError as e:
        return None, text, f"the YAML front matter does not parse: {e}"
    if not isinstance(front, dict):
        return None, text, "the YAML front matter is not a mapping"
    return front, text[end + 5:], None


def sections(body: str) -> dict[str, str]:
    """``{H2 heading: its text}`` of a card body (code blocks are not headings)."""
    out: dict[str, list[str]] = {}
    cur = None
    fence = False
    for line in body.splitlines():
        if line.startswith("```"):
            fence = not fence
        if not fence and line.startswith("## "):
            cur = line[3:].strip()
            out[cur] = []
        elif cur is not None:
            out[cur].append(line)
    return {k: "\n".join(v).strip() for k, v in out.items()}


def load_snippet(text: str) -> str:
    """The Python code block of the card's "How to load" section."""
    _front, body, _err = _front_and_body(text)
    sec = sections(body).get("How to load", "")
    m = re.search(r"```python\n(.*?)\n```", sec, re.S)
    if not m:
        raise DatasetError("the card's 'How to load' section has no ```python block")
    return m.group(1)


def check_card(text: str, dataset_dir: str | Path | None = None, for_publish: bool = False) -> list[str]:
    """Offline checks of a rendered card; the problems found (empty: the card is fine).

    With ``dataset_dir``: the configs' data_files must match its shards, the split sizes
    and features its meta and schemas. ``for_publish``: the licence must be declared.
    """
    from huggingface_hub import DatasetCard

    problems: list[str] = []
    front, body, err = _front_and_body(text)
    if err:
        return [err]
    try:
        DatasetCard(text, ignore_metadata_errors=False)
    except Exception as e:  # noqa: BLE001 - any parse failure is the problem reported
        problems.append(f"huggingface_hub.DatasetCard cannot parse the card: {type(e).__name__}: {e}")

    def need(key: str, typ, nonempty: bool = True):
        v = front.get(key)
        if not isinstance(v, typ) or (nonempty and not v):
            problems.append(f"front matter: '{key}' must be a non-empty {typ.__name__}, got {v!r}")
            return None
        return v

    lic = need("license", str)
    if lic is not None:
        if not LICENCE_ID_RE.match(lic):
            problems.append(f"front matter: license {lic!r} is not a Hugging Face licence id")
        if lic == "other" and not front.get("license_name"):
            problems.append("front matter: license 'other' needs license_name")
        if for_publish and lic == "unknown":
            problems.append("front matter: license 'unknown': declare the licence of the builder's own recordings "
                            "(licences={'bdd': ID} / --license bdd=ID) before publishing")
    need("pretty_name", str)
    tasks = need("task_categories", list)
    for t in tasks or []:
        if t not in HF_TASK_CATEGORIES:
            problems.append(f"front matter: task category {t!r} is not one of {sorted(HF_TASK_CATEGORIES)}")
    tags = need("tags", list)
    if tags is not None and not all(isinstance(t, str) and t for t in tags):
        problems.append("front matter: tags must be non-empty strings")
    sizes = need("size_categories", list)
    if sizes is not None and not all(s in {b for _, b in SIZE_BINS} | {"n>1B"} for s in sizes):
        problems.append(f"front matter: size_categories {sizes} are not Hugging Face size bins")
    configs = need("configs", list) or []
    names = []
    for c in configs:
        if not isinstance(c, dict) or not isinstance(c.get("config_name"), str):
            problems.append(f"front matter: config {c!r} has no config_name")
            continue
        names.append(c["config_name"])
        df = c.get("data_files")
        if not isinstance(df, list) or not df:
            problems.append(f"front matter: config '{c['config_name']}' has no data_files list")
            continue
        for item in df:
            if not (isinstance(item, dict) and item.get("split") in SPLITS and isinstance(item.get("path"), str)):
                problems.append(f"front matter: config '{c['config_name']}' data_files entry {item!r} needs a "
                                f"split in {list(SPLITS)} and a path")
    if configs and "default" not in names:
        problems.append("front matter: no 'default' config")
    infos = need("dataset_info", list) or []
    by_cfg = {}
    for d in infos:
        if not isinstance(d, dict):
            problems.append(f"front matter: dataset_info entry {d!r} is not a mapping")
            continue
        name = d.get("config_name", "default")
        by_cfg[name] = d
        feats = d.get("features")
        if not isinstance(feats, list) or not feats or not all(isinstance(f, dict) and "name" in f and
                                                              ("dtype" in f or "list" in f) for f in feats):
            problems.append(f"front matter: dataset_info '{name}' features must be a list of {{name, dtype | list}}")
        spl = d.get("splits")
        if not isinstance(spl, list) or not spl or not all(
                isinstance(s, dict) and s.get("name") in SPLITS and isinstance(s.get("num_examples"), int) and
                isinstance(s.get("num_bytes"), int) and s["num_examples"] >= 0 for s in spl):
            problems.append(f"front matter: dataset_info '{name}' splits must list name, num_examples and "
                            "num_bytes (integers)")
    for n in names:
        if n not in by_cfg:
            problems.append(f"front matter: config '{n}' has no dataset_info entry")

    # ---- against the dataset folder
    if dataset_dir is not None:
        import fnmatch

        root = dataset_root(dataset_dir)
        info = json.loads((root / INFO_FILE).read_text())
        files = sorted(str(p.relative_to(root)) for p in root.rglob("*.parquet"))
        for c in configs:
            for item in c.get("data_files") or []:
                if isinstance(item, dict) and isinstance(item.get("path"), str) and \
                        not fnmatch.filter(files, item["path"]):
                    problems.append(f"front matter: config '{c.get('config_name')}' split {item.get('split')}: "
                                    f"path {item['path']!r} matches no file in {root}")
        with_rows = [s for s in SPLITS if info["splits"].get(s, {}).get("rows")]
        for name, d in by_cfg.items():
            got = {s.get("name"): s.get("num_examples") for s in d.get("splits") or [] if isinstance(s, dict)}
            want = {s: int(info["splits"][s]["rows"]) for s in with_rows}
            if got != want:
                problems.append(f"front matter: dataset_info '{name}' split sizes {got}, meta/info.json has {want}")
            folder = "data" if name == "default" else "labels"
            cinfo = config_info(root, folder, with_rows) if (root / folder).is_dir() else None
            if cinfo is None:
                problems.append(f"front matter: dataset_info '{name}' describes {folder}/, which holds no shards")
            elif [f.get("name") for f in d.get("features") or []] != cinfo["columns"]:
                problems.append(f"front matter: dataset_info '{name}' features "
                                f"{[f.get('name') for f in d.get('features') or []]} differ from the shards' "
                                f"columns {cinfo['columns']}")

    # ---- prose
    secs = sections(body)
    for s in REQUIRED_SECTIONS:
        if s not in secs:
            problems.append(f"section '## {s}' is missing")
        elif len(re.sub(r"\s+", " ", secs[s])) < 40:
            problems.append(f"section '## {s}' is empty or a stub: {secs[s]!r}")
    # sub-sections must have content too
    fence = False
    lines = body.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("```"):
            fence = not fence
        if fence or not line.startswith("#"):
            continue
        nxt = next((x for x in lines[i + 1:] if x.strip()), "")
        level = len(line) - len(line.lstrip("#"))
        if nxt.startswith("#") and len(nxt) - len(nxt.lstrip("#")) <= level:
            problems.append(f"heading {line.strip()!r} has no content")
    for pat in PLACEHOLDERS:
        m = re.search(pat, text, re.I if pat == "lorem ipsum" else 0)
        if m:
            ctx = text[max(0, m.start() - 40): m.end() + 40].replace("\n", " ")
            problems.append(f"placeholder text {m.group(0)!r} in the card: ...{ctx}...")
    try:
        from dataset_cards import fields

        for f in fields():
            if re.search(r"\$\{" + f + r"\}|\$" + f + r"\b", text):
                problems.append(f"template field ${f} was not filled")
    except ImportError:  # pragma: no cover - dataset_cards is part of the distribution
        pass
    try:
        ast.parse(load_snippet(text))
    except (DatasetError, SyntaxError) as e:
        problems.append(f"load snippet: {e}")
    cite = secs.get("Citation", "")
    if PAPER_TITLE not in cite or "BMVC" not in cite or not all(a in cite for a in CITATION_AUTHORS):
        problems.append("section 'Citation' does not cite the D³Nav paper (BMVC 2024) with all its authors")
    return problems


