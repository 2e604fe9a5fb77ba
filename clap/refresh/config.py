"""The refresh's configuration (``refresh.yaml``): the run record, read strictly from YAML, every stage's settings
its own typed record.

Relative paths are read against the config file's folder, so a config and the data beside it move together. Every
check names the key it is about (``prompts.methods[2]: ...``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from clap.augment.editors import EditorSpec
from clap.augment.settings import AugmentSettings
from clap.conditions import CONDITIONS
from clap.errors import ClapError
from clap.labeling.labelers import LabelerSpec
from clap.labeling.settings import LabelSettings
from clap.methods.registry import DEMO_METHODS, PRODUCT_METHOD
from clap.methods.settings import ClapSettings
from clap.navsim.settings import IngestSettings
from clap.partition.settings import PartitionSettings
from clap.planner.data import ImageView
from clap.planner.pretrain import PlannerSettings
from clap.planner.qwen_settings import QwenPlannerSettings
from clap.promote.rule import PromotionRule
from clap.refresh.records import ConfigError, from_mapping, to_mapping, without_derived

# The refresh's stages, in order; `until` stops after one of them. Each stage is a flow that also runs alone.
STAGES = ("ingest", "planner", "label", "partition", "augment", "train", "promote", "report")
Stage = Literal["ingest", "planner", "label", "partition", "augment", "train", "promote", "report"]


@dataclass(frozen=True, slots=True)
class Sources:
    navsim_root: str  # a NAVSIM-format folder: navsim_logs/<split>/*.pkl and sensor_blobs/<split>/<log>/
    splits: tuple[str, ...] = ("pretrain", "trainval", "test")
    # the V2X service's inbox of vehicles' uploads (`clap v2x serve --inbox`), a NAVSIM folder too: its logs of
    # each split join the sources' in the split's one commit, each log its own cached task (so only new uploads
    # are read); a name the sources have already is not ingested twice (a quarantine row says so)
    inbox: str | None = None
    trusted_pickle: bool = False  # allow arbitrary globals in log pickles (only for files you made)


@dataclass(frozen=True, slots=True)
class Roadblocks:
    strategy: Literal["geofence", "navsim-route", "trace-cluster"] = "geofence"
    file: str | None = None  # the strategy's file: the geofence GeoJSON, or a fitted trace-cluster model
    map: str | None = None  # the GeoJSON map with scene words (planner hints, labeling context); default: file
    # GeoJSON polygons of the road surfaces the evaluation checks plans against (drivable-area compliance and the
    # PDM-shaped score, docs/evaluation.md); without one those two are not scored
    drivable_area: str | None = None


@dataclass(frozen=True, slots=True)
class Planner:
    backbone: str = "reference"  # reference (pretrained here), or a frozen VLM family read from model_dir
    model_dir: str | None = None
    # the reference planner's pretraining, and the fine-tuning budget of the upper bound the diagnostics measure
    settings: PlannerSettings = PlannerSettings()
    vlm: QwenPlannerSettings = QwenPlannerSettings()  # a VLM backbone's input sizes and trajectory decoder


@dataclass(frozen=True, slots=True)
class Labeling:
    labeler: Literal["kinematic", "claude"] = "kinematic"
    budget_usd: float | None = None  # a refresh spends at most this on the labeling API (None: no limit)
    allowed_failures: int = 0  # routes that may fail transiently (an API outage) before the refresh stops
    settings: LabelSettings = LabelSettings()
    spec: LabelerSpec = field(init=False)  # the labeler the label stage runs: kind and settings, made once here

    def __post_init__(self) -> None:
        object.__setattr__(self, "spec", LabelerSpec(self.labeler, self.settings))


@dataclass(frozen=True, slots=True)
class PartitionStage:
    train_on: str = "oracle"  # the partition the prompts train on: oracle (a synthetic world's) or the labeler's
    oracle: str | None = None  # a synthetic world's oracle/labels.parquet
    settings: PartitionSettings = PartitionSettings()


@dataclass(frozen=True, slots=True)
class Augment:
    editor: EditorSpec = EditorSpec()  # classical (CPU), or qwen with a local Qwen-Image-Edit folder
    settings: AugmentSettings = AugmentSettings()  # the conditions, the presets' seed, the geometry gate


@dataclass(frozen=True, slots=True)
class Prompts:
    methods: tuple[str, ...] = DEMO_METHODS
    seeds: int = 1
    protocol: Literal["test", "validation"] = "test"
    settings: ClapSettings = ClapSettings()  # every method's changes apply on top (clap/methods/registry.py)
    # the pixels held-out frames are evaluated in (clap prompts train --eval-views); None: clear, and each
    # augmentation condition as the editor made it
    eval_views: tuple[str, ...] | None = None


@dataclass(frozen=True, slots=True)
class Promotion:
    method: str = PRODUCT_METHOD  # the pairs of this method (seed `seed`) are the candidates
    seed: int = 0
    rule: PromotionRule = PromotionRule()


@dataclass(frozen=True, slots=True)
class Schedule:
    cron: str | None = None  # e.g. "0 3 * * *": `clap serve` runs the refresh then
    timezone: str = "UTC"


@dataclass(frozen=True, slots=True)
class Runner:
    kind: Literal["local", "dask", "ray"] = "local"  # local: each stage's own threads and worker processes
    # dask: the scheduler, tcp://HOST:PORT (its workers need PREFECT_API_URL); ray: the cluster as ray.init takes
    # it (auto: the one `ray start --head` runs on this machine; ray://HOST:10001 a remote one's client server)
    address: str | None = None
    # stages whose tasks need a worker that declares `resource` (dask worker --resources "GPU=1"; a Ray node's
    # GPUs, or its custom resource of that name): the editor's and a VLM backbone's; every other stage's tasks run
    # on any worker
    gpu_stages: tuple[str, ...] = ()
    resource: str = "GPU"


@dataclass(frozen=True, slots=True)
class RefreshConfig:
    """The run record: every stage's own typed settings, built and checked once (``load``/``parse``); the flows
    receive these records as they are."""

    catalog: str  # catalog root: a folder, or an object-store URI
    sources: Sources
    roadblocks: Roadblocks = Roadblocks()
    report: str | None = None  # the report's folder (default: report/ beside the catalog)
    planner: Planner = Planner()
    labeling: Labeling = Labeling()
    partition: PartitionStage = PartitionStage()
    augment: Augment | None = Augment()  # null: no edits (and no _aug method)
    prompts: Prompts = Prompts()
    promotion: Promotion = Promotion()
    schedule: Schedule = Schedule()
    runner: Runner = Runner()
    until: Stage = "report"
    name: str = "refresh"  # the deployment's name under `clap serve`
    # one ingestion record per split, made from sources and roadblocks (their checks run here)
    ingest: tuple[IngestSettings, ...] = field(init=False)

    def __post_init__(self) -> None:
        try:
            ingest = tuple(IngestSettings(split=split, strategy=self.roadblocks.strategy, geofence=self.roadblocks.file,
                                          trusted_pickle=self.sources.trusted_pickle) for split in self.sources.splits)
        except ClapError as exc:
            raise ConfigError(f"roadblocks: {exc}") from None
        object.__setattr__(self, "ingest", ingest)

    @property
    def stages(self) -> tuple[str, ...]:
        return STAGES[:STAGES.index(self.until) + 1]

    @property
    def map_file(self) -> str | None:
        return self.roadblocks.map or (self.roadblocks.file if self.roadblocks.strategy == "geofence" else None)

    @property
    def report_dir(self) -> str:
        if self.report:
            return self.report
        if "://" in self.catalog:
            raise ConfigError("report: a catalog on an object store needs a local report folder")
        return str(Path(self.catalog).parent / "report")

    @property
    def conditions(self) -> tuple[str, ...]:
        return () if self.augment is None else self.augment.settings.conditions

    @property
    def eval_views(self) -> tuple[str, ...]:
        if self.prompts.eval_views is not None:
            return self.prompts.eval_views
        return ("clear", *(f"{c}/edited" for c in self.conditions))


# A refresh config holds about a hundred values. YAML aliases can make a few lines stand for billions of them
# (each alias of a list of aliases multiplies), which a reader that walks or prints the value never finishes.
MAX_VALUES = 100_000


def _is_uri(text: str) -> bool:
    return "://" in text


def _resolve(config: RefreshConfig, base: Path) -> RefreshConfig:
    """Relative paths read against ``base``, the config file's folder."""
    def path(key: str, value: str | None) -> str | None:
        if value is None or _is_uri(value):
            return value
        if "\x00" in value:
            raise ConfigError(f"{key}: {value!r} holds a NUL byte; expected a path")
        try:
            return str((base / Path(value).expanduser()).resolve())
        except (RuntimeError, OSError, ValueError) as exc:  # ~user without a home, a symbolic link loop, ...
            raise ConfigError(f"{key}: cannot read {value!r} as a path ({exc})") from None

    r = dataclasses.replace
    return r(config, catalog=path("catalog", config.catalog), report=path("report", config.report),
             sources=r(config.sources, navsim_root=path("sources.navsim_root", config.sources.navsim_root),
                       inbox=path("sources.inbox", config.sources.inbox)),
             roadblocks=r(config.roadblocks, file=path("roadblocks.file", config.roadblocks.file),
                          map=path("roadblocks.map", config.roadblocks.map),
                          drivable_area=path("roadblocks.drivable_area", config.roadblocks.drivable_area)),
             planner=r(config.planner, model_dir=path("planner.model_dir", config.planner.model_dir)),
             partition=r(config.partition, oracle=path("partition.oracle", config.partition.oracle)),
             augment=None if config.augment is None else r(config.augment, editor=r(
                 config.augment.editor, model_dir=path("augment.editor.model_dir", config.augment.editor.model_dir))))


