"""A curved road made of constant-curvature segments (straights and circular arcs).

Every geometric question has a closed form on such a road: the point and heading at
arc length s, and the signed lateral offset of a point from a segment's centre line,

    e = (2a - kappa (a^2 + b^2)) / (1 + sqrt((1 - kappa a)^2 + (kappa b)^2)),

where (b, a) are the point's coordinates along and across the segment's tangent at its
start, and kappa its curvature (> 0 turns left). The formula is exact for arcs and
straights alike (kappa -> 0 gives e = a), uses only arithmetic and one sqrt, and so is
written once for numpy, CasADi and torch (the road-boundary constraint uses it).

One road interface serves TOML scenarios and CommonRoad files alike. Its centre line is
always such a chain of straights and arcs (the Frenet frame: `frame`, `point`, `project`,
`anchor`), and its drivable corridor is `bounds(s)`, the right and left edges' lateral
offsets at arc length s, with lane centres `lane_offset(lane, s)`:

- a `Road` alone is the TOML scenarios' road: `lanes` equal lanes of `lane_width` around
  the centre line, edges at +-half_width, its ends open (the first and last segments
  continue);
- a `Road` with a `Corridor` is a road read from a lanelet network
  (`scenarios.commonroad`): edges and lane centres that vary with s (lanes of any width,
  lane counts that change, merges), sampled on a grid of arc lengths and interpolated
  linearly, and closed ends (`end_excess`: past the last lanelet is off the road).
"""
from __future__ import annotations

from dataclasses import dataclass, field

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


