"""Road geometry, the constraints in their three forms, and the footprint distance."""
import numpy as np
import pytest

from scenarios.constraints import CollisionConstraint, RoadBoundaryConstraint, superellipse_axes
from scenarios.geometry import rectangle_gap
from scenarios.road import Corridor, Road, arc_spline, lateral_offset


@pytest.fixture
def road():
    return Road(((50.0, 0.0), (100.0, 80.0), (60.0, -120.0), (50.0, 0.0)), lane_width=3.5, lanes=2)


def test_project_inverts_point(road):
    rng = np.random.default_rng(0)
    s = rng.uniform(0, road.length, 200)
    e = rng.uniform(-3, 3, 200)
    p, _ = road.point(s, e)
    s2, e2 = road.project(p)
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(e2, e, atol=1e-9)


def test_heading_and_continuity(road):
    s = np.linspace(0, road.length, 5001)
    p, th = road.point(s)
    step = np.diff(p, axis=0)
    np.testing.assert_allclose(np.hypot(*step.T), np.diff(s), rtol=1e-6)  # unit speed: continuous, arc-length parametrised
    np.testing.assert_allclose(np.arctan2(step[:, 1], step[:, 0]), (th[1:] + th[:-1]) / 2, atol=5e-4)  # steps across a junction
    assert th[-1] == pytest.approx(100 / 80 - 60 / 120)


def test_lateral_offset_of_an_arc_is_radial_distance():
    R = 80.0
    rng = np.random.default_rng(1)
    ang, rad = rng.uniform(-1, 2, 100), rng.uniform(60, 100, 100)
    px, py = rad * np.sin(ang), R - rad * np.cos(ang)  # circle centred at (0, R), start at origin heading +x
    np.testing.assert_allclose(lateral_offset(px, py, (0.0, 0.0, 1.0, 0.0, 1 / R)), R - rad, atol=1e-9)
    np.testing.assert_allclose(lateral_offset(px, py, (0.0, 0.0, 1.0, 0.0, 0.0)), py, atol=1e-12)


def _three_forms(c, x, u, t):
    import casadi as ca
    import torch

    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    f = ca.Function("g", [xs, us], [c.casadi(xs, us, t)])
    cas = np.array([np.array(f(xi, ui)).ravel() for xi, ui in zip(x, u)])
    tor = c.torch(torch.as_tensor(x), torch.as_tensor(u), t).numpy()
    return c(x, u, t), cas, tor


def test_constraint_forms_agree(road):
    rng = np.random.default_rng(2)
    H = 6
    poses = rng.normal(size=(H + 1, 2, 3)) * [10, 3, 0.2]
    axes = np.array([[6.0, 3.0], [5.0, 2.5]])
    x = np.column_stack([rng.normal(size=(30, 2)) * 8, rng.normal(size=30), rng.uniform(0, 20, 30)])
    u = rng.normal(size=(30, 2))
    anchors = road.anchor(rng.uniform(0, road.length, H + 1))
    s_ref = rng.uniform(0, road.length, H + 1)
    corridor = RoadBoundaryConstraint(road.anchor(s_ref), rng.uniform(1, 3, H + 1), -rng.uniform(1, 3, H + 1))
    for c in (CollisionConstraint(poses, axes), RoadBoundaryConstraint(anchors, 2.6), corridor):
        for t in (0, 4):
            npy, cas, tor = _three_forms(c, x, u, t)
            assert npy.shape == (30, c.ng)
            np.testing.assert_allclose(cas, npy, atol=1e-9)
            np.testing.assert_allclose(tor, npy, atol=1e-9)
        # all steps at once: x (N, H+1, nx) with t = arange(H+1)
        X = np.broadcast_to(x[:, None], (30, H + 1, 4))
        U = np.broadcast_to(u[:, None], (30, H + 1, 2))
        allt = c(X, U, np.arange(H + 1))
        np.testing.assert_allclose(allt[:, 4], c(x, u, 4), atol=1e-12)


