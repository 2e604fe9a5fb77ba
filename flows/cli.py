"""The ``clap`` command line: the outermost layer, over the library and the flows.

It lives beside the flows it launches because ``clap/`` may not import Prefect.
Flows are imported inside the commands that run them, so ``clap catalog ...``
and ``--help`` start without loading Prefect.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from clap.catalog import DEFAULT_ROOT, Catalog
from clap.errors import ClapError
from clap.methods.registry import DEFAULT_METHODS, PRODUCT_METHOD

app = typer.Typer(help="CLAP pipeline: NAVSIM ingestion, labeling, prompt training and evaluation.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
catalog_app = typer.Typer(help="Inspect the versioned data catalog.", no_args_is_help=True)
navsim_app = typer.Typer(help="NAVSIM-format helpers.", no_args_is_help=True)
app.add_typer(catalog_app, name="catalog")
app.add_typer(navsim_app, name="navsim")

class _LazyConsole:
    """A rich console made at first use, so it sees the streams of the moment.

    Off a terminal (logs of scheduled runs, pipes) tables get a wide fixed
    width instead of rich's 80 columns, so they do not fold into unreadable cells.
    """

    def __init__(self, stderr: bool = False) -> None:
        self._stderr = stderr

    def print(self, *args, **kwargs) -> None:
        stream = sys.stderr if self._stderr else sys.stdout
        width = None if stream.isatty() else 200
        Console(stderr=self._stderr, soft_wrap=True, width=width).print(*args, **kwargs)


out = _LazyConsole()
err = _LazyConsole(stderr=True)
_state = {"debug": False}

CatalogOpt = typer.Option(DEFAULT_ROOT, "--catalog", help="Catalog root URI (local path or object-store URI).")


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks and Prefect's logs.")) -> None:
    _state["debug"] = debug


def cli_errors(fn):
    """One clear line and a non-zero exit for any failure; the traceback only with --debug."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except ClapError as exc:
            if _state["debug"]:
                raise
            err.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except Exception as exc:  # a bug or an infrastructure failure: still one line
            if _state["debug"]:
                raise
            err.print(f"[red]error:[/red] {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                      highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper


def _quiet_prefect() -> None:
    """Prefect settings for an interactive run; set before Prefect is imported."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    # A first run against a new PREFECT_HOME migrates a fresh SQLite database before the ephemeral API answers: a
    # one-task flow took 31-34 s there on a 2-core VM (2026-12-17) and timed out at Prefect's 20 s default, so
    # `clap demo` failed on a fresh machine.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    if not _state["debug"]:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
        os.environ.setdefault("PREFECT_LOGGING_LOGGERS_PREFECT_LEVEL", "WARNING")
    from flows.prefect_server import use_server

    server = use_server()
    if server is not None and not server.reused:
        err.print(f"started a Prefect server for this and later commands: {server.ui} (pid {server.pid}; "
                  "`clap server stop` ends it)", highlight=False, soft_wrap=True)


# ------------------------------------------------------------------ catalog
@catalog_app.command("list")
@cli_errors
def catalog_list(catalog: str = CatalogOpt) -> None:
    """Every declared dataset with its latest version and row count."""
    cat = Catalog(catalog)
    table = Table(title=f"catalog {cat.root}")
    for col in ("dataset", "kind", "version", "rows", "description"):
        table.add_column(col, overflow="fold")
    for s in cat.summaries():
        table.add_row(s.name, s.kind, "-" if s.version is None else str(s.version),
                      "-" if s.rows is None else f"{s.rows:,}", s.description)
    out.print(table)


@catalog_app.command("show")
@cli_errors
def catalog_show(name: str, version: Optional[int] = typer.Option(None, "--version", help="Version to show (default latest)."),
                 catalog: str = CatalogOpt) -> None:
    """Schema, row count and lineage of one version of a dataset."""
    cat = Catalog(catalog)
    spec = cat.spec.get(name)
    out.print(f"[bold]{name}[/bold] ({spec.kind}): {spec.description}")
    out.print(f"producer: {spec.producer}")
    if spec.kind == "table":
        schema = Table(title="schema")
        for col in ("column", "type", "nullable", "doc"):
            schema.add_column(col)
        for c in spec.columns:
            schema.add_row(c.name, c.type, "yes" if c.nullable else "no", c.doc)
        out.print(schema)
        if cat.version(name) is None:
            out.print("not written yet")
            return
        shown = cat.version(name) if version is None else version
        out.print(f"version {shown}: {cat.scan(name, shown).count_rows():,} rows; partitioned by {list(spec.partition_by)}")
        lineage = cat.lineage(name, shown)
        if lineage is None:
            out.print("lineage: none recorded (written outside clap)")
            return
        out.print(f"lineage: producer {lineage.producer}, code {lineage.code_version}, config {lineage.config_hash}")
        out.print(f"  partition {dict(lineage.partition)}; content key {lineage.content_key[:16]}")
        for key, value in dict(lineage.inputs).items():
            out.print(f"  input {key}: {value}")
        for key, value in dict(lineage.prompt_hashes).items():
            out.print(f"  prompt {key}: {value}")
        for key, value in dict(lineage.extra).items():
            out.print(f"  {key}: {value}")


@catalog_app.command("history")
@cli_errors
def catalog_history(name: str, catalog: str = CatalogOpt) -> None:
    """Every committed version of a table, newest first, with its lineage."""
    cat = Catalog(catalog)
    cat.table_uri(name)
    records = cat.history(name)
    if not records:
        out.print(f"{name}: not written yet")
        return
    table = Table(title=f"history of {name}")
    for col in ("version", "committed (UTC)", "mode", "replaced", "rows added", "producer", "code", "config"):
        table.add_column(col)
    for r in records:
        lin = r.lineage
        table.add_row(str(r.version), r.timestamp.strftime("%Y-%m-%d %H:%M:%S"), r.mode,
                      r.predicate or "-", "-" if r.rows_added is None else f"{r.rows_added:,}",
                      lin.producer if lin else "-", lin.code_version if lin else "-", lin.config_hash if lin else "-")
    out.print(table)


@catalog_app.command("export")
@cli_errors
def catalog_export(name: str, out_file: Path = typer.Option(..., "--out", help="Parquet file to write."),
                   version: Optional[int] = typer.Option(None, "--version"), catalog: str = CatalogOpt) -> None:
    """Write one version of a table as a plain Parquet file."""
    rows = Catalog(catalog).export(name, out_file, version)
    out.print(f"wrote {rows:,} rows of {name} to {out_file}")


# ------------------------------------------------------------------- ingest
@app.command("ingest")
@cli_errors
def ingest(
    navsim_root: Path = typer.Option(..., "--navsim-root", help="Folder holding navsim_logs/ and sensor_blobs/."),
    split: str = typer.Option(..., "--split", help="Split folder name, e.g. trainval, test, mini."),
    roadblocks: Optional[Path] = typer.Option(None, "--roadblocks", help="The strategy's file: a GeoJSON geofence, "
                                              "or a trace-cluster model (`clap navsim fit-traces`)."),
    strategy: Optional[str] = typer.Option(None, "--strategy", help="geofence, navsim-route or trace-cluster "
                                           "(default: geofence with --roadblocks, else navsim-route)."),
    catalog: str = CatalogOpt,
    trusted_pickle: bool = typer.Option(False, "--trusted-pickle", help="Allow any Python object in log pickles (files you made only)."),
) -> None:
    """Ingest one split of NAVSIM logs into frames, samples, routes and quarantine."""
    run_ingest(navsim_root, split, roadblocks, catalog, trusted_pickle, strategy)


def run_ingest(navsim_root: Path, split: str, roadblocks: Path | None, catalog: str, trusted_pickle: bool = False,
               strategy: str | None = None):
    from clap.navsim.settings import IngestSettings

    settings = IngestSettings(
        split=split,
        strategy=strategy or ("geofence" if roadblocks else "navsim-route"),
        geofence=str(roadblocks.resolve()) if roadblocks else None,
        trusted_pickle=trusted_pickle,
    )
    if not navsim_root.is_dir():
        raise ClapError(f"--navsim-root {navsim_root} is not a directory")
    _quiet_prefect()
    from flows.ingest import ingest_flow

    run = ingest_flow(str(navsim_root.resolve()), settings, catalog)
    c = run.commit
    out.print(
        f"ingested {split}: {c.n_logs} logs ({run.cached} cached, {c.n_logs - run.cached} read), "
        f"{c.n_frames:,} of {c.n_raw_frames:,} frames, {c.n_samples:,} samples, {c.n_routes:,} routes, "
        f"{c.n_quarantined:,} quarantined"
    )
    out.print("tables: " + ", ".join(f"{t} v{v}" for t, v in c.versions.items())
              + ("" if c.written else " (unchanged: nothing committed)"))
    if c.n_quarantined:
        import pyarrow.dataset as pads

        mine = Catalog(catalog).read_table(
            "quarantine", c.versions["quarantine"],
            filter=(pads.field("stage") == "ingest") & (pads.field("split") == split),
        ).to_pylist()
        for row in mine[:5]:
            out.print(f"  [yellow]quarantine[/yellow] {row['action']}: {row['reason']}", highlight=False, soft_wrap=True)
        if len(mine) > 5:
            out.print(f"  ... {len(mine) - 5} more: clap catalog export quarantine --out q.parquet")
    if c.n_frames == 0:
        raise ClapError(f"nothing could be ingested from {navsim_root}/navsim_logs/{split}; see the quarantine rows above")
    return run


# -------------------------------------------------------------------- navsim
@navsim_app.command("sample")
@cli_errors
def navsim_sample(out_dir: Path = typer.Option(..., "--out", help="Folder to write the sample into.")) -> None:
    """Write the small NAVSIM-format sample (3 logs, geofence, tiny JPEGs) that the demo and tests use."""
    from clap.navsim.sample import write_sample

    sample = write_sample(out_dir)
    out.print(f"wrote {len(sample.log_names)} logs of split {sample.split} under {out_dir}; geofence {sample.geofence}")


@navsim_app.command("fit-traces")
@cli_errors
def navsim_fit_traces(
    catalog: str = CatalogOpt,
    split: str = typer.Option(..., "--split", help="Split whose ingested frames to cluster, e.g. trainval."),
    out_file: Path = typer.Option(..., "--out", help="JSON file to write the trace-cluster model to."),
    extent: float = typer.Option(90.0, "--extent", help="Length of a road piece along the road, metres."),
) -> None:
    """Fit the trace-cluster roadblock strategy on a split's frames (position and heading) and save the model."""
    from clap.navsim.trace_cluster import (TraceClusterSettings, adjusted_rand_against, fit_trace_clusters,
                                           read_trace_frames)

    settings = TraceClusterSettings(extent_m=extent)
    frames = read_trace_frames(Catalog(catalog), split)
    model = fit_trace_clusters(frames["x"].to_numpy(), frames["y"].to_numpy(), frames["heading"].to_numpy(), settings)
    model.save(out_file)
    out.print(f"{model.n_clusters} trace clusters from {len(frames):,} frames of {split} "
              f"(extent {extent:g} m): {out_file}")
    with_roadblock = int(frames["roadblock_id"].notna().sum())
    if with_roadblock:
        ari = adjusted_rand_against(model, frames)
        out.print(f"adjusted Rand index against the ingested roadblock_id: {ari:.3f} "
                  f"({with_roadblock:,} frames with a roadblock, {frames['roadblock_id'].nunique()} roadblocks)")
    else:
        out.print("no frame has a roadblock_id (ingested without a geofence?): no adjusted Rand index")


# --------------------------------------------------------------------- world
world_app = typer.Typer(help="The synthetic NAVSIM-format world.", no_args_is_help=True)
planner_app = typer.Typer(help="The frozen reference planner.", no_args_is_help=True)
app.add_typer(world_app, name="world")
app.add_typer(planner_app, name="planner")


@world_app.command("generate")
@cli_errors
def world_generate(preset_name: str = typer.Option("demo", "--preset", help="tiny, intro, demo or bench."),
                   seed: int = typer.Option(0, "--seed"), out_dir: Path = typer.Option(..., "--out"),
                   width: Optional[int] = typer.Option(None, "--width", help="Image width (default: the preset's)."),
                   height: Optional[int] = typer.Option(None, "--height"),
                   weather: str = typer.Option("", "--weather", help="Also render the world's own weather for "
                                               "trainval and test, comma-separated: rain, dusk.")) -> None:
    """Write a world: navsim_logs/, sensor_blobs/ (images and lidar), maps/roadblocks.geojson, oracle/labels.parquet,
    world.json."""
    import time

    from clap.sim.ensure import record_world
    from clap.sim.presets import preset
    from clap.sim.world import generate_world

    t0 = time.perf_counter()
    chosen = preset(preset_name, width, height)
    summary = generate_world(chosen, seed, out_dir, weather=_conditions(weather))
    record_world(summary, chosen)  # the preset and seed that `clap world render-weather` simulates again
    frames = ", ".join(f"{k} {v:,}" for k, v in summary.frames.items())
    out.print(f"world {preset_name} seed {seed} in {time.perf_counter() - t0:.1f} s under {summary.root}: {frames} frames")
    share = ", ".join(f"{k} {v:.1%}" for k, v in summary.challenging_share.items())
    out.print(f"challenging frames in pretrain by scenario: {share}")


def _conditions(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


@world_app.command("render-weather")
@cli_errors
def world_render_weather(world: Path = typer.Option(..., "--world", help="A folder written by `clap world generate`."),
                         conditions: str = typer.Option("rain,dusk", "--conditions", help="Comma-separated: rain, "
                                                        "dusk."),
                         splits: str = typer.Option("trainval,test", "--splits",
                                                    help="Comma-separated splits.")) -> None:
    """Render the world's own rain and dusk beside its images (<CAM>/<token>_<condition>.jpg); a rerun writes only
    what is missing or stale."""
    import time

    from clap.sim.weather import render_weather

    t0 = time.perf_counter()
    summary = render_weather(world, _conditions(conditions), _conditions(splits))
    frames = ", ".join(f"{k} {v:,}" for k, v in summary.frames.items())
    current = f"; already current: {', '.join(summary.current)}" if summary.current else ""
    out.print(f"weather {', '.join(summary.conditions)} under {summary.root}: {summary.written:,} images written in "
              f"{time.perf_counter() - t0:.1f} s ({frames} frames){current}")


def _world_files(world: Path) -> tuple[str, str]:
    geofence, oracle = world / "maps" / "roadblocks.geojson", world / "oracle" / "labels.parquet"
    for path in (geofence, oracle):
        if not path.exists():
            raise ClapError(f"{path} does not exist; --world must be a folder written by `clap world generate`")
    return str(geofence), str(oracle)


BackboneOpt = typer.Option("reference", "--backbone", help="reference (trained here), qwen2_5_vl or qwen3_vl "
                                                              "(a frozen VLM read from --model-dir).")
ModelDirOpt = typer.Option(None, "--model-dir", help="Local folder of a saved Hugging Face VLM (weights, tokenizer, "
                                                     "image processor); nothing is downloaded.")
FindBackboneOpt = typer.Option(None, "--backbone", help="Use the newest planner of this kind (default: the newest).")
FrontSizeOpt = typer.Option(None, "--front-size", help="VLM input size of CAM_F0 as HxW, multiples of the vision "
                                                       "tower's patch x merge (default 8 x 16 of them: 224x448 for "
                                                       "Qwen2.5-VL, 256x512 for Qwen3-VL).")
SideSizeOpt = typer.Option(None, "--side-size", help="VLM input size of CAM_L0/R0/B0 as HxW (default 4 x 8 of them).")


def _size(text: str | None, option: str) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ClapError(f"{option} must be HxW in pixels, e.g. 224x448, not {text!r}") from None
    return h, w


def _vlm_settings(front_size: str | None, side_size: str | None, epochs: int | None = None):
    """The VLM planner's settings with the sizes and decoder epochs the command line gives."""
    import dataclasses

    from clap.planner.qwen_planner import QwenPlannerSettings

    settings = QwenPlannerSettings()
    sizes = {k: v for k, v in (("front_hw", _size(front_size, "--front-size")),
                               ("side_hw", _size(side_size, "--side-size"))) if v is not None}
    template = dataclasses.replace(settings.template, **sizes)
    return dataclasses.replace(settings, template=template, **({} if epochs is None else {"epochs": epochs}))


def _check_backbone(backbone: str, model_dir: Path | None) -> str | None:
    """The VLM folder for ``backbone``, checked; None for the reference planner (which takes none)."""
    from clap.planner.factory import check_kind

    check_kind(backbone)
    if backbone == "reference":
        if model_dir is not None:
            raise ClapError("--model-dir is for a VLM backbone (--backbone qwen2_5_vl or qwen3_vl); the reference "
                            "planner is trained here")
        return None
    if model_dir is None:
        raise ClapError(f"--backbone {backbone} reads a frozen VLM from a local folder: pass --model-dir")
    from clap.planner.qwen_planner import check_model_dir

    return str(check_model_dir(model_dir, backbone))


def _vlm_only(folder: str | None, **options) -> None:
    """Refuse options that only a VLM backbone reads when the reference planner is asked for."""
    given = [name for name, value in options.items() if value is not None]
    if folder is None and given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise ClapError(f"{flags}: for a VLM backbone (--backbone qwen2_5_vl or qwen3_vl), not the reference planner")


def _planner(catalog: str, backbone_hash: str | None, backbone: str | None, model_dir: Path | None):
    """The planner a command runs: the newest (of ``backbone``, or with ``backbone_hash``), its VLM read from
    ``model_dir`` when given (the load checks it holds the same weights)."""
    import dataclasses

    from clap.planner.artifacts import latest_planner

    ref = latest_planner(Catalog(catalog), backbone_hash, backbone)
    if model_dir is not None:
        if ref.kind == "reference":
            raise ClapError(f"planner {ref.backbone_hash} is the reference planner: it has no --model-dir")
        from clap.planner.qwen_planner import check_model_dir

        ref = dataclasses.replace(ref, model_dir=str(check_model_dir(model_dir, ref.kind)))
    return ref


@planner_app.command("train")
@cli_errors
def planner_train(world: Path = typer.Option(..., "--world", help="World folder (for the map's scene words)."),
                  catalog: str = CatalogOpt, backbone: str = BackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                  decoder: Optional[Path] = typer.Option(None, "--decoder", help="A trajectory decoder's safetensors "
                                                         "to use instead of training one (VLM backbones)."),
                  front_size: Optional[str] = FrontSizeOpt, side_size: Optional[str] = SideSizeOpt,
                  epochs: Optional[int] = typer.Option(None, "--epochs", help="Decoder epochs (VLM backbones).")) -> None:
    """Pretrain the reference planner on the ingested `pretrain` split, then freeze it; or freeze a VLM from a local
    folder and train only its trajectory decoder on the world's cameras."""
    geofence, _ = _world_files(world)
    folder = _check_backbone(backbone, model_dir)
    _vlm_only(folder, decoder=decoder, front_size=front_size, side_size=side_size, epochs=epochs)
    _quiet_prefect()
    if folder is None:
        from flows.planner import pretrain_flow

        ref = pretrain_flow(catalog, geofence)
    else:
        from flows.planner import vlm_planner_flow

        ref = vlm_planner_flow(catalog, backbone, folder, _vlm_settings(front_size, side_size, epochs),
                               None if decoder is None else str(decoder.resolve()))
    out.print(f"planner {ref.backbone_hash} ({ref.kind}): {ref.weights_path}"
              + (f", VLM from {ref.model_dir}" if ref.model_dir else ""))


@planner_app.command("predict")
@cli_errors
def planner_predict(split: list[str] = typer.Option(["pretrain", "trainval", "test"], "--split"),
                    planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest)."),
                    backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                    catalog: str = CatalogOpt) -> None:
    """Frozen-planner and constant-velocity predictions with ADE/FDE for every sample of the splits."""
    ref = _planner(catalog, planner, backbone, model_dir)
    _quiet_prefect()
    from flows.planner import predict_flow

    versions = predict_flow(catalog, ref, tuple(split))
    out.print("predictions: " + ", ".join(f"{s} v{v}" for s, v in versions.items()))


@planner_app.command("diagnose")
@cli_errors
def planner_diagnose(world: Path = typer.Option(..., "--world", help="World folder (its oracle labels)."),
                     planner: Optional[str] = typer.Option(None, "--planner"), catalog: str = CatalogOpt,
                     backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                     as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON.")) -> None:
    """The frozen planner as a target for CLAP, on the scenario roadblocks' test frames: the hard / normal gap,
    constant velocity, a roadblock probe and the fine-tuned upper bound."""
    geofence, oracle = _world_files(world)
    ref = _planner(catalog, planner, backbone, model_dir)
    _quiet_prefect()
    from flows.planner import diagnose_flow

    print_diagnostics(diagnose_flow(catalog, ref, oracle, geofence), ref.backbone_hash, as_json)


def print_diagnostics(metrics: dict, backbone: str, as_json: bool = False) -> None:
    if as_json:
        import json

        print(json.dumps(metrics, sort_keys=True))
        return
    table = Table(title=f"frozen planner {backbone} on the test frames of the scenario roadblocks")
    for col in ("measure", "value", "goal"):
        table.add_column(col)
    m = metrics
    rows = [
        ("challenging ADE@4s (m)", f"{m['hard_ade']:.3f} ({m['n_hard']} frames)", ""),
        ("normal ADE@4s (m)", f"{m['normal_ade']:.3f} ({m['n_normal']} frames)", ""),
        ("  before / after the event", f"{m['normal_before_ade']:.3f} / {m['normal_after_ade']:.3f}", ""),
        ("challenging / normal", f"{m['hard_over_normal']:.2f}x", ">= 2x"),
        ("constant velocity: challenging / normal", f"{m['cv_hard_ade']:.3f} / {m['cv_normal_ade']:.3f}",
         "planner < CV on normal"),
        ("roadblock probe on pooled visual rows", f"{m['probe_accuracy']:.1%}", ">= 90%"),
        ("fine-tuned upper bound: challenging ADE", "not measured (the backbone's weights are never trained)"
         if m["finetune_hard_ade"] is None else f"{m['finetune_hard_ade']:.3f} (-{m['finetune_hard_reduction']:.0%})",
         ">= 40% lower"),
    ]
    for r in rows:
        table.add_row(*r)
    out.print(table)


# ---------------------------------------------------------------------- CLAP
prompts_app = typer.Typer(help="Train per-roadblock prompts (CLAP and its baselines) and evaluate them.",
                          no_args_is_help=True)
app.add_typer(prompts_app, name="prompts")
MethodsOpt = typer.Option(",".join(DEFAULT_METHODS), "--methods",
                          help="Comma-separated methods (clap/methods/registry.py lists them all), or a list: "
                               "demo, default, all.")
DemoMethodsOpt = typer.Option("demo", "--methods",
                              help="Comma-separated methods, or a list: demo (frozen, soft_prompt, clap_paper, clap, "
                                   "clap_aug), default (clap, its ablations and the main baselines), all (every "
                                   "registered baseline and ablation: `make paper`).")


def _methods(text: str) -> tuple[str, ...]:
    from clap.methods.registry import parse_methods

    return parse_methods(text)


def _seeds(n: int) -> tuple[int, ...]:
    if n < 1:
        raise ClapError("--seeds must be at least 1")
    return tuple(range(n))


def _run_settings(path: Path | None, **flags):
    """ClapSettings from a YAML file (if any) and the command line's flags, each checked with a one-line error."""
    import yaml

    from clap.methods.settings import settings_from_dict

    settings = settings_from_dict({})
    if path is not None:
        if not path.is_file():
            raise ClapError(f"--settings {path} is not a file")
        values = yaml.safe_load(path.read_text()) or {}
        if not isinstance(values, dict):
            raise ClapError(f"{path}: expected a mapping of setting names to values")
        try:
            settings = settings_from_dict(values)
        except ClapError as exc:
            raise ClapError(f"{path}: {exc}") from None
    return settings_from_dict({k: v for k, v in flags.items() if v is not None}, settings)


PartitionOpt = typer.Option("oracle", "--partition", help="The partition source prompts train on: oracle (the "
                            "synthetic world's), or a labeler's (`clap partition build --labels SOURCE`).")
EvalPartitionOpt = typer.Option(None, "--eval-partition", help="The source of the held-out frames' labels "
                                "(default: the --partition source).")


def _label_partition_version(catalog: str, *sources: str | None) -> int | None:
    """The partition version holding the newest rows of every non-oracle source named."""
    versions = []
    for source in {s for s in sources if s and s != "oracle"}:
        commit = Catalog(catalog).latest_commit_for("partition", {"source": source})
        if commit is None:
            raise ClapError(f"the catalog at {catalog} has no partition of source {source!r}; run "
                            f"`clap label --labeler {source}` and `clap partition build --labels {source}` first")
        versions.append(commit.version)
    return max(versions) if versions else None


@prompts_app.command("train")
@cli_errors
def prompts_train(world: Path = typer.Option(..., "--world", help="World folder (oracle labels, map)."),
                  catalog: str = CatalogOpt, methods: str = MethodsOpt,
                  seeds: int = typer.Option(1, "--seeds", help="Seeds 0..N-1 per trained method."),
                  protocol: str = typer.Option("test", "--protocol",
                                               help="test (train on trainval, evaluate on test) or validation (train "
                                                    "on the validation split's train role, evaluate on its held-out "
                                                    "traversal)."),
                  planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest)."),
                  backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                  settings_file: Optional[Path] = typer.Option(None, "--settings", help="YAML mapping of the run's "
                                                               "settings (clap/methods/settings.py), e.g. "
                                                               "`stage2_epochs: 200`; every method's changes apply "
                                                               "on top."),
                  stage1_epochs: Optional[int] = typer.Option(None, "--stage1-epochs"),
                  stage2_epochs: Optional[int] = typer.Option(None, "--stage2-epochs"),
                  partition: str = PartitionOpt, eval_partition: Optional[str] = EvalPartitionOpt,
                  eval_views: str = typer.Option("clear", "--eval-views", help="The pixels held-out frames are "
                                                 "evaluated in, comma-separated: clear, rain/edited, dusk/edited "
                                                 "(`clap augment`), rain/world, dusk/world (`clap world "
                                                 "render-weather`). Shifted views go to frozen and the *_aug "
                                                 "pairs (Table 3).")) -> None:
    """One cached job per roadblock x method x seed: train, evaluate on held-out frames, commit both tables."""
    from clap.partition.frames import PROTOCOLS

    if protocol not in PROTOCOLS:
        raise ClapError(f"--protocol must be one of {', '.join(PROTOCOLS)}, not {protocol!r}")
    geofence, oracle = _world_files(world)
    ref = _planner(catalog, planner, backbone, model_dir)
    settings = _run_settings(settings_file, stage1_epochs=stage1_epochs, stage2_epochs=stage2_epochs)
    _quiet_prefect()
    from flows.clap import clap_flow

    from clap.sim.world import drivable_area

    run = clap_flow(catalog, ref, oracle, geofence, _methods(methods), _seeds(seeds), settings, protocol,
                    labels=partition, eval_labels=eval_partition,
                    label_partition_version=_label_partition_version(catalog, partition, eval_partition),
                    eval_views=tuple(v.strip() for v in eval_views.split(",") if v.strip()),
                    drivable_area=drivable_area(world))
    out.print(f"{len(run.job_states)} jobs ({run.trained} trained, {len(run.job_states) - run.trained} cached); "
              f"committed {', '.join(run.commit.written) or 'nothing new'}")


@app.command("evaluate")
@cli_errors
def evaluate(catalog: str = CatalogOpt,
             out_dir: Optional[Path] = typer.Option(None, "--out", help="Report folder (default: CATALOG/../report)."),
             split: str = typer.Option("test", "--split", help="test, or val for the validation split."),
             planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest rows)."),
             backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
             figure_method: Optional[str] = typer.Option(
                 None, "--figure-method", help=f"Method drawn in blue (default: {PRODUCT_METHOD} where trained, "
                 "else the first trained prompt method)."),
             as_json: bool = typer.Option(False, "--json", help="Print the mean over seeds per method as JSON."),
             partition: str = PartitionOpt, eval_partition: Optional[str] = EvalPartitionOpt) -> None:
    """The evaluation report (Markdown + PNG): Table 1, the ablation, merged vs per-roadblock, figures."""
    from clap.evaluate.summary import gate_rates, method_means, read_evaluation

    cat = Catalog(catalog)
    ref = _planner(catalog, planner, backbone, model_dir) if (backbone or model_dir) else None
    planner = ref.backbone_hash if ref is not None else planner
    if as_json:
        import json

        df = read_evaluation(cat, split, planner, partition, eval_partition)
        means = method_means(df)
        keys = ("hard", "normal", "overall", "collision_rate", "hard_collision_rate", "nc", "dac", "ep", "ttc",
                "comfort", "pdm", "n_scored")
        # NaN (a sub-score no frame had) is not JSON: null
        print(json.dumps({"methods": {m: {k: (None if isinstance(v[k], float) and v[k] != v[k] else v[k])
                                          for k in keys} for m, v in means.items()},
                          "gates": gate_rates(df)}))
        return
    from clap.evaluate.report import write_evaluation_report

    target = out_dir or Path(catalog).resolve().parent / "report"
    report = write_evaluation_report(cat, target, split, planner, figure_method,
                                     model_dir=ref.model_dir if ref is not None else None, labels=partition,
                                     eval_labels=eval_partition)
    print_means(report.means, split)
    out.print(f"report: {report.markdown}")


