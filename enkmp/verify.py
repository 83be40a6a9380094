"""Independent verification of an episode with CommonRoad's drivability checker (optional extra).

`verify_episode(scenario, states)` judges the ego's driven states twice, step by step:

- by commonroad-drivability-checker (pycrcc): the ego's rectangle (scenario.ego_length x
  ego_width, centred on [px, py], heading psi) as a `pycrcc.RectOBB` against each obstacle's
  occupancy at that step (its CommonRoad rectangle), and for road compliance against the
  lanelet network: the rectangle must be enclosed by the union of the lanelet polygons
  (`obb_enclosure_polygons_static` on the lanelet polygons, buffered by 5e-5 m as
  commonroad_dc's own lane-polygon construction does, so neighbouring lanelets leave no gap);
- by enkmp's own figures, as `enkmp.metrics.summarize` counts them: a collision where some
  `scenario.footprint_gaps(x, k)` <= 0, off road where `scenario.road_excess(x)` > 0.

The lanelet network and the obstacles' occupancies are those of the CommonRoad file a
scenario was imported from, or of `scenarios.commonroad.to_commonroad(scenario)` otherwise.
A scenario with idm vehicles (which reacted to the ego) is checked against the run's recorded
obstacle states (``obstacles``, `enkmp.closed_loop.Episode.obstacles`): they are exported as
the obstacles' trajectories and enkmp's gaps are measured to them; without them it is refused.

Time: enkmp's step k is the time k * dt after the episode's start, the planning problem's
initial time step t0, so the checker reads the file at time step t0 + k * dt / dt_file
(`file_step`), with dt the scenario's and dt_file the file's time step size (a highD file: t0 =
116, dt_file = 0.04 s). Where that is a whole time step (within 1e-6) the obstacle is the file's
occupancy there (`occupancy_at_time`); where it falls between two, its rectangle is interpolated
linearly between the two neighbouring occupancies (centre, and heading the short way round),
which is what the importer gives the planner (`scenarios.commonroad.TrackedVehicle.at`); an
obstacle without an occupancy at either neighbour is absent. `checker_obstacles` returns the
rectangles the checker uses.

Agreement at the boundary: enkmp counts contact at gap <= 0, the checker an overlap (pycrcc
counts exact touching as contact too). A step where the two differ, enkmp's smallest gap is
at most `TOUCH_TOL` (1e-9 m) and the checker's verdict flips when the ego's half-extents grow or
shrink by TOUCH_TOL is touching, not a disagreement; for the road (enkmp's excess at most the
tolerance, the checker's verdict flipping within it) the tolerance is
`ROAD_TOL` (1e-3 m: the lanelet polylines' chords lie up to 1e-4 m inside the true arcs and the
buffer adds 5e-5 m). enkmp's road figure (`Scenario.road_excess`) measures the footprint's
farthest corner against the road's half width, as the checker's enclosure test does (on an
imported file, where that leaves the corridor, against the union of every lanelet,
`CommonRoadScenario.road_excess`, the checker's road); until
2026-12-14 it measured the centre and missed yawed cars' corners, which is how this check
earned its keep. A disagreeing step is reported with both figures.

Counts are over the T+1 states x_0..x_T, like `summarize`.
"""
from __future__ import annotations

import math

import numpy as np

TOUCH_TOL = 1e-9
ROAD_TOL = 1e-3
STEP_TOL = 1e-6   # file time steps: how close t0 + k * dt / dt_file must be to a whole step to be read there


def _require():
    try:
        import commonroad_dc.pycrcc  # noqa: F401
    except ImportError:
        raise ValueError("verification needs the commonroad extra: pip install -e '.[commonroad]'") from None


