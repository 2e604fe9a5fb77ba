"""Planner flows: pretrain and freeze (the reference planner, or a frozen VLM's decoder), predict a split, diagnose."""

from __future__ import annotations

from prefect import flow

from clap.planner.artifacts import PlannerRef
from clap.planner.pretrain import PlannerSettings
from orchestration.catalog_lease import holds_catalog
from tasks.frozen import diagnose, predict
from tasks.planner import pretrain


@flow(name="planner-pretrain", validate_parameters=False)
@holds_catalog()
def pretrain_flow(catalog_root: str, geofence: str, settings: PlannerSettings = PlannerSettings()) -> PlannerRef:
    return pretrain(catalog_root, geofence, settings)


@flow(name="vlm-planner", validate_parameters=False)
@holds_catalog()
def vlm_planner_flow(catalog_root: str, family: str, model_dir: str, settings=None,
                     decoder: str | None = None) -> PlannerRef:
    from clap.planner.qwen_settings import QwenPlannerSettings
    from tasks.vlm import pretrain_vlm

    return pretrain_vlm(catalog_root, family, model_dir, settings or QwenPlannerSettings(), decoder)


@flow(name="planner-predict", validate_parameters=False)
@holds_catalog()
def predict_flow(catalog_root: str, planner: PlannerRef, splits: tuple[str, ...]) -> dict[str, int]:
    return {split: predict(catalog_root, planner, split) for split in splits}


@flow(name="planner-diagnose", validate_parameters=False)
@holds_catalog()
def diagnose_flow(catalog_root: str, planner: PlannerRef, oracle: str, geofence: str,
                  settings: PlannerSettings = PlannerSettings()) -> dict:
    return diagnose(catalog_root, planner, oracle, geofence, settings)
