"""The refresh: one flow over every stage, ingest -> planner -> label -> partition -> augment -> train -> promote ->
report, each stage a flow that also runs alone (`clap ingest`, `clap label`, ...), configured by one refresh.yaml.

Every stage's work is cached on its inputs (log contents, table content keys, settings, code), so a refresh with
nothing new recomputes nothing, and a rerun of a failed refresh redoes only what failed and what follows it. A
stage that fails stops the refresh with one line naming it; each finished stage publishes a summary artifact.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

from prefect import flow
from prefect.runtime import deployment as run_deployment
from prefect.runtime import flow_run as run_flow

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.lease import hold
from clap.planner.artifacts import PlannerRef
from clap.refresh.config import RefreshConfig, Runner, parse_stored
from clap.refresh.summary import StageSummary
from clap.refresh.trust import refuse_trusted_pickle
from clap.navsim.settings import IngestSettings
from flows.augment import AugmentRun, augment_flow
from flows.ingest import IngestRun, ingest_flow
from flows.label import LabelRun, label_flow, refresh_budget_key
from flows.train import ClapRun, clap_flow
from flows.partition import partition_flow
from flows.planner import predict_flow, pretrain_flow, vlm_planner_flow
from flows.promote import promote_flow
from orchestration.runners import on_runner, stage_resources
from tasks.train import build_partition
from tasks.evaluate import evaluation_report
from tasks.refresh import publish_report_link, publish_stage


class StageFailed(ClapError):
    """A refresh stage raised: the message names the stage and the first line of why."""


@dataclass(frozen=True, slots=True)
class RefreshRun:
    stages: tuple[StageSummary, ...]
    planner: PlannerRef | None
    report: str | None  # the report's Markdown file
    promoted: tuple[str, ...]  # roadblocks whose current pair changed
    means: dict[str, dict[str, float]]
    # each stage's own run record, None where the stage did not run (`until`, or no augmentation)
    ingest_settings: tuple[IngestSettings, ...] = ()
    ingests: tuple[IngestRun, ...] = ()
    labeling: LabelRun | None = None
    augment: AugmentRun | None = None
    train: ClapRun | None = None

    @property
    def backbone_hash(self) -> str | None:
        return None if self.planner is None else self.planner.backbone_hash


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, ClapError) else f"{type(exc).__name__}: {text}"


@contextlib.contextmanager
def _stage(name: str, runner: Runner):
    t0 = time.monotonic()
    clock = {"t0": t0}
    try:
        with stage_resources(runner, name):
            yield clock
    except StageFailed:
        raise
    except Exception as exc:
        raise StageFailed(f"refresh stopped at stage {name}: {_one_line(exc)}") from exc


def _versions(catalog: str, *tables: str) -> dict[str, int | None]:
    cat = Catalog(catalog)
    return {t: cat.version(t) for t in tables}


def _split_version(catalog: str, table: str, split: str) -> int | None:
    record = Catalog(catalog).latest_commit_for(table, {"split": split})
    return None if record is None else record.version


@flow(name="refresh", validate_parameters=False)
def refresh_flow(config: RefreshConfig | dict, show_progress: bool | None = None) -> RefreshRun:
    """``config``: the run record as `clap.refresh.config.load` made it, used as it is; or, where a deployment or a
    rerun stored the parameters, its plain mapping (clap.refresh.config.as_parameters), held here to the file's
    rules."""
    cfg: RefreshConfig = config if isinstance(config, RefreshConfig) else parse_stored(config)
    deployment = run_deployment.id  # set when a schedule or the API started this run, not `clap refresh`
    if deployment:
        refuse_trusted_pickle(cfg, f"a run of deployment {deployment}")
    # one refresh per catalog at a time: a second one refuses here, before it reads or writes anything
    with hold(Catalog(cfg.catalog), f"refresh run {run_flow.id} ({run_flow.name})"):
        return _run_stages(cfg, show_progress)


def _run_stages(cfg: RefreshConfig, show_progress: bool | None) -> RefreshRun:
    catalog, stages, runner, done = cfg.catalog, cfg.stages, cfg.runner, []

    def finish(summary: StageSummary) -> None:
        done.append(summary)
        publish_stage(summary, return_state=True)  # a note on the run: its failure is not the stage's

    with _stage("ingest", runner) as clock:
        runs = [on_runner(ingest_flow, runner)(cfg.sources.navsim_root, settings, catalog, show_progress=show_progress,
                                               inbox=cfg.sources.inbox)
                for settings in cfg.ingest]
        finish(StageSummary("ingest", sum(r.commit.n_raw_frames for r in runs), sum(r.commit.n_samples for r in runs),
                            sum(r.commit.n_quarantined for r in runs), sum(r.commit.n_logs for r in runs),
                            sum(r.cached for r in runs), time.monotonic() - clock["t0"],
                            note=f"{len(runs)} splits; {sum(bool(r.commit.written) for r in runs)} committed"))
    planner: PlannerRef | None = None
    lab = aug = run = None
    if "planner" in stages:
        with _stage("planner", runner) as clock:
            before = {s: _split_version(catalog, "predictions", s) for s in cfg.sources.splits}
            planners_before = _versions(catalog, "planners")
            if cfg.planner.backbone == "reference":
                planner = pretrain_flow(catalog, cfg.map_file, cfg.planner.settings)
            else:
                planner = vlm_planner_flow(catalog, cfg.planner.backbone, cfg.planner.model_dir, cfg.planner.vlm)
            predict_flow(catalog, planner, cfg.sources.splits)
            unchanged = sum(_split_version(catalog, "predictions", s) == before[s] for s in cfg.sources.splits)
            n_samples = sum(r.commit.n_samples for r in runs)
            finish(StageSummary("planner", n_samples, 2 * n_samples, work=1 + len(cfg.sources.splits),
                                cached=unchanged + (_versions(catalog, "planners") == planners_before),
                                seconds=time.monotonic() - clock["t0"], note=f"backbone {planner.backbone_hash}"))
    labeled = [s for s in cfg.sources.splits if s != "pretrain"]
    if "label" in stages:
        with _stage("label", runner) as clock:
            spec = cfg.labeling.spec
            # the budget is the first run's and its reruns' together: `clap rerun` tags a rerun with that run's id
            lab = label_flow(catalog, spec, planner.backbone_hash, tuple(labeled), cfg.map_file,
                             cfg.labeling.budget_usd, show_progress=show_progress, budget_key=refresh_budget_key())
            plan = lab.plan.plan
            if lab.failed > cfg.labeling.allowed_failures:
                raise ClapError(f"{lab.failed} of {lab.sent} routes sent to the {spec.kind} labeler failed after the "
                                "SDK's retries (an API outage?); their answers are missing, so nothing downstream "
                                "ran. Rerun this refresh when the API answers (`clap rerun RUN_ID`): answered routes "
                                "are not sent again")
            finish(StageSummary("label", lab.plan.n_routes, lab.sent + len(plan.cached) + len(plan.triaged),
                                lab.flagged, lab.plan.n_routes, len(plan.cached) + len(plan.triaged),
                                time.monotonic() - clock["t0"], lab.dollars,
                                f"{spec.kind}: sent {lab.sent}, triaged {len(plan.triaged)}, failed {lab.failed}"))
    if "partition" in stages:
        with _stage("partition", runner) as clock:
            build = partition_flow(catalog, cfg.labeling.labeler, planner.backbone_hash, cfg.partition.settings)
            if cfg.partition.oracle is not None:
                build_partition(catalog, cfg.partition.oracle)
            finish(StageSummary("partition", build.counts.get("frames", 0), build.counts.get("challenging", 0),
                                build.counts.get("removed_validation", 0) + build.counts.get("removed_coherence", 0),
                                1, int(not build.rebuilt), time.monotonic() - clock["t0"],
                                note=f"{cfg.labeling.labeler} v{build.version}; challenging frames out"))
    if "augment" in stages and cfg.augment is not None:
        with _stage("augment", runner) as clock:
            spec = cfg.augment.editor
            aug = on_runner(augment_flow, runner)(catalog, spec, cfg.augment.settings, ("trainval", "test"), None,
                                                  cfg.partition.train_on, show_progress=show_progress)
            c = aug.counts
            finish(StageSummary("augment", c.edited + c.cached, c.edited + c.cached - c.rejected, c.rejected,
                                len(aug.shards), sum(s == "Cached" for s in aug.states),
                                time.monotonic() - clock["t0"], note=f"{spec.kind}: {', '.join(cfg.conditions)}"))
    if "train" in stages:
        with _stage("train", runner) as clock:
            label_version = None
            if cfg.partition.train_on != "oracle":
                commit = Catalog(catalog).latest_commit_for("partition", {"source": cfg.partition.train_on})
                label_version = None if commit is None else commit.version
            oracle = cfg.partition.oracle if cfg.partition.train_on == "oracle" else None
            run = on_runner(clap_flow, runner)(
                catalog, planner, oracle, cfg.map_file, cfg.prompts.methods, tuple(range(cfg.prompts.seeds)),
                cfg.prompts.settings, cfg.prompts.protocol, show_progress, labels=cfg.partition.train_on,
                label_partition_version=label_version, eval_views=cfg.eval_views,
                drivable_area=cfg.roadblocks.drivable_area)
            jobs = len(run.job_states)
            finish(StageSummary("train", jobs, jobs, 0, jobs, jobs - run.trained, time.monotonic() - clock["t0"],
                                note=f"{', '.join(cfg.prompts.methods)} x {cfg.prompts.seeds} seed(s); "
                                     f"{run.trained} trained"))
    promoted: tuple[str, ...] = ()
    if "promote" in stages:
        with _stage("promote", runner) as clock:
            p = cfg.promotion
            result = promote_flow(catalog, planner, p.method, p.seed, cfg.prompts.protocol, cfg.partition.train_on,
                                  p.rule)
            promoted = tuple(d.roadblock_id for d in result.decisions if d.outcome == "promoted")
            finish(StageSummary("promote", len(result.decisions), len(promoted), len(result.decisions) - len(promoted),
                                len(result.decisions), 0, time.monotonic() - clock["t0"],
                                note=f"{p.method}: {len(promoted)} promoted, "
                                     f"{len(result.decisions) - len(promoted)} kept"))
    report, means = None, {}
    if "report" in stages:
        with _stage("report", runner) as clock:
            figure = cfg.promotion.method if cfg.promotion.method in cfg.prompts.methods else None
            evaluation = evaluation_report(catalog, cfg.report_dir, "test", figure, planner.backbone_hash)
            report, means = str(evaluation.markdown), evaluation.means
            finish(StageSummary("report", len(means), len(evaluation.figures) + 1, 0, 1, 0,
                                time.monotonic() - clock["t0"], note=report))
            publish_report_link(report, return_state=True)
    return RefreshRun(tuple(done), planner, report, promoted, means, cfg.ingest, tuple(runs), lab, aug, run)
