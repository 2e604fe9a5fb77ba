"""A client-side requests-per-minute limit, shared by the threads that send labeling requests.

The API's own rate limits answer 429 with a Retry-After the SDK honours; this limiter keeps a run under its tier's
limit in the first place, so those retries stay rare. It is the generic cell rate algorithm (a token bucket kept as
one timestamp): request k may start no earlier than ``k * interval`` after the bucket's start, less ``burst - 1``
intervals of credit, so with ``burst=1`` requests are spaced exactly ``60 / per_minute`` seconds apart.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from clap.errors import ClapError


class RateLimiter:
    """``acquire()`` blocks until the caller may send; thread-safe. ``clock`` and ``sleep`` are injectable (tests)."""

    def __init__(self, per_minute: float, burst: int = 1, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if per_minute <= 0 or burst < 1:
            raise ClapError(f"rate limit needs per_minute > 0 and burst >= 1, not {per_minute} and {burst}")
        self.interval = 60.0 / per_minute  # seconds between two requests at the sustained rate
        self.burst = burst
        self._clock = clock
        self._sleep = sleep
        self._tat: float | None = None  # theoretical arrival time of the next request
        self._lock = threading.Lock()

    def reserve(self) -> float:
        """Take the next slot and return how long to wait for it (seconds, >= 0); does not sleep."""
        with self._lock:
            now = self._clock()
            tat = now if self._tat is None else max(self._tat, now)
            wait = max(0.0, tat - (self.burst - 1) * self.interval - now)
            self._tat = tat + self.interval
            return wait

    def acquire(self) -> float:
        """Wait for the next slot (outside the lock, so other threads reserve theirs meanwhile); the seconds waited."""
        wait = self.reserve()
        if wait > 0:
            self._sleep(wait)
        return wait
