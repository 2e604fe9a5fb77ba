"""Token and dollar arithmetic of labeling: estimates for a dry run, and the price of a measured response.

Prices are per million tokens, at the published list prices (Sonnet 4.6: $3 input, $15 output; a cache write costs
1.25x input, a cache read 0.1x; the Message Batches API halves every price). An image costs about
width x height / 750 tokens, after the API shrinks it to at most 1568 px on its long edge and about 1.15 megapixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clap.errors import ClapError

MAX_IMAGE_EDGE = 1568
MAX_IMAGE_PIXELS = 1_150_000


@dataclass(frozen=True, slots=True)
class Prices:
    input: float  # dollars per million tokens
    output: float
    cache_write: float
    cache_read: float
    batch_discount: float = 0.5


PRICES = {
    "claude-sonnet-4-6": Prices(3.0, 15.0, 3.75, 0.30),
    "claude-sonnet-4-5": Prices(3.0, 15.0, 3.75, 0.30),
    "claude-opus-4-6": Prices(5.0, 25.0, 6.25, 0.50),
    "claude-haiku-4-5": Prices(1.0, 5.0, 1.25, 0.10),
}


def prices_for(model: str) -> Prices:
    for name, prices in PRICES.items():
        if model == name or model.startswith(name + "-"):  # dated snapshots share their family's price
            return prices
    raise ClapError(f"no price known for model {model!r}; known: {', '.join(PRICES)} (clap/labeling/cost.py)")


@dataclass(frozen=True, slots=True)
class Usage:
    """One response's token counts, as the API reports them."""

    input_tokens: int  # uncached input
    output_tokens: int
    cache_creation_input_tokens: int = 0
    cache_read_input_tokens: int = 0

    def dollars(self, model: str, batch: bool) -> float:
        p = prices_for(model)
        total = (self.input_tokens * p.input + self.output_tokens * p.output
                 + self.cache_creation_input_tokens * p.cache_write + self.cache_read_input_tokens * p.cache_read) / 1e6
        return total * (p.batch_discount if batch else 1.0)


def image_tokens(width: int, height: int) -> int:
    scale = min(1.0, MAX_IMAGE_EDGE / max(width, height), math.sqrt(MAX_IMAGE_PIXELS / (width * height)))
    return math.ceil(round(width * scale) * round(height * scale) / 750)


def text_tokens(text: str) -> int:
    # about 4 characters per token for English prose and JSON; a dry run's estimate, not a count
    return math.ceil(len(text) / 4)


@dataclass(frozen=True, slots=True)
class RequestEstimate:
    prefix_tokens: int  # the shared, cacheable prefix (tool and system text)
    route_tokens: int  # the route's own text and images
    output_tokens: int

    def dollars(self, model: str, batch: bool, cached: bool, first: bool = False) -> float:
        """With ``cached``, the prefix is read from the prompt cache (written once, by the ``first`` request)."""
        if cached:
            usage = Usage(self.route_tokens, self.output_tokens,
                          cache_creation_input_tokens=self.prefix_tokens if first else 0,
                          cache_read_input_tokens=0 if first else self.prefix_tokens)
        else:
            usage = Usage(self.route_tokens + self.prefix_tokens, self.output_tokens)
        return usage.dollars(model, batch)
