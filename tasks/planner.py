"""Prefect tasks of the reference planner: pretrain, predict, report."""

from __future__ import annotations

import dataclasses

from prefect import task

from clap.catalog import Catalog
from clap.hashing import file_digest, stable_hash
from clap.planner.artifacts import PlannerRef
from clap.planner.pipeline import PlannerSettings, planner_report, predict_split, pretrain_planner
from clap.version import code_version
from tasks.cache import partition_content

PLANNER_CODE = ("clap.planner", "clap.metrics", "clap.catalog", "clap.navsim.ingest", "data_catalog")


def _code() -> str:
    return code_version(*PLANNER_CODE)


def pretrain_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    return "pretrain-" + stable_hash(
        partition_content(cat, "samples", "pretrain"), file_digest(parameters["geofence"]),
        dataclasses.asdict(parameters["settings"]), _code(), cat.instance_id(), length=32)


def predict_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    return "predict-" + stable_hash(partition_content(cat, "samples", parameters["split"]), parameters["split"],
                                    parameters["planner"].backbone_hash, _code(), cat.instance_id(), length=32)


def report_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    return "report-" + stable_hash(
        parameters["planner"].backbone_hash, partition_content(cat, "predictions", "test"),
        [partition_content(cat, "samples", s) for s in ("trainval", "test")], file_digest(parameters["oracle"]),
        file_digest(parameters["geofence"]),
        dataclasses.asdict(parameters["settings"]), _code(), cat.instance_id(), length=32)


@task(cache_key_fn=pretrain_key, persist_result=True)
def pretrain(catalog_root: str, geofence: str, settings: PlannerSettings) -> PlannerRef:
    return pretrain_planner(Catalog(catalog_root), geofence, settings, _code())


@task(task_run_name="predict-{split}", cache_key_fn=predict_key, persist_result=True)
def predict(catalog_root: str, planner: PlannerRef, split: str) -> int:
    return predict_split(Catalog(catalog_root), planner, split, _code())


@task(cache_key_fn=report_key, persist_result=True)
def report(catalog_root: str, planner: PlannerRef, oracle: str, geofence: str, settings: PlannerSettings) -> dict:
    return planner_report(Catalog(catalog_root), planner, oracle, geofence, settings, _code())
