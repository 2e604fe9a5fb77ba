"""Prefect task: a frozen VLM from a local folder as the planner, its trajectory decoder trained on its features."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from prefect import task

from clap.catalog import Catalog
from clap.evaluate.notice import hint_words, notice_hints
from clap.hashing import file_digest, stable_hash
from clap.planner.artifacts import PlannerRef
from clap.planner.qwen_planner import check_model_dir, train_decoder
from clap.planner.qwen_settings import QwenPlannerSettings
from clap.version import code_version
from tasks.cache import CatalogCache, partition_content


def _code() -> str:
    # this module and everything it imports, found from the import graph (clap/version.py)
    return code_version(__name__)


def model_dir_fingerprint(model_dir: Path) -> list:
    """Names, sizes and modification times of the folder's files: reading gigabytes of weights to key a cache is
    what the load does anyway (the factory checks the weights hash on every load)."""
    return sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in model_dir.iterdir() if p.is_file())


def vlm_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    path = check_model_dir(parameters["model_dir"], parameters["family"])
    decoder = parameters["decoder"]
    return "vlm-planner-" + stable_hash(
        partition_content(cat, "samples", "pretrain"), parameters["family"], str(path), model_dir_fingerprint(path),
        dataclasses.asdict(parameters["settings"]), file_digest(decoder) if decoder else None, _code(),
        cat.instance_id(), length=32)


@task(cache_policy=CatalogCache(cache_key_fn=vlm_key), persist_result=True)
def pretrain_vlm(catalog_root: str, family: str, model_dir: str, settings: QwenPlannerSettings,
                 decoder: str | None = None) -> PlannerRef:
    notices = [hint_words(text) for text in notice_hints().values()]
    return train_decoder(Catalog(catalog_root), family, model_dir, settings, _code(), decoder, notices)
