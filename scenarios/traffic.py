"""The other vehicles: what they do (behaviours) and what the planner is told they will do (predictions).

Every behaviour is a closed form in the vehicle's road coordinates (arc length s along the
centre line, lateral offset n, > 0 left), evaluated for arrays of times at once, and then
mapped to the plane by the road's exact geometry:

    lane_keep    s = s0 + v t,  n = n_lane                          (the paper's traffic)
    lane_change  s = s0 + v t,  n = n_lane + (n_target - n_lane) p(tau),
                 tau = clip((t - start_time) / duration, 0, 1),
                 p(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5             (the minimum-jerk quintic:
                 zero lateral speed and acceleration at both ends; Flash and Hogan 1985)
    oncoming     s = s0 - v t,  n = n_lane, heading = road heading + pi
    parked       s = s0,        n = n_lane + offset, v = 0

Predictions (what the constraints and the reference see):

    exact              the true future above.
    constant_velocity  each vehicle's pose at step k moved in a straight line along its
                       heading at its current speed: p(k + t) = p(k) + v(k) t dt [cos psi, sin psi],
                       psi and v held (the usual baseline of prediction benchmarks, e.g.
                       Schoeller et al., "What the constant velocity model can teach us about
                       pedestrian motion prediction", RA-L 2020).
    lane_constant_velocity
                       each vehicle moved along the road from its road coordinates at
                       step k, at its along-road speed then:
                           s(k + t) = s(k) + (ds/dt)(k) t dt,   n(k + t) = n(k),
                           heading = road heading at s(k + t) (+ pi when oncoming),
                           v = (1 - kappa n) |ds/dt|   (the plane speed of that motion),
                       so a lane-keeping vehicle's prediction is its exact future, also on
                       a curve where the straight line of constant_velocity leaves the lane.
                       n is held where it is now: a vehicle in mid lane change is predicted
                       to go on at its current lateral offset, not to finish the change (the
                       lane-following form of the constant-velocity baseline: it knows the
                       road, not the manoeuvre). It needs vehicles that drive along the road
                       (a `Traffic`); recorded tracks are refused.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BEHAVIOURS = ("lane_keep", "lane_change", "oncoming", "parked")
PREDICTIONS = ("exact", "constant_velocity", "lane_constant_velocity")


@dataclass(frozen=True)
class Vehicle:
    """An obstacle vehicle (field meanings as in the scenario file's [[obstacles]] tables).

    s: start arc length (m); lane: start lane (0 rightmost); speed: m/s (>= 0; an oncoming
    vehicle drives towards decreasing s); length, width: footprint (m); behaviour: one of
    `BEHAVIOURS`; target_lane, start_time (s), duration (s): the lane change; offset: a
    parked vehicle's lateral offset (m, > 0 left) from its lane centre.
    """

    s: float
    lane: int
    speed: float
    length: float
    width: float
    behaviour: str = "lane_keep"
    target_lane: int = 0
    start_time: float = 0.0
    duration: float = 3.5
    offset: float = 0.0

    @property
    def direction(self) -> float:
        """+1 along the road, -1 against it (oncoming)."""
        return -1.0 if self.behaviour == "oncoming" else 1.0


def quintic(tau):
    """The minimum-jerk blend p(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and dp/dtau, tau in [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2), 30 * tau ** 2 * (1 - tau) ** 2


class Traffic:
    """The M vehicles on `road`, their true motion and its prediction.

    vehicles: tuple of `Vehicle`; road: `scenarios.road.Road`; dt: step (s).
    """

    def __init__(self, vehicles: tuple, road, dt: float):
        self.vehicles, self.road, self.dt = tuple(vehicles), road, float(dt)
        col = lambda name: np.array([getattr(v, name) for v in self.vehicles], dtype=float)  # noqa: E731
        kind = lambda name: np.array([v.behaviour == name for v in self.vehicles], dtype=bool)  # noqa: E731
        lane = road.lane_offset(col("lane"))
        self._s0, self._dir = col("s"), col("direction")
        self._v = np.where(kind("parked"), 0.0, col("speed"))
        self._n0 = lane + np.where(kind("parked"), col("offset"), 0.0)
        self._dn = np.where(kind("lane_change"), road.lane_offset(col("target_lane")) - lane, 0.0)
        self._t0, self._T = col("start_time"), np.maximum(col("duration"), 1e-9)

    def __len__(self):
        return len(self.vehicles)

    def road_coordinates(self, k):
        """The true (s, n, ds/dt, dn/dt) of every vehicle at step k: four (..., M) arrays."""
        t = np.asarray(k, dtype=float)[..., None] * self.dt
        s = self._s0 + self._dir * self._v * t
        p, dp = quintic((t - self._t0) / self._T)
        n = self._n0 + self._dn * p
        return s, n, np.broadcast_to(self._dir * self._v, s.shape), self._dn * dp / self._T

    def states(self, k) -> np.ndarray:
        """(..., M, 4) the true [px, py, psi, v] of every vehicle at step k (scalar or array).

        The heading is the road's plus the slope of the path across it, pi added for an
        oncoming vehicle; v is the speed along that heading."""
        s, n, ds, dn = self.road_coordinates(k)
        p, th, kappa = self.road.frame(s)
        normal = np.stack([-np.sin(th), np.cos(th)], axis=-1)
        # velocity in the road frame: along (1 - kappa n) ds/dt, across dn/dt
        along = (1 - kappa * n) * ds
        psi = th + np.arctan2(dn * self._dir, np.abs(along)) + np.where(self._dir < 0, np.pi, 0.0)
        speed = np.hypot(along, dn)
        return np.concatenate([p + n[..., None] * normal, psi[..., None], speed[..., None]], axis=-1)

    def lane_prediction(self, k: int, steps: np.ndarray) -> tuple:
        """The lane-constant-velocity prediction in road coordinates: s, n (T, M) at steps
        k + steps (T,), and the along-road speed ds/dt (M,) at step k that it holds."""
        s, n, ds, _ = self.road_coordinates(k)
        t = np.asarray(steps, dtype=float)[:, None] * self.dt
        return s + ds * t, np.broadcast_to(n, t.shape[:1] + n.shape), ds

    def predicted_states(self, k: int, steps: np.ndarray, prediction: str) -> np.ndarray:
        """(T, M, 4) what the planner is told about steps k + steps (T,): the truth, or the
        constant-velocity extrapolation of the true state at step k in a straight line or
        along the lane (see the module docstring)."""
        steps = np.asarray(steps)
        if prediction == "exact":
            return self.states(k + steps)
        if prediction == "lane_constant_velocity":
            if not isinstance(self, Traffic):  # e.g. CommonRoad tracks, which need not follow the road
                raise ValueError(f"prediction = {prediction!r} needs vehicles that drive along the road's lanes "
                                 f"(scenarios.traffic.Traffic), not {type(self).__name__}")
            s, n, ds = self.lane_prediction(k, steps)
            p, th, kappa = self.road.frame(s)
            normal = np.stack([-np.sin(th), np.cos(th)], axis=-1)
            psi = th + np.where(self._dir < 0, np.pi, 0.0)
            speed = (1 - kappa * n) * np.abs(ds)
            return np.concatenate([p + n[..., None] * normal, psi[..., None], speed[..., None]], axis=-1)
        if prediction != "constant_velocity":
            raise ValueError(f"prediction = {prediction!r}: must be one of {', '.join(map(repr, PREDICTIONS))}")
        now = self.states(k)  # (M, 4)
        dist = now[:, 3] * self.dt * steps[:, None].astype(float)  # (T, M)
        heading = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], axis=-1)
        pos = now[:, :2] + dist[..., None] * heading
        return np.concatenate([pos, np.broadcast_to(now[:, 2:], pos.shape[:-1] + (2,))], axis=-1)
