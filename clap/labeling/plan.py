"""Which routes a labeling run sends (not cached, not triaged), and what sending them costs before it is done."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import pandas as pd

from clap.labeling.base import SegmentLabeler
from clap.labeling.cost import RequestEstimate, image_tokens, text_tokens
from clap.labeling.request import LabelingInstructions, map_text
from clap.labeling.routes import RouteInput
from clap.labeling.segments import tool_definition
from clap.labeling.settings import LabelSettings
from clap.labeling.store import CACHED_OUTCOMES
from clap.labeling.triage import TRIAGED_SPLITS, worth_sending

# the system prompt the API adds for tool use with a forced tool_choice (Anthropic's tool-use pricing table)
TOOL_OVERHEAD_TOKENS = 313
# a shorter prefix is not cached at all (the API ignores the breakpoint): the estimate then prices it uncached
MIN_CACHEABLE_TOKENS = 2048


@dataclass(frozen=True, slots=True)
class LabelPlan:
    keys: dict[str, str]  # route id -> request key
    send: tuple[str, ...]  # route ids to send, in order
    cached: tuple[str, ...]  # unchanged since they were labelled or flagged: never sent again
    triaged: tuple[str, ...]  # no frame above the route mean + delta: never sent
    newly_triaged: tuple[str, ...]  # triaged routes whose recorded state is not yet "triaged" with this key
    # cached routes whose current state is another key's: (route id, outcome, n_segments) of the answer to restore
    restored: tuple[tuple[str, str, int], ...] = ()


def plan_labels(routes: Sequence[RouteInput], labeler: SegmentLabeler, ade: Mapping[str, float], delta: float,
                history: pd.DataFrame) -> LabelPlan:
    """``history``: every ``label_requests`` row of the labeler, oldest first (store.request_history)."""
    keys = {r.route_id: labeler.request_key(r) for r in routes}
    current = {row.route_id: (row.request_key, row.outcome) for row in history.itertuples(index=False)}
    # any answer ever given to this exact request counts, not only the newest: a setting changed and changed
    # back must not pay for the same request twice
    answered = {(row.route_id, row.request_key): (row.outcome, int(row.n_segments))
                for row in history.itertuples(index=False) if row.outcome in CACHED_OUTCOMES}
    send, cached, triaged, newly, restored = [], [], [], [], []
    for r in routes:
        key = keys[r.route_id]
        previous = current.get(r.route_id)
        if (r.route_id, key) in answered:
            cached.append(r.route_id)
            if previous is None or previous[0] != key:
                restored.append((r.route_id, *answered[(r.route_id, key)]))
        elif r.split in TRIAGED_SPLITS and not worth_sending(r.tokens, ade, delta):
            triaged.append(r.route_id)
            if previous != (key, "triaged"):
                newly.append(r.route_id)
        else:
            send.append(r.route_id)
    return LabelPlan(keys, tuple(send), tuple(cached), tuple(triaged), tuple(newly), tuple(restored))


def prefix_tokens(instructions: LabelingInstructions, settings: LabelSettings) -> int:
    text = instructions.system + "\n\n" + instructions.taxonomy.as_text()
    if settings.structured == "tool":
        return text_tokens(text) + text_tokens(json.dumps(tool_definition(instructions.taxonomy))) + TOOL_OVERHEAD_TOKENS
    return text_tokens(text)


def estimate_request(route: RouteInput, instructions: LabelingInstructions, settings: LabelSettings,
                     output_tokens: float | None = None) -> RequestEstimate:
    per_image = image_tokens(settings.image_width, settings.image_height)
    text = text_tokens(map_text(route)) + sum(text_tokens(route.telemetry_line(i)) for i in range(len(route.frames)))
    return RequestEstimate(prefix_tokens(instructions, settings), text + per_image * len(route.frames),
                           round(output_tokens if output_tokens is not None else settings.expected_output_tokens))


def estimate_dollars(route: RouteInput, instructions: LabelingInstructions, settings: LabelSettings, output_tokens: float | None = None,
                     history: Sequence[dict] = (), first: bool = False) -> float:
    """One request's dollars as the dry run prices it (in the settings' mode, the prefix cached when it is long
    enough to be, written by the ``first`` request); ``history``: a re-ask's turns, priced as their text. A batch
    run reserves this from its budget before the request joins a batch."""
    e = estimate_request(route, instructions, settings, output_tokens)
    if history:
        e = RequestEstimate(e.prefix_tokens, e.route_tokens + text_tokens(json.dumps(list(history))), e.output_tokens)
    return e.dollars(settings.model, settings.mode == "batch", cached=e.prefix_tokens >= MIN_CACHEABLE_TOKENS,
                     first=first)


@dataclass(frozen=True, slots=True)
class CostEstimate:
    requests: int
    input_tokens: int  # prefix included
    output_tokens: int
    dollars: float  # in the chosen mode, with the prefix cached when it is long enough to be
    dollars_sync_uncached: float  # the same requests sent one by one without a prompt cache
    prefix_cached: bool


def estimate_cost(routes: Sequence[RouteInput], instructions: LabelingInstructions, settings: LabelSettings,
                  output_tokens: float | None = None) -> CostEstimate:
    batch = settings.mode == "batch"
    estimates = [estimate_request(r, instructions, settings, output_tokens) for r in routes]
    cacheable = prefix_tokens(instructions, settings) >= MIN_CACHEABLE_TOKENS
    return CostEstimate(
        requests=len(estimates),
        input_tokens=sum(e.prefix_tokens + e.route_tokens for e in estimates),
        output_tokens=sum(e.output_tokens for e in estimates),
        dollars=sum(e.dollars(settings.model, batch, cached=cacheable, first=(i == 0))
                    for i, e in enumerate(estimates)),
        dollars_sync_uncached=sum(e.dollars(settings.model, False, cached=False) for e in estimates),
        prefix_cached=cacheable)
