"""Prefect tasks of the frozen planner, any backbone: predict a split, diagnose it as a target for CLAP."""

from __future__ import annotations

import dataclasses

from prefect import task

from clap.catalog import Catalog
from clap.hashing import file_digest, stable_hash
from clap.planner.artifacts import PlannerRef
from clap.planner.frozen import diagnose_planner, predict_split
from clap.planner.pretrain import PlannerSettings
from clap.version import code_version
from tasks.cache import CatalogCache, partition_content


def _code() -> str:
    # this module and everything it imports, found from the import graph (clap/version.py)
    return code_version(__name__)


def predict_key(context, parameters) -> str | None:
    cat = Catalog(parameters["catalog_root"])
    split, backbone = parameters["split"], parameters["planner"].backbone_hash
    # A split's predictions hold one planner's rows. While they are another planner's, no cached run of this one
    # describes the table: no key, so it runs (and writes this planner's rows back); while they are this planner's
    # (or none yet), the key is the same one every time, so a rerun with nothing new is read from the cache.
    record = cat.latest_commit_for("predictions", {"split": split})
    if record is not None and record.lineage is not None and record.lineage.config_hash != backbone:
        return None
    return "predict-" + stable_hash(partition_content(cat, "samples", split), split, backbone, _code(),
                                    cat.instance_id(), length=32)


def diagnose_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    return "diagnose-" + stable_hash(
        parameters["planner"].backbone_hash, partition_content(cat, "predictions", "test"),
        [partition_content(cat, "samples", s) for s in ("trainval", "test")], file_digest(parameters["oracle"]),
        file_digest(parameters["geofence"]),
        dataclasses.asdict(parameters["settings"]), _code(), cat.instance_id(), length=32)


@task(task_run_name="predict-{split}", cache_policy=CatalogCache(cache_key_fn=predict_key), persist_result=True)
def predict(catalog_root: str, planner: PlannerRef, split: str) -> int:
    return predict_split(Catalog(catalog_root), planner, split, _code())


@task(cache_policy=CatalogCache(cache_key_fn=diagnose_key), persist_result=True)
def diagnose(catalog_root: str, planner: PlannerRef, oracle: str, geofence: str, settings: PlannerSettings) -> dict:
    return diagnose_planner(Catalog(catalog_root), planner, oracle, geofence, settings, _code())
