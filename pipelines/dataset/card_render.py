"""The dataset card: ``README.md`` of a dataset folder, rendered from the build and checked.

:func:`render_card` fills ``dataset_cards/default.md`` (a :class:`string.Template`) from
the dataset's meta files (``meta/info.json``, ``meta/stats.json``,
``meta/recordings.parquet``, the shards' schemas and Parquet metadata) and the build
record (:mod:`pipelines.dataset.build_record`). The card has YAML front matter
(``license``, ``task_categories``, ``tags``, ``size_categories``, ``configs`` with
``data_files``, ``dataset_info`` with the features of every config from the shards'
Arrow schemas and each split's ``num_examples`` and ``num_bytes`` (uncompressed bytes
from the Parquet metadata)) and the prose sections of
:data:`pipelines.dataset.card_check.REQUIRED_SECTIONS`. ``datasets.load_dataset(DIR)``
reads the folder through ``configs`` and verifies ``num_examples`` against the rows it
reads. :func:`render_minimal_card` is the card the ``shards`` stage writes before the
build record exists.
"""

from __future__ import annotations

import json
import logging
import os
import uuid
from pathlib import Path

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.schema import SPLITS
from pipelines.dataset.build_record import build_record_json, dataset_root, load_build, read_json
from pipelines.dataset.card_check import check_card
from pipelines.dataset.card_sections import (
    config_info,
    count_of,
    duration_words,
    front_matter,
    importance_section,
    models_section,
    provenance_section,
    read_recordings,
    sources_section,
    stages_detail,
    stages_table,
)
from pipelines.dataset.card_structure import (
    features_section,
    files_section,
    licence_section,
    limitations_section,
    load_section,
    sequence_layout,
    splits_section,
    token_layout,
    windows_section,
)
from pipelines.dataset.layout import (
    BUILD_FILE,
    CARD_FILE,
    DATA_FOLDER,
    INFO_FILE,
    LABELS_FOLDER,
    STATS_FILE,
    split_glob,
)
from pipelines.dataset.licences import licences_for, source_citation, source_words

log = logging.getLogger(__name__)


def render_minimal_card(name: str, splits_with_rows: list[str], labels: bool, info: dict) -> str:
    """The minimal dataset card the ``shards`` stage writes: YAML front matter with ``configs`` so
    ``load_dataset(DIR)`` works (:func:`write_card` replaces it with the full card)."""
    import yaml

    configs = [{"config_name": "default", "default": True,
                "data_files": [{"split": s, "path": split_glob(DATA_FOLDER, s)} for s in splits_with_rows]}]
    if labels:
        configs.append({"config_name": "labels",
                        "data_files": [{"split": s, "path": split_glob(LABELS_FOLDER, s)} for s in splits_with_rows]})
    front = yaml.safe_dump({"configs": configs}, sort_keys=False)
    def n_of(n: int, what: str) -> str:
        return f"{n} {what}" + ("" if n == 1 else "s")

    counts = ", ".join(f"{s}: {n_of(info['splits'][s]['rows'], 'frame')} of "
                       f"{n_of(info['splits'][s]['recordings'], 'recording')}" for s in splits_with_rows)
    return (f"---\n{front}---\n\n# {name}\n\n"
            f"Frame rows at {info['fps']:g} Hz with T = {info['T']} image tokens (V_img = {info['V_img']}) and "
            f"ego trajectories as {info['N_waypoints']} waypoints over {info['horizon_s']:g} s, in metres and as "
            f"one of K = {info['K']} template tokens ({counts}). Schema, token ids and counts: "
            "`meta/info.json`; statistics: `meta/stats.json`; valid training windows: "
            "`meta/windows.parquet`.\n")


def card_title(info: dict) -> str:
    return f"D³Nav driving tokens and trajectories: {info.get('name') or 'dataset'}"


