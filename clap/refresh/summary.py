"""What each stage of a refresh did, in one record per stage: the rows of its Prefect artifact and of the
terminal's closing table."""

from __future__ import annotations

from dataclasses import asdict, dataclass

COLUMNS = ("stage", "rows_in", "rows_out", "quarantined", "work", "cached", "seconds", "dollars", "note")


@dataclass(frozen=True, slots=True)
class StageSummary:
    stage: str
    rows_in: int  # what the stage read: logs, samples, routes, frames, jobs
    rows_out: int  # what it holds after the run: samples, predictions, labeled routes, edits, evaluations
    quarantined: int = 0  # rows it refused (bad input, flagged answers, gate rejections, kept pairs)
    work: int = 0  # units of work it had: log files, route chunks, roadblocks, prompt jobs
    cached: int = 0  # of those, how many were answered from the cache (nothing recomputed)
    seconds: float = 0.0
    dollars: float = 0.0  # paid API calls
    note: str = ""

    def row(self) -> dict:
        out = asdict(self)
        out["seconds"] = round(self.seconds, 1)
        out["dollars"] = round(self.dollars, 4)
        return out

