"""``d3nav report DIR``: one self-contained HTML page about a built dataset.

The page (every image inlined as a base64 PNG, no external resource) shows

- split sizes (recordings, frames, shards, windows);
- for a few sample frames (one per split first, each in the middle of its valid
  trajectories): the 128x256 frame, depth, segmentation, importance map, the
  tokenizer's reconstruction of the frame's tokens, the future path projected into the
  frame, and a bird's-eye view of the past, future and template paths;
- the image-token histogram (code usage, perplexity) and the trajectory-template
  histograms per split, with the templates drawn from above;
- per-stage timings, counts and metrics from the build's manifest, and the warnings.

The dataset does not store RGB frames or labels at full rate: the page takes them from
the build's cache (:mod:`pipelines.report_data` gathers them). The reconstruction uses
:mod:`models.vqvae` when it imports and the tokenizer checkpoint of the manifest is in
the cache (verified by sha256). Whatever is missing is said on the page, panel by
panel, instead of failing.

Projection of a path (:func:`project_path`): waypoints (x forward, y left, metres, on
the road: z = 0 in the ego frame, whose origin is on the road below the camera) are
mapped to the camera by the inverse of :func:`autolabel.scale.body_from_camera` (camera
height and pitch of ``meta/recordings.parquet``), then to 128x256 pixels with that
recording's intrinsics and distortion (``cv2.projectPoints``).

:func:`screenshot` renders the page in headless Chromium (Debian's ``chromium``) to a
PNG, for checking that it displays.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import os
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import DatasetError
from pipelines.contracts.schema import SPLITS
from pipelines.dataset.build_record import find_manifest, load_build
from pipelines.dataset.layout import INFO_FILE
from pipelines.report_data import (
    BuildOutputs,
    TokenDecoder,
    array_row,
    decode_png,
    fixed_column,
    frame_position,
    histograms,
    labels_row,
    pick_samples,
)
from pipelines.stages.depth import DEPTH_FILE
from pipelines.stages.importance import IMPORTANCE_FILE
from pipelines.stages.ingest import FRAMES_FILE
from pipelines.stages.segmentation import SEMANTIC_FILE

log = logging.getLogger(__name__)

# display colours of the d3nav classes (Cityscapes-like), index = class id
CLASS_COLOURS = np.array([
    (0, 0, 0), (128, 64, 128), (244, 35, 232), (70, 70, 70), (107, 142, 35),
    (153, 153, 153), (0, 0, 142), (119, 11, 32), (220, 20, 60), (70, 130, 180),
], np.uint8)
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars")


# ================================================================ geometry


def project_path(xy: np.ndarray, K: np.ndarray, dist, height_m: float, pitch_rad: float,
                 min_depth_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Road points of the ego frame → pixels.

    ``xy``: (N, 2) metres (x forward, y left) on the road (z = 0); ``K``: 3x3
    intrinsics of the image; ``dist``: OpenCV distortion (k1, k2, p1, p2, k3) or None;
    camera ``height_m`` above the road and ``pitch_rad`` (positive = looking down).
    Returns ``(uv (N, 2) float64 pixels, in_front (N,) bool)`` where ``in_front`` means
    at least ``min_depth_m`` ahead of the camera (other rows of ``uv`` are NaN).
    """
    import cv2

    from autolabel.scale import body_from_camera

    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    T_cb = np.linalg.inv(body_from_camera(float(height_m), float(pitch_rad)))
    pts_b = np.c_[xy, np.zeros(len(xy))]
    pts_c = pts_b @ T_cb[:3, :3].T + T_cb[:3, 3]
    front = pts_c[:, 2] >= min_depth_m
    uv = np.full((len(xy), 2), np.nan)
    if front.any():
        d = np.zeros(5) if dist is None else np.asarray(dist, np.float64).reshape(-1)
        proj, _ = cv2.projectPoints(pts_c[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                    np.asarray(K, np.float64), d)
        uv[front] = proj.reshape(-1, 2)
    return uv, front


def intrinsics(rec: dict) -> tuple[np.ndarray, np.ndarray]:
    """(K 3x3, dist (5,)) of a ``meta/recordings.parquet`` row (the 128x256 frames)."""
    K = np.array([[rec["fx"], 0.0, rec["cx"]], [0.0, rec["fy"], rec["cy"]], [0.0, 0.0, 1.0]])
    dist = np.asarray(rec.get("dist") or [0.0] * 5, np.float64)
    return K, dist


# ================================================================ pictures


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _missing(ax, text: str) -> None:
    import textwrap

    ax.set_facecolor("#dddddd")
    ax.text(0.5, 0.5, "\n".join(textwrap.wrap(text, 30)), ha="center", va="center", fontsize=8, color="#333333",
            transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])