def _road_polygons(network):
    """The lanelets' union as the checker's road, without the slivers between neighbours.

    Recorded maps draw each lanelet's bounds apart, so neighbouring lanes overlap and leave
    slivers between them (USA_US101-11_4: 79 holes, at most 4 mm wide, in the union), where
    an enclosure test finds a car in the middle of the road "off road". Holes narrower than
    SLIVER (by 2 area / perimeter) are filled; what is left is the road's outline and its real
    holes (islands between carriageways)."""
    import commonroad_dc.pycrcc as pycrcc

    from scenarios.commonroad import ROAD_BUFFER, bare_lanelet_union, lanelet_outlines, sliver_holes

    group = pycrcc.ShapeGroup()
    outlines = lanelet_outlines(network)
    for outline in outlines:
        group.add_shape(pycrcc.Polygon(outline.tolist(), []))
    # the slivers, as polygons of their own, merged with the lanelets by the postprocessing
    # (the holes `scenarios.commonroad.lanelet_union` fills for enkmp's own road figure)
    for ring in sliver_holes(bare_lanelet_union(outlines)):
        group.add_shape(pycrcc.Polygon(np.asarray(ring.exterior.coords)[:-1].tolist(), []))
    return pycrcc.Util.lane_polygons_postprocess(group, ROAD_BUFFER, False)


def _commonroad_of(scenario, commonroad, steps: int, obstacles=None):
    if commonroad is None:
        commonroad = getattr(scenario, "commonroad", None)
    if commonroad is None:
        from scenarios.commonroad import to_commonroad

        commonroad = to_commonroad(scenario, steps=max(steps, 1), obstacles=obstacles)
    return commonroad


def time_base(scenario, commonroad) -> tuple[int, float]:
    """(t0, dt_file): the initial time step of the planning problem the scenario plans for (the
    one its import recorded, else the lowest ID) and the file's time step size."""
    cr, problems = commonroad
    info = getattr(scenario, "config", {}).get("commonroad", {})
    chosen = info.get("planning_problem_id", min(problems.planning_problem_dict))
    return int(problems.planning_problem_dict[chosen].initial_state.time_step), float(cr.dt)


def file_step(scenario, commonroad, k) -> float:
    """The file's time step (a float: it may fall between two) at enkmp's step k."""
    t0, dt_file = time_base(scenario, commonroad)
    return t0 + k * scenario.dt / dt_file


def _rectangle(obstacle, step: float):
    """[cx, cy, psi, length, width] of the obstacle's occupancy at file time `step` (interpolated
    between whole steps), or None where it has none."""
    def at(j):
        occ = obstacle.occupancy_at_time(int(j))
        if occ is None:
            return None
        c = occ.rect_center
        return np.array([c.x, c.y, occ.orientation, occ.length, occ.width], dtype=float)

    j = round(step)
    if abs(step - j) <= STEP_TOL:
        return at(j)
    lo = math.floor(step)
    a, b = at(lo), at(lo + 1)
    if a is None or b is None:
        return None
    f = step - lo
    turn = math.remainder(b[2] - a[2], 2 * math.pi)
    return np.array([*(a[:2] + f * (b[:2] - a[:2])), a[2] + f * turn, a[3], a[4]])


def whole_file_steps(scenario, commonroad, count: int) -> list[tuple[int, int]]:
    """[(k, j)]: enkmp's steps k < count that fall on one of the file's time steps j (all of
    them at equal dts; every other one for a file at 0.2 s), the states CommonRoad's goal test
    and a solution to the file see."""
    steps = file_step(scenario, commonroad, np.arange(count))
    return [(k, int(round(float(j)))) for k, j in enumerate(steps) if abs(j - round(j)) <= STEP_TOL]