@dataclass(frozen=True, eq=False)
class Corridor:
    """The drivable corridor along a centre line, sampled at arc lengths `grid` (G,),
    increasing: the right and left edges' lateral offsets `right`, `left` (G,) (m, > 0 left),
    and the lane centres `lanes` (L, G), lane 0 the rightmost anywhere along the road; a lane
    that is absent at some s (it has ended, or not begun; `present` (L, G) says where each
    exists) holds its nearest present neighbour's centre there, so that a reference in it
    moves over (a step, where the lanelets end: not a smooth path). Between grid points every figure is
    interpolated linearly; the corridor ends at grid[0] and grid[-1]."""

    grid: np.ndarray
    right: np.ndarray
    left: np.ndarray
    lanes: np.ndarray
    present: np.ndarray | None = None  # (L, G) bool: where each lane exists (all of it when None)

    def __post_init__(self):
        g, r, l, c = (np.array(a, dtype=float) for a in (self.grid, self.right, self.left, self.lanes))
        present = np.ones(np.shape(c), dtype=bool) if self.present is None else np.array(self.present, dtype=bool)
        if present.shape != np.shape(c) or not present.any(axis=0).all():
            raise ValueError(f"Corridor: present must be (L, G) like lanes {np.shape(c)} with some lane at every s")
        present.setflags(write=False)
        object.__setattr__(self, "present", present)
        if g.ndim != 1 or len(g) < 2 or np.any(np.diff(g) <= 0):
            raise ValueError(f"Corridor: grid must be an increasing (G,) array with G >= 2, got shape {g.shape}")
        c = c.reshape(-1, len(g)) if c.size else c
        if r.shape != g.shape or l.shape != g.shape or c.ndim != 2 or c.shape[1] != len(g) or len(c) < 1:
            raise ValueError(f"Corridor: right, left (G,) and lanes (L, G) must match grid (G = {len(g)}), "
                             f"got {r.shape}, {l.shape}, {c.shape}")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(l)) and np.all(np.isfinite(c))):
            raise ValueError("Corridor: right, left and lanes must be finite")
        if np.any(l <= r):
            i = int(np.argmax(l <= r))
            raise ValueError(f"Corridor: left edge {l[i]:.3f} m is not left of the right edge {r[i]:.3f} m at s = {g[i]:.2f} m")
        for name, a in (("grid", g), ("right", r), ("left", l), ("lanes", c)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def edges(self, s):
        """(right, left) offsets (...) at arc lengths s (...): held constant beyond the ends."""
        s = np.asarray(s, dtype=float)
        return np.interp(s, self.grid, self.right), np.interp(s, self.grid, self.left)

    def envelope(self, s_lo, s_hi):
        """(right, left) (...): the innermost edges over the arc-length ranges [s_lo, s_hi]
        (...), the largest right edge and the smallest left one: a bound that holds for a car
        anywhere in the range, also where an edge steps (a lane that joins or ends between two
        lanelets). Exact for the piecewise-linear edges: their grid points inside each range
        and its two ends are compared."""
        s_lo, s_hi = np.broadcast_arrays(np.asarray(s_lo, dtype=float), np.asarray(s_hi, dtype=float))
        right, left = np.empty(s_lo.shape), np.empty(s_lo.shape)
        g = self.grid
        for idx in np.ndindex(s_lo.shape):
            a, b = sorted((float(s_lo[idx]), float(s_hi[idx])))
            inner = (g > a) & (g < b)
            right[idx] = max(np.interp([a, b], g, self.right).max(), self.right[inner].max(initial=-np.inf))
            left[idx] = min(np.interp([a, b], g, self.left).min(), self.left[inner].min(initial=np.inf))
        return right, left

    def lane(self, lane, s):
        """Lane centres' offsets at (lane, s), broadcast."""
        lane, s = np.broadcast_arrays(np.asarray(lane), np.asarray(s, dtype=float))
        idx = np.clip(lane.astype(int), 0, len(self.lanes) - 1)
        out = np.empty(s.shape)
        for i in np.unique(idx):
            m = idx == i
            out[m] = np.interp(s[m], self.grid, self.lanes[i])
        return out


@dataclass(frozen=True)
class Road:
    """A road whose centre line starts at `start` with heading `heading` and is made of
    `segments`, each (length m, radius m) with radius 0 for a straight, > 0 turning left
    and < 0 turning right. `lanes` lanes of `lane_width` m, lane 0 the rightmost; the
    centre line is the middle of the road.

    With a `corridor` the edges and lane centres are the corridor's (`bounds`,
    `lane_offset`), `lanes` the corridor's lane count and `lane_width` a nominal figure (the
    median lane width, used where a rule needs one), and the road ends where the corridor
    does (`end_excess`)."""

    segments: tuple[tuple[float, float], ...]
    lane_width: float = 3.7
    lanes: int = 2
    start: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0
    corridor: Corridor | None = field(default=None, compare=False)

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
        """Half the road's width, for a road of equal lanes (a corridor's varies: `bounds`)."""
        if self.corridor is not None:
            raise AttributeError("Road.half_width: a corridor road's width varies along it; use Road.bounds(s)")
        return self.lanes * self.lane_width / 2

    def lane_offset(self, lane, s=None) -> np.ndarray:
        """Lateral offset (m) of lane centres from the centre line (lane 0 rightmost), at arc
        length s (needed on a corridor, whose lanes move; ignored on equal lanes)."""
        if self.corridor is not None:
            if s is None:
                raise ValueError("Road.lane_offset: a corridor road's lane centres vary along it; give the arc length s")
            return self.corridor.lane(lane, s)
        return (np.asarray(lane, dtype=float) - (self.lanes - 1) / 2) * self.lane_width

    def lane_at(self, s, n) -> np.ndarray:
        """The lane (int, ...) a point at arc length s and lateral offset n (...) lies in: on
        equal lanes the one whose strip holds it (clipped to the road's), on a corridor the
        one whose centre is nearest."""
        s, n = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(n, dtype=float))
        if self.corridor is None:
            return np.clip(np.floor(n / self.lane_width + self.lanes / 2), 0, self.lanes - 1).astype(int)
        centres = np.stack([self.corridor.lane(i, s) for i in range(len(self.corridor.lanes))], axis=-1)
        # only the lanes that exist at s: an absent lane stands on its neighbour's centre
        g = self.corridor.grid
        above = np.clip(np.searchsorted(g, s), 1, len(g) - 1)
        near = np.where(s - g[above - 1] <= g[above] - s, above - 1, above)  # the nearest grid point
        present = np.moveaxis(self.corridor.present[:, near], 0, -1)
        return np.argmin(np.where(present, np.abs(centres - n[..., None]), np.inf), axis=-1)

    def bounds(self, s):
        """(right, left): the drivable corridor's edges, lateral offsets (m, > 0 left) at arc
        length s (...): -+half_width on a road of equal lanes, the corridor's otherwise."""
        if self.corridor is not None:
            return self.corridor.edges(s)
        s = np.asarray(s, dtype=float)
        return np.full(s.shape, -self.half_width), np.full(s.shape, self.half_width)

    def bounds_within(self, s_lo, s_hi):
        """(right, left) edges that hold over the arc lengths [s_lo, s_hi] (`Corridor.envelope`);
        `bounds` on a road of equal lanes (constant edges)."""
        if self.corridor is not None:
            return self.corridor.envelope(s_lo, s_hi)
        return self.bounds(s_lo)

    def excess(self, p) -> float:
        """How far (m) the farthest of the points p (..., 2) lies off the road: past the
        corridor's edge at its arc length, or before the start or past the end of a road with
        closed ends; negative when every point is inside (by the smallest margin)."""
        s, e = self.project(np.asarray(p, dtype=float))
        right, left = self.bounds(s)
        return float(np.max(np.maximum(np.maximum(e - left, right - e), self.end_excess(s))))

    def end_excess(self, s) -> np.ndarray:
        """How far (m) arc length s lies before the road's start or past its end: 0 on a
        road with open ends (no corridor: its first and last segments continue)."""
        s = np.asarray(s, dtype=float)
        if self.corridor is None:
            return np.zeros(s.shape)
        g = self.corridor.grid
        return np.maximum(0.0, np.maximum(g[0] - s, s - g[-1]))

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

    def project(self, p, window=None):
        """Arc length s (...) and signed lateral offset e (...) of points p (..., 2).

        Each segment's closed form is tried; the nearest one whose arc covers the point wins.
        window = (s_lo, s_hi) tries only the segments that overlap it (points known to lie
        alongside that stretch: the answer is the same, in a fraction of the time on a long road)."""
        p = np.asarray(p, dtype=float)
        px, py = p[..., 0][..., None], p[..., 1][..., None]
        idx = np.arange(len(self._kappa))
        if window is not None:
            s_end = self._s0[:-1] + self._len
            idx = idx[(s_end >= window[0]) & (self._s0[:-1] <= window[1])]
            if not len(idx):
                idx = np.arange(len(self._kappa))
        th0 = self._th0[idx]
        c, s_, k = np.cos(th0), np.sin(th0), self._kappa[idx]
        x0, y0 = self._p0[idx, 0], self._p0[idx, 1]
        e = lateral_offset(px, py, (x0, y0, c, s_, k))
        dx, dy = px - x0, py - y0
        b, a = c * dx + s_ * dy, c * dy - s_ * dx
        curved = np.abs(k) > 1e-12
        k_safe = np.where(curved, k, 1.0)
        along = np.where(curved, np.arctan2(k * b, 1 - k * a) / k_safe, b)
        # Outside its own arc a segment answers with the distance to its nearer end.
        first, last = idx == 0, idx == len(self._kappa) - 1
        clipped = np.clip(along, np.where(first, -np.inf, 0.0), np.where(last, np.inf, self._len[idx]))
        outside = np.abs(along - clipped)
        score = np.hypot(e, outside)
        j = np.argmin(score, axis=-1)
        pick = lambda arr: np.take_along_axis(arr, j[..., None], axis=-1)[..., 0]  # noqa: E731
        return self._s0[idx][j] + pick(clipped), pick(e)