def _sample_figure(s: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(17, 5.6), dpi=72)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    a = axes[0]
    if s["frame"] is not None:
        a[0].imshow(s["frame"])
    else:
        _missing(a[0], s["notes"]["frame"])
    a[0].set_title("frame (128x256)", fontsize=9)
    if s["depth"] is not None:
        d = np.ma.masked_where(~(s["depth"] > 0), s["depth"])
        vmax = float(np.percentile(s["depth"][s["depth"] > 0], 98)) if (s["depth"] > 0).any() else 1.0
        cmap = matplotlib.colormaps["turbo"].with_extremes(bad="black")
        im = a[1].imshow(d, cmap=cmap, vmin=0, vmax=max(vmax, 1e-3))
        fig.colorbar(im, ax=a[1], fraction=0.025, pad=0.01).set_label("m", fontsize=8)
    else:
        _missing(a[1], s["notes"]["depth"])
    a[1].set_title("depth", fontsize=9)
    if s["semantic"] is not None:
        a[2].imshow(CLASS_COLOURS[np.clip(s["semantic"], 0, len(CLASS_COLOURS) - 1)])
    else:
        _missing(a[2], s["notes"]["semantic"])
    a[2].set_title("segmentation", fontsize=9)
    if s["importance"] is not None:
        im = a[3].imshow(s["importance"], cmap="inferno", vmin=0, vmax=1)
        fig.colorbar(im, ax=a[3], fraction=0.025, pad=0.01)
    else:
        _missing(a[3], s["notes"]["importance"])
    a[3].set_title("importance", fontsize=9)
    b = axes[1]
    if s["recon"] is not None:
        b[0].imshow(s["recon"])
    else:
        _missing(b[0], s["notes"]["recon"])
    b[0].set_title("tokenizer reconstruction", fontsize=9)
    canvas = s["frame"] if s["frame"] is not None else np.full((128, 256, 3), 200, np.uint8)
    b[1].imshow(canvas)
    drew = False
    for key, colour, style, label in (("future_uv", "lime", "-", "future path"),
                                      ("template_uv", "orange", "--", "future template")):
        uv = s.get(key)
        if uv is not None and np.isfinite(uv).any():
            ok = np.isfinite(uv).all(1)
            b[1].plot(uv[ok, 0], uv[ok, 1], style, color=colour, lw=2, marker="o", ms=3, label=label)
            drew = True
    b[1].set_xlim(0, 255)
    b[1].set_ylim(127, 0)
    if drew:
        b[1].legend(fontsize=7, loc="upper right", framealpha=0.6)
    elif s["notes"].get("overlay"):
        b[1].text(128, 64, s["notes"]["overlay"], ha="center", va="center", fontsize=8, wrap=True)
    b[1].set_title("future path in the frame" + ("" if s["frame"] is not None else " (no frame)"), fontsize=9)
    gs = b[2].get_gridspec()
    b[2].remove()
    b[3].remove()
    bev = fig.add_subplot(gs[1, 2:])
    bev.set_aspect("equal")
    for key, colour, style, label in (("past", "tab:blue", "-", "past (causal)"),
                                      ("future", "green", "-", "future"),
                                      ("template", "orange", "--", "future template")):
        p = s.get(key)
        if p is not None:
            xy = np.r_[[[0.0, 0.0]], p] if key != "past" else np.r_[p, [[0.0, 0.0]]]
            bev.plot(xy[:, 0], xy[:, 1], style, color=colour, lw=2, marker="o", ms=3, label=label)
    bev.plot([0], [0], marker=">", color="k", ms=9, label="ego (t)")
    bev.set_xlabel("x forward (m)", fontsize=8)
    bev.set_ylabel("y left (m)", fontsize=8)
    lo, hi = bev.get_ylim()
    half = max(5.0, (hi - lo) / 2)
    bev.set_ylim((lo + hi) / 2 - half, (lo + hi) / 2 + half)
    bev.grid(alpha=0.3)
    bev.legend(fontsize=7, loc="upper left")
    bev.set_title("bird's-eye view (ego frame at t)", fontsize=9)
    fig.suptitle(s["title"], fontsize=10)
    return _png(fig)