def goal_reached(scenario, states, commonroad=None):
    """The first enkmp step k whose state satisfies the planning problem's goal by CommonRoad's
    own test (`GoalRegion.is_reached`: position, orientation, velocity and time window, at the
    file's time step of k), or None when no state does. A scenario that is no imported file is
    checked against its export's goal (`scenarios.commonroad.to_commonroad`: the road from 90 % of the
    reference's distance on, at any step). States
    between two of the file's time steps (a file at 0.2 s, enkmp at 0.1 s) are not tested:
    CommonRoad's test is on whole time steps, and a solution to the file
    (`scenarios.commonroad.solution_of`) holds the states on them only, so the step found is
    one CommonRoad's evaluation of that solution finds too (where such a solution exists: a
    file whose step is no whole multiple of enkmp's gets none)."""
    from commonroad.scenario.state import CustomState

    commonroad = _commonroad_of(scenario, commonroad, len(states) - 1)
    problems = commonroad[1].planning_problem_dict
    info = getattr(scenario, "config", {}).get("commonroad") or {}
    problem = problems.get(info.get("planning_problem_id"), problems[min(problems)])
    states = np.asarray(states, dtype=float)
    for k, j in whole_file_steps(scenario, commonroad, len(states)):
        x = states[k]
        state = CustomState(time_step=j, position=np.array(x[:2]), orientation=float(x[2]), velocity=float(x[3]))
        if problem.goal.is_reached(state):
            return k
    return None


def checked_obstacles(cr) -> list:
    """The file's obstacles in the order the import lists them: dynamic by ID, then static by ID."""
    return sorted(cr.dynamic_obstacles, key=lambda o: o.obstacle_id) + sorted(cr.static_obstacles, key=lambda o: o.obstacle_id)


def checker_obstacles(scenario, k: int, commonroad=None) -> np.ndarray:
    """(M, 5) [cx, cy, psi, length, width] of every dynamic obstacle of the file (by ID) as the
    checker sees it at enkmp's step k (see the module docstring); NaN rows where absent."""
    commonroad = _commonroad_of(scenario, commonroad, k)
    step = file_step(scenario, commonroad, k)
    out = np.full((len(checked_obstacles(commonroad[0])), 5), np.nan)
    for i, o in enumerate(checked_obstacles(commonroad[0])):
        r = _rectangle(o, step)
        if r is not None:
            out[i] = r
    return out


def footprint_excess(scenario, x) -> float:
    """How far (m) the farthest corner of the ego's rectangle at x lies beyond the road edge
    (negative: inside), from the road's closed-form projection (`Road.excess`): enkmp's
    `road_excess` before it is clipped at 0."""
    return scenario.road.excess(scenario.corners(x))


