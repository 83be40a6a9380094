"""Exact distance between vehicle footprints (oriented rectangles), for metrics only."""
from __future__ import annotations

import numpy as np


def _corners(center, heading, length, width):
    c, s = np.cos(heading), np.sin(heading)
    axes = np.array([[c, s], [-s, c]])  # rows: along, across
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.array([length / 2, width / 2])
    return np.asarray(center, dtype=float) + signs @ axes, axes


def _point_to_rect(points, center, axes, half):
    local = (points - center) @ axes.T
    return np.hypot(*np.maximum(np.abs(local) - half, 0.0).T)


def rectangle_gap(c1, h1, l1, w1, c2, h2, l2, w2) -> float:
    """Distance (m) between two oriented rectangles (centre, heading, length, width); 0 if
    they overlap. Overlap is decided by the separating-axis theorem; for disjoint convex
    polygons the distance is attained at a corner of one of them."""
    p1, a1 = _corners(c1, h1, l1, w1)
    p2, a2 = _corners(c2, h2, l2, w2)
    for axis in np.vstack([a1, a2]):
        r1, r2 = p1 @ axis, p2 @ axis
        if r1.max() < r2.min() or r2.max() < r1.min():
            break
    else:
        return 0.0
    d12 = _point_to_rect(p1, np.asarray(c2, float), a2, np.array([l2 / 2, w2 / 2])).min()
    d21 = _point_to_rect(p2, np.asarray(c1, float), a1, np.array([l1 / 2, w1 / 2])).min()
    return float(min(d12, d21))