def _non_finite(record: Any, prefix: str = "") -> str | None:
    """The dotted key of the first number that is NaN or infinite (a NaN budget compares false with every spend,
    so it would never stop one), or None."""
    if dataclasses.is_dataclass(record):
        items = [(f.name, getattr(record, f.name)) for f in dataclasses.fields(record)]
    elif isinstance(record, dict):
        items = [(str(k), v) for k, v in record.items()]
    elif isinstance(record, (list, tuple)):
        items = [(f"[{i}]", v) for i, v in enumerate(record)]
    else:
        return None
    for name, value in items:
        key = f"{prefix}{name}" if name.startswith("[") or not prefix else f"{prefix}.{name}"
        if isinstance(value, float) and not math.isfinite(value):
            return f"{key}: expected a finite number, got {value}"
        found = _non_finite(value, key)
        if found:
            return found
    return None


def _too_many_values(values: Any) -> bool:
    """Whether the document holds more than MAX_VALUES values once its aliases are expanded (walked without
    recursion, and stopped at the bound, so a self-referencing alias ends too)."""
    stack, seen = [values], 0
    while stack:
        value = stack.pop()
        seen += 1
        if seen > MAX_VALUES:
            return True
        if isinstance(value, dict):
            stack.extend(value.keys())
            stack.extend(value.values())
        elif isinstance(value, (list, tuple, set, frozenset)):
            stack.extend(value)
    return False


