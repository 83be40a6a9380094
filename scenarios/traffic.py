"""The other vehicles: what they do (behaviours) and what the planner is told they will do (predictions).

Every scripted behaviour is a closed form in the vehicle's road coordinates (arc length s along the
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

The one behaviour that is not a closed form in time reacts to the ego:

    idm          keeps its lane (n = n_lane; or changes it by MOBIL, below) and sets its along-road speed v = ds/dt by the
                 Intelligent Driver Model (Treiber, Hennecke and Helbing, "Congested traffic
                 states in empirical observations and microscopic simulations", Phys. Rev. E
                 62, 1805, 2000) behind its leader:
                     a = a_max [1 - (v / v0)^delta - (s*(v, dv) / gap)^2],
                     s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a_max b))),
                 dv = v - v_leader, gap = s_leader - s - (length + length_leader) / 2 (bumper
                 to bumper along the road); without a leader the last term is 0. a is then
                 bounded below by -max_decel (a car brakes no harder than its tyres allow),
                 and the step is the ballistic update over dt (SUMO's
                 ``--step-method.ballistic``; recommended by Treiber and Kanagaraj,
                 "Comparing numerical integration schemes for time-continuous car-following
                 models", Physica A 419, 2015): v' = max(v + a dt, 0), s' = s + v dt +
                 a dt^2 / 2, or s' = s - v^2 / (2 a) when the vehicle stops within the step.
                 v is the along-road rate ds/dt, as `speed` is for lane_keep: an idm vehicle
                 without a leader at v = v0 drives exactly as a lane_keep one at that speed.
                 The gap, v and v0 are centre-line (arc-length) quantities: in a lane at
                 offset n on a curve the physical gap and speed are (1 - kappa n) times them.
                 Its leader is the nearest vehicle ahead (larger s) that is in its lane at
                 step k and not moving against the road (ds/dt >= 0), the ego included. A
                 vehicle is in a lane when its footprint's lateral extent overlaps the lane:
                 |n - n_lane| < lane_width / 2 + h, with
                 h = (length / 2) |sin(psi - theta)| + (width / 2) |cos(psi - theta)| the
                 half extent across the road of its rectangle (theta the road heading). A
                 car straddling two lanes is in both, so a cut-in is seen as soon as its
                 side crosses the line. (highway-env's `Road.neighbour_vehicles` takes a
                 vehicle whose centre is in the lane with a fixed margin,
                 `lane.on_lane(position, margin=1)`: |n - n_lane| <= lane_width / 2 + 1 m,
                 so a car within 1 m of the line is in both lanes there too; here the
                 margin is the footprint's own half extent, which grows with the car's width
                 and its yaw to the road.) A vehicle moving against the road (an oncoming
                 one, ds/dt < 0) is never a leader: the IDM's s*(v, dv) is a following
                 distance behind a car going the same way (v_leader >= 0), and with a
                 negative v_leader it is no model of anything. The idm vehicle ignores it
                 and, as every vehicle here, may drive through it (the traffic does not
                 avoid collisions among the obstacle vehicles: keep oncoming traffic out
                 of an idm vehicle's lane). Every idm vehicle steps at once from
                 the states of step k (the ego's x_k included): the update is synchronous.
                 Its state at step k exists once the traffic has been advanced there
                 (`Traffic.advance`); `reset` returns to the file's initial traffic.
                 With lane_changes = "mobil" it also changes lanes by MOBIL (Kesting,
                 Treiber and Helbing 2007; `Traffic._mobil_decisions`, docs/scenarios.md):
                 its lateral offset is then a realized state too.

An idm vehicle's future depends on what the ego will do, so ``prediction = "exact"`` is
refused for a scenario that has one; the two constant-velocity predictions start from its
realized state at step k like every other vehicle's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BEHAVIOURS = ("lane_keep", "lane_change", "oncoming", "parked", "idm")
IDM_DEFAULTS = {  # an idm vehicle's parameters when its [[obstacles]] table does not set them (docs/scenarios.md)
    "time_headway": 1.5,    # T (s): highway-env's IDMVehicle.TIME_WANTED
    "min_gap": 2.0,         # s0 (m): Treiber et al. 2000
    "max_accel": 1.0,       # a_max (m/s^2): Treiber et al.'s 0.73, rounded up (highway-env: 3)
    "comfort_decel": 2.0,   # b (m/s^2): Treiber et al.'s 1.67, rounded up (highway-env: 5)
    "accel_exponent": 4.0,  # delta: Treiber et al. 2000, highway-env
    "max_decel": 9.0,       # m/s^2: the hardest braking (about 0.9 g, dry asphalt; highway-env clips at 6)
}
# MOBIL's parameters (Kesting, Treiber and Helbing, "General lane-changing model MOBIL for
# car-following models", Transp. Res. Rec. 1999, 2007): Treiber's typical values, a change
# over change_duration s (the scripted lane_change's default) and a decision at most every
# MOBIL_DELAY s (highway-env's LANE_CHANGE_DELAY)
MOBIL_DEFAULTS = {
    "politeness": 0.5,        # p: the followers' accelerations' weight (0: selfish; Treiber: 0 .. 0.5)
    "change_threshold": 0.2,  # a_thr (m/s^2): the least gain worth a change
    "safe_decel": 4.0,        # b_safe (m/s^2): the hardest braking a change may impose on the new follower
    "change_duration": 3.5,   # s: the minimum-jerk lateral move, as a scripted lane_change
}
MOBIL_DELAY = 1.0
LANE_CHANGES = ("none", "mobil")
PREDICTIONS = ("exact", "constant_velocity", "lane_constant_velocity")


@dataclass(frozen=True)
class Vehicle:
    """An obstacle vehicle (field meanings as in the scenario file's [[obstacles]] tables).

    s: start arc length (m); lane: start lane (0 rightmost); speed: m/s (>= 0; an oncoming
    vehicle drives towards decreasing s); length, width: footprint (m); behaviour: one of
    `BEHAVIOURS`; target_lane, start_time (s), duration (s): the lane change; offset: a
    parked vehicle's lateral offset (m, > 0 left) from its lane centre. An idm vehicle's
    `speed` is its initial one; desired_speed (m/s, v0; None: `speed`), time_headway (s,
    T), min_gap (m, s0), max_accel (m/s^2, a_max), comfort_decel (m/s^2, b),
    accel_exponent (delta) and max_decel (m/s^2) are its IDM parameters (module docstring);
    with lane_changes = "mobil" it changes lanes by MOBIL (politeness, change_threshold,
    safe_decel, change_duration: `MOBIL_DEFAULTS`).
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
    desired_speed: float | None = None
    time_headway: float = IDM_DEFAULTS["time_headway"]
    min_gap: float = IDM_DEFAULTS["min_gap"]
    max_accel: float = IDM_DEFAULTS["max_accel"]
    comfort_decel: float = IDM_DEFAULTS["comfort_decel"]
    accel_exponent: float = IDM_DEFAULTS["accel_exponent"]
    max_decel: float = IDM_DEFAULTS["max_decel"]
    lane_changes: str = "none"
    politeness: float = MOBIL_DEFAULTS["politeness"]
    change_threshold: float = MOBIL_DEFAULTS["change_threshold"]
    safe_decel: float = MOBIL_DEFAULTS["safe_decel"]
    change_duration: float = MOBIL_DEFAULTS["change_duration"]

    @property
    def direction(self) -> float:
        """+1 along the road, -1 against it (oncoming)."""
        return -1.0 if self.behaviour == "oncoming" else 1.0


def idm_acceleration(v, v0, v_lead, gap, T, s0, a_max, b, delta):
    """The Intelligent Driver Model's acceleration (Treiber, Hennecke and Helbing 2000), elementwise:

        a = a_max [1 - (v / v0)^delta - (s* / gap)^2],  s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b))),

    gap the bumper-to-bumper distance to the leader (inf: no leader, then v_lead is ignored);
    a gap at or below zero (touching or overlapping) counts as 1e-9 m."""
    free = 1.0 - (v / v0) ** delta
    led = np.isfinite(gap)
    dv = np.where(led, v - np.where(led, v_lead, 0.0), 0.0)
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a_max * b)))
    interaction = np.where(led, (s_star / np.maximum(np.where(led, gap, 1.0), 1e-9)) ** 2, 0.0)
    return a_max * (free - interaction)


