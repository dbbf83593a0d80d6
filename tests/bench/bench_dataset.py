"""Dataset benchmarks: trajectory-template quality on held-out paths, reader throughput.

Templates (``dataset.template_ade_pct``, ``dataset.template_fde_p95_m``): K = 256
K-means templates fitted on the future and mirrored past paths of synthetic-world ego
drives (the world's kinematic-bicycle ego with turns, sharp turns, stops and speed
changes; its exact ground-truth motion from ``build_road`` + ``simulate_ego``, no
rendering and no odometry, so there is no pose noise in these paths) and measured on
the paths of drives with other seeds. The cruise speed varies per seed (4-14 m/s, the
world caps speeds at 15 m/s). Baseline, same run: a codebook of K random train paths.

Reader: a dataset built through the engine (the ``shards`` stage on the test stand-in
drives of ``tests/pipelines/test_dataset.py`` with T = 128, V_img = 1024, K = 256), every
train window of 6 + 6 frames one frame apart (1563 tokens) delivered in batches of 32 by
:class:`pipelines.dataset.reader.DatasetReader` as one trains with it, against a flat
uint16 memmap of the same tokens (nanoGPT style: the per-frame blocks ``BOS_FRAME, past
token, T image tokens`` as one (N, T + 2) uint16 file, the future tokens in memory),
windows gathered from it into the same int64 sequences by the same code
(``DatasetReader._assemble``, vectorised over the batch). Both files are written in this
run and read on every pass, so both are in the page cache; best of ``reps`` passes each,
interleaved.

- ``dataset.reader_ratio_vs_memmap`` (the headline): the reader with its default
  settings, i.e. no decoded-token cache, so every pass decodes the Parquet rows (a
  decoding thread ``prefetch`` pieces ahead, which only gains where a core is free); the
  note adds decoding inline (``prefetch=0``), whose ratio is bounded by memmap / (memmap
  + decoding);
- ``dataset.reader_cached_ratio_vs_memmap``: the same reader with its optional
  decoded-token cache (``cache_dir``), warm, i.e. its later passes memory-mapping the
  cache its first pass wrote; the cached windows are checked equal to the uncached ones;
  the note adds the cold first pass (decode + cache write) and a new reader's first pass
  over the warm cache (it checks the files' sha256);
- ``dataset.reader_vs_xs_model_ratio``: the default reader against one AdamW training
  step of the XS GPT (models/gpt.py: 6 layers x 384) on a batch of those windows, on
  this CPU.

Build (group ``dataset_build``, apart so that ``--only dataset`` stays short):
``dataset.build_fresh_s`` is ``d3nav build`` (the CLI, in a subprocess, as ``make
dataset`` runs it) of the default config ``pipelines/configs/default.yaml`` into an
empty temporary workdir and output; ``dataset.build_cached_ratio`` is the same command
run again, nothing changed, over the fresh build's time. Quick mode runs the default
config cut down to 2 recordings of 60 frames at 256x128 and a few tokenizer steps.
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.bench.harness import Figure, register

log = logging.getLogger(__name__)


def ego_paths(seeds, frames: int) -> np.ndarray:
    """Future and mirrored past paths (M, 16) of the synthetic world's ego on drives ``seeds``."""
    from autolabel.trajectory import mirror_past, trajectories
    from pipelines.sources.synthetic import world as W
    from pipelines.sources.synthetic.config import WorldConfig
    from pipelines.sources.synthetic.ego import simulate_ego
    from pipelines.sources.synthetic.road import build_road

    out = []
    for s in seeds:
        rng = np.random.default_rng([7, s])
        cfg = WorldConfig(seed=int(s), frames=frames, cruise_speed_mps=float(rng.uniform(4, 14)),
                          stops=int(rng.integers(0, 3)), sharp_turns=int(rng.integers(1, 4)))
        road = build_road(cfg, W.rng_for(cfg, W._ROAD))
        ego = simulate_ego(cfg, road, W.rng_for(cfg, W._EGO))
        t = np.asarray(cfg.frame_times_ms(), np.int64) * 1_000_000
        st = ego.state_at(t)
        body = np.tile(np.eye(4), (len(t), 1, 1))
        c, si = np.cos(st["psi"]), np.sin(st["psi"])
        body[:, 0, 0], body[:, 0, 1], body[:, 1, 0], body[:, 1, 1] = c, -si, si, c
        body[:, 0, 3], body[:, 1, 3] = st["x"], st["y"]
        fut, fv, past, pv = trajectories(body, body, t, np.ones(len(t), bool))
        out += [fut[fv], mirror_past(past[pv])]
    return np.concatenate(out)


