"""Commit a run's job results as the ``prompts`` and ``evaluation`` tables, one partition per method and
partition source.

Each (protocol, method, partition sources) partition is replaced as a whole by the run's rows for it,
so the tables hold the newest run of every method while history keeps the
older ones. The commit is idempotent: a partition whose newest commit has the
same content key is not written again.
"""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict
from dataclasses import dataclass

import pyarrow as pa

from clap.catalog import Catalog, Lineage
from clap.evaluate.frame_safety import SUB_SCORES
from clap.hashing import stable_hash
from clap.jobs.run import JobResult, settings_hash
from clap.planner.artifacts import PlannerRef


SAFETY_COLUMNS = ("n_scored", "collision_rate", *SUB_SCORES)


@dataclass(frozen=True, slots=True)
class RunCommit:
    versions: dict[str, int]  # "table/protocol-or-split/method" -> version holding the rows
    written: tuple[str, ...]  # partitions written by this call (empty on an unchanged rerun)


def _prompt_rows(results: list[JobResult], planner: PlannerRef, partition_version: int) -> pa.Table:
    rows = []
    for r in results:
        settings = json.loads(r.settings_json)
        rows.append({
            "roadblock_id": r.job.scope, "method": r.job.method, "seed": r.job.seed, "protocol": r.job.protocol,
            "m": settings["m"], "n": settings["n"], "layer": settings["layer"],
            "readout": "suffix",  # every shipped method reads h from the suffix rows after P_B
            "backbone_hash": planner.backbone_hash, "partition_version": partition_version,
            "partition_source": r.job.labels, "settings_hash": settings_hash(r.settings_json), "settings_json": r.settings_json,
            "n_train_frames": r.n_train_frames, "train_losses_json": r.train_losses_json,
            "train_seconds": r.train_seconds, "path": r.prompts.path,
        })
    return pa.Table.from_pylist(rows)


def _evaluation_rows(results: list[JobResult], planner: PlannerRef, partition_version: int) -> pa.Table:
    rows = []
    for r in results:
        for row in r.rows:
            rows.append({
                "method": r.job.method, "roadblock_id": row.roadblock_id, "scope": r.job.scope, "subset": row.subset,
                "seed": r.job.seed, "split": r.job.eval_split, "ade": row.ade, "fde": row.fde,
                "n_frames": row.n_frames, "view": row.view, "backbone_hash": planner.backbone_hash,
                "partition_version": partition_version, "partition_source": r.job.labels,
                "eval_partition_source": r.job.eval_labels, "prompts_path": r.prompts.path if r.prompts else None,
                **{k: getattr(row, k) for k in SAFETY_COLUMNS},
            })
    return pa.Table.from_pylist(rows)


def commit_runs(catalog: Catalog, results: list[JobResult], planner: PlannerRef, partition_version: int,
                code: str) -> RunCommit:
    groups: dict[tuple[str, str, str, str], list[JobResult]] = defaultdict(list)
    for r in results:
        groups[(r.job.protocol, r.job.method, r.job.labels, r.job.eval_labels)].append(r)
    versions, written = {}, []
    for (protocol, method, labels, eval_labels), group in sorted(groups.items()):
        group.sort(key=lambda r: (r.job.scope, r.job.seed))
        key = stable_hash(planner.backbone_hash, partition_version, code,
                          [(dataclasses.asdict(r.job), r.prompts.digest if r.prompts else None, r.settings_json,
                            [dataclasses.asdict(x) for x in r.rows]) for r in group], length=32)
        split = group[0].job.eval_split
        targets = [("evaluation", {"split": split, "method": method, "partition_source": labels,
                                   "eval_partition_source": eval_labels}, _evaluation_rows)]
        if group[0].prompts is not None:
            targets.insert(0, ("prompts", {"protocol": protocol, "method": method, "partition_source": labels},
                               _prompt_rows))
        for table, partition, build in targets:
            name = f"{table}/{'/'.join(partition.values())}"
            previous = catalog.latest_commit_for(table, partition)
            if previous is not None and previous.lineage.content_key == key:
                versions[name] = previous.version
                continue
            lineage = Lineage(producer="tasks.train.commit_runs", code_version=code, config_hash=key,
                              inputs={"partition": partition_version, "planners": catalog.version("planners")},
                              content_key=key, partition=partition,
                              extra={"backbone_hash": planner.backbone_hash, "n_jobs": len(group)})
            versions[name] = catalog.write_table(table, build(group, planner, partition_version), lineage,
                                                 replace_where=partition)
            written.append(name)
    return RunCommit(versions, tuple(written))
