"""One prompt job: train a method's prompts for one scope and seed, then evaluate them on held-out frames.

A job is the unit the flow caches and retries (one per roadblock x method x seed; one per seed for the merged
scope). It writes only its content-addressed prompt file and returns a small record; the flow's commit step writes
the ``prompts`` and ``evaluation`` tables once for the whole run, so concurrent jobs never race on a table commit.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from typing import Any
from dataclasses import dataclass

import numpy as np

from clap.catalog import Catalog, FileRef
from clap.errors import ClapError
from clap.evaluate.frame_safety import SafetyInputs
from clap.evaluate.predict import predict_frames
from clap.evaluate.subsets import SubsetRow, subset_rows
from clap.hashing import stable_hash
from clap.methods.registry import METHODS, Recipe, augmentation_pairs, method
from clap.methods.settings import ClapSettings
from clap.partition.frames import (MERGED, EvalProtocol, LabelledFrames, assert_no_test_frames, concat_frames,
                                   eval_split, load_frames)
from clap.planner.artifacts import PlannerRef
from clap.planner.backbone import Backbone, require
from clap.planner.data import ImageView, NoImagesError
from clap.planner.loading import capabilities, load_backbone
from clap.prompting.prompt_set import PromptSet, store_prompts
from clap.train.batching import RoadblockInputs, prepare
from clap.train.recipes import train_method


@dataclass(frozen=True, slots=True)
class PromptJob:
    scope: str  # a roadblock id, or MERGED
    method: str
    seed: int
    protocol: EvalProtocol
    labels: str = "oracle"  # the partition source the prompts train on
    eval_labels: str = "oracle"  # the partition source whose held-out labels define hard and normal frames
    # the pixels the held-out frames are evaluated in: clear, <condition>/edited, <condition>/world (Table 3)
    eval_views: tuple[str, ...] = ("clear",)

    @property
    def eval_split(self) -> str:
        return eval_split(self.protocol)

    def settings(self, base: ClapSettings) -> ClapSettings:
        """The run's settings with this method's changes and this job's seed."""
        return dataclasses.replace(method(self.method).settings(base), seed=self.seed)


@dataclass(frozen=True, slots=True)
class JobIdentity:
    """What makes a prompt job the job it is: its record and the settings it trains with (the run's, with its
    method's changes and its seed). Its cache key, the settings the prompts table stores and their hash all derive
    from here."""

    job: PromptJob
    settings: ClapSettings

    @property
    def settings_json(self) -> str:
        return json.dumps(dataclasses.asdict(self.settings), sort_keys=True)

    @property
    def settings_hash(self) -> str:
        return settings_hash(self.settings_json)

    def key(self, *inputs: Any) -> str:
        """The job's identity with what it reads (``inputs``: the planner, the roadblock's data keys, the code)."""
        return stable_hash(dataclasses.asdict(self.job), self.settings_hash, *inputs, length=32)


def job_identity(job: PromptJob, run_settings: ClapSettings) -> JobIdentity:
    return JobIdentity(job, job.settings(run_settings))


@dataclass(frozen=True, slots=True)
class JobResult:
    job: PromptJob
    prompts: FileRef | None
    settings_json: str
    n_train_frames: int
    train_losses_json: str
    train_seconds: float
    rows: tuple[SubsetRow, ...]


def plan_jobs(roadblocks: list[str], methods: list[str], seeds: list[int], protocol: EvalProtocol,
              labels: str = "oracle", eval_labels: str | None = None,
              eval_views: tuple[str, ...] = ("clear",)) -> list[PromptJob]:
    """``eval_views``: the clear frames are always evaluated; a shifted view only for the methods Table 3 compares
    (frozen and the augmentation pairs), so the other methods' jobs cost what they did."""
    shifted = tuple(dict.fromkeys(v for v in eval_views if ImageView.parse(v).source != "original"))
    table3 = {"frozen", *(m for pair in augmentation_pairs() for m in pair)}
    jobs = []
    for name in methods:
        spec = method(name)
        sources = (labels, eval_labels or labels, ("clear", *shifted) if name in table3 else ("clear",))
        if not spec.trained:  # deterministic: one seed says it all
            jobs += [PromptJob(rb, name, 0, protocol, *sources) for rb in roadblocks]
        elif spec.merged:
            jobs += [PromptJob(MERGED, name, s, protocol, *sources) for s in seeds]
        else:
            jobs += [PromptJob(rb, name, s, protocol, *sources) for rb in roadblocks for s in seeds]
    return jobs


