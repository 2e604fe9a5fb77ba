"""Prefect tasks that pretrain the planner: the reference planner (every weight), or a frozen VLM's trajectory decoder.

Each lives in its own module's import graph: the reference planner's key never sees the Qwen-VL code, so an edit
there does not retrain it (clap/version.py derives a key's code from what its module imports).
"""

from __future__ import annotations

import dataclasses

from prefect import task

from clap.catalog import Catalog
from clap.hashing import file_digest, stable_hash
from clap.planner.artifacts import PlannerRef
from clap.planner.pretrain import PlannerSettings, pretrain_planner
from clap.version import code_version
from tasks.cache import CatalogCache, partition_content


def _code() -> str:
    # this module and everything it imports, found from the import graph (clap/version.py)
    return code_version(__name__)


def pretrain_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    return "pretrain-" + stable_hash(
        partition_content(cat, "samples", "pretrain"), file_digest(parameters["geofence"]),
        dataclasses.asdict(parameters["settings"]), _code(), cat.instance_id(), length=32)


@task(cache_policy=CatalogCache(cache_key_fn=pretrain_key), persist_result=True)
def pretrain(catalog_root: str, geofence: str, settings: PlannerSettings) -> PlannerRef:
    return pretrain_planner(Catalog(catalog_root), geofence, settings, _code())