def render_card(dataset_dir: str | Path, manifest_path: str | Path | None = None, *, repo: str | None = None,
                licences: dict | None = None, hub: bool = False, build: dict | None = None,
                stage_words: dict[str, str] | None = None) -> str:
    """The card text of a dataset folder (see the module docstring).

    ``manifest_path``: the build's manifest (default: ``meta/build.json``, else the
    manifest found beside the dataset); or ``build``: a build record already loaded
    (:func:`card_record`). ``repo``: what the load snippet opens (a Hub repo id with
    ``hub=True``; default the dataset folder's absolute path). ``licences``:
    ``{source kind: licence}`` for sources without a fixed licence (``bdd``, ``video``)
    or to override one; default those stored in the build record. ``stage_words``:
    ``{stage name: Stage.description}`` (default: the descriptions of the loaded stage classes).
    """
    from dataset_cards import template

    root = dataset_root(dataset_dir)
    info = read_json(root / INFO_FILE, "dataset info")
    if build is None:
        build = load_build(root, manifest_path)
    stored = (build.get("card") or {}).get("licences") or {}
    declared = {**stored, **(licences or {})}
    try:
        stats = json.loads((root / STATS_FILE).read_text())
    except (OSError, ValueError):
        stats = {}
    recs = read_recordings(root)
    lic, per = licences_for([r["source"] for r in recs], declared)
    with_rows = [s for s in SPLITS if info["splits"].get(s, {}).get("rows")]
    if not with_rows:
        raise DatasetError(f"{root}: no split holds rows; there is nothing to describe")
    configs = {"default": config_info(root, DATA_FOLDER, with_rows)}
    lab = config_info(root, LABELS_FOLDER, with_rows) if (root / LABELS_FOLDER).is_dir() else None
    if lab is not None:
        configs["labels"] = lab
    title = card_title(info)
    n_rows, n_rec = int(info.get("total_rows", 0)), int(info.get("total_recordings", 0))
    dur = sum(float(r["duration_s"]) for r in recs)
    sources = sorted({r["source"] for r in recs})
    split_words = ", ".join(f"{s} {count_of(info['splits'][s]['rows'], 'frame')} of "
                            f"{count_of(info['splits'][s]['recordings'], 'recording')}" for s in with_rows)
    code = info.get("code_version") or build.get("code") or {}
    code_words = f"d3nav {code.get('d3nav')}, git commit `{code.get('git_commit')}`" + \
        (" with uncommitted changes" if code.get("git_dirty") else "")
    tools = build.get("tools") or {}
    tool_words = ", ".join(f"{k} {v}" for k, v in sorted(tools.items()) if v) or "not recorded"
    labels_sentence = ("The `labels` config adds per-frame 128x256 depth, semantic and importance maps as PNG "
                       "bytes (for training tokenizers and for inspection)." if lab is not None else
                       "This build has no `labels` config (no per-frame depth, semantic or importance maps).")
    src_cites = "\n".join(f"\nThe {s} recordings: {source_citation(s)}" for s in sources if source_citation(s))
    values = {
        "front_matter": front_matter(info, recs, lic, configs, title),
        "title": title,
        "summary": (f"{count_of(n_rows, 'frame')} ({duration_words(dur)} of driving) from {count_of(n_rec, 'recording')} "
                    f"({', '.join(sources)}); {split_words}. Dataset id `{info.get('dataset_id')}`, config hash "
                    f"`{info.get('config_hash')}`, format version {info.get('format_version')}."),
        "what_it_is": ("A driving dataset in the format of the **Bengaluru embeddings and trajectory dataset** "
                       f"of D³Nav, built by the d3nav toolkit from {'; '.join(source_words(s, s) for s in sources)}."),
        "fps": f"{float(info['fps']):g}", "tokens_per_frame": str(info["T"]),
        "waypoints": str(info["N_waypoints"]), "horizon_s": f"{float(info['horizon_s']):g}", "k": str(info["K"]),
        "labels_sentence": labels_sentence,
        "sources_section": sources_section(recs, per, float(info["fps"])),
        "code_version": code_words, "tool_versions": tool_words,
        "stages_table": stages_table(build, stage_words), "stages_detail": stages_detail(build, stage_words),
        "models_section": models_section(info, build),
        "importance_section": importance_section(info, build),
        "provenance_section": provenance_section(info, build, recs),
        "files_section": files_section(root, len(record_bytes(build_record_json(build, declared)))),
        "features_section": features_section(info, "default", configs["default"]["columns"]),
        "labels_features_section": ("\n### Label rows (config `labels`)\n\n"
                                    + features_section(info, "labels", lab["columns"]) + "\n")
                                   if lab is not None else "",
        "token_layout": token_layout(info), "sequence_layout": sequence_layout(info),
        "splits_section": splits_section(info), "windows_section": windows_section(info),
        "load_section": load_section(repo or str(root.absolute()), hub, info, lab is not None),
        "intended_extra": ("- Training depth, segmentation or importance predictors on the `labels` config "
                           "(auto-labels: see their provenance).\n" if lab is not None else ""),
        "limitations_section": limitations_section(info, build, recs, stats),
        "licence_section": licence_section(lic, per),
        "source_citations": src_cites,
    }
    return template("default").substitute(values)


