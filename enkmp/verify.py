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

Agreement at the boundary: enkmp counts contact at gap <= 0, the checker an overlap (pycrcc
counts exact touching as contact too). A step where the two differ, enkmp's smallest gap is
at most `TOUCH_TOL` (1e-9 m) and the checker's verdict flips when the ego's half-extents grow or
shrink by TOUCH_TOL is touching, not a disagreement; for the road (enkmp's excess at most the
tolerance, the checker's verdict flipping within it) the tolerance is
`ROAD_TOL` (1e-3 m: the lanelet polylines' chords lie up to 1e-4 m inside the true arcs and the
buffer adds 5e-5 m). enkmp's road figure (`Scenario.road_excess`) measures the footprint's
farthest corner against the road's half width, as the checker's enclosure test does; until
2026-12-14 it measured the centre and missed yawed cars' corners, which is how this check
earned its keep. A disagreeing step is reported with both figures.

Counts are over the T+1 states x_0..x_T, like `summarize`.
"""
from __future__ import annotations

import numpy as np

TOUCH_TOL = 1e-9
ROAD_TOL = 1e-3
BUFFER = 5e-5


def _require():
    try:
        import commonroad_dc.pycrcc  # noqa: F401
    except ImportError:
        raise ValueError("verification needs the commonroad extra: pip install -e '.[commonroad]'") from None


def _road_polygons(network):
    import commonroad_dc.pycrcc as pycrcc

    group = pycrcc.ShapeGroup()
    for lanelet in network.lanelets:
        outline = np.vstack([lanelet.right_vertices, lanelet.left_vertices[::-1]])
        group.add_shape(pycrcc.Polygon(outline.tolist(), []))
    return pycrcc.Util.lane_polygons_postprocess(group, BUFFER, False)


def _occupancy_box(occupancy):
    import commonroad_dc.pycrcc as pycrcc

    if occupancy is None:
        return None
    c = occupancy.rect_center
    return pycrcc.RectOBB(occupancy.length / 2, occupancy.width / 2, occupancy.orientation, c.x, c.y)


def footprint_excess(scenario, x) -> float:
    """How far (m) the farthest corner of the ego's rectangle at x lies beyond the road edge
    (negative: inside), from the road's closed-form projection: what enkmp's `road_excess`
    would be if it looked at the corners rather than the centre."""
    c, s = np.cos(x[2]), np.sin(x[2])
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.array([scenario.ego_length / 2, scenario.ego_width / 2])
    corners = np.asarray(x[:2]) + half @ np.array([[c, s], [-s, c]])
    _, e = scenario.road.project(corners)
    return float(np.max(np.abs(e)) - scenario.road.half_width)


def verify_episode(scenario, states, commonroad=None) -> dict:
    """Check the ego states (T+1, 4) [px, py, psi, v] of an episode on `scenario`.

    commonroad: a (Scenario, PlanningProblemSet) of commonroad-io to check against (default: the
    file the scenario came from, or its export).
    Returns {"steps": T+1 states checked, "cr_collisions", "cr_off_road" (the checker's counts),
    "collisions", "off_road" (enkmp's), "agree": bool, "collision_steps" / "off_road_steps":
    the steps where the two disagree beyond the tolerance ("off_road_detail": enkmp's road
    excess and the footprint's, `footprint_excess`, at each), "touching_steps": where they differ
    only within it, "tolerance_m": {"touch", "road"}}.
    """
    _require()
    import commonroad_dc.pycrcc as pycrcc
    from commonroad_dc.collision.trajectory_queries.trajectory_queries import obb_enclosure_polygons_static

    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] != 4 or not np.all(np.isfinite(states)):
        raise ValueError(f"verify_episode: states must be a finite (T+1, 4) array, got shape {states.shape}")
    if commonroad is None:
        commonroad = getattr(scenario, "commonroad", None)
    if commonroad is None:
        from scenarios.commonroad import to_commonroad

        commonroad = to_commonroad(scenario, steps=max(len(states) - 1, 1))
    cr = commonroad[0]
    road = _road_polygons(cr.lanelet_network)
    obstacles = sorted(cr.dynamic_obstacles, key=lambda o: o.obstacle_id)
    hl, hw = scenario.ego_length / 2, scenario.ego_width / 2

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
        boxes = [_occupancy_box(o.occupancy_at_time(k)) for o in obstacles]
        gaps = np.asarray(scenario.footprint_gaps(x, k))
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
    return {"steps": len(states), "cr_collisions": int(sum(theirs_c)), "cr_off_road": int(sum(theirs_r)),
            "collisions": int(sum(mine_c)), "off_road": int(sum(mine_r)),
            "agree": not collision_steps and not off_road_steps, "collision_steps": collision_steps,
            "off_road_steps": off_road_steps,
            "off_road_detail": off_road_detail, "touching_steps": sorted(set(touching)),
            "tolerance_m": {"touch": TOUCH_TOL, "road": ROAD_TOL}}