def test_superellipse_contains_the_grown_footprints():
    hl, hw, d = 4.5, 1.8, 1.0
    A, B = superellipse_axes(hl, hw, d)
    # points just outside the rectangle grown by d (rounded corners) are outside the superellipse's interior bound
    phi = np.linspace(0, np.pi / 2, 50)
    corner = np.column_stack([hl + d * np.cos(phi), hw + d * np.sin(phi)])
    assert np.all((corner[:, 0] / A) ** 4 + (corner[:, 1] / B) ** 4 <= 1 + 1e-9)
    # and it is tight: some corner point lies on it
    assert np.max((corner[:, 0] / A) ** 4 + (corner[:, 1] / B) ** 4) > 0.999
    # a car centred in the next 3.7 m lane is outside it
    assert (0 / A) ** 4 + (3.7 / B) ** 4 > 1


def test_collision_constraint_sign():
    poses = np.zeros((1, 1, 3))
    c = CollisionConstraint(poses, np.array([[6.0, 3.0]]))
    inside, outside = np.array([1.0, 0.5, 0, 10]), np.array([0.0, 3.5, 0, 10])
    assert c(inside, np.zeros(2), 0)[0] > 0 > c(outside, np.zeros(2), 0)[0]
    # about 1 per metre across the lane at the boundary
    a = c(np.array([0.0, 3.0, 0, 0]), np.zeros(2), 0)[0]
    b = c(np.array([0.0, 3.01, 0, 0]), np.zeros(2), 0)[0]
    assert (a - b) / 0.01 == pytest.approx(1.0, rel=0.02)


def test_rectangle_gap():
    assert rectangle_gap((0, 0), 0, 4, 2, (10, 0), 0, 4, 2) == pytest.approx(6.0)
    assert rectangle_gap((0, 0), 0, 4, 2, (0, 5), 0, 4, 2) == pytest.approx(3.0)
    assert rectangle_gap((0, 0), 0, 4, 2, (3, 1), 0, 4, 2) == 0.0
    # a cross: overlapping although no corner lies inside the other
    assert rectangle_gap((0, 0), 0, 10, 1, (0, 0), np.pi / 2, 10, 1) == 0.0
    # corner to corner along the diagonal
    assert rectangle_gap((0, 0), 0, 2, 2, (3, 3), 0, 2, 2) == pytest.approx(np.sqrt(2))
    rot = rectangle_gap((0, 0), 0, 2, 2, (4, 0), np.pi / 4, 2, 2)
    assert rot == pytest.approx(4 - 1 - np.sqrt(2))


