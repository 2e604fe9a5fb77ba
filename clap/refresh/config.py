"""The refresh's configuration (``refresh.yaml``): one frozen record, read strictly from YAML.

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

from clap.errors import ClapError
from clap.methods.registry import DEMO_METHODS, PRODUCT_METHOD
from clap.labeling.settings import LabelSettings
from clap.partition.settings import PartitionSettings
from clap.planner.train import TrainSettings
from clap.refresh.records import ConfigError, from_mapping, to_mapping

# The refresh's stages, in order; `until` stops after one of them. Each stage is a flow that also runs alone.
STAGES = ("ingest", "planner", "label", "partition", "augment", "train", "promote", "report")
Stage = Literal["ingest", "planner", "label", "partition", "augment", "train", "promote", "report"]


@dataclass(frozen=True, slots=True)
class Sources:
    navsim_root: str  # a NAVSIM-format folder: navsim_logs/<split>/*.pkl and sensor_blobs/<split>/<log>/
    splits: tuple[str, ...] = ("pretrain", "trainval", "test")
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
    pretrain: TrainSettings = TrainSettings()
    finetune: TrainSettings = TrainSettings(epochs=30, lr=5e-4, hint_rate=0.0)


@dataclass(frozen=True, slots=True)
class Labeling:
    labeler: Literal["kinematic", "claude"] = "kinematic"
    budget_usd: float | None = None  # a refresh spends at most this on the labeling API (None: no limit)
    allowed_failures: int = 0  # routes that may fail transiently (an API outage) before the refresh stops
    settings: LabelSettings = LabelSettings()


@dataclass(frozen=True, slots=True)
class PartitionStage:
    train_on: str = "oracle"  # the partition the prompts train on: oracle (a synthetic world's) or the labeler's
    oracle: str | None = None  # a synthetic world's oracle/labels.parquet
    settings: PartitionSettings = PartitionSettings()


@dataclass(frozen=True, slots=True)
class Augment:
    editor: Literal["classical", "qwen", "none"] = "classical"
    model_dir: str | None = None  # qwen: a local diffusers folder of Qwen-Image-Edit
    device: str = "cpu"
    conditions: tuple[str, ...] = ("rain", "dusk")


@dataclass(frozen=True, slots=True)
class Prompts:
    methods: tuple[str, ...] = DEMO_METHODS
    seeds: int = 1
    protocol: Literal["test", "validation"] = "test"
    settings: dict[str, Any] = field(default_factory=dict)  # ClapSettings overrides (clap prompts train --settings)


@dataclass(frozen=True, slots=True)
class Promotion:
    method: str = PRODUCT_METHOD  # the pairs of this method (seed `seed`) are the candidates
    seed: int = 0
    min_gain: float = 0.0
    normal_tolerance: float = 0.02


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
    catalog: str  # catalog root: a folder, or an object-store URI
    sources: Sources
    roadblocks: Roadblocks = Roadblocks()
    report: str | None = None  # the report's folder (default: report/ beside the catalog)
    planner: Planner = Planner()
    labeling: Labeling = Labeling()
    partition: PartitionStage = PartitionStage()
    augment: Augment = Augment()
    prompts: Prompts = Prompts()
    promotion: Promotion = Promotion()
    schedule: Schedule = Schedule()
    runner: Runner = Runner()
    until: Stage = "report"
    name: str = "refresh"  # the deployment's name under `clap serve`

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
        return () if self.augment.editor == "none" else self.augment.conditions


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
             sources=r(config.sources, navsim_root=path("sources.navsim_root", config.sources.navsim_root)),
             roadblocks=r(config.roadblocks, file=path("roadblocks.file", config.roadblocks.file),
                          map=path("roadblocks.map", config.roadblocks.map),
                          drivable_area=path("roadblocks.drivable_area", config.roadblocks.drivable_area)),
             planner=r(config.planner, model_dir=path("planner.model_dir", config.planner.model_dir)),
             partition=r(config.partition, oracle=path("partition.oracle", config.partition.oracle)),
             augment=r(config.augment, model_dir=path("augment.model_dir", config.augment.model_dir)))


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
    """The checks across keys, and the files the config names, each refused with the key it is about."""
    from clap.augment.settings import AugmentSettings
    from clap.methods.registry import METHODS, parse_methods
    from clap.methods.settings import settings_from_dict
    from clap.navsim.settings import IngestSettings
    from clap.promote.rule import PromotionRule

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
    if not config.sources.splits:
        raise ConfigError("sources.splits: expected at least one split")
    try:
        IngestSettings(split=config.sources.splits[0], strategy=config.roadblocks.strategy,
                       geofence=config.roadblocks.file)
    except ClapError as exc:
        raise ConfigError(f"roadblocks: {exc}") from None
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
        from clap.planner.factory import VLM_KINDS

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
    if config.augment.editor != "none":
        try:
            AugmentSettings(conditions=config.augment.conditions)
        except ClapError as exc:
            raise ConfigError(f"augment.conditions: {exc}") from None
    if config.augment.editor != "none" and _is_uri(config.catalog) and "augment" in stages:
        raise ConfigError(f"augment.editor: edited images are written under <catalog>/augmented/ on a local file "
                          f"system, and catalog {config.catalog} is on an object store; set augment.editor: none "
                          "(and drop the _aug methods), or use a local catalog")
    if config.augment.editor == "qwen":
        if config.augment.model_dir is None:
            raise ConfigError("augment.model_dir: the qwen editor is read from a local diffusers folder")
        need("augment.model_dir", config.augment.model_dir, "folder")
    try:
        methods = parse_methods(config.prompts.methods)
    except ClapError as exc:
        raise ConfigError(f"prompts.methods: {exc}") from None
    for m in methods:  # an augmentation method must not quietly train on fewer edits than its name says
        missing = [c for c in METHODS[m].changes.get("train_conditions", ()) if c not in config.conditions]
        if missing:
            raise ConfigError(f"prompts.methods: {m} trains on {', '.join(missing)} edits, which augment leaves "
                              f"out; add them to augment.conditions, or drop {m}")
    if config.prompts.seeds < 1:
        raise ConfigError(f"prompts.seeds: expected an integer >= 1, got {config.prompts.seeds}")
    try:
        settings_from_dict(config.prompts.settings)
    except ClapError as exc:
        raise ConfigError(f"prompts.settings: {exc}") from None
    if "promote" in stages:
        if config.promotion.method not in methods or config.promotion.method == "frozen":
            raise ConfigError(f"promotion.method: expected one of the prompt methods trained ("
                              f"{', '.join(m for m in methods if m != 'frozen')}), got {config.promotion.method!r}")
        if config.promotion.seed not in range(config.prompts.seeds):
            raise ConfigError(f"promotion.seed: expected one of the seeds trained (0..{config.prompts.seeds - 1})")
    try:
        PromotionRule(config.promotion.min_gain, config.promotion.normal_tolerance)
    except ClapError as exc:
        raise ConfigError(f"promotion: {exc}") from None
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


def load(path: str | Path) -> RefreshConfig:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file (`clap refresh init` writes one)")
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
    return parse(values, path.resolve().parent, str(path))


def as_parameters(config: RefreshConfig) -> dict:
    """The config as a flow's JSON parameters (absolute paths): what a deployment stores and a rerun reads back."""
    return to_mapping(config)
