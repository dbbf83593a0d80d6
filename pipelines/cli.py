"""The ``d3nav`` command line.

Examples::

    d3nav build                                   # the default synthetic build
    d3nav build --config my_drives.yaml --workers 2
    d3nav build --set ingest.fps=5 --only ingest
    d3nav plan                                    # what would run, what is cached
    d3nav show-config --set build.workers=1
    d3nav synth --out /tmp/world --seed 3 --frames 300 --preview

Heavy modules are imported inside the commands so ``--help`` stays fast.
"""

from __future__ import annotations

import logging
import sys
from importlib import resources
from pathlib import Path

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="d3nav: build the Bengaluru embeddings and trajectory dataset from driving video.",
    rich_markup_mode=None,
)
log = logging.getLogger("d3nav")

CONFIG_HELP = "Build config YAML (default: the packaged synthetic build, pipelines/configs/default.yaml)."
SET_HELP = "Dotted override KEY=VALUE, repeatable, e.g. --set build.workers=1 --set ingest.fps=5."


def default_config_path() -> Path:
    return Path(str(resources.files("pipelines") / "configs" / "default.yaml"))


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _load(config: Path | None, overrides: list[str], recordings: list[str]):
    from pipelines.config import load_config
    from pipelines.stages import default_pipeline

    pipeline = default_pipeline()
    cfg = load_config(config or default_config_path(), overrides, pipeline.config_classes())
    if recordings:
        import dataclasses

        from pipelines.config import RecordingEntry

        cfg = dataclasses.replace(cfg, recordings=tuple(RecordingEntry(spec=s) for s in recordings))
    return pipeline, cfg


# commands that hand their arguments to a module's own argparse CLI: --help (or --help-tool)
# prints that tool's options
PASSTHROUGH = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}


def _tool_args(ctx: typer.Context, prefix: list[str] | None = None) -> list[str]:
    args = ["--help" if a == "--help-tool" else a for a in ctx.args]
    return [*(prefix or []), *args]


def _fail(e: Exception) -> None:
    typer.echo(f"error: {e}", err=True)
    raise typer.Exit(code=2)


def _planned(specs: list[str], cfg, base_dir: Path):
    """``cfg`` with the recordings of ``d3nav build SPEC ...`` and splits planned for them
    (:mod:`pipelines.split_plan`); the plan's sentence is logged."""
    import dataclasses

    from pipelines.config import BuildConfig, RecordingEntry, SplitConfig
    from pipelines.sources.spec import open_recording, parse_spec
    from pipelines.split_plan import plan_splits, spec_of

    found = []
    for text in specs:
        spec = spec_of(text)
        rec = open_recording(spec, base_dir=base_dir, cache_dir=Path(cfg.build.workdir) / "sources")
        ts = rec.timestamps_ns
        found.append((spec, parse_spec(spec).id or rec.id, float(ts[-1] - ts[0]) / 1e9 if len(ts) else 0.0))
    horizon = getattr(cfg.stages.get("trajectories"), "horizon_s", 4.0)
    planned, how = plan_splits(found, horizon)
    logging.getLogger("d3nav").warning("splits: %s", how)
    by = {s: tuple(p.id for p in planned if p.split == s) for s in ("train", "validation", "test")}
    # the default config's name says "synthetic": a build of the user's own drives gets its own
    name = f"d3nav-{found[0][1]}" if cfg.build.name == BuildConfig().name else cfg.build.name
    return dataclasses.replace(
        cfg, build=dataclasses.replace(cfg.build, name=name),
        recordings=tuple(RecordingEntry(spec=p.spec) for p in planned),
        splits=SplitConfig(**by, required=("train",)))