def _local_cubic(X, window: int):
    """The Savitzky-Golay smoothing of the rows of X (m, 2) by cubics over `window` (odd)
    samples, and its derivative per sample: value and slope at each sample of the least-squares
    cubic through the window around it (the first and last windows' cubics at the ends).
    Written out because scipy.signal takes seconds to import, more than the whole import of a
    recorded file may."""
    h = window // 2
    t = np.arange(-h, h + 1, dtype=float)
    V = np.vander(t, 4, increasing=True)  # columns 1, t, t^2, t^3
    coef = np.linalg.pinv(V)  # (4, window): the cubic's coefficients from the window's samples
    m = len(X)
    # interior: coefficient 0 is the value and 1 the slope at the window's middle
    windows = np.lib.stride_tricks.sliding_window_view(X, window, axis=0)  # (m - 2h, 2, window)
    value, slope = np.empty_like(X), np.empty_like(X)
    value[h:m - h] = windows @ coef[0]
    slope[h:m - h] = windows @ coef[1]
    for rows, centre in ((np.arange(h), h), (np.arange(m - h, m), m - 1 - h)):
        c = coef @ X[centre - h:centre + h + 1]  # (4, 2): the end window's cubic
        u = (rows - centre).astype(float)
        value[rows] = np.vander(u, 4, increasing=True) @ c
        slope[rows] = np.column_stack([np.zeros_like(u), np.ones_like(u), 2 * u, 3 * u * u]) @ c
    return value, slope