def print_means(means: dict, split: str = "test", world: str | None = None) -> None:
    from clap.evaluate.summary import relative

    where = f" of world {world}" if world else ""
    table = Table(title=f"ADE@4s on the {split} frames of the scenario roadblocks{where} (mean over seeds)")
    for col in ("method", "hard", "vs frozen", "normal", "vs frozen", "overall", "collisions", "PDM", "seeds"):
        table.add_column(col)
    ref = means.get("frozen")

    def share(x) -> str:  # a safety figure no frame had (no annotations): a dash
        return f"{x:.1%}" if isinstance(x, float) and x == x else "-"

    for m, v in means.items():
        pdm = v.get("pdm", float("nan"))
        table.add_row(m, f"{v['hard']:.3f}", relative(v["hard"], ref["hard"]) if ref else "-", f"{v['normal']:.3f}",
                      relative(v["normal"], ref["normal"]) if ref else "-", f"{v['overall']:.3f}",
                      share(v.get("collision_rate")), f"{pdm:.3f}" if pdm == pdm else "-", str(v["n_seeds"]))
    out.print(table)


# ---------------------------------------------------------------------- demo
def _demo_conditions(text: str) -> tuple[str, ...]:
    """``none``, or conditions as `clap augment` takes them (checked by AugmentSettings, the one place that knows)."""
    from clap.augment.settings import CONDITIONS, AugmentSettings

    if text.strip().lower() == "none":
        return ()
    try:
        return AugmentSettings(conditions=tuple(c.strip() for c in text.split(",") if c.strip())).conditions
    except ClapError as exc:
        raise ClapError(f"--conditions {text!r}: expected some of {', '.join(CONDITIONS)} (each once), or none "
                        f"({exc})") from None