def _one_line(text: str, limit: int = 500) -> str:
    """A message on one line and at most ``limit`` characters: a value quoted in it may be 100 kB of YAML."""
    head = text[:limit]
    if not head.isprintable():
        head = "".join(c if c.isprintable() else repr(c)[1:-1] for c in head)
    return head if len(text) <= limit else f"{head}... ({len(text)} characters)"


def check(config: RefreshConfig) -> RefreshConfig:
    """The checks across keys, and the files the config names, each refused with the key it is about. Each
    section's own values were checked when its record was made."""
    from clap.methods.registry import missing_edits

    def need(key: str, value: str | None, kind: str) -> None:
        if value is None or _is_uri(value):
            return
        p = Path(value)
        if not (p.is_dir() if kind == "folder" else p.is_file()):
            raise ConfigError(f"{key}: {value} is not a {kind}")

    stages = config.stages
    problem = _non_finite(config)
    if problem:
        raise ConfigError(problem)
    need("sources.navsim_root", config.sources.navsim_root, "folder")
    inbox, navsim_root = config.sources.inbox, config.sources.navsim_root
    if inbox is not None and _is_uri(inbox):
        raise ConfigError(f"sources.inbox: {inbox}: expected a local folder (the service moves uploads in by renames; "
                          "an inbox on an object store is not built)")
    need("sources.inbox", inbox, "folder")
    if inbox is not None and navsim_root is not None and not _is_uri(navsim_root) and \
            Path(inbox).resolve() == Path(navsim_root).resolve():
        raise ConfigError(f"sources.inbox: {inbox} is sources.navsim_root itself; expected the service's own folder "
                          "(each log would shadow itself)")
    if not config.sources.splits:
        raise ConfigError("sources.splits: expected at least one split")
    need("roadblocks.file", config.roadblocks.file, "file")
    need("roadblocks.map", config.roadblocks.map, "file")
    need("roadblocks.drivable_area", config.roadblocks.drivable_area, "file")
    if config.map_file is None and "planner" in stages:
        raise ConfigError("roadblocks.map: the planner, labeling and prompts read a GeoJSON map of the roadblocks "
                          "(its scene words); give one")
    if config.planner.backbone == "reference":
        if config.planner.model_dir is not None:
            raise ConfigError("planner.model_dir: the reference planner is pretrained here and reads no model folder")
        if "planner" in stages and "pretrain" not in config.sources.splits:
            raise ConfigError("sources.splits: the reference planner pretrains on the pretrain split; add it")
    else:
        from clap.planner.loading import VLM_KINDS

        if config.planner.backbone not in VLM_KINDS:
            raise ConfigError(f"planner.backbone: expected reference or one of {', '.join(VLM_KINDS)}, got "
                              f"{config.planner.backbone!r}")
        if config.planner.model_dir is None:
            raise ConfigError(f"planner.model_dir: the {config.planner.backbone} backbone is read from a local "
                              "folder (no weights can be downloaded)")
        need("planner.model_dir", config.planner.model_dir, "folder")
    if config.labeling.budget_usd is not None and config.labeling.budget_usd < 0:
        raise ConfigError(f"labeling.budget_usd: expected a number >= 0, got {config.labeling.budget_usd}")
    if config.labeling.allowed_failures < 0:
        raise ConfigError("labeling.allowed_failures: expected an integer >= 0")
    if config.partition.train_on not in ("oracle", config.labeling.labeler):
        raise ConfigError(f"partition.train_on: expected oracle or the labeler ({config.labeling.labeler}), got "
                          f"{config.partition.train_on!r}")
    if config.partition.train_on == "oracle" and config.partition.oracle is None and "train" in stages:
        raise ConfigError("partition.oracle: training on the oracle's partition needs the world's "
                          "oracle/labels.parquet; or set partition.train_on to the labeler")
    need("partition.oracle", config.partition.oracle, "file")
    if config.augment is not None:
        if _is_uri(config.catalog) and "augment" in stages:
            raise ConfigError(f"augment: edited images are written under <catalog>/augmented/ on a local file "
                              f"system, and catalog {config.catalog} is on an object store; set augment: null "
                              "(and drop the _aug methods), or use a local catalog")
        need("augment.editor.model_dir", config.augment.editor.model_dir, "folder")
    prompts = check_prompts(config.prompts)
    methods = prompts.methods
    for m, missing in missing_edits(methods, config.conditions).items():
        raise ConfigError(f"prompts.methods: {m} trains on {', '.join(missing)} edits, which augment leaves "
                          f"out; add them to augment.settings.conditions, or drop {m}")
    if "promote" in stages:
        if config.promotion.method not in methods or config.promotion.method == "frozen":
            raise ConfigError(f"promotion.method: expected one of the prompt methods trained ("
                              f"{', '.join(m for m in methods if m != 'frozen')}), got {config.promotion.method!r}")
        if config.promotion.seed not in range(config.prompts.seeds):
            raise ConfigError(f"promotion.seed: expected one of the seeds trained (0..{config.prompts.seeds - 1})")
    if config.runner.kind in ("dask", "ray") and not config.runner.address:
        raise ConfigError(f"runner.address: a {config.runner.kind} runner needs its cluster's address "
                          f"({'tcp://HOST:PORT' if config.runner.kind == 'dask' else 'auto, or ray://HOST:10001'})")
    if config.runner.kind == "local" and (config.runner.address or config.runner.gpu_stages):
        raise ConfigError("runner: address and gpu_stages are for a cluster (runner.kind: dask or ray)")
    for i, stage in enumerate(config.runner.gpu_stages):
        if stage not in STAGES:
            raise ConfigError(f"runner.gpu_stages[{i}]: expected one of {', '.join(STAGES)}, got {stage!r}")
    if config.schedule.cron is not None:
        _check_cron(config.schedule.cron)
    config.report_dir  # noqa: B018  (raises for an object-store catalog without a report folder)
    return config