@app.command()
def build(
    specs: list[str] = typer.Argument(None, help="Recording specs or video files to build without a config "
                                                 "(splits planned for them: whole recordings first, then time "
                                                 "blocks); e.g. d3nav build drive.mp4"),
    workdir: Path | None = typer.Option(None, "--workdir", help="Cache, manifests and the dataset go here "
                                                                "(build.workdir)."),
    config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    recording: list[str] = typer.Option([], "--recording", "-r", help="Recording spec (replaces the config's list), repeatable."),
    only: list[str] = typer.Option([], "--only", help="Run only this stage (its inputs must be built)."),
    from_: list[str] = typer.Option([], "--from", help="Run this stage and everything downstream."),
    force: list[str] = typer.Option([], "--force", help="Re-run this stage and everything downstream even if cached."),
    workers: int | None = typer.Option(None, "--workers", "-j", help="Processes for per-recording stages."),
    executor: str | None = typer.Option(None, "--executor", help="local (default) or ray."),
    ray_address: str | None = typer.Option(None, "--ray-address", help="Existing Ray cluster, e.g. auto or ray://head:10001."),
    keep_going: bool = typer.Option(False, "--keep-going", "-k", help="Continue with the other recordings when one fails."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace another dataset already at build.output."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
):
    """Run the stage DAG; cached stages are skipped.

    Example: d3nav build --config my_drives.yaml --workers 2 --keep-going

    Example: d3nav build drive.mp4 --workdir runs/drive   (no config: splits from time blocks)
    """
    _setup_logging(verbose)
    from pipelines.contracts.errors import D3navError
    from pipelines.runner import build as run_build

    try:
        if ray_address:
            set_ = [*set_, f"build.ray_address={ray_address}"]
        if workdir is not None:
            set_ = [*workdir_overrides(workdir), *set_]
        if specs and recording:
            raise typer.BadParameter("give recordings as arguments or with --recording, not both")
        pipeline, cfg = _load(config, set_, recording)
        if specs:
            cfg = _planned(specs, cfg, Path.cwd())
        report = run_build(pipeline, cfg, only=only, from_=from_, force=force, keep_going=keep_going,
                           progress=not quiet, workers=workers, executor=executor,
                           command=" ".join(["d3nav", *sys.argv[1:]]), overwrite=overwrite)
    except D3navError as e:
        _fail(e)
        return
    if report.exported and report.manifest_path:
        from pipelines.dataset.card_render import write_card

        try:
            write_card(report.exported, report.manifest_path,
                       stage_words={s.name: s.description for s in pipeline.stages})
        except D3navError as e:
            typer.echo(f"warning: dataset card not written: {e}", err=True)
    _summary(report)
    if not report.ok:
        raise typer.Exit(code=1)


def workdir_overrides(workdir: Path) -> list[str]:
    """``--workdir DIR``: the cache, manifests *and* the dataset go under DIR (a config's
    ``build.output`` would otherwise put the dataset of every workdir in the same folder);
    ``--set build.output=...`` after it still wins."""
    return [f"build.workdir={workdir}", f"build.output={Path(workdir) / 'dataset'}"]


def _summary(report) -> None:
    rows = {}
    for o in report.outcomes:
        r = rows.setdefault(o.task.stage, {"ran": 0, "cached": 0, "failed": 0, "skipped": 0, "s": 0.0})
        r[o.status] += 1
        r["s"] += o.duration_s
    typer.echo(f"{'stage':<22}{'ran':>6}{'cached':>8}{'failed':>8}{'skipped':>9}{'time s':>10}")
    for name, r in rows.items():
        typer.echo(f"{name:<22}{r['ran']:>6}{r['cached']:>8}{r['failed']:>8}{r['skipped']:>9}{r['s']:>10.1f}")
    typer.echo(f"total {report.duration_s:.1f} s; splits {report.registry.counts()}")
    for rid, err in report.failed_recordings.items():
        typer.echo(f"FAILED {rid}: {err}", err=True)
    if report.manifest_path:
        typer.echo(f"manifest: {report.manifest_path}")
    if report.exported:
        typer.echo(f"dataset: {report.exported}")


@app.command()
def plan(
    config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    recording: list[str] = typer.Option([], "--recording", "-r"),
    only: list[str] = typer.Option([], "--only"),
    from_: list[str] = typer.Option([], "--from"),
    force: list[str] = typer.Option([], "--force"),
):
    """Print the stages a build would run and which are cached.

    Example: d3nav plan --set ingest.fps=5
    """
    _setup_logging(False)
    from pipelines.contracts.errors import D3navError
    from pipelines.runner import plan as make_plan

    try:
        pipeline, cfg = _load(config, set_, recording)
        rows = make_plan(pipeline, cfg, only=only, from_=from_, force=force)
    except D3navError as e:
        _fail(e)
        return
    typer.echo(f"{'stage':<22}{'recording':<24}{'key':<26}status")
    for task, status in rows:
        typer.echo(f"{task.stage:<22}{task.recording or '-':<24}{task.key:<26}{status}")
    n_run = sum(1 for _, s in rows if s == "run")
    typer.echo(f"{n_run} to run, {len(rows) - n_run} cached")


@app.command("show-config")
def show_config(
    config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
):
    """Print the resolved config (defaults + file + overrides) as YAML.

    Example: d3nav show-config --set build.workers=1
    """
    from pipelines.config import dump_yaml
    from pipelines.contracts.errors import D3navError

    try:
        _pipeline, cfg = _load(config, set_, [])
    except D3navError as e:
        _fail(e)
        return
    typer.echo(dump_yaml(cfg), nl=False)


@app.command()
def validate(path: Path = typer.Argument(..., help="A built (or published) dataset folder.")):
    """Check a dataset: schema, token ranges, splits, counts, templates, windows. Exit 1 on problems.

    Example: d3nav validate work/dataset
    """
    from pipelines.dataset.validate import main as validate_main

    raise typer.Exit(code=validate_main([str(path)]))


@app.command()
def publish(
    path: Path = typer.Argument(..., help="A built dataset folder."),
    to: str = typer.Option(..., "--to", help="hf://datasets/OWNER/NAME, a folder, or an fsspec URL."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List what would be uploaded."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing target."),
    license_: list[str] = typer.Option([], "--license", help="SOURCE=LICENCE for sources without a known licence, e.g. bdd=cc-by-nc-4.0."),
    private: bool = typer.Option(False, "--private", help="Create a private Hub repo."),
):
    """Publish a validated dataset (token read from $HF_TOKEN, never echoed).

    Example: d3nav publish work/dataset --to hf://datasets/me/bengaluru-synthetic --dry-run
    """
    _setup_logging(False)
    from pipelines.contracts.errors import D3navError
    from pipelines.dataset.publish import format_result
    from pipelines.dataset.publish import publish as do_publish

    try:
        lic = {}
        for item in license_:
            k, _, v = item.partition("=")
            if not k or not v:
                raise D3navError(f"--license {item!r}: expected SOURCE=LICENCE, e.g. --license bdd=CC-BY-NC-4.0")
            lic[k] = v
        result = do_publish(path, to, dry_run=dry_run, overwrite=overwrite, licences=lic or None,
                            private=private or None)
    except (D3navError, ValueError) as e:
        _fail(e)
        return
    typer.echo(format_result(result))


@app.command()
def report(
    path: Path = typer.Argument(..., help="A dataset folder or the build's workdir."),
    out: Path | None = typer.Option(None, "--out", help="HTML file (default <workdir>/report.html)."),
    samples: int = typer.Option(3, "--samples", help="Sample frames shown."),
    screenshot_png: Path | None = typer.Option(None, "--screenshot", help="Also render the page to this PNG (headless Chromium)."),
    scaling: Path | None = typer.Option(None, "--scaling", help="A world-model scaling.json to show (default: "
                                        "<dataset>/../scaling/scaling.json when it is this dataset's)."),
):
    """One self-contained HTML page: frames, labels, reconstructions, paths, histograms, timings.

    Example: d3nav report work/dataset --screenshot work/report.png
    """
    _setup_logging(False)
    from pipelines.contracts.errors import D3navError
    from pipelines.report import report as make_report
    from pipelines.report import screenshot

    try:
        html = make_report(path, out, samples=samples, scaling=scaling)
        typer.echo(f"report: {html}")
        if screenshot_png:
            typer.echo(f"screenshot: {screenshot(html, screenshot_png)}")
    except D3navError as e:
        _fail(e)


def _stage_run(workdir: Path, stage: str, recording: str, output: str | None = None) -> tuple[Path, dict]:
    """A stage's output folder of the newest build that has it (:func:`pipelines.manifest.find_run`),
    and that build's manifest; a :class:`D3navError` when there is none."""
    from pipelines.contracts.errors import D3navError
    from pipelines.manifest import find_run

    try:
        run, m = find_run(workdir, stage, recording)
    except FileNotFoundError as e:
        raise D3navError(str(e)) from None
    return run / (output or stage), m


def _stage_dir(workdir: Path, stage: str, recording: str, output: str | None = None) -> Path:
    """The cache folder of one stage run's output, found through the build manifests."""
    return _stage_run(workdir, stage, recording, output)[0]


@app.command("eval-depth")
def eval_depth(
    recording: str = typer.Argument(..., help="Recording id of the build (e.g. synth-s0009)."),
    workdir: Path = typer.Option(Path("work"), "--workdir", help="The build's workdir."),
    max_depth: float = typer.Option(40.0, "--max-depth", help="Evaluate pixels up to this depth (m)."),
    median_scaling: bool = typer.Option(False, "--median-scaling"),
):
    """Depth metrics (AbsRel, SqRel, RMSE, RMSE-log, delta<1.25^i, edge F) of a build's depth labels.

    Example: d3nav eval-depth synth-s0009 --workdir work
    """
    import json

    from autolabel.depth.metrics import evaluate_recording
    from pipelines.contracts.errors import D3navError

    _setup_logging(False)
    try:
        depth_dir, m = _stage_run(workdir, "depth", recording)
        frames_dir = _stage_dir(workdir, "ingest", recording, "frames")
        spec = next((e["spec"] for e in m.get("registry", []) if e["id"] == recording), None)
        if spec is None:
            raise D3navError(f"recording {recording!r} is not in the registry of the build that made its depth")
        if not max_depth > 0:
            raise D3navError(f"--max-depth {max_depth}: expected a positive depth (m)")
        from pipelines.sources.spec import open_recording

        rec = open_recording(spec, cache_dir=Path(workdir) / "sources")
        typer.echo(json.dumps(evaluate_recording(depth_dir, frames_dir, rec, max_depth=max_depth,
                                                 median_scaling=median_scaling), indent=1, default=float))
    except D3navError as e:
        _fail(e)


@app.command("depth-cloud")
def depth_cloud(
    recording: str = typer.Argument(..., help="Recording id of the build."),
    frame: int = typer.Option(0, "--frame", help="Dataset frame index."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for the PLY / occupancy files."),
    workdir: Path = typer.Option(Path("work"), "--workdir"),
):
    """Coloured 3-D point cloud (PLY) of one frame's depth, and its semantic occupancy grid when segmented.

    Example: d3nav depth-cloud synth-s0001 --frame 40 --out work/cloud
    """
    from autolabel.depth.pointcloud import export_frame
    from pipelines.contracts.errors import D3navError

    try:
        depth_dir = _stage_dir(workdir, "depth", recording)
        frames_dir = _stage_dir(workdir, "ingest", recording, "frames")
        try:
            seg = _stage_dir(workdir, "segmentation", recording)
        except D3navError:
            seg = None
        for name, path in export_frame(depth_dir, frames_dir, frame, out, segmentation_dir=seg).items():
            typer.echo(f"{name}: {path}")
    except D3navError as e:
        _fail(e)


@app.command("train-tokenizer", context_settings=PASSTHROUGH)
def train_tokenizer(ctx: typer.Context):
    """Train / fine-tune the VQ-VAE frame tokenizer; all options of models.tokenizer_train (train).

    Example: d3nav train-tokenizer --help-tool   (or --help: the tool's own options)
    """
    _setup_logging(False)
    from models.tokenizer_train import main as tok_main

    raise typer.Exit(code=tok_main(_tool_args(ctx, ["train"])) or 0)


@app.command("eval-tokenizer", context_settings=PASSTHROUGH)
def eval_tokenizer(ctx: typer.Context):
    """RMSE, masked RMSE, a1/a2/a3, PSNR, codebook usage and perplexity of a tokenizer on held-out frames.

    Example: d3nav eval-tokenizer --help-tool   (or --help: the tool's own options)
    """
    _setup_logging(False)
    from models.tokenizer_train import main as tok_main

    raise typer.Exit(code=tok_main(_tool_args(ctx, ["eval"])) or 0)


@app.command("train-segmenter", context_settings=PASSTHROUGH)
def train_segmenter(ctx: typer.Context):
    """Train the Mask R-CNN + PointRend segmenter; all options of autolabel.segmentation.train.

    Examples: d3nav train-segmenter --camvid ../shared/data/camvid (real frames + the synthetic world);
    d3nav train-segmenter --out work/models/segmenter-synthetic.pt (synthetic only)
    """
    _setup_logging(False)
    from autolabel.segmentation.train import main as seg_main
    from pipelines.sources.camvid import camvid_specs
    from pipelines.sources.spec import open_recording

    raise typer.Exit(code=seg_main(_tool_args(ctx), open_recording, camvid_specs) or 0)


@app.command("eval-segmentation")
def eval_segmentation_cmd(
    recording: list[str] = typer.Argument(..., help="Recording specs with instance ground truth."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="Segmenter checkpoint (default: work/models/segmenter.pt from make segmenter, else work/models/segmenter-synthetic.pt from make segmenter-synthetic)."),
    sha256: str | None = typer.Option(None, "--sha256"),
    no_refine: bool = typer.Option(False, "--no-refine", help="Plain bilinear masks instead of PointRend."),
    max_frames: int | None = typer.Option(None, "--max-frames"),
):
    """Per-class pixel IoU, matched mask IoU and boundary F-score on recordings with ground truth.

    Example: d3nav eval-segmentation synthetic:seed=2001,frames=20 cityscapes:../shared/data/cityscapes_sample
    """
    import json

    from autolabel.segmentation.evaluate import eval_segmentation
    from pipelines.contracts.errors import D3navError
    from pipelines.sources.spec import open_recording

    _setup_logging(False)
    try:
        recs = [open_recording(s, cache_dir=Path("work") / "sources") for s in recording]
        res = eval_segmentation(recs, checkpoint=None if checkpoint is None else str(checkpoint),
                                sha256=sha256, refine=not no_refine, max_frames=max_frames)
    except D3navError as e:
        _fail(e)
        return
    typer.echo(json.dumps(res, indent=1, default=float))


@app.command("train-gpt", context_settings=PASSTHROUGH)
def train_gpt(ctx: typer.Context):
    """Train the GPT world model on a dataset (or commaVQ tokens); all options of models.gpt_train.

    Example: d3nav train-gpt --data work/dataset --out work/gpt --size XS

    Example: d3nav train-gpt --commavq ../shared/data/commavq/tokens.npy --out work/gpt-commavq
    """
    _setup_logging(False)
    from models.gpt_train import main as gpt_main

    raise typer.Exit(code=gpt_main(_tool_args(ctx)) or 0)


@app.command("eval-gpt", context_settings=PASSTHROUGH)
def eval_gpt(ctx: typer.Context):
    """Evaluate a GPT checkpoint on a dataset split (test by default); options: python -m models.gpt_eval --help.

    Trajectory macro F1 / DTW against the most-frequent template and constant-velocity /
    yaw-rate extrapolation, next-frame PSNR against copying the last frame, CE, frames/s.

    Example: d3nav eval-gpt --ckpt work/gpt-synth/finetune/best.pt --data work/dataset

    Example: d3nav eval-gpt --ckpt CKPT --data DIR --tokenizer tok.pt --figure fig4.png --out metrics.json
    """
    _setup_logging(False)
    from models.gpt_eval import main as eval_main
    from pipelines.manifest import dataset_tokenizer

    raise typer.Exit(code=eval_main(_tool_args(ctx), find_tokenizer=dataset_tokenizer) or 0)


@app.command("paper-tables", context_settings=PASSTHROUGH)
def paper_tables(ctx: typer.Context):
    """The paper's Tables 1-3 measured on a dataset's test split; options: d3nav paper-tables --help-tool.

    Example: d3nav paper-tables --data work/world-model/dataset --gpt work/world-model/gpt --out work/paper-tables
    """
    _setup_logging(False)
    from models.paper_tables import main as tables_main
    from pipelines.manifest import dataset_tokenizer

    raise typer.Exit(code=tables_main(_tool_args(ctx), find_tokenizer=dataset_tokenizer) or 0)


@app.command("scaling-curve", context_settings=PASSTHROUGH)
def scaling_curve(ctx: typer.Context):
    """The world model's data-scaling curve: the same recipe on 1/8, 1/4, 1/2 and all training recordings
    (same budget per frame), each scored on the test split; options: d3nav scaling-curve --help-tool.

    Example: d3nav scaling-curve --data work/world-model/dataset --out work/world-model/scaling --full-budget 3600
    """
    _setup_logging(False)
    from models.scaling import main as scaling_main

    raise typer.Exit(code=scaling_main(_tool_args(ctx)) or 0)


@app.command()
def sources():
    """List the recording sources and their spec syntax."""
    from pipelines.sources.kinds import SOURCES

    for kind, desc in SOURCES.items():
        typer.echo(f"{kind:<12}{desc}")


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Parent folder: the recording is written to OUT/<id>/."),
    seed: int = typer.Option(0, "--seed"),
    frames: int = typer.Option(300, "--frames"),
    set_: list[str] = typer.Option([], "--set", help="World parameter KEY=VALUE, e.g. --set width=640 --set height=480."),
    rec_id: str | None = typer.Option(None, "--id", help="Recording id (default synth-sNNNN)."),
    preview: bool = typer.Option(False, "--preview", help="Also write a contact sheet preview.png."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a synthetic recording already at OUT/<id>."),
):
    """Render a synthetic recording (bdd layout + gt/ ground truth).

    Example: d3nav synth --out /tmp/world --seed 3 --frames 300 --preview
    """
    _setup_logging(False)
    import yaml

    from pipelines.contracts.errors import D3navError
    from pipelines.sources.synthetic import SyntheticRecording, WorldConfig, generate

    try:
        params: dict = {"seed": seed, "frames": frames}
        for item in set_:
            if "=" not in item:
                raise D3navError(f"--set {item!r}: expected KEY=VALUE")
            k, v = item.split("=", 1)
            params[k.strip()] = yaml.safe_load(v)
        cfg = WorldConfig.from_params(params)
        if out.exists() and not out.is_dir():
            raise D3navError(f"--out {out} exists and is not a folder; expected the folder to write OUT/<id>/ into")
        from pipelines.sources.synthetic.config import check_rec_id, default_id

        target = out / check_rec_id(rec_id or default_id(cfg))
        if target.exists():
            if not (target / "gt" / "world.json").is_file():
                raise D3navError(f"{target} exists and is not a synthetic recording; refusing to replace it "
                                 "(choose another --out or --id)")
            if not overwrite:
                raise D3navError(f"{target} already holds a synthetic recording; pass --overwrite to replace it")
        path = generate(cfg, out, rec_id=rec_id, progress=True)
        typer.echo(f"recording: {path}")
        if preview:
            from pipelines.sources.synthetic.preview import contact_sheet

            png = contact_sheet(SyntheticRecording(path), path / "preview.png")
            typer.echo(f"preview: {png}")
    except D3navError as e:
        _fail(e)


@app.command()
def odometry(
    recording: str = typer.Argument(..., help="Recording spec, e.g. kitti:../shared/data/kitti06"),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    set_: list[str] = typer.Option([], "--set", help="tracks.KEY=VALUE or vo.KEY=VALUE, e.g. --set vo.window=8."),
    self_calibration: bool = typer.Option(True, "--self-calibration/--no-self-calibration",
                                          help="Without a calibration file, estimate the focal length from the "
                                               "video (else keep the assumed field of view)."),
):
    """Visual odometry on every frame of a recording: poses.txt, vo.parquet, plots, metrics.

    Example: d3nav odometry kitti:../shared/data/kitti06 --out /tmp/vo06
    """
    _setup_logging(False)
    from autolabel.tracking import TrackerConfig
    from autolabel.vo_config import VOConfig
    from pipelines.config import apply_overrides, from_dict
    from pipelines.contracts.errors import D3navError
    from pipelines.odometry import run_odometry
    from pipelines.sources.spec import open_recording

    try:
        data = apply_overrides({}, set_)
        for k in data:
            if k not in ("tracks", "vo"):
                raise D3navError(f"--set {k}...: only tracks.* and vo.* keys apply here")
        tcfg = from_dict(TrackerConfig, data.get("tracks"), "tracks")
        vcfg = from_dict(VOConfig, data.get("vo"), "vo")
        rec = open_recording(recording, cache_dir=Path("work") / "sources")
        summary = run_odometry(rec, out, tcfg, vcfg, progress=True, self_calibrate=self_calibration)
    except D3navError as e:
        _fail(e)
        return
    n = summary["frames"]
    typer.echo(f"{n} frames: tracking {n / max(summary['tracking_s'], 1e-9):.1f} frames/s, "
               f"vo {n / max(summary['vo_s'], 1e-9):.1f} frames/s")
    if "metrics" in summary:
        m = summary["metrics"]
        typer.echo(f"ATE Sim(3) {m['ate_sim3_m']:.4f} m, ATE SE(3) {m['ate_se3_m']:.4f} m over {m['path_length_m']:.1f} m; "
                   f"RPE {m['rpe_trans_pct']:.2f} % / {m['rpe_rot_deg']:.3f} deg per frame")
    typer.echo(f"written to {out}")


@app.command()
def drive(
    recording: str = typer.Argument(..., help="Recording spec, e.g. kitti:../shared/data/kitti06 or "
                                              "synthetic:seed=9,frames=200"),
    gpt: Path = typer.Option(..., "--gpt", help="Fine-tuned GPT checkpoint (d3nav train-gpt: <out>/finetune/best.pt)."),
    data: Path = typer.Option(Path("work/dataset"), "--data", help="The dataset the GPT was trained on "
                                                                   "(vocabulary, fps, templates)."),
    tokenizer: Path | None = typer.Option(None, "--tokenizer", help="Tokenizer checkpoint.pt (default: the one of "
                                                                    "the build that made --data)."),
    out: Path = typer.Option(Path("work/drive"), "--out", "-o", help="Output folder."),
    n_in: int = typer.Option(3, "--n-in", help="Input frames of the GPT's window (as trained)."),
    stride: float = typer.Option(0.5, "--stride", help="Seconds between those frames (as trained)."),
    future_frames: int = typer.Option(0, "--future-frames", help="Also generate this many future frames "
                                                                 "(Figure-4 grids, slow on a CPU)."),
    future_every: float = typer.Option(2.0, "--future-every", help="Seconds between Figure-4 grids."),
    max_frames: int | None = typer.Option(None, "--max-frames", help="Stop after this many frames."),
    camera_height: float | None = typer.Option(None, "--camera-height", help="Camera height over the road, m "
                                                                             "(default: the recording's)."),
    no_video: bool = typer.Option(False, "--no-video", help="Do not write drive.mp4."),
):
    """Drive a recording: causal odometry, tokenizer, GPT trajectory token, MPC → controls.csv, drive.mp4.

    Example: d3nav drive synthetic:seed=9,frames=200 --gpt work/gpt-synth/finetune/best.pt --out work/drive

    Example: d3nav drive kitti:../shared/data/kitti06 --gpt work/gpt-synth/finetune/best.pt --max-frames 200
    """
    _setup_logging(False)
    from models.agent import AgentConfig, load_models
    from models.agent import drive as run_drive
    from pipelines.contracts.errors import D3navError
    from pipelines.manifest import dataset_tokenizer
    from pipelines.sources.spec import open_recording

    try:
        if tokenizer is None:
            tokenizer = dataset_tokenizer(data)
        cfg = AgentConfig(n_in=n_in, stride_s=stride, future_frames=future_frames, future_every_s=future_every,
                          camera_height_m=camera_height)
        g, tok, q, fps, horizon = load_models(gpt, data, tokenizer)
        rec = open_recording(recording, cache_dir=Path("work") / "sources")
        s = run_drive(rec, g, tok, q, fps, horizon, out, cfg, max_frames=max_frames, video=not no_video,
                      progress=True)
    except D3navError as e:
        _fail(e)
        return
    share = ", ".join(f"{k} {100 * v:.0f}%" for k, v in s["part_share"].items())
    typer.echo(f"{s['frames']} frames, {s['predictions']} with a trajectory and controls "
               f"(first at frame {s['first_prediction_frame']}); agent {s['agent_fps']:.1f} frames/s ({share})")
    typer.echo(f"written to {out}: {', '.join(s['outputs'])}")


@app.command("eval-odometry")
def eval_odometry_cmd(
    est: Path = typer.Argument(..., help="Estimated poses, KITTI format."),
    gt: Path = typer.Argument(..., help="Ground-truth poses, KITTI format, same frames."),
    fps: float | None = typer.Option(None, "--fps", help="Frame rate for RPE per second."),
):
    """ATE (after SE(3) and after Sim(3) alignment), RPE per frame / per second, scale drift.

    Example: d3nav eval-odometry /tmp/vo06/poses.txt ../shared/data/kitti06/poses.txt --fps 10
    """
    import json

    from pipelines.contracts.errors import D3navError
    from pipelines.odometry import eval_odometry

    try:
        typer.echo(json.dumps(eval_odometry(est, gt, fps), indent=1))
    except D3navError as e:
        _fail(e)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