def _template_figures(quick: bool) -> list[Figure]:
    from models.trajectory_quantizer import FitConfig, TrajectoryQuantizer, quantization_report

    k = 256
    n_train, n_held, frames = (6, 3, 600) if quick else (16, 6, 600)
    t0 = time.perf_counter()
    train = ego_paths(range(1, n_train + 1), frames)
    held = ego_paths(range(1000, 1000 + n_held), frames)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    q, rep = TrajectoryQuantizer.fit(train, FitConfig(k=k, seed=0))
    t_fit = time.perf_counter() - t0
    r = quantization_report(held, q.encode(held), q, 4.0)
    rnd = TrajectoryQuantizer(train[np.random.default_rng(0).choice(len(train), k, replace=False)])
    r0 = quantization_report(held, rnd.encode(held), rnd, 4.0)
    bins = "; ".join(f"{b}: n={v['n']}" + (f", ADE {v['ade_mean_m']:.2f} m" if v["n"] else "")
                     for b, v in r["by_speed"].items())
    note = (f"K={k} fitted ({rep.method}) on {len(train)} paths (>= 20·K = {20 * k}: "
            f"{len(train) >= 20 * k}) from {n_train} synthetic-world ego drives of {frames} frames "
            f"(exact kinematic-bicycle ego motion, not odometry); measured on {len(held)} held-out paths of "
            f"{n_held} other seeds; mean path length {r['mean_path_length_m']:.1f} m; ADE mean "
            f"{r['ade_mean_m']:.3f} m, p95 {r['ade_p95_m']:.3f} m; FDE mean {r['fde_mean_m']:.3f} m; DTW mean "
            f"{r['dtw_mean_m']:.2f} m; templates used {r['templates_used']}, perplexity {r['perplexity']:.0f}; "
            f"by speed: {bins}; paths {t_gen:.1f} s, fit {t_fit:.1f} s")
    return [
        Figure("dataset.template_ade_pct", r["ade_pct_of_length"], "% of mean path length",
               baselines={f"K={k} random train paths as templates": r0["ade_pct_of_length"]}, better="lower",
               target=5.0, target_op="<=", note=note),
        Figure("dataset.template_fde_p95_m", r["fde_p95_m"], "m",
               baselines={f"K={k} random train paths as templates": r0["fde_p95_m"]}, better="lower",
               note="held-out paths, see template_ade_pct"),
    ]


def _build_dataset(work: Path, quick: bool) -> Path:
    from pipelines.runner import build
    from tests.pipelines.test_dataset import dataset_config, dataset_pipeline

    n_rec, frames = (4, 300) if quick else (8, 600)
    seeds = range(1, n_rec + 3)
    ids = [f"synth-s{i:04d}" for i in seeds]
    p = dataset_pipeline()
    cfg = dataset_config(work, ["fake_tokenizer.T=128", "fake_tokenizer.V_img=1024", "trajectory_quantizer.k=256",
                                "fake_drive.gap_ids=[]"], p, frames=frames, seeds=seeds,
                         train=ids[:n_rec], val=ids[n_rec:n_rec + 1], test=ids[n_rec + 1:])
    report = build(p, cfg)
    if not report.ok:
        raise RuntimeError(f"dataset build failed: {[o.error for o in report.outcomes if o.status == 'failed']}")
    return report.output_dir("shards") / "dataset"


