"""Planner flows: pretrain and freeze, predict a split, diagnose."""

from __future__ import annotations

from prefect import flow

from clap.planner.artifacts import PlannerRef
from clap.planner.pipeline import PlannerSettings
from tasks.planner import diagnose, predict, pretrain


@flow(name="planner-pretrain", validate_parameters=False)
def pretrain_flow(catalog_root: str, geofence: str, settings: PlannerSettings = PlannerSettings()) -> PlannerRef:
    return pretrain(catalog_root, geofence, settings)


@flow(name="planner-predict", validate_parameters=False)
def predict_flow(catalog_root: str, planner: PlannerRef, splits: tuple[str, ...]) -> dict[str, int]:
    return {split: predict(catalog_root, planner, split) for split in splits}


@flow(name="planner-diagnose", validate_parameters=False)
def diagnose_flow(catalog_root: str, planner: PlannerRef, oracle: str, geofence: str,
                  settings: PlannerSettings = PlannerSettings()) -> dict:
    return diagnose(catalog_root, planner, oracle, geofence, settings)
