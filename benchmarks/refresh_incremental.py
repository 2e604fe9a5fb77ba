"""What a refresh recomputes: from scratch, with nothing new, and with one new log, in task runs executed and read
from the cache, and seconds, measured in one process against one Prefect API.

    python -m benchmarks.refresh_incremental --world DIR --out DIR [--quick] [--methods frozen,clap]
        [--conditions rain]

The world's logs but one trainval log are linked into DIR/logs (clap.navsim.view); the first refresh runs on them,
the second again with nothing new, the third after the held-back log is linked in. Writes DIR/refresh_incremental.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

SPLITS = ("pretrain", "trainval", "test")
TABLES = ("frames", "samples", "predictions", "augmented_frames", "prompts", "evaluation", "prompt_registry")
WORK = ("ingest", "planner-pretrain", "planner-predict", "augment", "clap")  # flows whose tasks are the work


def _refresh(parameters: dict) -> tuple[float, str, dict]:
    from flows.refresh import refresh_flow

    t0 = time.perf_counter()
    state = refresh_flow(parameters, show_progress=False, return_state=True)
    seconds = time.perf_counter() - t0
    if not state.is_completed():
        raise SystemExit(f"refresh failed: {state.message}")
    return seconds, str(state.state_details.flow_run_id), state.result()


def _counts(run_id: str) -> dict:
    from orchestration.task_runs import flow_run_tasks

    tasks = flow_run_tasks(run_id)
    by_flow: dict[str, Counter] = {}
    for t in tasks:
        by_flow.setdefault(t.flow, Counter())[t.state] += 1
    total = Counter(t.state for t in tasks)
    work = Counter(t.state for t in tasks if t.flow in WORK and not t.name.startswith(("find_logs", "commit",
                                                                                      "plan_run", "build_",
                                                                                      "roadblock_inputs")))
    return {"all": dict(total), "work": dict(work), "by_flow": {f: dict(c) for f, c in by_flow.items()}}


def stage_config(world: Path, out: Path, quick: bool, methods: str, conditions: str) -> tuple[Path, Path, str]:
    """DIR/logs (every log of ``world`` but its last trainval one) and DIR/refresh.yaml over it; returns the view,
    the config and the held-back log's name."""
    import yaml

    from clap.navsim.discover import log_paths
    from clap.navsim.view import link_logs
    from clap.refresh.template import world_config

    out.mkdir(parents=True, exist_ok=True)
    held_back = log_paths(world.resolve(), "trainval")[-1].stem
    view = link_logs(world, out / "logs", SPLITS, exclude=(held_back,))
    config = out / "refresh.yaml"
    values = yaml.safe_load(world_config(world, config, quick=quick, logs=view, methods=tuple(methods.split(","))))
    values["augment"] = (None if conditions == "none"
                         else {"editor": {"kind": "classical"}, "settings": {"conditions": conditions.split(",")}})
    config.write_text(yaml.safe_dump(values))
    return view, config, held_back


def measure(world: Path, out: Path, quick: bool = False, methods: str = "frozen,clap",
            conditions: str = "rain") -> dict:
    """The three refreshes against the Prefect API of the moment; their figures, also written to
    DIR/refresh_incremental.json."""
    from clap.catalog import Catalog
    from clap.navsim.view import link_logs
    from clap.refresh.config import as_parameters, load

    view, config, held_back = stage_config(world, out, quick, methods, conditions)
    parameters = as_parameters(load(config))
    results = {}
    for name, deliver in (("from scratch", False), ("nothing new", False), ("one new log", True)):
        if deliver:
            link_logs(world, view, SPLITS)
        seconds, run_id, run = _refresh(parameters)
        cat = Catalog(parameters["catalog"])
        results[name] = {"seconds": round(seconds, 1), "run": run_id, **_counts(run_id),
                         "stages": [s.row() for s in run.stages], "versions": {t: cat.version(t) for t in TABLES}}
        work = results[name]["work"]
        print(f"{name}: {seconds:.1f} s; work tasks executed {work.get('Completed', 0)}, cached "
              f"{work.get('Cached', 0)}; all task runs {results[name]['all']}", flush=True)
    doc = {"world": str(world.resolve()), "held_back": held_back, "methods": methods, "conditions": conditions,
           "quick": quick, "catalog": str(load(config).catalog), "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "runs": results}
    (out / "refresh_incremental.json").write_text(json.dumps(doc, indent=1))
    return doc


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--quick", action="store_true", help="Smoke-test budgets (the tiny world's tests use them).")
    parser.add_argument("--methods", default="frozen,clap")
    parser.add_argument("--conditions", default="rain", help="Comma-separated, or none.")
    args = parser.parse_args(argv)
    from prefect.testing.utilities import prefect_test_harness  # one local API for the three runs, then gone

    with prefect_test_harness(server_startup_timeout=120):
        measure(args.world, args.out, args.quick, args.methods, args.conditions)
    print(f"wrote {args.out / 'refresh_incremental.json'}")


if __name__ == "__main__":
    main()