def _atomic_write(path: Path, data: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.write_text(data, encoding="utf-8")
    os.replace(tmp, path)


def card_record(dataset_dir: str | Path, manifest_path: str | Path | None = None,
                licences: dict | None = None) -> dict:
    """The build record to render a card from and to store as ``meta/build.json``.

    :func:`load_build` of the manifest (or of the stored ``meta/build.json``), its
    deterministic part (:func:`build_record_json`), with the declared ``licences``
    merged over those stored before.
    """
    root = dataset_root(dataset_dir)
    build = load_build(root, manifest_path)
    stored = {}
    if (root / BUILD_FILE).is_file():
        try:
            stored = json.loads((root / BUILD_FILE).read_text()).get("card", {}).get("licences", {})
        except json.JSONDecodeError:
            stored = {}
    stored = {**stored, **((build.get("card") or {}).get("licences") or {})}
    return build_record_json(build, {**stored, **(licences or {})})


def record_bytes(record: dict) -> bytes:
    """``meta/build.json`` as written (canonical JSON, so the same record gives the same bytes)."""
    return (json.dumps(record, indent=1, sort_keys=True) + "\n").encode("utf-8")


def write_card(dataset_dir: str | Path, manifest_path: str | Path | None = None, *, licences: dict | None = None,
               repo: str | None = None, stage_words: dict[str, str] | None = None) -> Path:
    """Render the card into ``<dataset>/README.md`` (and ``meta/build.json``); returns the card's path.

    ``manifest_path``: the build's manifest (default: the stored ``meta/build.json``,
    else the manifest found beside the dataset). Refuses the build cache's own copy
    (``cache/shards/<key>/dataset``: cache entries never change) and a card that fails
    :func:`check_card`. ``stage_words``: as for :func:`render_card`.
    """
    root = dataset_root(dataset_dir)
    from pipelines.cache import RESULT_FILE

    if (root.parent / RESULT_FILE).is_file():
        raise DatasetError(f"{root} is the build cache's copy of the dataset, which never changes; write the "
                           "card into the exported dataset (build.output, default <workdir>/dataset)")
    record = card_record(root, manifest_path, licences)
    _atomic_write(root / BUILD_FILE, record_bytes(record).decode("utf-8"))
    text = render_card(root, repo=repo, build=record, stage_words=stage_words)
    problems = check_card(text, root)
    if problems:
        raise DatasetError(f"the card rendered for {root} fails its checks:\n  " + "\n  ".join(problems))
    _atomic_write(root / CARD_FILE, text)
    log.info("dataset card: %s", root / CARD_FILE)
    return root / CARD_FILE