RESAMPLE = 0.5        # m: the polyline's resampling before smoothing (arc_spline)
SMOOTH_LENGTH = 20.0  # m: the smoothing window along the line (arc_spline)


def arc_spline(points, spacing: float = 2.0):
    """A centre line of arcs along a polyline (P, 2), for a Frenet frame along a lanelet
    route: (start (2,), heading, segments [(length, radius), ...]) for `Road`.

    The polyline, resampled every RESAMPLE m, is smoothed coordinate by coordinate by a cubic
    Savitzky-Golay filter over SMOOTH_LENGTH m (`_local_cubic`: recorded lanelets
    carry survey noise of centimetres, which raw differences would turn into curvatures of
    0.1 1/m, and a cubic window keeps a real bend's curvature); the heading of the smoothed line is sampled every
    `spacing` m (at least) and each interval becomes the arc whose turn equals the heading's
    change over it. The heading is continuous by construction and the curvature piecewise
    constant. The line is a frame to measure offsets in, the corridor's edges are measured in
    it, so it need not pass through any bound: integrating the smoothed heading, it drifts
    from the polyline by the noise's random walk (0.17 m over 1 km of 2 cm noise; 1 mm
    without noise)."""
    P = np.asarray(points, dtype=float)
    P = P[np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > 1e-6])]
    if len(P) < 2:
        raise ValueError("arc_spline: the polyline needs two distinct points")
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(P, axis=0).T))])
    n = max(2, int(np.ceil(s[-1] / spacing)) + 1)
    q = np.linspace(0.0, s[-1], n)
    # resampled every RESAMPLE m, then each coordinate smoothed by a cubic Savitzky-Golay filter
    m = max(2, int(np.ceil(s[-1] / RESAMPLE)) + 1)
    r = np.linspace(0.0, s[-1], m)
    X = np.column_stack([np.interp(r, s, P[:, 0]), np.interp(r, s, P[:, 1])])
    window = min(int(SMOOTH_LENGTH / (r[1] - r[0])) // 2 * 2 + 1, (m - 1) // 2 * 2 + 1)
    if window >= 5:
        X, dX = _local_cubic(X, window)
    else:
        dX = np.gradient(X, axis=0)
    start = X[0]
    heading = np.unwrap(np.arctan2(dX[:, 1], dX[:, 0]))
    th = np.interp(q, r, heading)
    L = np.diff(q)
    kappa = np.diff(th) / L
    segments = [(float(li), 0.0 if abs(k) < 1e-9 else float(1.0 / k)) for li, k in zip(L, kappa)]
    return start, float(th[0]), segments
