"""A labeled segment, the strict tool schema the model answers through, and the validation of its answer.

The API enforces the schema's shape and enums when the tool is strict, but not every rule a segment list must
obey (indices inside the route, in order, no overlap), and a non-strict gateway may enforce nothing: every answer
is validated here with pydantic, whatever the server promised.
"""

from __future__ import annotations

import reprlib
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, create_model

from clap.errors import ClapError
from clap.labeling.taxonomy import AXES, Taxonomy

TOOL_NAME = "report_segments"
FIELDS = ("start_frame", "end_frame", *AXES, "reasoning")


class LabelValidationError(ClapError):
    """An answer that must not become a label; its message is what the model is told on the re-ask."""


@dataclass(frozen=True, slots=True)
class Segment:
    start_frame: int  # index into the route's frames, inclusive
    end_frame: int  # inclusive
    longitudinal: str
    lateral: str
    component: str
    uncertainty: str
    reasoning: str

    @property
    def fine_label(self) -> str:
        return f"{self.longitudinal}__{self.lateral}__{self.component}__{self.uncertainty}"


def tool_schema(taxonomy: Taxonomy) -> dict:
    """The JSON schema of the tool's input: ``{"segments": [...]}`` with the taxonomy's values as enums."""
    segment = {
        "type": "object",
        "properties": {
            "start_frame": {"type": "integer", "description": "first frame index of the segment (inclusive)"},
            "end_frame": {"type": "integer", "description": "last frame index of the segment (inclusive)"},
            **{axis: {"type": "string", "enum": list(taxonomy.allowed(axis))} for axis in AXES},
            "reasoning": {"type": "string", "description": "one or two sentences: what shows the decision"},
        },
        "required": list(FIELDS),
        "additionalProperties": False,
    }
    return {"type": "object", "properties": {"segments": {"type": "array", "items": segment}},
            "required": ["segments"], "additionalProperties": False}


def tool_definition(taxonomy: Taxonomy) -> dict:
    return {"name": TOOL_NAME, "strict": True, "input_schema": tool_schema(taxonomy),
            "description": "Report the route's decision segments (an empty list when there is none)."}


def _answer_model(taxonomy: Taxonomy) -> type[BaseModel]:
    enums = {axis: (Literal[taxonomy.allowed(axis)], ...) for axis in AXES}  # type: ignore[valid-type]
    item = create_model("SegmentAnswer", __config__=ConfigDict(extra="forbid"),
                        start_frame=(StrictInt, ...), end_frame=(StrictInt, ...),
                        reasoning=(str, Field(min_length=1)), **enums)
    return create_model("SegmentsAnswer", __config__=ConfigDict(extra="forbid"), segments=(list[item], ...))


def _brief(text: str, limit: int) -> str:
    """``text`` on one line and at most ``limit`` characters: the reason goes back to the model on the re-ask, so
    it names what was wrong without echoing a 100 kB answer (and paying for it)."""
    head = text[:limit]
    if not head.isprintable():
        head = "".join(c if c.isprintable() else repr(c)[1:-1] for c in head)
    return head if len(text) <= limit else f"{head}... ({len(text)} characters)"


_INPUT = reprlib.Repr()
_INPUT.maxlevel, _INPUT.maxstring, _INPUT.maxother, _INPUT.maxlong = 2, 60, 60, 40


def _shown(value: object) -> str:
    try:
        return _brief(_INPUT.repr(value), 100)
    except ValueError:  # an integer past Python's 4,300-digit str() limit
        return "a number too long to show"


def _explain(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:6]:
        where = ".".join(_brief(str(p), 40) for p in err["loc"])
        parts.append(f"{where}: {_brief(err['msg'], 200)} (got {_shown(err.get('input'))})")
    more = f"; and {exc.error_count() - 6} more" if exc.error_count() > 6 else ""
    return "; ".join(parts) + more


def parse_segments(tool_input: object, n_frames: int, taxonomy: Taxonomy) -> tuple[Segment, ...]:
    """The answer's segments, or a LabelValidationError saying what is wrong (unknown label, bad indices, overlap)."""
    try:
        answer = _answer_model(taxonomy).model_validate(tool_input)
    except ValidationError as exc:
        raise LabelValidationError(_explain(exc)) from None
    segments = tuple(Segment(**s.model_dump()) for s in answer.segments)
    last = n_frames - 1
    for k, s in enumerate(segments):
        if not 0 <= s.start_frame <= last or not 0 <= s.end_frame <= last:
            raise LabelValidationError(f"segments.{k}: frames {_shown(s.start_frame)}..{_shown(s.end_frame)} lie "
                                       f"outside the route's frames 0..{last}")
        if s.end_frame < s.start_frame:
            raise LabelValidationError(f"segments.{k}: end_frame {s.end_frame} comes before start_frame "
                                       f"{s.start_frame}")
    ordered = sorted(segments, key=lambda s: s.start_frame)
    for a, b in zip(ordered, ordered[1:]):
        if b.start_frame <= a.end_frame:
            raise LabelValidationError(f"segments overlap: {a.start_frame}..{a.end_frame} and "
                                       f"{b.start_frame}..{b.end_frame}; segments must not share a frame")
    return tuple(ordered)