def _memmap_windows(ds: Path, reader, tmp: Path):
    """(iterate-all function, n windows): the same windows from a flat uint16 memmap."""
    import pyarrow.parquet as pq

    img, past, fut, rows = [], [], [], []
    offset = 0
    runs = reader.runs
    for f in reader.files:
        t = pq.read_table(f, columns=["recording_id", "frame_index", "image_tokens", "traj_past_token",
                                      "traj_future_token"])
        rid = np.asarray(t.column("recording_id").to_pylist(), dtype=object)
        fi = t.column("frame_index").to_numpy()
        img.append(t.column("image_tokens").combine_chunks().flatten().to_numpy().reshape(t.num_rows, -1))
        past.append(t.column("traj_past_token").to_numpy().astype(np.int64))
        fut.append(t.column("traj_future_token").to_numpy().astype(np.int64))
        for r in dict.fromkeys(rid):
            sel = np.flatnonzero(rid == r)
            for start, n in runs.get(r, []):
                r0 = offset + sel[np.searchsorted(fi[sel], start)]
                k = reader._starts(n)
                offs = np.arange(reader.n_frames) * reader.step
                rows.append(r0 + (np.arange(k) * reader.hop)[:, None] + offs[None, :])
        offset += t.num_rows
    # the frame blocks of the layout (BOS_FRAME, past token, T image tokens) as one flat uint16 file
    blocks = reader.frame_blocks(np.concatenate(img), np.concatenate(past)).astype(np.uint16)
    path = tmp / "tokens.bin"
    blocks.tofile(path)
    mm = np.memmap(path, dtype=np.uint16, mode="r", shape=blocks.shape)
    future = np.concatenate(fut)
    all_rows = np.concatenate(rows)

    def run(batch: int):
        s = 0
        for a in range(0, len(all_rows), batch):
            s += int(reader._assemble(mm, future, all_rows[a:a + batch])[:, -2].sum())
        return s

    return run, len(all_rows)


