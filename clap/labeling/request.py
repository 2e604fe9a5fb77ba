"""One Messages API request per route: the shared prefix (tool, system text, taxonomy) marked for prompt caching,
then the route's map context and, per frame, a telemetry line and the downscaled front-camera JPEG."""

from __future__ import annotations

import base64
from dataclasses import dataclass

import cv2
import numpy as np

from clap.errors import InputFormatError
from clap.hashing import stable_hash
from clap.labeling.routes import RouteInput
from clap.labeling.segments import TOOL_NAME, tool_definition, tool_schema
from clap.labeling.settings import LabelSettings
from clap.labeling.taxonomy import Taxonomy


@dataclass(frozen=True, slots=True)
class LabelingInstructions:
    """The versioned text every request shares, and its hash."""

    system: str
    taxonomy: Taxonomy
    hash: str


def request_key(route: RouteInput, settings: LabelSettings, instructions: LabelingInstructions) -> str:
    """Equal keys mean the same request: a route with an equal key is never sent again."""
    return stable_hash(route.fingerprint(), settings.request_shape(), instructions.hash, length=32)


def encode_frame(path: str, width: int, height: int, quality: int) -> bytes:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise InputFormatError(f"{path}: not a readable image; expected the front camera's JPEG")
    if image.shape[1] != width or image.shape[0] != height:
        shrink = width * height < image.shape[0] * image.shape[1]
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise InputFormatError(f"{path}: JPEG encoding failed")
    return np.asarray(data).tobytes()


def map_text(route: RouteInput) -> str:
    m = route.map
    return (f"Route {route.route_id} with {len(route.frames)} frames. Map context: intersection {m.intersection}, "
            f"lanes {m.lane_count}, road type {m.road_type}.")


def user_content(route: RouteInput, settings: LabelSettings) -> list[dict]:
    content: list[dict] = [{"type": "text", "text": map_text(route)}]
    for i, frame in enumerate(route.frames):
        jpeg = encode_frame(frame.image, settings.image_width, settings.image_height, settings.jpeg_quality)
        content.append({"type": "text", "text": route.telemetry_line(i)})
        content.append({"type": "image", "source": {"type": "base64", "media_type": "image/jpeg",
                                                     "data": base64.b64encode(jpeg).decode("ascii")}})
    return content


def request_params(route: RouteInput, settings: LabelSettings, instructions: LabelingInstructions,
                   history: list[dict] | None = None) -> dict:
    """Keyword arguments of ``messages.create`` (and a batch request's ``params``).

    ``history``: earlier turns of a re-ask (the rejected answer and the validation error), appended after the
    route's own message. The temperature is not here: this SDK's ``create`` has no such argument, so the sync
    path sends it through ``extra_body`` and a batch request puts it into its ``params``.
    """
    # the cache breakpoint closes the prefix every route shares: tools, then the system text with the taxonomy
    system = [{"type": "text", "text": instructions.system + "\n\n" + instructions.taxonomy.as_text(),
               "cache_control": {"type": "ephemeral"}}]
    params: dict = {"model": settings.model, "max_tokens": settings.max_tokens, "system": system,
                    "messages": [{"role": "user", "content": user_content(route, settings)}, *(history or [])]}
    if settings.structured == "tool":
        params["tools"] = [tool_definition(instructions.taxonomy)]
        params["tool_choice"] = {"type": "tool", "name": TOOL_NAME}
    else:
        params["output_config"] = {"format": {"type": "json_schema", "schema": tool_schema(instructions.taxonomy)}}
    return params