def _token_figure(hist: np.ndarray) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(14, 3.4), dpi=72)
    a.bar(np.arange(len(hist)), hist, width=1.0, color="tab:blue")
    a.set_xlabel("image code id")
    a.set_ylabel("count")
    a.set_title("image-token histogram", fontsize=10)
    srt = np.sort(hist)[::-1]
    srt = srt[srt > 0]
    if len(srt):
        b.semilogy(np.arange(1, len(srt) + 1), srt, color="tab:blue")
    b.set_xlabel("rank")
    b.set_ylabel("count (log)")
    b.set_title("codes by frequency", fontsize=10)
    return _png(fig)


def _template_figure(counts: dict[str, dict[str, np.ndarray]], templates: np.ndarray | None,
                     train_count: np.ndarray | None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(14, 3.8), dpi=72, gridspec_kw={"width_ratios": [2.2, 1]})
    splits = [s for s in SPLITS if s in counts]
    k = max((len(v) for c in counts.values() for v in c.values()), default=0)
    width = 0.8 / max(2 * len(splits), 1)
    i = 0
    for s in splits:
        for kind in ("future", "past"):
            h = counts[s][kind]
            a.bar(np.arange(k) + (i - len(splits)) * width, h / max(h.sum(), 1), width=width,
                  label=f"{s} {kind}")
            i += 1
    a.set_xlabel("template id")
    a.set_ylabel("fraction of valid paths")
    a.set_title("trajectory-template histograms", fontsize=10)
    a.legend(fontsize=7, ncol=3)
    if templates is not None and len(templates):
        xy = templates.reshape(len(templates), -1, 2)
        c = np.asarray(train_count if train_count is not None else np.ones(len(xy)), np.float64)
        cmap = matplotlib.colormaps["viridis"]
        norm = c / max(c.max(), 1)
        for t, v in zip(xy, norm, strict=True):
            b.plot(np.r_[0, t[:, 0]], np.r_[0, t[:, 1]], color=cmap(v), lw=1)
        b.set_aspect("equal", adjustable="datalim")
        b.set_xlabel("x forward (m)")
        b.set_ylabel("y left (m)")
        b.set_title("templates (colour: train count)", fontsize=10)
    else:
        _missing(b, "meta/trajectory_templates.parquet could not be read")
    return _png(fig)


