"""Hostile answers through the labeler's validation (clap.labeling.claude.validate_message -> parse_segments).

Property: whatever the model (or a gateway in front of it) returns as the tool's input or as JSON text, the answer
becomes valid segments (inside the route, in order, no overlap, the taxonomy's values, text the catalog can store)
or a LabelValidationError whose reason is one line, short enough to send back on the re-ask; never another
exception. Cases: random JSON-like trees, the schema's fields with wrong types, out-of-range and overlapping frames,
huge and unencodable strings, and JSON text that is truncated, nested deeper than any parser recurses, or holds
numbers of thousands of digits. benchmarks/fuzz.py runs the same properties longer.
"""

from __future__ import annotations

import json

import anthropic
from hypothesis import given
from hypothesis import strategies as st

from clap.labeling.claude import validate_message
from clap.labeling.routes import RouteFrame, RouteInput
from clap.labeling.segments import FIELDS, TOOL_NAME, LabelValidationError, Segment
from clap.labeling.taxonomy import AXES, load_taxonomy
from clap.navsim.map_context import MapContext
from tests.fixtures import fuzz_values as fv

TAXONOMY = load_taxonomy()
MAX_REASON = 2000  # told to the model on the re-ask: it names the problem, it does not echo the answer


def route(n_frames: int) -> RouteInput:
    frames = tuple(RouteFrame(f"t{i}", 0.5 * i, 5.0, 0.0, 0.0, float(i), 0.0, 0.0, "/nonexistent.jpg")
                   for i in range(n_frames))
    return RouteInput("log:t0", "rb", "trainval", "log", frames, MapContext("no", "2", "arterial"))


def message(structured: str, answer: object, stop_reason: str = "end_turn") -> anthropic.types.Message:
    """A Messages API response carrying ``answer``: the forced tool call's input, or (json) its text."""
    if structured == "tool":
        content = [{"type": "tool_use", "id": "toolu_1", "name": TOOL_NAME, "input": answer}]
    else:
        content = [{"type": "text", "text": answer}]
    # model_construct: the SDK builds responses without validating them, so nothing checks the input's type
    blocks = [anthropic.types.ToolUseBlock.model_construct(**c) if c["type"] == "tool_use"
              else anthropic.types.TextBlock.model_construct(**c) for c in content]
    return anthropic.types.Message.model_construct(
        id="msg_1", type="message", role="assistant", model="claude", content=blocks, stop_reason=stop_reason,
        stop_sequence=None, usage=anthropic.types.Usage(input_tokens=1, output_tokens=1))


# ------------------------------------------------------------------ the cases
def _label(axis: str) -> st.SearchStrategy:
    return st.one_of(st.sampled_from(TAXONOMY.allowed(axis)), st.sampled_from(TAXONOMY.allowed(axis)),
                     fv.TEXTS, fv.JSON_VALUES)


# 10**5000: past the 4,300 digits str() takes (tool input built in Python, not parsed from JSON)
_FRAME = st.one_of(st.integers(-3, 20), fv.INTS, fv.JSON_VALUES, st.floats(-2, 20), st.booleans(),
                   st.just(10**5000))
_REASONING = st.one_of(st.text(max_size=40), fv.TEXTS, fv.JSON_VALUES)


@st.composite
def segment_trees(draw) -> dict:
    """A segment: the schema's fields, each sometimes wrong, some left out, some added."""
    seg = {"start_frame": draw(_FRAME), "end_frame": draw(_FRAME), "reasoning": draw(_REASONING),
           **{axis: draw(_LABELS[axis]) for axis in AXES}}
    for key in draw(st.lists(st.sampled_from(FIELDS), max_size=2)):
        seg.pop(key, None)
    if draw(st.integers(0, 9)) == 0:
        seg[draw(fv.SHORT_TEXTS)] = draw(fv.JSON_VALUES)
    return seg


_LABELS = {axis: _label(axis) for axis in AXES}
_SEGMENTS = st.lists(segment_trees(), max_size=5)
_TOP = st.one_of(
    st.fixed_dictionaries({"segments": _SEGMENTS}),
    st.fixed_dictionaries({"segments": _SEGMENTS}),
    st.fixed_dictionaries({"segments": st.one_of(fv.JSON_VALUES, st.lists(fv.JSON_VALUES, max_size=4))}),
    fv.JSON_VALUES,
    st.dictionaries(fv.TEXTS, fv.JSON_VALUES, max_size=3),
)