@app.command("demo")
@cli_errors
def demo(workdir: Path = typer.Option(Path("demo_data"), "--workdir", help="Writes DIR/world, DIR/catalog, DIR/report."),
         seed: int = typer.Option(0, "--seed", help="World seed."),
         preset_name: str = typer.Option("demo", "--preset", help="World preset (tiny is for quick checks)."),
         methods: str = DemoMethodsOpt,
         seeds: int = typer.Option(1, "--seeds", help="Prompt-training seeds per method."),
         stage1_epochs: Optional[int] = typer.Option(None, "--stage1-epochs", help="Stage-1 epochs of the "
                                                     "budget every method shares (default the paper's 50; `make demo` "
                                                     "runs 20)."),
         stage2_epochs: Optional[int] = typer.Option(None, "--stage2-epochs", help="Stage-2 epochs (default "
                                                     "the paper's 100; `make demo` runs 40)."),
         quick: bool = typer.Option(False, "--quick", help="Smoke-test budgets (1 pretraining epoch, 2 + 2 prompt "
                                                          "epochs of 4 + 4 rows): checks the wiring, not the method."),
         backbone: str = BackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
         front_size: Optional[str] = FrontSizeOpt, side_size: Optional[str] = SideSizeOpt,
         labeler: str = typer.Option("kinematic", "--labeler", help="Route labeler: kinematic (offline), or "
                                     "claude (needs ANTHROPIC_API_KEY; the demo never spends money unasked)."),
         conditions: str = typer.Option("rain,dusk", "--conditions", help="Shifts for Table 3: the world's own "
                                        "weather and the classical editor's (comma-separated; none: neither, and "
                                        "the prompts are evaluated on clear frames only).")) -> None:
    """The whole pipeline: world, ingestion, frozen planner, labeling and partition, augmentation, CLAP and every
    baseline, evaluation report."""
    from clap.labeling.factory import LabelerSpec
    from clap.sim.presets import preset

    chosen, seed_list, shifts = _methods(methods), _seeds(seeds), _demo_conditions(conditions)
    from clap.methods.registry import METHODS

    for m in chosen:  # an augmentation method must not quietly train on fewer edits than its name says
        missing = [c for c in METHODS[m].changes.get("train_conditions", ()) if c not in shifts]
        if missing:
            raise ClapError(f"method {m} trains on {', '.join(missing)} edits, which --conditions "
                            f"{conditions!r} leaves out; add them, or drop {m}")
    folder = _check_backbone(backbone, model_dir)
    _vlm_only(folder, front_size=front_size, side_size=side_size)
    budgets = {}
    if folder is not None:
        budgets = {"backbone": backbone, "model_dir": folder,
                   "vlm_settings": _vlm_settings(front_size, side_size, 1 if quick else None)}
    if quick:
        from clap.methods.settings import ClapSettings
        from clap.planner.pretrain import PlannerSettings
        from clap.planner.train import TrainSettings

        budgets.update(settings=PlannerSettings(pretrain=TrainSettings(epochs=1),
                                                finetune=TrainSettings(epochs=1, hint_rate=0.0)),
                       clap_settings=ClapSettings(m=4, n=4, stage1_epochs=2, stage2_epochs=2))
    if stage1_epochs is not None or stage2_epochs is not None:
        import dataclasses

        from clap.methods.settings import ClapSettings

        given = {k: v for k, v in (("stage1_epochs", stage1_epochs), ("stage2_epochs", stage2_epochs)) if v is not None}
        budgets["clap_settings"] = dataclasses.replace(budgets.get("clap_settings", ClapSettings()), **given)
    _quiet_prefect()
    from flows.demo import demo_flow

    world = f"{preset_name!r} seed {seed}"
    # seed 0's demo world chose every preset of clap (research/journal.md): its figures are not the method's across worlds;
    # seed 0's intro world has the same main-road layouts (each roadblock's layout is drawn from the seed and its place)
    tuned = {("demo", 0): "; the world clap's presets were chosen on, so read docs/method.md for other worlds",
             ("intro", 0): "; its long-tail roadblocks and trainval traversals are those of demo seed 0, the world "
                           "clap's presets were chosen on, so read docs/method.md for other worlds"}.get((preset_name, seed), "")
    out.print(f"world: preset {world}{tuned}")
    spec = LabelerSpec(labeler)
    run = demo_flow(str(workdir.resolve()), preset(preset_name), seed, methods=chosen, seeds=seed_list,
                    labeler=spec, conditions=shifts, **budgets)
    for split, ing in run.ingests.items():
        c = ing.commit
        out.print(f"ingested {split}: {c.n_frames:,} frames, {c.n_samples:,} samples, {c.n_routes:,} routes, "
                  f"{c.n_quarantined:,} quarantined ({ing.cached} of {c.n_logs} logs cached)")
    print_diagnostics(run.diagnostics, run.planner.backbone_hash)
    lab, plan = run.labeling, run.labeling.plan.plan
    out.print(f"labeled routes ({spec.kind}): {run.labeling.plan.n_routes:,}; sent {lab.sent:,}, skipped by triage "
              f"{len(plan.triaged):,}, cached {len(plan.cached):,}, flagged {lab.flagged:,}; ${lab.dollars:.2f}")
    overall = next((r for r in run.partition["roadblocks"] if r["roadblock_id"] == "overall"), None)
    if overall is not None:
        pct = lambda x: "-" if x is None else f"{x:.0%}"  # noqa: E731  (None: no frame to count)
        out.print(f"partition {spec.kind} against the oracle's: precision {pct(overall['precision'])}, recall "
                  f"{pct(overall['recall'])} of the challenging frames (`clap partition report` for each "
                  "roadblock; the prompts below train on the oracle's)")
    if run.augment is not None:
        a = run.augment.counts
        out.print(f"augmented (classical editor; {', '.join(shifts)}): {a.edited + a.cached:,} frame edits "
                  f"({a.cached:,} cached), {a.rejected:,} rejected by the geometry gate; {a.seconds:.0f} s")
    out.print(f"prompt jobs: {len(run.clap.job_states)} ({run.clap.trained} trained)")
    print_means(run.means, world=world)
    out.print(f"world {run.world}; catalog {run.catalog}")
    out.print(f"report: {run.evaluation}")


from flows.cli_labeling import register as _register_labeling  # noqa: E402  (needs the helpers above)

_register_labeling(app, out, cli_errors, CatalogOpt, _planner, _quiet_prefect)

from flows.cli_augment import register as _register_augment  # noqa: E402

_register_augment(app, out, cli_errors, CatalogOpt, _quiet_prefect)

from flows.cli_server import register as _register_server  # noqa: E402

_register_server(app, out, cli_errors)

from flows.cli_runs import register as _register_runs  # noqa: E402

_register_runs(app, out, cli_errors, _quiet_prefect)

from flows.cli_promote import register as _register_promote  # noqa: E402

_register_promote(prompts_app, out, cli_errors, CatalogOpt, _planner, _quiet_prefect)


from flows.cli_doctor import register as _register_doctor  # noqa: E402

_register_doctor(app, out, cli_errors, CatalogOpt)

from flows.cli_refresh import register as _register_refresh  # noqa: E402

_register_refresh(app, out, cli_errors, _quiet_prefect)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