def _bar_figure(labels: list[str], values: list[float], xlabel: str, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 0.35 * len(labels) + 1.2), dpi=72)
    ax.barh(np.arange(len(labels)), values, color="tab:green")
    ax.set_yticks(np.arange(len(labels)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=10)
    return _png(fig)


# ================================================================ the page


def _esc(x) -> str:
    return html.escape(str(x))


def _html_table(headers: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{_esc(alt)}" src="data:image/png;base64,{b64}">'


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


CSS = """
body { font-family: sans-serif; margin: 24px; color: #222; max-width: 1400px; }
h1 { font-size: 22px; } h2 { font-size: 18px; border-bottom: 1px solid #ccc; padding-bottom: 4px; }
table { border-collapse: collapse; font-size: 12px; margin: 8px 0; }
td, th { border: 1px solid #ccc; padding: 3px 6px; text-align: left; vertical-align: top; }
th { background: #f0f0f0; } img { max-width: 100%; display: block; margin: 6px 0; }
.note { background: #fff6d6; border-left: 4px solid #e0b000; padding: 6px 10px; font-size: 13px; }
.small { font-size: 12px; color: #555; }
"""


def _resolve_input(dir: Path, manifest) -> tuple[Path, Path | None]:
    """(dataset folder, manifest) from a dataset folder or a workdir."""
    d = Path(dir)
    if (d / INFO_FILE).is_file():
        return d, (Path(manifest) if manifest else None)
    m = Path(manifest) if manifest else d / "manifest.json"
    if not m.is_file() and (d / "dataset" / INFO_FILE).is_file():
        return d / "dataset", None
    if not m.is_file():
        raise DatasetError(f"{d}: neither a dataset folder (meta/info.json) nor a workdir (manifest.json)")
    mf = json.loads(m.read_text())
    cfg = mf.get("config", {}).get("build", {})
    cands = [Path(cfg["output"])] if cfg.get("output") else []
    cands.append(Path(cfg.get("workdir") or d) / "dataset")
    key = next((r["key"] for s in mf.get("stages", []) if s["name"] == "shards" for r in s["runs"]), None)
    if key:
        cands.append(Path(cfg.get("workdir") or d) / "cache" / "shards" / key / "dataset")
    for c in cands:
        if not c.is_absolute():
            c = d / c
        if (c / INFO_FILE).is_file():
            return c, m
    where = list(dict.fromkeys(str(c if c.is_absolute() else d / c) for c in cands))
    raise DatasetError(f"{m}: the build's dataset is not at {' or '.join(where)}")


def report(dir: str | Path, out_html: str | Path | None = None, *, manifest: str | Path | None = None,
           samples: int = 3, max_token_rows: int = 200_000, scaling: str | Path | None = None) -> Path:
    """Write the report page of a dataset (or of a workdir's latest build); returns its path.

    ``out_html`` default: ``<workdir>/report.html`` when the build's workdir is known,
    else ``<dataset>-report.html`` beside the dataset folder (never inside it, so it is
    not published with it). ``samples``: how many frames to show; ``max_token_rows``:
    rows read for the image-token histogram. ``scaling``: a world-model data-scaling
    result (:mod:`models.scaling`'s ``scaling.json``) to show; by default the one of
    ``<dataset>/../scaling/`` when it exists and was measured on this dataset.
    """
    import pyarrow.parquet as pq

    from pipelines.contracts.schema import require_readable_parquet

    root, manifest = _resolve_input(Path(dir), manifest)
    info = json.loads((root / INFO_FILE).read_text())
    require_readable_parquet(sorted((root / "meta").glob("*.parquet")) + sorted((root / "data").glob("*.parquet"))
                             + sorted((root / "labels").glob("*.parquet")))
    notes: list[str] = []
    build = None
    try:
        mpath = manifest or find_manifest(root)
        build = load_build(root, mpath) if mpath else load_build(root)
        if mpath is None:
            notes.append("no manifest of this build was found beside the dataset: the stage timings are not "
                         f"available (the page uses {build.get('source')})")
    except DatasetError as e:
        notes.append(f"no build record: {e}; frames, labels, reconstructions and timings cannot be shown")
    outputs = BuildOutputs(build, notes)
    recs = {r["recording_id"]: r for r in pq.read_table(root / "meta" / "recordings.parquet").to_pylist()}
    tt = pq.read_table(root / "meta" / "trajectory_templates.parquet")
    n_wp = int(info["N_waypoints"])
    templates = fixed_column(tt.column("path"), 2 * n_wp, np.float32) if tt.num_rows else None
    train_count = tt.column("train_count").to_numpy() if "train_count" in tt.column_names else None
    decoder = TokenDecoder(outputs, info, build)

    # ---- samples
    sample_html = []
    for smp in pick_samples(root, samples):
        sample_html.append(_sample_block(root, smp, recs, outputs, decoder, templates, n_wp))

    # ---- histograms
    img_hist, tmpl_counts, hist_rows = histograms(root, info, max_token_rows)
    used = int((img_hist > 0).sum())
    p = img_hist[img_hist > 0] / max(img_hist.sum(), 1)
    perplexity = float(np.exp(-(p * np.log(p)).sum())) if len(p) else 0.0

    # ---- splits
    split_rows = [[s, info["splits"][s].get("recordings", 0), info["splits"][s].get("rows", 0),
                   info["splits"][s].get("shards", 0), info["splits"][s].get("windows", 0),
                   info["splits"][s].get("frames_in_windows", 0)] for s in SPLITS if s in info["splits"]]

    # ---- stages
    stage_rows, labels, totals = [], [], []
    if build is not None:
        for st in build.get("stages", []):
            runs = st["runs"]
            dur = [float(r["duration_s"]) for r in runs if r.get("duration_s") is not None]
            status = {}
            for r in runs:
                status[r.get("status") or "recorded"] = status.get(r.get("status") or "recorded", 0) + 1
            metrics: dict[str, list[float]] = {}
            for r in runs:
                for k, v in (r.get("metrics") or {}).items():
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        metrics.setdefault(k, []).append(float(v))
            mtext = ", ".join(f"{k} = {_fmt(sum(v) / len(v))}" for k, v in sorted(metrics.items())) or "-"
            counts: dict[str, float] = {}
            for r in runs:
                for k, v in (r.get("counts") or {}).items():
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        counts[k] = counts.get(k, 0) + v
            ctext = ", ".join(f"{k} = {_fmt(v)}" for k, v in sorted(counts.items())) or "-"
            stage_rows.append([st["name"], st.get("scope"), len(runs),
                               ", ".join(f"{k} {v}" for k, v in sorted(status.items())),
                               f"{sum(dur):.2f}" if dur else "not recorded",
                               f"{max(dur):.2f}" if dur else "-", ctext, mtext])
            if dur:
                labels.append(st["name"])
                totals.append(sum(dur))
    warnings = list(info.get("warnings") or [])
    if build is not None:
        warnings += [f"{st['name']}[{r.get('recording') or 'global'}]: {w}" for st in build.get("stages", [])
                     for r in st["runs"] for w in (r.get("warnings") or []) if w not in info.get("warnings", [])]

    # ---- assemble
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_esc(info.get('name'))} report</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>d3nav dataset report: {_esc(info.get('name'))}</h1>",
             f"<p class='small'>dataset {_esc(root)}; id {_esc(info.get('dataset_id'))}; "
             f"{info.get('total_rows')} frames of {info.get('total_recordings')} recordings at {info.get('fps')} Hz; "
             f"T = {info.get('T')}, V_img = {info.get('V_img')}, K = {info.get('K')}; build record: "
             f"{_esc(build.get('source') if build else 'none')}"
             + (f"; built {_esc(build.get('created_utc'))}" if build and build.get("created_utc") else "") + "</p>"]
    if notes:
        parts.append("<div class='note'><b>Not shown or partial:</b><ul>"
                     + "".join(f"<li>{_esc(n)}</li>" for n in notes) + "</ul></div>")
    parts.append("<h2>Splits</h2>" + _html_table(["split", "recordings", "frames", "shards", "windows",
                                                   "frames in windows"], split_rows))
    parts.append("<h2>Sample frames</h2>" + ("".join(sample_html) or "<p class='note'>no frames</p>"))
    parts.append("<h2>Image tokens</h2>"
                 f"<p>{hist_rows} frames read: {used} of {info['V_img']} codes used, perplexity {perplexity:.1f}.</p>"
                 + _img(_token_figure(img_hist), "image-token histogram"))
    parts.append("<h2>Trajectory templates</h2>" + _img(_template_figure(tmpl_counts, templates, train_count),
                                                        "template histograms"))
    parts.append("<h2>Stages</h2>")
    if stage_rows:
        parts.append(_html_table(["stage", "scope", "runs", "status", "total s", "max s", "counts (sum)",
                                  "metrics (mean over runs)"], stage_rows))
        if totals:
            parts.append(_img(_bar_figure(labels, totals, "seconds (this build's runs; cached runs count 0)",
                                          "time per stage"), "stage timings"))
    else:
        parts.append("<p class='note'>no manifest: per-stage timings and metrics are not available</p>")
    scaling_html = _scaling_section(root, scaling)
    if scaling_html:
        parts.append(scaling_html)
    parts.append("<h2>Warnings</h2>" + ("<ul>" + "".join(f"<li>{_esc(w)}</li>" for w in warnings) + "</ul>"
                                        if warnings else "<p>none</p>"))
    parts.append("</body></html>")
    page = "\n".join(parts)

    if out_html is None:
        out_html = (outputs.workdir / "report.html") if outputs.workdir else \
            root.parent / f"{root.name}-report.html"
    out = Path(out_html)
    if root.absolute() in out.absolute().parents:
        raise DatasetError(f"{out}: the report must not be written inside the dataset folder {root} (it would be "
                           "published with it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    log.info("report: %s (%d bytes)", out, len(page))
    return out


def _scaling_section(root: Path, scaling: str | Path | None) -> str | None:
    """The world model's data-scaling curve on this dataset (figure and table), or None."""
    path = Path(scaling) if scaling else root.parent / "scaling" / "scaling.json"
    if not path.is_file():
        if scaling:
            raise DatasetError(f"{path}: no such scaling result (d3nav scaling-curve writes scaling.json)")
        return None
    res = json.loads(path.read_text())
    if scaling is None and Path(res.get("data_dir", "")).resolve() != root.resolve():
        return None  # another dataset's curve
    from models.scaling import plot_curve

    rows = [[r["recordings"], r["frames"], f"{r['budget_s']:.0f}", _fmt(r["dtw_m"]), _fmt(r["accuracy"]),
             _fmt(r["traj_ce"]), _fmt(r["image_ce"]), _fmt(r["past_table_dtw_m"]),
             _fmt(min(r["cv_dtw_m"], r["ctrv_dtw_m"]))] for r in sorted(res["rows"], key=lambda r: r["recordings"])]
    return ("<h2>World model: data scaling</h2>"
            f"<p class='small'>{_esc(path)}: the same recipe trained on nested shares of the "
            f"{res['train_recordings']} training recordings, the same budget per frame, each scored on the test "
            f"split.</p>" + _img(_png(plot_curve(res)), "data-scaling curve")
            + _html_table(["training recordings", "frames", "budget s", "test DTW m", "top-1 accuracy",
                           "trajectory CE", "image CE", "past-token table DTW m", "best physics DTW m"], rows))


def _sample_block(root: Path, smp: dict, recs: dict, outputs: BuildOutputs, decoder: TokenDecoder,
                  templates: np.ndarray | None, n_wp: int) -> str:
    rid, fi, row, split = smp["recording_id"], smp["frame_index"], smp["row"], smp["split"]
    notes: dict[str, str] = {}
    s: dict = {"notes": notes, "frame": None, "depth": None, "semantic": None, "importance": None, "recon": None}
    fdir = outputs.get("frames", rid)
    k = frame_position(fdir, fi) if fdir is not None else None
    if fdir is None:
        notes["frame"] = "no frames output of this recording in the cache"
    elif k is None:
        notes["frame"] = f"frame {fi} is not in {fdir / 'index.parquet'}"
    else:
        s["frame"] = array_row(fdir / FRAMES_FILE, k, (128, 256, 3))
        if s["frame"] is None:
            notes["frame"] = f"{fdir.parent.parent.name} wrote no frames.npy (RGB frames unavailable)"
    lab = None
    for key, out_name, fname, shape, col in (
            ("depth", "depth", DEPTH_FILE, (128, 256), "depth_png"),
            ("semantic", "segmentation", SEMANTIC_FILE, (128, 256), "semantic_png"),
            ("importance", "importance", IMPORTANCE_FILE, (128, 256), "importance_png")):
        d = outputs.get(out_name, rid)
        if d is not None and k is not None:
            a = array_row(d / fname, k, shape)
            if a is not None:
                s[key] = a.astype(np.float32) if key != "semantic" else a
                continue
        if lab is None:
            lab = labels_row(root, split, rid, fi) or {}
        img = decode_png(lab.get(col))
        if img is not None:
            s[key] = (img.astype(np.float32) / 1000.0 if key == "depth" else
                      img.astype(np.float32) / 255.0 if key == "importance" else img)
            continue
        notes[key] = f"no {out_name} output in the cache and no {col} in the dataset's labels config"
    s["recon"] = decoder(row["image_tokens"])
    if s["recon"] is None:
        notes["recon"] = decoder.note
    fut = np.asarray(row["traj_future"], np.float64).reshape(-1, 2)
    past = np.asarray(row["traj_past"], np.float64).reshape(-1, 2)
    s["future"] = fut if row["traj_future_valid"] else None
    s["past"] = past if row["traj_past_valid"] else None
    tok = int(row["traj_future_token"])
    s["template"] = templates[tok].reshape(-1, 2).astype(np.float64) if templates is not None and tok >= 0 else None
    rec = recs.get(rid) or {}
    h, pitch = rec.get("camera_height_m"), rec.get("camera_pitch_rad")
    if h is None or pitch is None or not np.isfinite(rec.get("fx", np.nan)):
        notes["overlay"] = "camera height, pitch or intrinsics unknown: no projection"
    else:
        K, dist = intrinsics(rec)
        for key in ("future", "template"):
            if s[key] is not None:
                s[f"{key}_uv"] = project_path(s[key], K, dist, h, pitch)[0]
        if s["future"] is None:
            notes["overlay"] = "no valid future path at this frame"
    s["title"] = (f"{split} / {rid} / frame {fi}: speed {row['speed_mps']:.1f} m/s, yaw rate "
                  f"{row['yaw_rate']:.3f} rad/s, future template {tok}, past template {int(row['traj_past_token'])}")
    b64 = _sample_figure(s)
    missing = "".join(f"<li>{_esc(k)}: {_esc(v)}</li>" for k, v in notes.items())
    return (f"<h3>{_esc(split)} / {_esc(rid)} / frame {fi}</h3>" + _img(b64, f"{rid} frame {fi}")
            + (f"<ul class='small'>{missing}</ul>" if missing else ""))


# ================================================================ rendering check


def find_chromium() -> str | None:
    """Path of a Chromium / Chrome executable on PATH, or None."""
    for name in CHROMIUM_NAMES:
        p = shutil.which(name)
        if p:
            return p
    return None


def screenshot(html_path: str | Path, png_path: str | Path, width: int = 1200, height: int = 3000,
               timeout_s: float = 120.0, chromium: str | None = None) -> Path:
    """Render ``html_path`` in headless Chromium to ``png_path`` (``width x height`` pixels)."""
    exe = chromium or find_chromium()
    if exe is None:
        raise DatasetError("no Chromium found (looked for " + ", ".join(CHROMIUM_NAMES) + "); on Debian: "
                           "apt-get install -y chromium")
    png = Path(png_path).absolute()
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(prefix="d3nav-chromium-") as profile:
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--screenshot={png}",
               f"--window-size={int(width)},{int(height)}", Path(html_path).absolute().as_uri()]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired as e:
            raise DatasetError(f"chromium did not finish the screenshot of {html_path} in {timeout_s:.0f} s") from e
    if not png.is_file():
        raise DatasetError(f"chromium wrote no screenshot of {html_path} (exit {proc.returncode}): "
                           f"{proc.stderr.strip()[-500:]}")
    return png
