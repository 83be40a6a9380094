"""A curved road made of constant-curvature segments (straights and circular arcs).

Every geometric question has a closed form on such a road: the point and heading at
arc length s, and the signed lateral offset of a point from a segment's centre line,

    e = (2a - kappa (a^2 + b^2)) / (1 + sqrt((1 - kappa a)^2 + (kappa b)^2)),

where (b, a) are the point's coordinates along and across the segment's tangent at its
start, and kappa its curvature (> 0 turns left). The formula is exact for arcs and
straights alike (kappa -> 0 gives e = a), uses only arithmetic and one sqrt, and so is
written once for numpy, CasADi and torch (the road-boundary constraint uses it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers.backend import numpy_ops


def offset_from_local(a, b, kappa, xp=numpy_ops):
    """The signed offset e from (a, b), a point's coordinates across (left) and along a
    segment's start tangent, and the segment's curvature kappa:

        e = n / (1 + sqrt(q)),  n = 2a - kappa (a^2 + b^2),  q = (1 - kappa a)^2 + (kappa b)^2.

    q equals 1 - kappa n, but written as a sum of squares it cannot round below zero, so e
    is finite for every finite point (the denominator is >= 1); 1 - kappa n, used before,
    cancels to a negative number far off the road and gave NaN. On an arc e = R - |p - c|
    (c its centre, R = 1 / kappa), on a straight e = a: e falls monotonically with the
    distance from the arc's centre, and grows without bound for points far outside the bend."""
    n = 2 * a - kappa * (a * a + b * b)
    c, kb = 1 - kappa * a, kappa * b
    return n / (1 + xp.sqrt(c * c + kb * kb))


def lateral_offset(px, py, anchor, xp=numpy_ops):
    """Signed offset (m, > 0 left) of (px, py) from the centre line of a constant-curvature
    segment. anchor = (x0, y0, cos theta0, sin theta0, kappa): its start point, tangent
    direction and curvature (1/m). Entries may be arrays that broadcast with px, py."""
    x0, y0, c, s, kappa = anchor
    dx, dy = px - x0, py - y0
    return offset_from_local(c * dy - s * dx, c * dx + s * dy, kappa, xp)


@dataclass(frozen=True)
class Road:
    """A road whose centre line starts at `start` with heading `heading` and is made of
    `segments`, each (length m, radius m) with radius 0 for a straight, > 0 turning left
    and < 0 turning right. `lanes` lanes of `lane_width` m, lane 0 the rightmost; the
    centre line is the middle of the road."""

    segments: tuple[tuple[float, float], ...]
    lane_width: float = 3.7
    lanes: int = 2
    start: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0

    def __post_init__(self):
        lengths = np.array([seg[0] for seg in self.segments], dtype=float)
        kappas = np.array([0.0 if seg[1] == 0 else 1.0 / seg[1] for seg in self.segments])
        s0 = np.concatenate([[0.0], np.cumsum(lengths)])
        # Start point and heading of every segment, then one past the end.
        pts = [np.array(self.start, dtype=float)]
        th = [float(self.heading)]
        for L, k in zip(lengths, kappas):
            pts.append(pts[-1] + self._chord(L, k, th[-1]))
            th.append(th[-1] + k * L)
        object.__setattr__(self, "_len", lengths)
        object.__setattr__(self, "_kappa", kappas)
        object.__setattr__(self, "_s0", s0)
        object.__setattr__(self, "_p0", np.array(pts))
        object.__setattr__(self, "_th0", np.array(th))

    @staticmethod
    def _chord(sigma, kappa, theta0):
        # Chord of an arc of length sigma: length sigma * sinc(kappa sigma / 2), at the mid heading.
        half = kappa * np.asarray(sigma) / 2
        chord = sigma * np.sinc(half / np.pi)
        mid = theta0 + half
        return np.stack([chord * np.cos(mid), chord * np.sin(mid)], axis=-1)

    @property
    def length(self) -> float:
        return float(self._s0[-1])

    @property
    def half_width(self) -> float:
        return self.lanes * self.lane_width / 2

    def lane_offset(self, lane) -> np.ndarray:
        """Lateral offset (m) of lane centres from the centre line (lane 0 rightmost)."""
        return (np.asarray(lane, dtype=float) - (self.lanes - 1) / 2) * self.lane_width

    def segment_index(self, s) -> np.ndarray:
        """Index of the segment holding arc length s (the first or last beyond the ends)."""
        return np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1)

    def frame(self, s):
        """Centre-line point (..., 2), heading (...) and curvature (...) at arc length s (...).
        Beyond the ends the first and last segments continue."""
        s = np.asarray(s, dtype=float)
        j = self.segment_index(s)
        sigma = s - self._s0[j]
        kappa, th0 = self._kappa[j], self._th0[j]
        point = self._p0[j] + self._chord(sigma, kappa, th0)
        return point, th0 + kappa * sigma, kappa

    def point(self, s, offset=0.0):
        """Point (..., 2) at arc length s and lateral offset (m, > 0 left), and the heading there."""
        p, th, _ = self.frame(s)
        offset = np.asarray(offset, dtype=float)
        normal = np.stack([-np.sin(th), np.cos(th)], axis=-1)
        return p + offset[..., None] * normal, th

    def anchor(self, s) -> np.ndarray:
        """(..., 5) the `lateral_offset` anchor (x0, y0, cos th0, sin th0, kappa) of the segment at s."""
        j = self.segment_index(np.asarray(s, dtype=float))
        th0 = self._th0[j]
        return np.stack([self._p0[j, ..., 0], self._p0[j, ..., 1], np.cos(th0), np.sin(th0), self._kappa[j]], axis=-1)

    def project(self, p):
        """Arc length s (...) and signed lateral offset e (...) of points p (..., 2).

        Each segment's closed form is tried; the nearest one whose arc covers the point wins."""
        p = np.asarray(p, dtype=float)
        px, py = p[..., 0][..., None], p[..., 1][..., None]
        th0 = self._th0[:-1]
        c, s_, k = np.cos(th0), np.sin(th0), self._kappa
        e = lateral_offset(px, py, (self._p0[:-1, 0], self._p0[:-1, 1], c, s_, k))
        dx, dy = px - self._p0[:-1, 0], py - self._p0[:-1, 1]
        b, a = c * dx + s_ * dy, c * dy - s_ * dx
        curved = np.abs(k) > 1e-12
        k_safe = np.where(curved, k, 1.0)
        along = np.where(curved, np.arctan2(k * b, 1 - k * a) / k_safe, b)
        # Outside its own arc a segment answers with the distance to its nearer end.
        first, last = np.arange(len(k)) == 0, np.arange(len(k)) == len(k) - 1
        clipped = np.clip(along, np.where(first, -np.inf, 0.0), np.where(last, np.inf, self._len))
        outside = np.abs(along - clipped)
        score = np.hypot(e, outside)
        j = np.argmin(score, axis=-1)
        pick = lambda arr: np.take_along_axis(arr, j[..., None], axis=-1)[..., 0]  # noqa: E731
        return self._s0[j] + pick(clipped), pick(e)
