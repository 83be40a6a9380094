"""The driving constraints of the paper, eq. (3) and (4), as `solvers.Constraint` objects."""
from __future__ import annotations

import numpy as np

from solvers.constraints import StepDataConstraint

from .road import lateral_offset

SUPERELLIPSE_ORDER = 4


def superellipse_axes(half_length: float, half_width: float, margin: float, order: int = SUPERELLIPSE_ORDER):
    """Semi-axes (A, B) of the smallest superellipse |l/A|^n + |w/B|^n = 1, with the aspect
    of the rectangle grown by `margin`, that contains that rectangle with its corners
    rounded by `margin` (the Minkowski sum of the footprints plus the safety margin)."""
    A0, B0 = half_length + margin, half_width + margin
    phi = np.linspace(0.0, np.pi / 2, 721)
    cx, cy = half_length + margin * np.cos(phi), half_width + margin * np.sin(phi)
    scale = np.max(((cx / A0) ** order + (cy / B0) ** order) ** (1.0 / order))
    return A0 * scale, B0 * scale


class CollisionConstraint(StepDataConstraint):
    """Eq. (3), d(EV, OV_i) >= d_min, one output per obstacle vehicle i:

        g_i = (B_i / n) (1 - (l / A_i)^n - (w / B_i)^n) <= 0,   n = 4,

    with (l, w) the ego position in OV i's frame (along, across its heading) at that
    step, and (A_i, B_i) from `superellipse_axes`, so g_i <= 0 keeps the footprints at
    least d_min apart when the headings agree. The factor B_i / n makes g_i change by
    about 1 per metre across the lane at the boundary, like the road constraint.

    poses: (H+1, M, 3) predicted [px, py, psi] of the M obstacle vehicles at t = 0..H.
    axes:  (M, 2) the (A_i, B_i).
    """

    def __init__(self, poses: np.ndarray, axes: np.ndarray):
        poses, axes = np.asarray(poses, dtype=float), np.asarray(axes, dtype=float)
        M = poses.shape[1]
        data = np.concatenate([poses[..., :2], np.cos(poses[..., 2:3]), np.sin(poses[..., 2:3])], axis=-1)
        super().__init__(data.reshape(poses.shape[0], 4 * M))
        self.axes = axes
        self.ng = M

    def expression(self, x, u, theta, xp):
        px, py = x[0], x[1]
        out = []
        for i, (A, B) in enumerate(self.axes):
            ox, oy, c, s = theta[4 * i:4 * i + 4]
            dx, dy = px - ox, py - oy
            lon, lat = (c * dx + s * dy) / A, (c * dy - s * dx) / B
            n = SUPERELLIPSE_ORDER
            out.append(B / n * (1 - (lon * lon) ** (n // 2) - (lat * lat) ** (n // 2)))
        return out


class RoadBoundaryConstraint(StepDataConstraint):
    """Eq. (4), d_B(x) <= L: the ego centre's lateral offset e from the road centre line
    stays within +-(half road width - half ego width). Two outputs: e - e_max, -e_max - e.

    anchors: (H+1, 5) the `scenarios.road.lateral_offset` anchor of the road segment
             that holds the reference waypoint at each step t = 0..H.
    e_max:   the largest allowed |e| (m).
    """

    ng = 2

    def __init__(self, anchors: np.ndarray, e_max: float):
        super().__init__(anchors)
        self.e_max = float(e_max)

    def expression(self, x, u, theta, xp):
        e = lateral_offset(x[0], x[1], theta, xp)
        return [e - self.e_max, -self.e_max - e]