@st.composite
def json_texts(draw) -> str:
    """The output_config mode's text: a tree's JSON, cut, nested past any recursion limit, or huge numbers."""
    kind = draw(st.sampled_from(("tree", "tree", "cut", "deep", "digits", "noise")))
    if kind == "deep":
        return draw(st.sampled_from(("[", '{"segments":[', '{"a":'))) * draw(st.sampled_from((1000, 100_000)))
    if kind == "digits":
        return '{"segments": [{"start_frame": ' + "9" * draw(st.sampled_from((4301, 20_000))) + "}]}"
    if kind == "noise":
        return draw(fv.TEXTS)
    tree = draw(_TOP)
    try:
        text = json.dumps(tree, allow_nan=True)
    except ValueError:  # 10**5000 has no decimal text in Python (str() stops at 4,300 digits): a long number instead
        text = '{"segments": [{"start_frame": ' + "9" * 5000 + "}]}"
    return text[: draw(st.integers(0, len(text)))] if kind == "cut" else text


class Answer:
    """A case: the mode, the answer, the route's length. A short repr: hypothesis prints a failing one."""

    __slots__ = ("structured", "answer", "n_frames", "stop")

    def __init__(self, structured: str, answer: object, n_frames: int, stop: str) -> None:
        self.structured, self.answer, self.n_frames, self.stop = structured, answer, n_frames, stop

    def __repr__(self) -> str:
        try:
            text = repr(self.answer)
        except ValueError:  # it holds 10**5000
            text = "<an answer holding an integer past 4,300 digits>"
        shown = text if len(text) <= 300 else f"{text[:300]}... ({len(text)} characters)"
        return f"Answer({self.structured}, {self.n_frames} frames, stop {self.stop}: {shown})"


_MODES = st.sampled_from(("tool", "tool", "json"))
_STOPS = st.sampled_from(("end_turn", "tool_use", "end_turn", "max_tokens", "refusal", "pause_turn"))
_JSON_TEXTS = json_texts()


@st.composite
def answers(draw) -> Answer:
    structured = draw(_MODES)
    answer = draw(_TOP) if structured == "tool" else draw(_JSON_TEXTS)
    return Answer(structured, answer, draw(st.integers(0, 16)), draw(_STOPS))


# ------------------------------------------------------------------ the property
def check_answer(case: Answer) -> str:
    """Validate the case's answer; the outcome's name, or an AssertionError saying what broke."""
    try:
        segments = validate_message(message(case.structured, case.answer, case.stop), route(case.n_frames), TAXONOMY,
                                    case.structured)
    except LabelValidationError as exc:
        reason = str(exc)
        assert reason and "\n" not in reason and len(reason) < MAX_REASON, f"reason of {len(reason)}: {reason[:300]}"
        return "refused"
    assert isinstance(segments, tuple) and all(isinstance(s, Segment) for s in segments)
    for s in segments:
        assert type(s.start_frame) is int and type(s.end_frame) is int
        assert 0 <= s.start_frame <= s.end_frame < case.n_frames, s
        for axis in AXES:
            assert getattr(s, axis) in TAXONOMY.allowed(axis)
        assert isinstance(s.reasoning, str) and s.reasoning and s.reasoning.encode("utf-8")
    assert all(a.end_frame < b.start_frame for a, b in zip(segments, segments[1:]))
    return "segments" if segments else "no segments"


@fv.fuzz_settings()
@given(case=answers())
def test_any_answer_becomes_segments_or_a_reason_to_reask(case):
    check_answer(case)


def test_a_valid_answer_passes():
    seg = {"start_frame": 2, "end_frame": 5, "longitudinal": "keep_speed", "lateral": "lane_keep",
           "component": "none", "uncertainty": "low", "reasoning": "steady"}
    assert check_answer(Answer("tool", {"segments": [seg]}, 8, "tool_use")) == "segments"
    assert check_answer(Answer("json", json.dumps({"segments": [seg]}), 8, "end_turn")) == "segments"