def test_offset_is_finite_and_monotone_far_off_the_road():
    """Samples far off the road (an ensemble spreads) get a finite offset that keeps falling
    with the distance from the arc's centre: e = R - |p - c| exactly, in all three forms."""
    import torch

    from scenarios.road import offset_from_local
    from solvers.backend import casadi_ops, torch_ops

    R = 120.0
    kappa = 1 / R
    # a ray from the centre of curvature (a = R, b = 0) through the road and far out, and a
    # ring of points around the centre at distances from 1e-9 m to 1e6 m
    a = np.concatenate([R - np.linspace(0.0, 5e3, 20001), R + 1e-9 * np.arange(5)])
    b = np.zeros_like(a)
    ang = np.linspace(0, 2 * np.pi, 37)
    rad = np.geomspace(1e-9, 1e6, 40)
    aa = (R - np.outer(rad, np.cos(ang))).ravel()
    bb = np.outer(rad, np.sin(ang)).ravel()
    for A, B in ((a, b), (aa, bb)):
        e = offset_from_local(A, B, kappa)
        assert np.all(np.isfinite(e))
        np.testing.assert_allclose(e, R - np.hypot(R - A, B), atol=1e-9 * R, rtol=1e-12)
        e32 = offset_from_local(A.astype(np.float32), B.astype(np.float32), np.float32(kappa))
        assert np.all(np.isfinite(e32))
    e = offset_from_local(a[:20001], b[:20001], kappa)
    assert np.all(np.diff(e) < 0)  # moving away from the centre, the offset keeps falling
    # numpy, CasADi and torch agree far off the road too
    import casadi as ca

    sa, sb = ca.SX.sym("a"), ca.SX.sym("b")
    f = ca.Function("e", [sa, sb], [offset_from_local(sa, sb, kappa, casadi_ops())])
    pick = np.linspace(0, len(aa) - 1, 60).astype(int)
    cas = np.array([float(f(x, y)) for x, y in zip(aa[pick], bb[pick])])
    tor = offset_from_local(torch.as_tensor(aa[pick]), torch.as_tensor(bb[pick]), kappa, torch_ops()).numpy()
    ref = offset_from_local(aa[pick], bb[pick], kappa)
    np.testing.assert_allclose(cas, ref, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(tor, ref, rtol=1e-12, atol=1e-9)


# --- corridor roads (a lanelet network's drivable area) ----------------------------------------
def _corridor(grid, right, left, lanes):
    straight = Road(((grid[-1] - grid[0], 0.0),), 3.5, len(lanes))
    return Road(straight.segments, 3.5, len(lanes), corridor=Corridor(np.asarray(grid, float), np.asarray(right, float),
                                                                        np.asarray(left, float), np.asarray(lanes, float)))


def test_corridor_of_variable_width_bounds_the_road_constraint_where_the_edge_is():
    # the left edge widens from 3.5 to 5.0 m over s = 40..60 (a lane that grows)
    grid = np.linspace(0.0, 100.0, 101)
    left = np.interp(grid, [0, 40, 60, 100], [3.5, 3.5, 5.0, 5.0])
    road = _corridor(grid, np.full_like(grid, -3.5), left, [np.full_like(grid, -1.75), np.full_like(grid, 1.75)])
    right_s, left_s = road.bounds([10.0, 50.0, 80.0])
    np.testing.assert_allclose(left_s, [3.5, 4.25, 5.0])
    # the constraint at a waypoint at s = 50, over s = 45..55 (`bounds_within`, as the scenario
    # gives it): its upper bound is the narrowest edge there, at s = 45 (3.875 m)
    half = 0.9
    s_ref = np.array([50.0])
    right_w, left_w = road.bounds_within(s_ref - 5.0, s_ref + 5.0)
    np.testing.assert_allclose([right_w[0], left_w[0]], [-3.5, 3.875])
    c = RoadBoundaryConstraint(road.anchor(s_ref), left_w - half, right_w + half)
    for s in (45.0, 50.0, 55.0):
        edge = 3.875 - half
        inside, outside = np.array([s, edge - 0.01, 0, 10]), np.array([s, edge + 0.01, 0, 10])
        assert c(inside, np.zeros(2), 0)[0] < 0 < c(outside, np.zeros(2), 0)[0], s
        assert float(np.interp(s, grid, left)) - half >= edge  # never past the edge where the car is


def test_corridor_lane_count_change_and_merge():
    grid = np.linspace(0.0, 200.0, 201)
    # three lanes; the rightmost (lane 0) merges into lane 1 over s = 100..140 and is gone after
    lane0 = np.where(grid < 100, -3.5, np.interp(grid, [100, 140], [-3.5, 0.0]))
    right = np.where(grid < 140, lane0 - 1.75, -1.75)
    road = _corridor(grid, right, np.full_like(grid, 5.25), [lane0, np.zeros_like(grid), np.full_like(grid, 3.5)])
    assert road.lanes == 3
    np.testing.assert_allclose(road.bounds([50.0, 180.0])[0], [-5.25, -1.75])
    # a reference in lane 0 moves over with the merge: its centre is lane 1's after it
    np.testing.assert_allclose(road.lane_offset(0, [50.0, 120.0, 180.0]), [-3.5, -1.75, 0.0])
    np.testing.assert_allclose(road.lane_at([50.0, 50.0, 180.0], [-3.4, 0.2, -0.2]), [0, 1, 0])
    # the end of the corridor is the end of the road; a road without one has open ends
    np.testing.assert_allclose(road.end_excess([-2.0, 100.0, 203.0]), [2.0, 0.0, 3.0])
    open_road = Road(((200.0, 0.0),), 3.5, 3)
    assert np.all(open_road.end_excess([-2.0, 203.0]) == 0)
    with pytest.raises(AttributeError, match="width varies"):
        road.half_width
    with pytest.raises(ValueError, match="give the arc length"):
        road.lane_offset(0)


def test_corridor_rejects_inconsistent_arrays():
    g = np.linspace(0, 10, 11)
    with pytest.raises(ValueError, match="not left of the right edge"):
        Corridor(g, np.zeros(11), np.where(g < 5, 1.0, -1.0), np.zeros((1, 11)))
    with pytest.raises(ValueError, match="increasing"):
        Corridor(g[::-1], np.zeros(11), np.ones(11), np.zeros((1, 11)))


def test_arc_spline_frame_follows_a_noisy_curved_polyline_with_a_smooth_curvature():
    s = np.linspace(0.0, 400.0, 600)
    truth = np.column_stack([s, 30.0 * np.sin(s / 80.0)])  # curvature up to 30 / 80^2 = 0.0047 1/m
    noisy = truth + np.random.default_rng(3).normal(0.0, 0.02, truth.shape)
    for points, drift in ((truth, 0.005), (noisy, 0.25)):
        start, heading, segments = arc_spline(points)
        frame = Road(tuple(segments), 3.5, 1, tuple(start), heading)
        _, e = frame.project(truth)
        assert np.max(np.abs(e)) < drift
        kappa = np.array([0.0 if r == 0 else 1.0 / r for _, r in segments])
        assert np.max(np.abs(kappa)) < 0.006  # no survey noise turned into curvature


def test_corridor_numbers_a_split_by_adjacency_and_refuses_it_only_on_the_route():
    pytest.importorskip("commonroad", reason="needs the commonroad extra")
    from types import SimpleNamespace

    from scenarios import commonroad as crio
    from scenarios.errors import ScenarioError

    W = 3.5

    def lanelet(i, x0, x1, n0, n1=None, succ=(), pred=(), left=None, right=None):
        x = np.linspace(x0, x1, 21)
        c = np.column_stack([x, np.linspace(n0, n0 if n1 is None else n1, 21)])
        return SimpleNamespace(lanelet_id=i, center_vertices=c, left_vertices=c + [0, W / 2], right_vertices=c - [0, W / 2],
                               successor=list(succ), predecessor=list(pred), adj_left=left,
                               adj_left_same_direction=True if left else None, adj_right=right,
                               adj_right_same_direction=True if right else None)

    def network(net):
        return SimpleNamespace(find_lanelet_by_id=net.get, lanelets=list(net.values()))

    # one lane (1) splits into two side by side (2 straight on, 3 on its left, a lane opening):
    # the adjacency numbers 3 one lane up, where succession alone would put it in 2's lane
    net = {1: lanelet(1, 0, 100, 0, succ=(2, 3)), 2: lanelet(2, 100, 200, 0, pred=(1,), left=3),
           3: lanelet(3, 100, 200, W, pred=(1,), right=2)}
    road, lanes, _, unlaned = crio.corridor_road(network(net), [1, 2], "split")
    assert road.lanes == 2 and lanes == {1: 0, 2: 0, 3: 1} and unlaned == []
    np.testing.assert_allclose(road.bounds(150.0), (-W / 2, 1.5 * W), atol=0.02)
    np.testing.assert_allclose(road.bounds(50.0), (-W / 2, W / 2), atol=0.02)
    assert road.corridor.present[1, 150] and not road.corridor.present[1, 50]

    # beside the route (the chain 4 -> 5, on the left), lane 6 splits into 7 and 8, and 8 opens
    # between 7 and the right lane 9 -> 10, which moves over for it (BMW's A9-3_1): no lane
    # numbering holds that (9's lane is 8's by adjacency from the left and 10's by succession),
    # so 8 is road (the edges hold it) but no lane, and the rest keep their lanes
    net = {4: lanelet(4, 0, 100, 0, succ=(5,), right=6), 5: lanelet(5, 100, 200, 0, pred=(4,), right=7),
           6: lanelet(6, 0, 100, -W, succ=(7, 8), left=4, right=9), 7: lanelet(7, 100, 200, -W, pred=(6,), left=5, right=8),
           8: lanelet(8, 100, 200, -W, -2 * W, pred=(6,), left=7, right=10),
           9: lanelet(9, 0, 100, -2 * W, succ=(10,), left=6), 10: lanelet(10, 100, 200, -2 * W, -3 * W, pred=(9,), left=8)}
    road, lanes, _, unlaned = crio.corridor_road(network(net), [4, 5], "beside")
    assert unlaned == [8]
    np.testing.assert_allclose(road.bounds(199.0)[0], -3 * W - W / 2 + 0.0525, atol=0.05)  # 10's right bound
    assert lanes[4] == lanes[5] == lanes[9] + 2 == lanes[10] + 3  # 10 numbered beside 8, a lane below 9
    # 9's lane is absent past the split; of the two lanes beside it there, the one nearer where
    # it last was stands in: 10's centre, on the road and on its mirror image alike
    assert road.lane_offset(lanes[9], 150.0) == pytest.approx(-2.5 * W, abs=0.05)

    def mirrored(lt):
        flip = np.array([1.0, -1.0])
        return SimpleNamespace(lanelet_id=lt.lanelet_id, center_vertices=lt.center_vertices * flip,
                               left_vertices=lt.right_vertices * flip, right_vertices=lt.left_vertices * flip,
                               successor=lt.successor, predecessor=lt.predecessor, adj_left=lt.adj_right,
                               adj_left_same_direction=lt.adj_right_same_direction, adj_right=lt.adj_left,
                               adj_right_same_direction=lt.adj_left_same_direction)

    mirror = {i: mirrored(lt) for i, lt in net.items()}
    road_m, lanes_m, _, unlaned_m = crio.corridor_road(network(mirror), [4, 5], "mirrored")
    assert unlaned_m == [8]
    assert road_m.lane_offset(lanes_m[9], 150.0) == pytest.approx(2.5 * W, abs=0.05)
    # an ordinary merge (lanes 11 and 12 into 14, lane 13 going on as 15 on its left) is no split:
    # its through lane is not dropped, the import is refused as before
    merge = {11: lanelet(11, 0, 100, 0, succ=(14,), left=12), 12: lanelet(12, 0, 100, W, succ=(14,), left=13, right=11),
             13: lanelet(13, 0, 100, 2 * W, succ=(15,), right=12), 14: lanelet(14, 100, 200, 0.5 * W, pred=(11, 12), left=15),
             15: lanelet(15, 100, 200, 2 * W, pred=(13,), right=14)}
    with pytest.raises(ScenarioError, match="lie side by side"):
        crio.corridor_road(network(merge), [11, 14], "merge")
    # where the route changes lanes through it (9 to 8), it is refused, naming both lanelets
    with pytest.raises(ScenarioError, match=r"lanelets 9 and 8 lie side by side .* on the route"):
        crio.corridor_road(network(net), [4, 5], "on the route", extra=(9, 6, 8))


def test_lane_at_asks_the_nearest_grid_point_which_lanes_are_present():
    grid = np.arange(0.0, 21.0)
    present = np.ones((2, len(grid)), dtype=bool)
    present[0, :10] = False  # lane 0 begins at s = 10
    corridor = Corridor(grid, np.full_like(grid, -3.5), np.full_like(grid, 3.5),
                        np.array([np.full_like(grid, -1.75), np.full_like(grid, 1.75)]), present)
    road = Road(((20.0, 0.0),), 3.5, 2, corridor=corridor)
    np.testing.assert_array_equal(road.lane_at([9.2, 9.6, 10.0, 0.0, 20.0], [-1.75] * 5), [1, 0, 0, 1, 0])


def test_project_in_a_window_answers_as_on_the_whole_road():
    """Road.project(p, window) tries only the segments overlapping the window, and gives the
    same (s, e) as the whole road for points alongside it, on arcs and straights alike."""
    road = Road(((40.0, 0.0), (60.0, 80.0), (50.0, -60.0), (30.0, 0.0)), 3.5, 2)
    s = np.linspace(45.0, 140.0, 200)
    p, _ = road.point(s, np.linspace(-4.0, 4.0, 200))
    whole, window = road.project(p), road.project(p, (s.min() - 20.0, s.max() + 20.0))
    np.testing.assert_allclose(window[0], whole[0], atol=1e-12)
    np.testing.assert_allclose(window[1], whole[1], atol=1e-12)
    np.testing.assert_allclose(whole[0], s, atol=1e-9)
    # a window that misses the points answers from its own segments' nearer ends: not the same
    assert np.max(np.abs(road.project(p, (0.0, 10.0))[0] - s)) > 30.0