def ballistic(s, v, a, dt):
    """One ballistic step (SUMO's ``--step-method.ballistic``) at constant acceleration a over
    dt, the speed held at >= 0: (s', v') with v' = max(v + a dt, 0) and s' = s + v dt + a dt^2 / 2,
    or s' = s - v^2 / (2 a) where the vehicle comes to a stop within the step."""
    v_next = v + a * dt
    stops = v_next < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s_next = np.where(stops, s - v * v / (2.0 * np.where(stops, a, -1.0)), s + v * dt + 0.5 * a * dt * dt)
    return s_next, np.maximum(v_next, 0.0)


def quintic(tau):
    """The minimum-jerk blend p(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and dp/dtau, tau in [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2), 30 * tau ** 2 * (1 - tau) ** 2


class Traffic:
    """The M vehicles on `road`, their true motion and its prediction.

    vehicles: tuple of `Vehicle`; road: `scenarios.road.Road`; dt: step (s).

    Scripted vehicles are closed forms in time (any step, fractional ones too). With an idm
    vehicle among them the traffic is `reactive`: it holds the realized states of steps
    0..`step` of the current run, `advance(k, x, ...)` moves it from step k to k + 1 reacting
    to the ego at x, and `reset()` returns it to the file's initial traffic. Asking for an
    idm vehicle's state at a step not reached yet raises a ValueError.
    """

    def __init__(self, vehicles: tuple, road, dt: float):
        self.vehicles, self.road, self.dt = tuple(vehicles), road, float(dt)
        col = lambda name: np.array([getattr(v, name) for v in self.vehicles], dtype=float)  # noqa: E731
        kind = lambda name: np.array([v.behaviour == name for v in self.vehicles], dtype=bool)  # noqa: E731
        lane = road.lane_offset(col("lane"), col("s"))  # at the start (a corridor's lanes move; TOML roads' do not)
        self._s0, self._dir = col("s"), col("direction")
        self._v = np.where(kind("parked"), 0.0, col("speed"))
        self._n0 = lane + np.where(kind("parked"), col("offset"), 0.0)
        self._dn = np.where(kind("lane_change"), road.lane_offset(col("target_lane"), col("s")) - lane, 0.0)
        self._t0, self._T = col("start_time"), np.maximum(col("duration"), 1e-9)
        self._idm = np.flatnonzero(kind("idm"))
        self._lengths, self._widths = col("length"), col("width")
        if self.reactive:
            idm = [self.vehicles[i] for i in self._idm]
            p = lambda name: np.array([getattr(v, name) for v in idm], dtype=float)  # noqa: E731
            self._v0 = np.array([v.speed if v.desired_speed is None else v.desired_speed for v in idm], dtype=float)
            self._Tgap, self._gap0, self._a = p("time_headway"), p("min_gap"), p("max_accel")
            self._b, self._delta, self._brake = p("comfort_decel"), p("accel_exponent"), p("max_decel")
            self._mobil = np.array([v.lane_changes == "mobil" for v in idm], dtype=bool)
            self._p, self._a_thr, self._b_safe = p("politeness"), p("change_threshold"), p("safe_decel")
            self._change_T = p("change_duration")
        self.reset()

    def __len__(self):
        return len(self.vehicles)

    @property
    def reactive(self) -> bool:
        """Whether some vehicle reacts to the ego (behaviour "idm")."""
        return len(self._idm) > 0

    def reset(self) -> None:
        """Back to step 0 of a run: the file's initial traffic (a no-op without idm vehicles)."""
        self.step = 0
        if self.reactive:
            # realized along-road position and rate of the idm vehicles, rows = steps 0..step (grown by doubling)
            self._hist_s = np.empty((64, len(self._idm)))
            self._hist_v = np.empty((64, len(self._idm)))
            self._hist_s[0], self._hist_v[0] = self._s0[self._idm], self._v[self._idm]
            # their lateral offset and its rate (a MOBIL change moves them), and the change under way:
            # lane now (the target once a change starts), the offset it started from, the step it
            # started at (-1: none), the last step a change was decided or ended
            self._hist_n = np.empty((64, len(self._idm)))
            self._hist_dn = np.zeros((64, len(self._idm)))
            self._hist_n[0] = self._n0[self._idm]
            self._lane = np.array([self.vehicles[i].lane for i in self._idm], dtype=int)
            self._from_n = self._n0[self._idm].copy()
            self._started = np.full(len(self._idm), -1)
            self._decided = np.full(len(self._idm), -10 ** 9)

    def _realized(self, k):
        """(s, ds/dt, n, dn/dt) of the idm vehicles at steps k (any shape): four (..., I) arrays."""
        k = np.asarray(k, dtype=float)
        j = np.rint(k)
        if np.any(np.abs(k - j) > 1e-9) or np.any(j < 0) or np.any(j > self.step):
            bad = k.ravel()[np.flatnonzero((np.abs(k - j) > 1e-9) | (j < 0) | (j > self.step))[0]]
            raise ValueError(f"step {bad:g}: an idm vehicle (behaviour = 'idm') reacts to the ego, so its state "
                             f"exists only at the whole steps 0..{self.step} the traffic has been advanced to in "
                             "this run (Scenario.advance); after a run, read the realized states it recorded "
                             "(Episode.obstacles, the results store's series 'obstacles')")
        j = j.astype(int)
        return self._hist_s[j], self._hist_v[j], self._hist_n[j], self._hist_dn[j]

    def road_coordinates(self, k):
        """The true (s, n, ds/dt, dn/dt) of every vehicle at step k: four (..., M) arrays."""
        t = np.asarray(k, dtype=float)[..., None] * self.dt
        s = self._s0 + self._dir * self._v * t
        p, dp = quintic((t - self._t0) / self._T)
        n = self._n0 + self._dn * p
        ds = np.broadcast_to(self._dir * self._v, s.shape)
        dn = self._dn * dp / self._T
        if self.reactive:  # the idm vehicles' realized s, ds/dt, n and dn/dt replace the closed form's
            s_idm, v_idm, n_idm, dn_idm = self._realized(k)
            s, ds, n, dn = s.copy(), ds.copy(), n.copy(), dn.copy()
            s[..., self._idm], ds[..., self._idm] = s_idm, v_idm
            n[..., self._idm], dn[..., self._idm] = n_idm, dn_idm
        return s, n, ds, dn

    def advance(self, k: int, x, ego_length: float, ego_width: float) -> None:
        """Move the traffic from step k to step k + 1, every idm vehicle by the IDM behind its
        leader among the vehicles and the ego (state x (4,) [px, py, psi, v], footprint
        ego_length x ego_width m) at step k (see the module docstring). Scripted vehicles
        need nothing: without idm vehicles this is a no-op. k must be the traffic's `step`."""
        if not self.reactive:
            return
        if k != self.step:
            raise ValueError(f"Traffic.advance: the traffic is at step {self.step}, not {k}: advance it one step at "
                             "a time from reset()")
        x = np.asarray(x, dtype=float)
        s, n, ds, _ = self.road_coordinates(k)  # (M,) each
        psi = self.states(k)[:, 2]
        s_e, n_e = self.road.project(x[:2])
        _, th_e, kappa_e = self.road.frame(s_e)
        rel_e = x[2] - th_e
        ds_e = x[3] * np.cos(rel_e) / (1 - kappa_e * n_e)
        _, th, _ = self.road.frame(s)
        # everyone who can lead: the M vehicles, then the ego
        S, N, V = np.append(s, s_e), np.append(n, n_e), np.append(ds, ds_e)
        half_len = np.append(self._lengths, ego_length) / 2
        half_across = np.append(self._lengths / 2 * np.abs(np.sin(psi - th)) + self._widths / 2 * np.abs(np.cos(psi - th)),
                                ego_length / 2 * abs(np.sin(rel_e)) + ego_width / 2 * abs(np.cos(rel_e)))
        i = self._idm
        width = self.road.lane_width / 2 + half_across  # (M+1,) how far off a lane's centre a vehicle still is in it
        lanes = self.road.lane_offset(self._lane, S[i])  # the lane each idm vehicle drives in (or changes into)
        a = self._idm_accel(S, N, V, half_len, width, lanes)
        changing = self._started >= 0
        if changing.any():  # a change under way also keeps behind the leader of the lane it leaves
            a = np.where(changing, np.minimum(a, self._idm_accel(S, N, V, half_len, width, self._from_n)), a)
        a = np.maximum(a, -self._brake)
        s_next, v_next = ballistic(S[i], V[i], a, self.dt)
        self._mobil_decisions(k, S, N, V, half_len, width, a)
        n_next, dn_next = self._lateral(k + 1, S[i])
        self._end_changes(k + 1)
        if self.step + 1 >= len(self._hist_s):
            self._hist_s, self._hist_v, self._hist_n, self._hist_dn = (
                np.concatenate([h, np.empty_like(h)]) for h in (self._hist_s, self._hist_v, self._hist_n, self._hist_dn))
        self.step += 1
        self._hist_s[self.step], self._hist_v[self.step] = s_next, v_next
        self._hist_n[self.step], self._hist_dn[self.step] = n_next, dn_next

    def _idm_accel(self, S, N, V, half_len, width, lane_n, follower=None, params=None, exclude=None):
        """The IDM acceleration of each follower (default: the idm vehicles; indices into the
        M + 1 vehicles, the ego last) behind its leader in the lane at offset lane_n (one per
        follower): the nearest vehicle ahead in that lane moving along the road, none of
        `exclude` (one index or -1 per follower). params: (v0, T, s0, a_max, b, delta) arrays,
        default the idm vehicles'."""
        i = self._idm if follower is None else np.asarray(follower)
        v0, T, gap0, a_max, b, delta = params if params is not None else (
            self._v0, self._Tgap, self._gap0, self._a, self._b, self._delta)
        in_lane = np.abs(N[None, :] - np.asarray(lane_n, dtype=float)[:, None]) < width[None, :]  # (F, M+1)
        ahead = S[None, :] > S[i, None]
        ahead[np.arange(len(i)), i] = False
        if exclude is not None:
            ex = np.asarray(exclude)
            ahead[np.arange(len(i))[ex >= 0], ex[ex >= 0]] = False
        # a vehicle moving against the road is outside the IDM's domain (v_leader < 0): not a leader
        candidate = in_lane & ahead & (V >= 0)[None, :]
        lead = np.where(candidate, S[None, :], np.inf).argmin(axis=1)
        has = candidate[np.arange(len(i)), lead]
        gap = S[lead] - S[i] - half_len[lead] - half_len[i]
        return idm_acceleration(V[i], v0, np.where(has, V[lead], np.nan), np.where(has, gap, np.inf), T, gap0, a_max, b, delta)

    def _follower(self, S, N, V, width, j, lane_n):
        """The nearest vehicle behind vehicle j (index into the M + 1) in the lane at offset
        lane_n and moving along the road (the ego may be it), or -1."""
        behind = (np.abs(N - lane_n) < width) & (S < S[j]) & (V >= 0)
        behind[j] = False
        return int(np.where(behind, S, -np.inf).argmax()) if behind.any() else -1

    def _params_of(self, f, V):
        """IDM parameters (v0, T, s0, a_max, b, delta), each (1,), of vehicle f (index into the
        M + 1) in MOBIL's sums: an idm vehicle's own; any other (scripted, or the ego) the
        defaults, with its speed now (V[f], at least 0.1 m/s) as its desired speed."""
        where = np.flatnonzero(self._idm == f)
        if len(where):
            w = where[0]
            return tuple(np.array([x[w]]) for x in (self._v0, self._Tgap, self._gap0, self._a, self._b, self._delta))
        d = IDM_DEFAULTS
        return tuple(np.array([x]) for x in (max(V[f], 0.1), d["time_headway"], d["min_gap"], d["max_accel"],
                                             d["comfort_decel"], d["accel_exponent"]))

    def _follower_accel(self, S, N, V, half_len, width, f, lane_n, exclude=-1):
        """The IDM acceleration of vehicle f (`_params_of`) in the lane at offset lane_n, not following `exclude`."""
        return float(self._idm_accel(S, N, V, half_len, width, [lane_n], follower=[f], params=self._params_of(f, V),
                                     exclude=[exclude])[0])

    def _mobil_decisions(self, k, S, N, V, half_len, width, a_now):
        """MOBIL (Kesting, Treiber and Helbing 2007), symmetric passing rules, for every idm
        vehicle with lane_changes = "mobil" that is not changing lanes and has not decided for
        MOBIL_DELAY s: into an adjacent lane (of the road's, same direction) when it is safe,
        the new follower braking no harder than safe_decel behind it, and worth it,
            a~_c - a_c + p [(a~_n - a_n) + (a~_o - a_o)] > a_thr,
        c itself, n the new follower, o the old one, ~ after the change (accelerations by the
        IDM; a follower that is not an idm vehicle, the ego too, counts with the default IDM
        parameters at its own speed as desired speed). The best such lane starts a change."""
        delay = int(round(MOBIL_DELAY / self.dt))
        for w, c in enumerate(self._idm):
            if not self._mobil[w] or self._started[w] >= 0 or k - self._decided[w] < delay:
                continue
            here = float(self.road.lane_offset(self._lane[w], S[c]))
            old_follower = self._follower(S, N, V, width, c, here)
            best, best_gain = None, self._a_thr[w]
            for target in (self._lane[w] - 1, self._lane[w] + 1):
                if not 0 <= target < self.road.lanes:
                    continue
                there = float(self.road.lane_offset(target, S[c]))
                new_follower = self._follower(S, N, V, width, c, there)
                a_c_new = self._follower_accel(S, N, V, half_len, width, c, there)
                gain = a_c_new - a_now[w]
                if new_follower >= 0:
                    # it now follows whoever it follows; after, the changing car (moved into its lane)
                    a_n = self._follower_accel(S, N, V, half_len, width, new_follower, there, exclude=c)
                    N_after = N.copy()
                    N_after[c] = there
                    a_n_new = self._follower_accel(S, N_after, V, half_len, width, new_follower, there)
                    if a_n_new < -self._b_safe[w]:
                        continue  # unsafe: the new follower would brake harder than safe_decel
                    gain += self._p[w] * (a_n_new - a_n)
                if old_follower >= 0:
                    a_o = self._follower_accel(S, N, V, half_len, width, old_follower, here)
                    a_o_new = self._follower_accel(S, N, V, half_len, width, old_follower, here, exclude=c)
                    gain += self._p[w] * (a_o_new - a_o)
                if gain > best_gain:
                    best, best_gain = target, gain
            if best is not None:
                self._from_n[w] = N[c]
                self._lane[w] = best
                self._started[w] = k
                self._decided[w] = k

    def _change_progress(self, k):
        """The idm vehicles changing lanes (indices) and how far each change is at step k:
        tau = elapsed / change_duration (1 and over: done)."""
        on = np.flatnonzero(self._started >= 0)
        return on, (k - self._started[on]) * self.dt / self._change_T[on]

    def _lateral(self, k, s):
        """(n, dn/dt) of the idm vehicles at step k: the minimum-jerk move of a change under way
        (from where it started to its target lane's centre over change_duration), else the
        lane's centre. A query: `_end_changes` frees the vehicles whose change is over."""
        target = self.road.lane_offset(self._lane, s)
        n, dn = np.array(target, dtype=float), np.zeros(len(self._idm))
        on, tau = self._change_progress(k)
        if len(on):
            p, dp = quintic(tau)
            n[on] = self._from_n[on] + (target[on] - self._from_n[on]) * p
            dn[on] = (target[on] - self._from_n[on]) * dp / self._change_T[on]
        return n, dn

    def _end_changes(self, k) -> None:
        """A change that is over at step k frees its vehicle to decide again (MOBIL_DELAY from k)."""
        on, tau = self._change_progress(k)
        done = on[tau >= 1.0]
        self._started[done] = -1
        self._decided[done] = k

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
            if getattr(self, "reactive", False):
                raise ValueError(f"prediction = {prediction!r}: an idm vehicle reacts to the ego, so its future is not "
                                 "known to the planner; use 'constant_velocity' or 'lane_constant_velocity'")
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
