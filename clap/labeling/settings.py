"""Labeling settings: what shapes a request (and so its cache key) and how requests are sent."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from clap.errors import ClapError

DEFAULT_MODEL = "claude-sonnet-4-6"  # the paper's labeler (Claude Sonnet 4.6)


@dataclass(frozen=True, slots=True)
class LabelSettings:
    model: str = DEFAULT_MODEL
    image_width: int = 800  # the front camera is downscaled to this size before sending (about 480 image tokens)
    image_height: int = 450
    jpeg_quality: int = 85
    max_tokens: int = 2048
    temperature: float = 0.0
    # "tool": a strict tool with a forced tool_choice; "output_config": the JSON-schema output format
    structured: Literal["tool", "output_config"] = "tool"
    mode: Literal["sync", "batch"] = "sync"
    max_concurrency: int = 4  # requests in flight at once (sync)
    requests_per_minute: float = 50.0  # client-side limit (sync), under the API tier's
    max_retries: int = 4  # the SDK's own retries of 408/409/429/5xx with backoff and Retry-After
    timeout_s: float = 120.0  # per request: a Prefect timeout cannot interrupt a blocking socket read
    batch_poll_s: float = 30.0
    batch_max_bytes: int = 200 * 1024 * 1024  # under the Message Batches limit of 256 MB per batch
    batch_max_requests: int = 100_000
    triage_delta: float = 0.5  # metres: the validation step's delta, so triage never drops a route it would keep
    # the dry run's estimate and a batch request's reservation, until label_usage holds measured answers
    expected_output_tokens: int = 350

    def __post_init__(self) -> None:
        if self.image_width < 16 or self.image_height < 16:
            raise ClapError(f"image size {self.image_width}x{self.image_height} is too small; expected WxH >= 16x16")
        if self.structured not in ("tool", "output_config"):
            raise ClapError(f"structured must be 'tool' or 'output_config', not {self.structured!r}")
        if self.mode not in ("sync", "batch"):
            raise ClapError(f"mode must be 'sync' or 'batch', not {self.mode!r}")
        if self.max_concurrency < 1 or self.requests_per_minute <= 0:
            raise ClapError(f"max_concurrency must be >= 1 and requests_per_minute > 0, not {self.max_concurrency} "
                            f"and {self.requests_per_minute}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ClapError(f"jpeg_quality must lie in 1..100, not {self.jpeg_quality}")

    def request_shape(self) -> dict:
        """The fields that change what is sent (and so the cache key); how it is sent does not."""
        return {"model": self.model, "image": [self.image_width, self.image_height, self.jpeg_quality],
                "max_tokens": self.max_tokens, "temperature": self.temperature, "structured": self.structured}


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ClapError(f"--image-size {text!r}: expected WIDTHxHEIGHT, e.g. 800x450") from None
    return w, h
