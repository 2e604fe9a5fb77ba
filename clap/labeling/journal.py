"""The sync labeling journal: each answer durable the moment it arrives, before its worker sends anything else.

A chunk's answers reach the labeling tables together, when the chunk ends (one commit per table, so the tables stay
a few files per chunk rather than one per route). Until then each answer is one small JSON file under the catalog's
``label_journal`` dataset, ``files/label_journal/<labeler>/<answer id>.json``, written to a temporary name and
renamed. The chunk's commit records in each table's lineage the answer ids it wrote, then discards their files; a
run killed before that leaves them, and the next run commits them (each table skipping the ids its lineage already
holds, so a commit killed half-way is finished, not repeated) before it plans what to send. A kill so re-sends at
most the requests that were in flight: one per worker.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import posixpath
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import pyarrow.fs as pafs

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.faults import commit_point
from clap.labeling.base import LabelOutcome
from clap.labeling.routes import RouteInput
from clap.labeling.store import commit_outcomes, outcome_from_json, outcome_to_json

DATASET = "label_journal"
log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class JournalEntry:
    """One answer and what its commit needs that the outcome does not say."""

    outcome: LabelOutcome  # its answer_id names the entry
    model: str
    instructions_hash: str
    budget_key: str | None  # label_usage.budget_key of its usage rows

    def __post_init__(self) -> None:
        if not self.outcome.answer_id:
            raise ClapError(f"route {self.outcome.route_id}: a journal entry needs the outcome's answer_id")


def new_answer_id() -> str:
    return uuid.uuid4().hex


class AnswerJournal:
    """The journal of one labeler in ``catalog`` (its files sit where the catalog keeps files)."""

    def __init__(self, catalog: Catalog, labeler: str) -> None:
        spec = catalog.spec.get(DATASET)
        if spec.kind != "files":
            raise ClapError(f"dataset {DATASET!r} is declared as {spec.kind}, not files")
        if not labeler or "/" in labeler:
            raise ClapError(f"labeler {labeler!r} cannot name a journal folder")
        self._fs, root = pafs.FileSystem.from_uri(catalog.root)
        self.folder = posixpath.join(root, "files", DATASET, labeler)

    def _path(self, answer_id: str) -> str:
        if not answer_id or not all(c.isalnum() for c in answer_id):
            raise ClapError(f"answer id {answer_id!r}: expected letters and digits only")
        return posixpath.join(self.folder, f"{answer_id}.json")

    def write(self, entry: JournalEntry) -> None:
        data = json.dumps({"outcome": outcome_to_json(entry.outcome), "model": entry.model,
                           "instructions_hash": entry.instructions_hash, "budget_key": entry.budget_key},
                          sort_keys=True).encode()
        final = self._path(entry.outcome.answer_id)
        self._fs.create_dir(self.folder, recursive=True)
        tmp = posixpath.join(self.folder, f".{entry.outcome.answer_id}.{uuid.uuid4().hex}.tmp")
        with self._fs.open_output_stream(tmp) as stream:
            stream.write(data)
        commit_point(f"files:{DATASET}:written")  # whole under a temporary name, not yet an entry
        self._fs.move(tmp, final)  # atomic on a local filesystem; an object store's PUT is whole or absent
        commit_point(f"files:{DATASET}:renamed")  # the answer is durable: a kill from here re-sends nothing

    def entries(self) -> list[JournalEntry]:
        """Every entry, oldest first (by the time its file was written); temporary files are not entries."""
        infos = self._fs.get_file_info(pafs.FileSelector(self.folder, allow_not_found=True))
        found = sorted((i for i in infos if i.type == pafs.FileType.File and i.base_name.endswith(".json")
                        and not i.base_name.startswith(".")), key=lambda i: (i.mtime_ns or 0, i.base_name))
        out = []
        for info in found:
            with self._fs.open_input_stream(info.path) as stream:
                raw = json.loads(stream.read())
            out.append(JournalEntry(outcome_from_json(raw["outcome"]), raw["model"],
                                    raw.get("instructions_hash", raw.get("prompt_hash")),
                                    raw["budget_key"]))
        return out

    def discard(self, answer_ids: Iterable[str]) -> None:
        """Remove the entries of committed answers (one missing already is fine: a discard a kill interrupted)."""
        removed = False
        for answer_id in answer_ids:
            try:
                self._fs.delete_file(self._path(answer_id))
                removed = True
            except FileNotFoundError:
                continue
        if removed:
            commit_point(f"files:{DATASET}:discarded")


def journaling(journal: AnswerJournal, model: str, instructions_hash: str, budget_key: str | None,
               keep: Callable[[LabelOutcome], None]) -> Callable[[LabelOutcome], None]:
    """A labeler's ``on_outcome`` that journals the outcome of every request sent (a budget stop with nothing paid
    was never sent), under a new answer id, before it hands the outcome to ``keep``."""

    def record(outcome: LabelOutcome) -> None:
        if outcome.issue_kind != "budget" or outcome.usage:
            outcome = dataclasses.replace(outcome, answer_id=new_answer_id())
            journal.write(JournalEntry(outcome, model, instructions_hash, budget_key))
        keep(outcome)

    return record


@dataclass(frozen=True, slots=True)
class Recovered:
    answers: int  # journaled answers committed now (a run died before it committed them)
    dollars: float
    left: int  # entries whose route was not found (left in the journal)


def commit_journal(catalog: Catalog, labeler: str, read_routes: Callable[[set[str]], Sequence[RouteInput]],
                   code: str) -> Recovered:
    """Commit every entry of ``labeler``'s journal (each table skipping the answers it holds), then discard them.
    ``read_routes``: the RouteInputs of a set of route ids (an entry whose route it does not return stays)."""
    journal = AnswerJournal(catalog, labeler)
    entries = journal.entries()
    if not entries:
        return Recovered(0, 0.0, 0)
    by_id = {r.route_id: r for r in read_routes({e.outcome.route_id for e in entries})}
    known = [e for e in entries if e.outcome.route_id in by_id]
    if len(known) < len(entries):
        log.warning("%d journaled answer(s) name routes that were not found: left in the journal",
                    len(entries) - len(known))
    groups: dict[tuple[str, str, str | None], list[LabelOutcome]] = {}
    for e in known:
        groups.setdefault((e.model, e.instructions_hash, e.budget_key), []).append(e.outcome)
    for (model, instructions_hash, budget_key), outcomes in groups.items():
        commit_outcomes(catalog, [by_id[o.route_id] for o in outcomes], outcomes, [], labeler, model, instructions_hash,
                        code, budget_key=budget_key)
    journal.discard(e.outcome.answer_id for e in known)
    dollars = sum(u.dollars(e.model, e.outcome.batch) for e in known for u in e.outcome.usage)
    return Recovered(len(known), dollars, len(entries) - len(known))