# Relative training cost per frame and epoch budget: the soft prompt recomputes all m + n of its rows every step
# (and runs a stage 1 for its gate), CLAP with a frozen P_A caches it with the prefix and recomputes n, CLAP that
# trains P_A on in stage 2 recomputes all m + n (measured on the validation split: 33 s, 16 s and 23 s per
# roadblock job)
_COST_PER_FRAME = {"soft_prompt": 2.0, "low_rank_adapter": 1.5}  # the adapter: measured level with clap
_COST_TRAINED_P_A = 1.5


def _cost_per_frame(job: PromptJob) -> float:
    spec = METHODS[job.method]
    if spec.changes.get("stage2_p_a") == "trained":
        return _COST_TRAINED_P_A
    return _COST_PER_FRAME.get(spec.recipe, 1.0)


def longest_first(jobs: list[PromptJob], train_frames: dict[str, int]) -> list[PromptJob]:
    """The jobs by expected training time, longest first (ties keep their order).

    Two workers take jobs in submission order; a long job taken last (the merged
    scope trains on every roadblock's frames) leaves one worker idle while it runs.
    Longest first bounds that idle tail by the shortest jobs instead.
    ``train_frames``: training frames per roadblock.
    """
    total = sum(train_frames.values())

    def cost(job: PromptJob) -> float:
        if not METHODS[job.method].trained:
            return 0.0
        frames = total if job.scope == MERGED else train_frames.get(job.scope, 0)
        return frames * _cost_per_frame(job)

    return sorted(jobs, key=cost, reverse=True)


class OneClassError(ClapError):
    """A roadblock's training frames are all challenging or all normal, and the method contrasts the two."""


def check_both_classes(job: PromptJob, recipe: Recipe, settings: ClapSettings, challenging) -> None:
    """Refuse, before training, a job whose method fits d* (CLAP's stage 1) or a gate on training frames of one
    class only, naming the roadblock and the counts."""
    contrasts = [what for what, used in (("d*", recipe == "clap_paper"), ("its gate", settings.gate is not None))
                 if used]
    if contrasts and (challenging.all() or not challenging.any()):
        raise OneClassError(f"job {job}: the training frames of {job.scope} ({job.protocol} protocol) are "
                            f"{int(challenging.sum())} challenging and {int((~challenging).sum())} normal; "
                            f"{job.method} contrasts the two to fit {' and '.join(contrasts)}, so it needs both")


def check_methods(planner: PlannerRef, methods: list[str]) -> None:
    """Refuse, before any training, a method that needs something the backbone cannot do."""
    for name in methods:
        require(name, method(name).needs, planner.kind, capabilities(planner.kind), planner.backbone_hash)


def run_job(catalog: Catalog, planner: PlannerRef, job: PromptJob, settings: ClapSettings, partition_version: int,
            validation_version: int | None, roadblocks: list[str], notice: dict[str, list[str]],
            drivable_area: str | None = None) -> JobResult:
    """Train (unless the method needs no training) and evaluate one job; the backbone is asserted frozen.
    ``drivable_area``: the map's GeoJSON of road surfaces the plans' drivable-area compliance is checked against
    (None: not checked)."""
    check_methods(planner, [job.method])
    return run_recipe(catalog, planner, job, job.settings(settings), method(job.method).recipe, partition_version,
                      validation_version, roadblocks, notice, drivable_area=drivable_area)


Trainer = Callable[[Backbone, RoadblockInputs, ClapSettings, Recipe], PromptSet]


