"""How a labeler partition compares with a reference partition (the world's oracle): precision and recall of the
challenging frames per roadblock and overall, and how many proposed frames each step removed."""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from clap.catalog import Catalog
from clap.errors import ClapError


@dataclass(frozen=True, slots=True)
class Agreement:
    roadblock_id: str  # or "overall"
    frames: int  # frames both partitions label
    reference_challenging: int
    challenging: int
    true_positives: int

    @property
    def precision(self) -> float | None:
        return self.true_positives / self.challenging if self.challenging else None

    @property
    def recall(self) -> float | None:
        return self.true_positives / self.reference_challenging if self.reference_challenging else None


@dataclass(frozen=True, slots=True)
class PartitionReport:
    source: str
    reference: str | None
    rows: tuple[Agreement, ...]  # per roadblock, then overall
    steps: dict[str, int]  # decision step -> frames (validation, coherence: removed; kept)
    proposed_frames: int
    challenging_outside_reference: int  # challenging frames in roadblocks the reference does not label
    # overall agreement after each step: what the labeler proposed, what validation left, what coherence left
    stages: tuple[tuple[str, Agreement], ...] = ()

    def as_json(self) -> dict:
        return {"source": self.source, "reference": self.reference, "proposed_frames": self.proposed_frames,
                "steps": self.steps, "challenging_outside_reference": self.challenging_outside_reference,
                "stages": {name: {"challenging": a.challenging, "true_positives": a.true_positives,
                                  "precision": a.precision, "recall": a.recall} for name, a in self.stages},
                "roadblocks": [{"roadblock_id": a.roadblock_id, "frames": a.frames,
                                "reference_challenging": a.reference_challenging, "challenging": a.challenging,
                                "true_positives": a.true_positives, "precision": a.precision, "recall": a.recall}
                               for a in self.rows]}


def _agreement(name: str, df: pd.DataFrame) -> Agreement:
    return Agreement(name, len(df), int(df.ref.sum()), int(df.ours.sum()), int((df.ref & df.ours).sum()))


def compare_partitions(ours: pd.DataFrame, reference: pd.DataFrame) -> tuple[list[Agreement], int]:
    merged = ours[["token", "roadblock_id", "is_challenging"]].rename(columns={"is_challenging": "ours"}).merge(
        reference[["token", "is_challenging"]].rename(columns={"is_challenging": "ref"}), on="token")
    rows = [_agreement(rb, g) for rb, g in merged.groupby("roadblock_id", sort=True)]
    rows.append(_agreement("overall", merged))
    outside = ours[~ours.roadblock_id.isin(set(reference.roadblock_id)) & ours.is_challenging]
    return rows, len(outside)


def partition_report(catalog: Catalog, source: str, reference: str | None = "oracle",
                     version: int | None = None) -> PartitionReport:
    if catalog.version("partition") is None:
        raise ClapError(f"no partition in the catalog at {catalog.root}; run `clap partition build` first")
    part = catalog.read_table("partition", version=version).to_pandas()
    ours = part[part.source == source]
    if ours.empty:
        have = ", ".join(sorted(part.source.unique()))
        raise ClapError(f"the partition has no rows of source {source!r} (it has: {have}); "
                        f"run `clap partition build --labels {source}`")
    ref = part[part.source == reference] if reference else part.iloc[0:0]
    rows, outside = compare_partitions(ours, ref) if not ref.empty else ([], 0)
    steps: dict[str, int] = {}
    proposed = 0
    stages: list[tuple[str, Agreement]] = []
    if catalog.version("partition_decisions") is not None:
        dec = catalog.read_table("partition_decisions").to_pandas()
        dec = dec[dec.source == source]
        steps = {str(k): int(v) for k, v in dec.step.value_counts().sort_index().items()}
        proposed = int(dec.token.nunique())
        if not ref.empty:
            after_validation = set(dec.token) - set(dec.token[dec.step == "validation"])
            for name, tokens in (("proposed", set(dec.token)), ("after validation", after_validation),
                                 ("after coherence", set(dec.token[dec.step == "kept"]))):
                staged = ours.assign(is_challenging=ours.token.isin(tokens))
                stages.append((name, compare_partitions(staged, ref)[0][-1]))
    return PartitionReport(source, reference if not ref.empty else None, tuple(rows), steps, proposed, outside,
                           tuple(stages))