def check_prompts(prompts: Prompts, where: str = "prompts") -> Prompts:
    """The prompts section checked, its method list expanded (``demo``, ``all``): for a refresh.yaml's, and for
    `clap prompts train`'s after its flags apply."""
    from clap.methods.registry import parse_methods

    try:
        methods = parse_methods(",".join(prompts.methods))
    except ClapError as exc:
        raise ConfigError(f"{where}.methods: {exc}") from None
    if prompts.seeds < 1:
        raise ConfigError(f"{where}.seeds: expected an integer >= 1, got {prompts.seeds}")
    for i, view in enumerate(prompts.eval_views or ()):
        try:
            parsed = ImageView.parse(view)
        except (ClapError, ValueError) as exc:
            raise ConfigError(f"{where}.eval_views[{i}]: {exc}") from None
        if parsed.condition != "clear" and parsed.condition not in CONDITIONS:
            raise ConfigError(f"{where}.eval_views[{i}]: {view!r}: expected clear or one of {', '.join(CONDITIONS)} "
                              "as the editor made it (/edited) or the world rendered it (/world)")
    return dataclasses.replace(prompts, methods=methods)


def load_prompts_section(path: str | Path) -> Prompts:
    """The ``prompts:`` section of a YAML file (a refresh.yaml, or a file holding that section alone), as the
    record a refresh reads; `clap prompts train --settings` takes it, and its flags override it."""
    path = Path(path)
    values = _read_document(path, "not a file (--settings takes a YAML file with a `prompts:` section)")
    if not isinstance(values, dict) or "prompts" not in values:
        raise ConfigError(f"{path}: expected a `prompts:` section, as refresh.yaml has (methods, seeds, protocol, "
                          "settings, eval_views)")
    try:
        return check_prompts(from_mapping(Prompts, values["prompts"], "prompts"))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {_one_line(str(exc))}") from None


