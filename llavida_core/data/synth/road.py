"""A road as a reference line (straights and circular arcs) with Frenet coordinates.

Every agent and the ego are placed by (s, d): arc length along the reference line and lateral offset,
left positive. Lanes, parking, sidewalks are offsets. The line runs in the global frame (x east, y north).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LANE_WIDTH_M = 3.5
# Lateral offsets (left positive) of the road layout, right-hand traffic: three lanes with the ego's
# direction (-3.5, 0, +3.5), two oncoming lanes, a parking lane and a bike strip on the right.
LANES_SAME = (-3.5, 0.0, 3.5)
LANES_ONCOMING = (7.0, 10.5)
PARKING_D = -6.9
BIKE_D = -5.0
SIDEWALK_RIGHT = (-11.0, -8.25)
SIDEWALK_LEFT = (12.25, 15.0)
ROAD_EDGES = (-8.25, 12.25)  # asphalt from the parking lane to the outer oncoming lane
STEP_M = 0.25


@dataclass
class Road:
    """Reference line sampled every STEP_M metres from ``s0`` (may be negative)."""

    s0: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray  # unwrapped, radians, counter-clockwise from +x
    curvature: np.ndarray  # 1/m, left positive

    @property
    def s_max(self) -> float:
        return self.s0 + STEP_M * (len(self.x) - 1)

    def _index(self, s):
        u = (np.asarray(s, dtype=float) - self.s0) / STEP_M
        u = np.clip(u, 0.0, len(self.x) - 1.000001)
        i = np.floor(u).astype(int)
        return i, u - i

    def pose(self, s, d=0.0):
        """World (x, y, tangent heading) at Frenet (s, d); arrays broadcast."""
        i, f = self._index(s)
        x = self.x[i] * (1 - f) + self.x[i + 1] * f
        y = self.y[i] * (1 - f) + self.y[i + 1] * f
        h = self.heading[i] * (1 - f) + self.heading[i + 1] * f
        d = np.asarray(d, dtype=float)
        return x - d * np.sin(h), y + d * np.cos(h), h

    def curvature_at(self, s):
        i, f = self._index(s)
        return self.curvature[i] * (1 - f) + self.curvature[i + 1] * f

    def point(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """Scalar fast path of :meth:`pose` for the integrator's inner loop."""
        u = (s - self.s0) / STEP_M
        n = len(self.x) - 1
        if u < 0.0:
            u = 0.0
        elif u > n - 1e-6:
            u = n - 1e-6
        i = int(u)
        f = u - i
        h = self.heading[i] * (1 - f) + self.heading[i + 1] * f
        x = self.x[i] * (1 - f) + self.x[i + 1] * f - d * math.sin(h)
        y = self.y[i] * (1 - f) + self.y[i + 1] * f + d * math.cos(h)
        return x, y, h


def build_road(x0: float, y0: float, heading0: float, segments, s_before: float, s_after: float) -> Road:
    """Integrate a reference line through (x0, y0, heading0) at s = 0.

    ``segments``: [(s_start, length, curvature)] arcs in increasing s; elsewhere the line is straight.
    The line covers [-s_before, end of last segment + s_after].
    """
    end = max([0.0] + [s + length for s, length, _ in segments]) + s_after
    s = np.arange(-s_before, end + STEP_M / 2, STEP_M)
    kappa = np.zeros_like(s)
    for start, length, curv in segments:
        kappa[(s >= start) & (s < start + length)] = curv
    # heading(s) = heading0 + integral of curvature from 0 to s (exact for piecewise-constant curvature
    # up to the sampling step), positions by the midpoint rule.
    dh = kappa[:-1] * STEP_M
    heading = np.concatenate([[0.0], np.cumsum(dh)])
    i0 = round(s_before / STEP_M)
    heading = heading - heading[i0] + heading0
    mid = heading[:-1] + dh / 2
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * STEP_M)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * STEP_M)])
    x = x - x[i0] + x0
    y = y - y[i0] + y0
    return Road(s0=float(s[0]), x=x, y=y, heading=heading, curvature=kappa)