def verify_episode(scenario, states, commonroad=None, obstacles=None) -> dict:
    """Check the ego states (T+1, 4) [px, py, psi, v] of an episode on `scenario`.

    commonroad: a (Scenario, PlanningProblemSet) of commonroad-io to check against (default: the
    file the scenario came from, or its export).
    obstacles: (T+1, M, 4) the run's realized obstacle states (`Episode.obstacles`): needed for a
    scenario with idm vehicles, whose trajectory is the run's; enkmp's gaps are measured to them.
    Returns {"goal_reached_step": the first step at which CommonRoad's goal test holds
    (`goal_reached`, None if never), "cr_success": the goal reached with no collision and no
    off-road step by the checker (CommonRoad's verdict of the run), "steps": T+1 states checked, "cr_collisions", "cr_off_road" (the checker's counts),
    "collisions", "off_road" (enkmp's), "agree": bool, "collision_steps" / "off_road_steps":
    the steps where the two disagree beyond the tolerance ("off_road_detail": enkmp's road
    excess and the footprint's, `footprint_excess`, at each), "touching_steps": where they differ
    only within it, "tolerance_m": {"touch", "road"}, "time": {"dt", "file_dt",
    "initial_time_step", "interpolated"} (how enkmp's steps were mapped to the file's)}.
    """
    _require()
    import commonroad_dc.pycrcc as pycrcc
    from commonroad_dc.collision.trajectory_queries.trajectory_queries import obb_enclosure_polygons_static

    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] not in (4, 7) or not np.all(np.isfinite(states)):
        raise ValueError(f"verify_episode: states must be a finite (T+1, 4) array (or (T+1, 7), the single-track "
                         f"network's, whose first four are these), got shape {states.shape}")
    states = states[:, :4]
    if obstacles is None and getattr(scenario, "reactive", False):
        raise ValueError(f"verify_episode: scenario {scenario.name} has idm vehicles, which reacted to the ego: "
                         "pass the run's recorded obstacle states (Episode.obstacles, the results store's series "
                         "'obstacles')")
    recorded = None if obstacles is None else np.asarray(obstacles, dtype=float)
    if recorded is not None and recorded.shape != (len(states), len(scenario.vehicles), 4):
        raise ValueError(f"verify_episode: obstacles must be ({len(states)}, {len(scenario.vehicles)}, 4), got "
                         f"shape {recorded.shape}")
    commonroad = _commonroad_of(scenario, commonroad, len(states) - 1, recorded)
    cr = commonroad[0]
    t0, dt_file = time_base(scenario, commonroad)
    road = _road_polygons(cr.lanelet_network)
    # in the import's order (scenarios.commonroad._obstacle_tracks): dynamic by ID, then static by ID
    obstacles = checked_obstacles(cr)
    hl, hw = scenario.ego_length / 2, scenario.ego_width / 2

    def box(r):
        return None if r is None else pycrcc.RectOBB(r[3] / 2, r[4] / 2, float(r[2]), float(r[0]), float(r[1]))

    def ego(x, grow=0.0):
        return pycrcc.RectOBB(hl + grow, hw + grow, float(x[2]), float(x[0]), float(x[1]))

    def hits(boxes, x, grow=0.0):
        e = ego(x, grow)
        return any(b is not None and b.collide(e) for b in boxes)

    def on_road(x, grow=0.0):
        return bool(obb_enclosure_polygons_static(road, ego(x, grow))[0])

    mine_c, mine_r, theirs_c, theirs_r = [], [], [], []
    collision_steps, off_road_steps, touching, off_road_detail = [], [], [], []
    for k, x in enumerate(states):
        step = file_step(scenario, commonroad, k)
        boxes = [box(_rectangle(o, step)) for o in obstacles]
        gaps = np.asarray(scenario.footprint_gaps(x, k) if recorded is None else scenario.gaps_to(x, recorded[k]))
        mine = bool(gaps.size and gaps.min() <= 0.0)
        theirs = hits(boxes, x)
        if mine != theirs:
            near = gaps.min() <= TOUCH_TOL and hits(boxes, x, TOUCH_TOL) != hits(boxes, x, -TOUCH_TOL)
            (touching if near else collision_steps).append(k)
        excess = scenario.road_excess(x)
        off_mine = excess > 0.0
        off_theirs = not on_road(x)
        if off_mine != off_theirs:
            if excess <= ROAD_TOL and on_road(x, ROAD_TOL) != on_road(x, -ROAD_TOL):
                touching.append(k)
            else:
                off_road_steps.append(k)
                off_road_detail.append({"step": k, "road_excess_m": float(scenario.road_excess(x)),
                                        "footprint_excess_m": footprint_excess(scenario, x)})
        mine_c.append(mine)
        theirs_c.append(theirs)
        mine_r.append(off_mine)
        theirs_r.append(off_theirs)
    on_file = file_step(scenario, commonroad, np.arange(len(states)))
    goal = goal_reached(scenario, states, commonroad)
    return {"goal_reached_step": goal, "cr_success": goal is not None and not any(theirs_c) and not any(theirs_r),
            "steps": len(states), "cr_collisions": int(sum(theirs_c)), "cr_off_road": int(sum(theirs_r)),
            "collisions": int(sum(mine_c)), "off_road": int(sum(mine_r)),
            "agree": not collision_steps and not off_road_steps, "collision_steps": collision_steps,
            "off_road_steps": off_road_steps,
            "off_road_detail": off_road_detail, "touching_steps": sorted(set(touching)),
            "tolerance_m": {"touch": TOUCH_TOL, "road": ROAD_TOL},
            "time": {"dt": float(scenario.dt), "file_dt": dt_file, "initial_time_step": t0,
                     "interpolated": bool(np.any(np.abs(on_file - np.round(on_file)) > STEP_TOL))}}