def _check_cron(text: str) -> None:
    """Five fields, as cron has them; the scheduler reads the rest (names, ranges, steps)."""
    fields = text.split()
    if len(fields) != 5:
        raise ConfigError(f"schedule.cron: expected five fields (minute hour day month weekday), got {text!r}")


def parse(values: Any, base: Path | None = None, where: str = "the config") -> RefreshConfig:
    """A checked config from a plain mapping; relative paths read against ``base`` (default: they must be
    absolute already, as a flow's parameters are)."""
    try:
        config = from_mapping(RefreshConfig, values)
        if base is not None:
            config = _resolve(config, base)
        return check(config)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {_one_line(str(exc))}") from None


def parse_stored(values: Any) -> RefreshConfig:
    """A flow run's stored ``config`` parameter read back as its record: a deployment's mapping, or the dump of a
    record that also holds the fields the record makes itself (each split's IngestSettings, the labeler spec)."""
    return parse(without_derived(RefreshConfig, values))


def _read_document(path: Path, missing: str) -> Any:
    """The YAML document in ``path``, refused in one line when it is not a file (``missing`` says what to do), not
    UTF-8, not YAML, or larger than a config once its aliases are expanded."""
    if not path.is_file():
        raise ConfigError(f"{path}: {missing}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); expected a YAML file") from None
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({_one_line(' '.join(str(exc).split()))})") from None
    except RecursionError:  # PyYAML composes nested collections recursively
        raise ConfigError(f"{path}: not valid YAML (nested deeper than the reader follows)") from None
    if _too_many_values(values):
        raise ConfigError(f"{path}: the document expands to more than {MAX_VALUES:,} values (aliases of aliases?); "
                          "a refresh config holds about a hundred")
    return values


def load(path: str | Path) -> RefreshConfig:
    path = Path(path)
    values = _read_document(path, "no such config file (`clap refresh init` writes one)")
    return parse(values, path.resolve().parent, str(path))


def as_parameters(config: RefreshConfig) -> dict:
    """The config as a flow's JSON parameters (absolute paths): what a deployment stores and a rerun reads back."""
    return to_mapping(config)
