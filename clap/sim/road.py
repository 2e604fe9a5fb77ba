"""Road geometry: a centreline built from roadblocks laid end to end.

Arc length ``s`` runs along the ego lane's centre; lateral offset ``d`` is
positive to the left. The ego lane is d = 0, the left lane d = +3.5; the road
surface spans d in [-1.75, +5.25].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LANE_WIDTH = 3.5
RIGHT_EDGE = -LANE_WIDTH / 2
LEFT_EDGE = 1.5 * LANE_WIDTH
STEP = 0.5  # metres between centreline samples


@dataclass(frozen=True, slots=True)
class CurveSpec:
    """A constant-curvature arc inside a roadblock: [start, start + length) in local arc length."""

    start: float
    length: float
    curvature: float  # 1/m, positive turns left


@dataclass(frozen=True)
class Road:
    """A sampled centreline. Arrays share one index: s (N,), x, y, heading, curvature."""

    origin: tuple[float, float, float]
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray

    @classmethod
    def build(cls, origin: tuple[float, float, float], length: float, curves: list[tuple[float, CurveSpec]]) -> "Road":
        """``curves``: (roadblock start s, curve in that roadblock's local coordinates)."""
        s = np.arange(0.0, length + STEP, STEP)
        kappa = np.zeros_like(s)
        for offset, c in curves:
            kappa[(s >= offset + c.start) & (s < offset + c.start + c.length)] = c.curvature
        heading = origin[2] + np.concatenate([[0.0], np.cumsum(kappa[:-1] * STEP)])
        # midpoint headings integrate arcs with second-order accuracy
        mid = heading[:-1] + 0.5 * kappa[:-1] * STEP
        x = origin[0] + np.concatenate([[0.0], np.cumsum(np.cos(mid) * STEP)])
        y = origin[1] + np.concatenate([[0.0], np.cumsum(np.sin(mid) * STEP)])
        return cls(origin, s, x, y, heading, kappa)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def frame_at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline x, y, heading at arc lengths ``s`` (linear interpolation)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        return (np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), np.interp(s, self.s, self.heading))

    def point(self, s, d) -> tuple[np.ndarray, np.ndarray]:
        """Global x, y of the point at arc length s, lateral offset d."""
        x, y, h = self.frame_at(s)
        d = np.asarray(d, dtype=np.float64)
        return x - d * np.sin(h), y + d * np.cos(h)

    def pose(self, s, d, dd_ds=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Global x, y, yaw of a vehicle at (s, d) whose offset changes at dd_ds per metre."""
        x, y = self.point(s, d)
        _, _, h = self.frame_at(s)
        return x, y, h + np.arctan(dd_ds)

    def heading_change_ahead(self, s: float, ahead: float = 20.0) -> float:
        _, _, h0 = self.frame_at(s)
        _, _, h1 = self.frame_at(s + ahead)
        return float(h1 - h0)

    def corridor(self, s0: float, s1: float, d0: float = RIGHT_EDGE - 4.0, d1: float = LEFT_EDGE + 4.0) -> list[list[float]]:
        """Closed polygon ring (x, y) around the road between arc lengths s0 and s1."""
        s = np.linspace(s0, s1, max(2, int((s1 - s0) / 2.0) + 1))
        xl, yl = self.point(s, np.full_like(s, d1))
        xr, yr = self.point(s, np.full_like(s, d0))
        ring = np.concatenate([np.column_stack([xr, yr]), np.column_stack([xl, yl])[::-1]])
        ring = np.vstack([ring, ring[:1]])
        return ring.round(3).tolist()
