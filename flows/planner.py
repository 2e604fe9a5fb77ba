"""Reference-planner flows: pretrain and freeze, predict a split, report."""

from __future__ import annotations

from prefect import flow

from clap.planner.artifacts import PlannerRef
from clap.planner.pipeline import PlannerSettings
from tasks.planner import predict, pretrain, report


@flow(name="planner-pretrain", validate_parameters=False)
def pretrain_flow(catalog_root: str, geofence: str, settings: PlannerSettings = PlannerSettings()) -> PlannerRef:
    return pretrain(catalog_root, geofence, settings)


@flow(name="planner-predict", validate_parameters=False)
def predict_flow(catalog_root: str, planner: PlannerRef, splits: tuple[str, ...]) -> dict[str, int]:
    return {split: predict(catalog_root, planner, split) for split in splits}


@flow(name="planner-report", validate_parameters=False)
def report_flow(catalog_root: str, planner: PlannerRef, oracle: str, geofence: str,
                settings: PlannerSettings = PlannerSettings()) -> dict:
    return report(catalog_root, planner, oracle, geofence, settings)