def _xs_windows_per_s(batch: np.ndarray, steps: int) -> tuple[float, str]:
    import torch
    import torch.nn.functional as F

    from models.gpt import GPT, GPTConfig

    torch.manual_seed(0)
    cfg = GPTConfig.from_size("XS", block_size=batch.shape[1])
    model = GPT(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    x = torch.from_numpy(batch)

    def step():
        logits = model(x[:, :-1])
        loss = F.cross_entropy(logits.flatten(0, 1), x[:, 1:].flatten())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    dt = (time.perf_counter() - t0) / steps
    return len(batch) / dt, (f"XS GPT ({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M params) training "
                             f"step on {len(batch)} windows of {batch.shape[1]} tokens: {dt:.2f} s on "
                             f"{torch.get_num_threads()} torch threads")


def _reader_figures(quick: bool) -> list[Figure]:
    from pipelines.dataset.reader import DatasetReader

    reps, bs = (3, 32) if quick else (10, 32)
    figs: list[Figure] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        ds = _build_dataset(tmp / "w", quick)
        t_build = time.perf_counter() - t0
        kw = dict(n_in=6, n_out=6, stride_s=0.1)
        reader = DatasetReader(ds, "train", **kw)  # no cache, a decoding thread (the defaults)
        inline = DatasetReader(ds, "train", prefetch=0, **kw)
        cache = tmp / "token_cache"
        cached = DatasetReader(ds, "train", cache_dir=cache, **kw)
        n = len(reader)
        mm_run, n_mm = _memmap_windows(ds, reader, tmp)
        if n_mm != n:
            raise RuntimeError(f"memmap baseline has {n_mm} windows, the reader {n}")
        t0 = time.perf_counter()
        got_cold = sum(len(b) for b, _ in cached.batches(bs))  # first pass: decode + write the cache
        t_cold = time.perf_counter() - t0
        cache_mb = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file()) / 2**20
        for (a, ma), (b, mb) in zip(cached.batches(bs), reader.batches(bs), strict=True):
            if not (np.array_equal(a, b) and ma.recording_id == mb.recording_id
                    and np.array_equal(ma.frame_index, mb.frame_index)):
                raise RuntimeError("the cached reader's windows differ from the uncached reader's")
        check_r = sum(int(b[:, -2].sum()) for b, _ in cached.batches(bs))
        if check_r != mm_run(bs):
            raise RuntimeError("memmap baseline and reader give different windows")
        t0 = time.perf_counter()
        got_fresh = sum(len(b) for b, _ in DatasetReader(ds, "train", cache_dir=cache, **kw).batches(bs))
        t_fresh = time.perf_counter() - t0
        t_cached, t_reader, t_inline, t_mm, t_dec = [], [], [], [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            got = sum(len(b) for b, _ in cached.batches(bs))
            t_cached.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            mm_run(bs)
            t_mm.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            got_reader = sum(len(b) for b, _ in reader.batches(bs))
            t_reader.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            for _rec in inline.recordings():
                pass
            t_dec.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            got_inline = sum(len(b) for b, _ in inline.batches(bs))
            t_inline.append(time.perf_counter() - t0)
        assert got == got_cold == got_fresh == got_reader == got_inline == n
        c_rate, m_rate = n / min(t_cached), n / min(t_mm)
        r_rate, i_rate = n / min(t_reader), n / min(t_inline)
        shards = json.loads((ds / "meta" / "info.json").read_text())["splits"]["train"]
        common = (f"{n} train windows (6+6 frames, stride 1 frame, {reader.block_size} tokens) of "
                  f"{shards['recordings']} recordings, {shards['rows']} rows in {shards['shards']} shard(s), "
                  f"batches of {bs}, best of {reps} interleaved passes; the memmap {m_rate:.0f} windows/s "
                  f"({1e3 * min(t_mm):.1f} ms per pass); both files written in this run and read every pass "
                  f"(page cache warm for both); load average {_load():.1f} on {_cpus()} cores; dataset built in "
                  f"{t_build:.1f} s")
        figs.append(Figure(
            "dataset.reader_ratio_vs_memmap", r_rate / m_rate, "x", target=0.5, target_op=">=",
            baseline_name="flat uint16 memmap of the same tokens, same assembly",
            note=f"the reader with its default settings (no decoded-token cache: every pass decodes the Parquet "
                 f"rows, a decoding thread {reader.prefetch} pieces ahead) {r_rate:.0f} windows/s "
                 f"({1e3 * min(t_reader):.1f} ms per pass); decoding inline (prefetch=0) {i_rate:.0f} windows/s "
                 f"({i_rate / m_rate:.2f}x); reading + decoding the Parquet rows alone takes "
                 f"{1e3 * min(t_dec):.1f} ms of the inline reader's {1e3 * min(t_inline):.1f} ms per pass "
                 f"({1e6 * min(t_dec) / shards['rows']:.2f} µs per frame: pyarrow's decoding of the fixed-size "
                 f"list of T uint16), so uncached and inline the ratio is bounded by memmap / (memmap + "
                 f"decoding); {common}"))
        figs.append(Figure(
            "dataset.reader_cached_ratio_vs_memmap", c_rate / m_rate, "x",
            baseline_name="flat uint16 memmap of the same tokens, same assembly",
            note=f"the reader with its optional decoded-token cache (cache_dir), warm: {c_rate:.0f} windows/s "
                 f"({1e3 * min(t_cached):.1f} ms per pass, memory-mapping the cache's {cache_mb:.1f} MB of .npy "
                 f"files); cold first pass (decode the Parquet rows + write the cache) {1e3 * t_cold:.1f} ms; a new "
                 f"reader's first pass over the warm cache (checks its sha256) {1e3 * t_fresh:.1f} ms; {common}"))
        try:
            batch = next(cached.batches(2 if quick else 8))[0]
            xs_rate, xs_note = _xs_windows_per_s(batch, 1 if quick else 2)
            figs.append(Figure(
                "dataset.reader_vs_xs_model_ratio", r_rate / xs_rate, "x", target=10.0, target_op=">=",
                baseline_name="XS world model training consumption",
                note=f"the reader with its default settings {r_rate:.0f} windows/s (with its warm decoded-token "
                     f"cache {c_rate:.0f}: {c_rate / xs_rate:.3g}x) vs XS model {xs_rate:.2f} windows/s; {xs_note}"))
        except Exception as e:  # noqa: BLE001 - models/gpt.py is another issue's; report, don't fail
            log.warning("XS world-model comparison skipped: %s", e)
    return figs


def _load() -> float:
    import os

    return os.getloadavg()[0]


def _cpus() -> int:
    import os

    return os.cpu_count() or 1


def _quick_build_overrides() -> list[str]:
    """The default config cut down to about a minute: 2 recordings of 60 frames at 256x128 (1 train,
    1 validation), the world's own depth instead of plane sweeping, 4 tokenizer steps, K = 8."""
    recs = [f"synthetic:seed={i},frames=60,width=256,height=128" for i in (1, 2)]
    return [f"recordings={json.dumps(recs)}", 'splits.train=["synth-s0001"]', 'splits.validation=["synth-s0002"]',
            "splits.test=[]", "splits.required=[train, validation]", "trajectory_quantizer.k=8",
            "tokenizer.train.steps=4", "tokenizer.train.warmup_steps=1", "depth.backend=source"]


def _timed_build(cmd: list[str], cwd: Path, log_path: Path) -> float:
    """Seconds ``cmd`` takes (a ``d3nav build``); its output goes to ``log_path``; error naming the log on failure."""
    import subprocess

    t0 = time.perf_counter()
    with open(log_path, "w") as logf:
        rc = subprocess.run(cmd, cwd=cwd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode
    dt = time.perf_counter() - t0
    if rc != 0:
        tail = log_path.read_text()[-2000:]
        raise RuntimeError(f"`{' '.join(cmd)}` exited with {rc} after {dt:.0f} s; its log ends:\n{tail}")
    return dt


def _build_figures(quick: bool) -> list[Figure]:
    import sys

    from pipelines.cli import default_config_path

    with tempfile.TemporaryDirectory(prefix="d3nav-bench-build-") as tmp:
        tmp = Path(tmp)
        sets = [f"build.workdir={tmp / 'work'}", f"build.output={tmp / 'dataset'}"]
        if quick:
            sets += _quick_build_overrides()
        cmd = [sys.executable, "-m", "pipelines.cli", "build", "--config", str(default_config_path()), "--quiet"]
        for o in sets:
            cmd += ["--set", o]
        load0 = _load()
        fresh = _timed_build(cmd, tmp, tmp / "fresh.log")
        load1 = _load()
        cached = _timed_build(cmd, tmp, tmp / "cached.log")
        load2 = _load()
        info = json.loads((tmp / "dataset" / "meta" / "info.json").read_text())
        # the CLI's summary table: "stage ran cached failed skipped time", one line per stage
        names = {s.name for s in _stages()}
        rows_ = [ln.split() for ln in (tmp / "cached.log").read_text().splitlines()]
        ran = [r[0] for r in rows_ if len(r) >= 2 and r[0] in names and r[1] != "0"]
    what = ("the default config cut down (2 recordings x 60 frames at 256x128, source depth, tokenizer 4 steps)"
            if quick else "the default config (pipelines/configs/default.yaml)")
    rows = {sp: v.get("rows") for sp, v in info.get("splits", {}).items()}
    loads = f"load average {load0:.1f} before, {load1:.1f} after the fresh build, {load2:.1f} after the cached one"
    note = (f"`d3nav build` (CLI subprocess) of {what} into an empty temporary workdir: fresh {fresh:.1f} s, "
            f"again with nothing changed {cached:.1f} s; rows per split {rows}; {loads}, on {_cpus()} cores"
            + ("" if not ran else f"; stages that ran again in the second build: {ran}"))
    return [
        Figure("dataset.build_fresh_s", fresh, "s", target=1200.0, target_op="<=", note=note),
        Figure("dataset.build_cached_ratio", cached / fresh, "x fresh build time", target=0.05, target_op="<=",
               note=f"second identical build {cached:.1f} s over the fresh {fresh:.1f} s; see build_fresh_s"),
    ]


def _task_statuses(workdir: Path) -> list[str]:
    """Status of every task of the last build in ``workdir`` (its manifest)."""
    m = json.loads((workdir / "manifest.json").read_text())
    return [r["status"] for st in m["stages"] for r in st["runs"]]


def _copied_tree_figures(quick: bool) -> list[Figure]:
    """``dataset.copied_tree_cached_fraction``: file-backed recordings (synthetic drives rendered
    to ``bdd`` folders) are built, copied elsewhere with ``cp -a`` (mtimes kept) and ``cp -r``
    (new mtimes), and built again from the copies under the same ids: the share of tasks that
    stayed cached (the smaller of the two). Reference: the same with ``build.fingerprint_mtime``
    (the old default), where ``cp -r`` changes every fingerprint."""
    import shutil
    import sys

    from pipelines.cli import default_config_path
    from pipelines.sources.spec import open_recording

    with tempfile.TemporaryDirectory(prefix="d3nav-bench-copy-") as tmp:
        tmp = Path(tmp)
        src = []
        for i in (1, 2):
            rec = open_recording(f"synthetic:seed={i},frames=60,width=256,height=128", cache_dir=tmp / "render")
            src.append(shutil.copytree(rec.root, tmp / "src" / f"drive{i}"))

        def build(folders: list[Path], work: Path, extra: list[str], log_name: str) -> tuple[float, list[str]]:
            recs = [f"bdd:{f}?id=drive{i}" for i, f in enumerate(folders, start=1)]
            sets = _quick_build_overrides() + [f"recordings={json.dumps(recs)}", 'splits.train=["drive1"]',
                                               'splits.validation=["drive2"]', f"build.workdir={work}",
                                               f"build.output={work / 'dataset'}", "build.workers=1", *extra]
            cmd = [sys.executable, "-m", "pipelines.cli", "build", "--config", str(default_config_path()),
                   "--quiet", "--overwrite"]
            for o in sets:
                cmd += ["--set", o]
            return _timed_build(cmd, tmp, tmp / log_name), _task_statuses(work)

        def copies(how: str):
            fn = shutil.copy2 if how == "cp -a" else shutil.copyfile  # copyfile: new mtimes, as plain cp -r
            return [shutil.copytree(f, tmp / how.replace(" ", "") / f.name, copy_function=fn) for f in src]

        def cached_share(statuses: list[str]) -> float:
            return statuses.count("cached") / len(statuses)

        fresh_s, first = build(src, tmp / "work", [], "fresh.log")
        shares, times = {}, {}
        for how in ("cp -r",) if quick else ("cp -a", "cp -r"):
            times[how], st = build(copies(how), tmp / "work", [], f"{how}.log")
            shares[how] = cached_share(st)
            shutil.rmtree(tmp / how.replace(" ", ""))
        ref = None
        if not quick:  # the old rule: mtimes in the fingerprint
            build(src, tmp / "work-mtime", ["build.fingerprint_mtime=true"], "mtime-fresh.log")
            _, st = build(copies("cp -r"), tmp / "work-mtime", ["build.fingerprint_mtime=true"], "mtime-cp-r.log")
            ref = cached_share(st)
    frac = min(shares.values())
    note = (f"2 synthetic drives of 60 frames at 256x128 rendered to bdd folders, built with the default "
            f"stages cut down as in the quick build ({len(first)} tasks, fresh {fresh_s:.0f} s), then built "
            f"again from copies under the same ids: "
            + ", ".join(f"{h}: {100 * s:.0f} % of the tasks cached ({times[h]:.0f} s)" for h, s in shares.items())
            + ("" if ref is None else f"; with build.fingerprint_mtime=true (the old default) a cp -r copy keeps "
                                      f"{100 * ref:.0f} % cached"))
    return [Figure("dataset.copied_tree_cached_fraction", frac, "fraction of tasks cached", target=1.0,
                   target_op=">=", baseline=ref, baseline_name=None if ref is None else
                   "the same copy with build.fingerprint_mtime=true (the old default, reference)", note=note)]


def _stages():
    from pipelines.stages import default_stages

    return default_stages()


@register("dataset", figures=["dataset.template_ade_pct", "dataset.template_fde_p95_m",
                              "dataset.reader_ratio_vs_memmap", "dataset.reader_cached_ratio_vs_memmap",
                              "dataset.reader_vs_xs_model_ratio"],
          sources=["models/trajectory_quantizer.py", "autolabel/trajectory.py", "pipelines/sources/synthetic",
                   "pipelines/dataset/reader.py", "pipelines/dataset/token_cache.py", "pipelines/dataset/layout.py",
                   "pipelines/dataset/writer.py", "pipelines/dataset/stats.py",
                   "pipelines/dataset/windows.py", "pipelines/dataset/labels.py", "pipelines/stages/shards.py",
                   "pipelines/stages/trajectory_quantizer.py", "pipelines/stages/trajectory_tokens.py",
                   "models/gpt.py",
                   "tests/pipelines/test_dataset.py"])
def bench_dataset(quick: bool) -> list[Figure]:
    return _template_figures(quick) + _reader_figures(quick)


@register("dataset_build", figures=["dataset.build_fresh_s", "dataset.build_cached_ratio",
                                    "dataset.copied_tree_cached_fraction"],
          sources=["pipelines"])  # a whole build: every stage, source and the engine
def bench_dataset_build(quick: bool) -> list[Figure]:
    return _build_figures(quick) + _copied_tree_figures(quick)