def run_recipe(catalog: Catalog, planner: PlannerRef, job: PromptJob, settings: ClapSettings, recipe: Recipe | None,
               partition_version: int, validation_version: int | None, roadblocks: list[str],
               notice: dict[str, list[str]], train: Trainer = train_method,
               drivable_area: str | None = None) -> JobResult:
    """``run_job`` with its recipe, settings and trainer given (research variants are not registered methods):
    train with ``recipe`` (None: nothing is trained), then evaluate on the job's held-out frames."""
    model = load_backbone(catalog, planner)  # checked against planner.backbone_hash: no second pass over the weights
    scope = roadblocks if job.scope == MERGED else [job.scope]
    pset, n_train, losses, seconds = None, 0, {}, 0.0
    if recipe is not None:
        frames = training_frames(catalog, model.cameras, job, settings, partition_version, validation_version, scope)
        idx = np.arange(len(frames))
        challenging, codes = frames.torch_labels(idx)
        check_both_classes(job, recipe, settings, challenging)
        inputs = prepare(model, model.inputs(frames.data, idx), frames.data.future, challenging, codes)
        t0 = time.perf_counter()
        pset = train(model, inputs, settings, recipe)
        seconds, n_train, losses = time.perf_counter() - t0, len(frames), pset.losses
        pset = dataclasses.replace(pset, method=job.method, seconds=seconds)
    if job.method == "notice" and any(rb not in notice for rb in scope):
        raise ClapError(f"job {job}: the notice method has no hint words for roadblock {job.scope}")
    rows, safety = [], None
    for label in job.eval_views:
        try:
            held = load_frames(catalog, model.cameras, partition_version, scope, "eval", job.protocol,
                               validation_version, source=job.eval_labels, view=ImageView.parse(label))
        except NoImagesError:
            if label == "clear":
                raise
            continue  # a shifted view without images of this scope: no rows (the report counts frames per view)
        pred = predict_frames(model, held.data, pset, settings.layer, notice if job.method == "notice" else None)
        if safety is None:  # every view's frames are frames of the same samples: their scenes are read once
            safety = SafetyInputs.load(catalog, held.data.tokens, drivable_area)
        rows += subset_rows(held.data.roadblock_ids, pred.ade, pred.fde, held.challenging, held.phase,
                            pred.applied, view=label, safety=safety.score(held.data.tokens, pred.trajectory))
    if model.weights_hash() != planner.backbone_hash:
        raise RuntimeError(f"job {job}: the frozen backbone's weights changed")
    ref = store_prompts(catalog, pset) if pset is not None else None
    return JobResult(job, ref, JobIdentity(job, settings).settings_json, n_train, json.dumps(losses), seconds,
                     tuple(rows))


def training_frames(catalog: Catalog, cameras, job: PromptJob, settings: ClapSettings, partition_version: int,
                    validation_version: int | None, scope: list[str]) -> LabelledFrames:
    """The job's training frames as recorded, plus their kept edits in each of ``settings.train_conditions``; no
    test frame, edited or not, ever gets through."""
    parts = [load_frames(catalog, cameras, partition_version, scope, "train", job.protocol, validation_version,
                         source=job.labels)]
    for condition in settings.train_conditions:
        try:
            parts.append(load_frames(catalog, cameras, partition_version, scope, "train", job.protocol,
                                     validation_version, source=job.labels, view=ImageView(condition, "edited")))
        except NoImagesError:  # every edit of the scope rejected (or none made): the originals train alone
            continue
    frames = concat_frames(parts)
    assert_no_test_frames(catalog, frames.data.tokens, f"job {job}")
    return frames


def settings_hash(settings_json: str) -> str:
    return stable_hash(json.loads(settings_json))


def run_job_at(catalog_root: str, planner: PlannerRef, job: PromptJob, settings: ClapSettings,
               partition_version: int, validation_version: int | None, roadblocks: list[str],
               notice: dict[str, list[str]], drivable_area: str | None = None) -> JobResult:
    """``run_job`` from plain, picklable arguments: the entry point of a worker process."""
    return run_job(Catalog(catalog_root), planner, job, settings, partition_version, validation_version, roadblocks,
                   notice, drivable_area)
