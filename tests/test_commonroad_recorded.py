"""Recorded CommonRoad scenarios (NGSIM US-101, B471) on the roads their lanelets describe."""
import copy
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad", reason="needs the commonroad extra: pip install -e '.[commonroad]'")
pytest.importorskip("commonroad_dc", reason="needs the commonroad extra: pip install -e '.[commonroad]'")

import scenarios  # noqa: E402
import solvers  # noqa: E402
from enkmp import closed_loop  # noqa: E402
from enkmp.verify import verify_episode  # noqa: E402
from scenarios import commonroad as crio  # noqa: E402

DATA = Path(scenarios.__file__).parent / "data" / "commonroad"


def _load(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crio.CommonRoadWarning)
        return scenarios.load(str(DATA / f"{name}.xml"))


@pytest.fixture(scope="module")
def us101():
    return _load("USA_US101-11_4_T-1")


def test_every_shipped_recorded_file_imports_as_a_lanelet_corridor():
    files = sorted(DATA.glob("*.xml"))
    assert len(files) >= 20
    for f in files:
        sc = _load(f.stem)
        info = sc.config["commonroad"]
        assert info["road"] == "corridor", f.stem
        assert info["benchmark_id"] == f.stem
        s0, e0 = sc.road.project(sc.x0[:2])
        right, left = sc.road.bounds(s0)
        assert right < e0 < left, f.stem  # the ego starts inside the corridor
        g = sc.road.corridor.grid  # in a lane that exists there (17_1: not the on-ramp lane that joins later)
        assert sc.road.corridor.present[sc.config["ego"]["lane"], np.searchsorted(g, s0)], f.stem
        assert sc.steps >= 1


def test_ngsim_corridor_has_the_lanelets_unequal_widths(us101):
    from commonroad.common.file_reader import CommonRoadFileReader

    cr, _ = CommonRoadFileReader(str(DATA / "USA_US101-11_4_T-1.xml")).open()
    assert us101.road.lanes == 5
    # the corridor's edges are the outermost lanelets' bounds, wherever they are
    s = np.linspace(20.0, 200.0, 50)
    right, left = us101.road.bounds(s)
    for lanelet_id, edge, side in ((14, right, "right"), (26, left, "left")):
        bound = np.asarray(getattr(cr.lanelet_network.find_lanelet_by_id(lanelet_id), f"{side}_vertices"))
        s_b, e_b = us101.road.project(bound)
        order = np.argsort(s_b)
        np.testing.assert_allclose(edge, np.interp(s, s_b[order], e_b[order]), atol=0.05)  # a 1 m grid on 3 m chords
    widths = np.diff(np.sort(np.stack([us101.road.lane_offset(i, 100.0) for i in range(5)])))
    assert widths.max() - widths.min() > 0.1  # lanes of unequal width (3.1-4.0 m in this file)


def test_a_lane_that_joins_changes_the_lane_count(tmp_path):
    sc = _load("USA_US101-15_1_T-1")  # an on-ramp lane joins on the right after about 107 m
    right, left = sc.road.bounds(np.array([20.0, 160.0]))
    assert (left - right)[1] - (left - right)[0] > 3.0  # one lane more after the junction
    g = sc.road.corridor.grid
    counts = sc.road.corridor.present.sum(axis=0)
    assert counts[np.searchsorted(g, 20.0)] + 1 == counts[np.searchsorted(g, 160.0)]
    # the road constraint holds the ego to the narrower edge until it is past the step, on both
    # sides of it: a car in the middle of its lane near the join is inside, and never past the edge
    lane = sc.config["ego"]["lane"]
    for s in (100.0, 105.0, 106.5, 108.0, 112.0):
        p, th = sc.road.point(s, sc.road.lane_offset(lane, s))
        reference = np.tile([*p, th, 10.0], (2, 1))
        road = next(c for c in sc.constraints_at(0, reference) if type(c).__name__ == "RoadBoundaryConstraint")
        assert np.all(road(np.array([*p, th, 10.0]), np.zeros(2), 1) < 0), s
        right_s, left_s = sc.road.bounds(s + np.linspace(-3, 3, 13))
        outside = sc.road.point(s, right_s.max() - 0.05)[0]  # just right of the nearest edge around s
        assert road(np.array([*outside, th, 10.0]), np.zeros(2), 1)[1] > 0, s


def test_goal_sets_reference_speed_and_episode_length():
    from commonroad.common.file_reader import CommonRoadFileReader

    sc = _load("USA_US101-5_1_T-1")
    _, pps = CommonRoadFileReader(str(DATA / "USA_US101-5_1_T-1.xml")).open()
    goal = pps.planning_problem_dict[min(pps.planning_problem_dict)].goal.state_list[0]
    # the goal allows at most goal.velocity.end at the goal, the ego starts faster: the starting
    # estimate is the speed to the goal's centre at its window's middle (the interval binds at the goal)
    s_goal, _ = sc.road.project(np.array([goal.position.center.x, goal.position.center.y]))
    s0, _ = sc.road.project(sc.x0[:2])
    assert sc.x0[3] > sc.reference_speed == pytest.approx((s_goal - s0) / ((goal.time_step.start + goal.time_step.end) / 2 * sc.dt))
    assert sc.reference_speed > goal.velocity.end
    # US101-11_4: its goal is a place, in a time window: the speed that gets there at the middle
    sc = _load("USA_US101-11_4_T-1")
    goal = sc.commonroad[1].planning_problem_dict[sc.config["commonroad"]["planning_problem_id"]].goal.state_list[0]
    s_goal, e_goal = sc.road.project(np.array([goal.position.center.x, goal.position.center.y]))
    s0, _ = sc.road.project(sc.x0[:2])
    middle = (goal.time_step.start + goal.time_step.end) / 2 * sc.dt
    assert sc.reference_speed == pytest.approx((s_goal - s0) / middle)
    assert goal.velocity.start <= sc.reference_speed <= goal.velocity.end
    assert sc.config["lane_change"]["home_lane"] == sc.road.lane_at(s_goal, e_goal)
    assert sc.steps == goal.time_step.end - sc.config["commonroad"]["initial_time_step"]  # to the window's end
    assert sc.config["commonroad"]["goal_end_step"] == goal.time_step.end
    # the frame runs on past the lanelets for the reference's horizon, the corridor does not
    end = sc.road.corridor.grid[-1]
    assert sc.road.length >= sc.config["ego"]["s"] + sc.reference_speed * sc.dt * (sc.steps + sc.horizon)
    assert sc.road_excess(np.array([*sc.road.point(end + 5.0)[0], sc.road.point(end + 5.0)[1], 1.0])) > 0


def test_static_obstacle_is_a_standing_vehicle_and_its_type_is_named():
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(__file__).parent / "data" / "C-DEU_B471-1_4_T-1.xml"  # one static obstacle (type unknown), no dynamic one
    with pytest.warns(crio.CommonRoadWarning, match=r"obstacles 399 \(unknown\) are not road vehicles"):
        sc = scenarios.load(str(path))
    cr, _ = CommonRoadFileReader(str(path)).open()
    static = cr.static_obstacles[0]
    assert len(sc.vehicles) == 1 and sc.vehicles[0].speed == 0.0
    assert sc.vehicles[0].obstacle_type == "unknown" == sc.config["commonroad"]["obstacles"][0]["type"]  # kept
    a, b = sc.obstacles_at(0), sc.obstacles_at(300)
    np.testing.assert_array_equal(a, b)  # it stands still all episode, at the file's pose
    np.testing.assert_allclose(a[0, :3], [*static.initial_state.position, static.initial_state.orientation])
    np.testing.assert_allclose([sc.vehicles[0].length, sc.vehicles[0].width],
                               [static.obstacle_shape.length, static.obstacle_shape.width])
    # the planner's collision constraint keeps an ego coming up to it off it: a pose on it
    # violates, the ego's own pose 20 m before it does not
    behind = np.array([*(a[0, :2] - 20.0 * np.array([np.cos(a[0, 2]), np.sin(a[0, 2])])), a[0, 2], 10.0])
    problem = sc.problem_at(0, behind)
    collision = next(c for c in problem.constraints if type(c).__name__ == "CollisionConstraint")
    on_it = np.array([*a[0, :2], a[0, 2], 10.0])
    assert collision(on_it, np.zeros(2), 20)[0] > 0 > collision(behind, np.zeros(2), 0)[0]  # in reach at t = 20


def test_verify_agrees_on_a_car_straddling_neighbouring_lanelets(us101):
    # along the seam between two lanes, where the recorded lanelets leave slivers between them
    s = np.linspace(30.0, 150.0, 61)
    n = (us101.road.lane_offset(1, s) + us101.road.lane_offset(2, s)) / 2
    p, th = us101.road.point(s, n)
    states = np.column_stack([p, th, np.full_like(s, 12.0)])
    report = verify_episode(us101, states)
    assert report["cr_off_road"] == 0 and report["off_road"] == 0 and report["agree"]


def test_past_the_last_lanelet_is_off_road_for_enkmp_and_for_the_checker(us101):
    end = us101.road.corridor.grid[-1]  # the last lanelet's end (the frame runs on beyond it)
    s = np.linspace(end - 30.0, end + 20.0, 26)
    n = us101.road.lane_offset(2, s)
    p, th = us101.road.point(s, n)
    states = np.column_stack([p, th, np.full_like(s, 12.0)])
    excess = np.array([us101.road_excess(x) for x in states])
    assert excess[0] == 0 and excess[-1] > 10.0
    report = verify_episode(us101, states)
    assert report["off_road"] > 0 and report["cr_off_road"] > 0 and report["agree"]


def test_a_corner_over_a_gap_the_corridor_spans_is_off_road_for_enkmp_as_for_the_checker():
    """US101-22_1's on-ramp: the route's corridor spans the gore between the ramp and the main
    road (its edge is the outermost lanelet bound), so by the corridor a car with a corner over
    it is on the road; CommonRoad's checker has it outside every lanelet. enkmp's figure is the
    lanelet union's (a suite run of Ipopt reached this state at step 3: the one disagreement
    in 160 verified runs before)."""
    sc = _load("USA_US101-22_1_T-1")
    start = sc.config["commonroad"]["x0"]
    x = np.array([3.89773748156549, -0.3375048013721884, -0.0394375477710565, 13.377591827532004])
    assert scenarios.Scenario.road_excess(sc, x) == 0.0  # the corridor's figure: on the road
    assert sc.road_excess(x) > 0.0
    report = verify_episode(sc, np.array([start, x]))
    assert report["cr_off_road"] == report["off_road"] == 1 and report["agree"]


@pytest.mark.parametrize("name, lanelet", [("USA_US101-22_1_T-1", 19), ("USA_Lanker-1_3_T-1", 3489)])
def test_a_lanelet_off_the_corridor_is_road_for_enkmp_as_for_the_checker(name, lanelet):
    """The corridor is the road the planners are held to; a car on a lanelet off it (22_1's
    off-ramp beside the on-ramp's route, a Lankershim lane off the route) is still on
    CommonRoad's road, so enkmp's off-road count is 0 there, as the checker's, and a car
    beside every lanelet is off the road for both, by how far it sticks out."""
    from scenarios.scenario import Scenario

    sc = _load(name)
    centre = sc.commonroad[0].lanelet_network.find_lanelet_by_id(lanelet).center_vertices
    m = len(centre) // 2
    along = centre[m + 1] - centre[m - 1]
    x = np.array([*centre[m], np.arctan2(along[1], along[0]), 10.0])
    assert Scenario.road_excess(sc, x) > 3.0  # off the corridor
    assert sc.road_excess(x) == 0.0
    normal = np.array([-along[1], along[0]]) / np.linalg.norm(along)
    far = x.copy()
    far[:2] += 60.0 * normal  # beside the whole road: well off every lanelet
    while sc.road_excess(far) == 0.0:
        far[:2] += 20.0 * normal
    report = verify_episode(sc, np.array([x, far]))
    assert (report["off_road"], report["cr_off_road"], report["agree"]) == (1, 1, True)
    assert sc.road_excess(far) <= Scenario.road_excess(sc, far)


def test_a_car_over_a_hairline_crack_between_lanelets_is_on_the_road():
    """Lanker-1_3's neighbouring lanelets leave a crack about 1e-8 m wide and metres long,
    open at one end (no hole for the sliver rule): the union is grown by the checker's buffer,
    so a car standing over it is on the road, for enkmp as for the checker."""
    sc = _load("USA_Lanker-1_3_T-1")
    p, th = np.array([25.5416, 40.3183]), 1.114  # on the crack, along it
    c, s = np.cos(th), np.sin(th)
    corners = p + np.array([[2.25, 0.9], [2.25, -0.9], [-2.25, -0.9], [-2.25, 0.9]]) @ np.array([[c, s], [-s, c]])
    import shapely

    network = sc.commonroad[0].lanelet_network
    assert crio.outside_extent(crio.lanelet_union(network), corners) == 0.0
    bare = shapely.union_all([shapely.Polygon(o).buffer(0) for o in crio.lanelet_outlines(network)])
    assert crio.outside_extent(bare, corners) > 0.0  # the crack is there in the lanelets' plain union
    x = np.array([*p, th, 10.0])
    report = verify_episode(sc, np.array([x, x]))
    assert (report["off_road"], report["cr_off_road"], report["agree"]) == (0, 0, True)


def test_a_planner_drives_a_recorded_file_and_verify_agrees(us101):
    episode = closed_loop(us101, solvers.make("enks", ensemble=50), steps=20, seed=0)
    assert np.all(np.isfinite(episode.states))
    report = verify_episode(us101, episode.states)
    assert report["agree"], report
    assert report["collisions"] == report["cr_collisions"]


def test_success_on_a_recorded_file_is_commonroads_goal_test():
    from enkmp.metrics import summarize

    sc = _load("USA_US101-1_1_T-1")
    episode = closed_loop(sc, solvers.make("mppi", ensemble=50), steps=sc.steps, seed=0)
    summary = summarize(episode, sc)
    report = verify_episode(sc, episode.states)
    assert summary["goal_reached_step"] == report["goal_reached_step"] is not None  # MPPI gets there (step 73)
    assert summary["success"] == int(report["cr_success"]) == 1
    # the same run cut short of the goal's window: safe, but no goal, so no success
    short = closed_loop(sc, solvers.make("mppi", ensemble=50), steps=30, seed=0)
    cut = summarize(short, sc)
    assert cut["goal_reached_step"] is None and cut["goal_reached"] == 0 and cut["success"] == 0
    assert cut["collisions"] == cut["off_road"] == 0
    assert summarize(short)["success"] == 1 and "goal_reached" not in summarize(short)  # without the scenario: enkmp's


def test_the_reference_speed_aims_at_the_goal_from_where_the_ego_is(us101):
    arrival = us101.config["commonroad"]["goal_arrival"]  # the goal's region along the road, its window (62..72)
    s_in, s_out, start, end = arrival["s_in"], arrival["s_out"], arrival["start"], arrival["end"]
    assert arrival["s_in"] < arrival["s"] < arrival["s_out"] < arrival["s"] + 2.2  # a 2.2 m long rectangle
    earliest, latest = start + 0.25 * (end - start), end - 0.25 * (end - start)  # the part of the window aimed at
    inner_in, inner_out = s_in + 0.25 * (s_out - s_in), s_out - 0.25 * (s_out - s_in)  # the part of the region aimed at
    k, dt = 10, us101.dt
    on_time = inner_in - 15.0 * (earliest + 1 - k) * dt  # at 15 m/s it is in the region's inner half inside the window
    assert us101.reference_speed_at(k, on_time, 15.0) == pytest.approx(15.0)  # it keeps its own speed
    behind = s_in - 15.0 * (end - k) * dt  # at 15 m/s it would get there at the window's end: too late
    assert us101.reference_speed_at(k, behind, 15.0) == pytest.approx((inner_in - behind) / ((latest - k) * dt))
    ahead = s_out - 15.0 * (start - k) * dt  # it would be through when the window opens: too early
    assert us101.reference_speed_at(k, ahead, 15.0) == pytest.approx((inner_out - ahead) / ((earliest - k) * dt))
    # among the speeds that arrive in time, those in the goal's velocity interval
    assert us101.reference_speed_at(int(start), s_in - 10.0, 25.0) == arrival["high"] < 25.0
    assert us101.reference_speed_at(k, s_in - 100.0, 0.0) > 0  # far off, a stopped ego is asked to go
    # late, one step before the window closes and 15 m short: asked for what full acceleration
    # gives in that step, not for the 150 m/s that would get there
    assert us101.reference_speed_at(int(end) - 1, s_in - 15.0, 15.0) == pytest.approx(15.0 + us101.u_max[0] * dt)
    assert us101.reference_speed_at(int(end), 0.0, 3.0) == us101.reference_speed  # the window has closed
    assert us101.reference_speed_at(k, s_out + 1.0, 3.0) == us101.reference_speed  # the goal is passed
    # in the region's last quarter while the window is open: it keeps a speed in the goal's
    # interval (the region's own end counts there, not the inner half's: it is not told to stop)
    v_in = (arrival["low"] + arrival["high"]) / 2
    assert us101.reference_speed_at(int(earliest) + 1, s_out - 0.1 * (s_out - s_in), v_in) == pytest.approx(v_in)
    x = np.array([*us101.road.point(behind, 0.0)[0], -0.7, 15.0])
    s_x = float(us101.road.project(x[:2])[0])
    bare = copy.copy(us101)
    bare.vehicles = ()  # no leader to follow: the waypoints keep the goal's speed
    reference = bare.reference_at(k, x)
    assert reference[:, 3] == pytest.approx(us101.reference_speed_at(k, s_x, 15.0)) != pytest.approx(15.0)


def test_a_start_closer_than_the_margin_gets_the_margin_it_allows(us101):
    # the recorded ego starts 0.94 m from a neighbour: the default 1 m margin is broken at step 0
    info = us101.config["commonroad"]
    assert info["start_margin_m"] < 1.0 and us101.d_min == pytest.approx(0.5 * info["start_margin_m"], abs=1e-3)
    problem = us101.problem_at(0, us101.x0)
    collision = next(c for c in problem.constraints if type(c).__name__ == "CollisionConstraint")
    assert np.max(collision(us101.x0, np.zeros(2), 0)) < 0  # the start keeps the margin it is given
    other = _load("USA_US101-15_1_T-1")  # a start with room: the default margin stays
    assert other.d_min == 1.0 and other.config["commonroad"]["d_min_from_start"] is None


def test_suite_entry_runs_the_recorded_files_each_to_its_own_end(tmp_path, monkeypatch):
    from enkmp import suite
    from enkmp.store import ResultsStore

    monkeypatch.setattr(suite, "suite_tuned", lambda planner: {})  # one form of mppi, whatever records ship

    entry = next(e for e in suite.SUITE if e.family == suite.RECORDED)
    runs = suite.suite_specs(["mppi"], (entry,), variants=2, seeds=1, ensembles=(20,), steps=150, slacked=False)
    assert [r.variant for r in runs] == [p.name[:-4] for p in suite.recorded_files()[:2]]
    assert all(r.spec.steps is None for r in runs)  # the file's own episode, not the suite's 150 steps
    with ResultsStore(tmp_path / "rec.db") as store:
        suite.run_suite(["mppi"], (entry,), variants=1, seeds=1, ensembles=(20,), store=store, steps=150,
                        progress=False, slacked=False, certify=False)
        records, times = suite.suite_records(runs[:1], store)
        driven = len(store.series(runs[0].spec.key)["states"]) - 1
        (row,) = store.runs()
    sc = _load(runs[0].variant)
    assert records[0]["entry"] == "commonroad" and np.isfinite(records[0]["total_cost"])
    # CommonRoad's verdicts beside enkmp's: the goal test from the stored states, and its success
    # the stored one (computed in the run by enkmp.metrics.summarize)
    assert records[0]["goal"] == row["goal_reached"] == int(row["goal_reached_step"] is not None)
    assert records[0]["cr_success"] == row["success"]
    table = suite.markdown(suite.suite_rows(records, times))
    assert "goal reached [95 % Wilson]" in table.splitlines()[0] and table.count("|") > 20
    # DEU_A9-3_1 (the first by name): to its goal's last time step, 30 at the file's 0.2 s, 60 of
    # enkmp's 0.1 s steps, not the suite's 150
    assert runs[0].variant == "DEU_A9-3_1_T-1" and sc.config["commonroad"]["dt"] == 0.2
    assert driven == sc.steps == 60


def test_import_benchmark_times_the_files_it_is_given(capsys, monkeypatch):
    from benchmarks import commonroad_import

    monkeypatch.setattr(commonroad_import, "TARGET_S", 1e6)  # the exit code, not the machine's speed
    assert commonroad_import.main(["--repeat", "1", str(DATA / "USA_US101-1_1_T-1.xml")]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("USA_US101-1_1_T-1"))
    assert row.split()[3:5] == ["corridor", "6"] and "slowest import" in out and "cores" in out


def test_import_benchmark_fails_when_an_import_misses_its_target(capsys, monkeypatch):
    from benchmarks import commonroad_import

    monkeypatch.setattr(commonroad_import, "TARGET_S", 1e-6)  # no import is that fast
    assert commonroad_import.main(["--repeat", "1", str(DATA / "USA_US101-1_1_T-1.xml")]) == 1
    assert "MISSED" in capsys.readouterr().out


def test_goal_reached_is_commonroads_own_test_on_the_files_time_steps(us101):
    from enkmp.verify import goal_reached

    problem = us101.commonroad[1].planning_problem_dict[us101.config["commonroad"]["planning_problem_id"]]
    goal = problem.goal.state_list[0]  # a rectangle, a velocity and an orientation interval, time steps 62..72
    centre = np.array([goal.position.center.x, goal.position.center.y])
    heading = (goal.orientation.start + goal.orientation.end) / 2
    speed = (goal.velocity.start + goal.velocity.end) / 2
    standing = np.tile([*centre, heading, speed], (80, 1))  # at the goal from step 0 on
    assert goal_reached(us101, standing) == goal.time_step.start  # not before its time window opens
    assert goal_reached(us101, standing[:goal.time_step.start]) is None
    too_fast = standing.copy()
    too_fast[:, 3] = goal.velocity.end + 1.0
    assert goal_reached(us101, too_fast) is None
    assert us101.steps == goal.time_step.end  # the episode lasts the goal's whole window (t0 = 0)


def test_road_bound_covers_the_ego_behind_its_waypoint_at_a_lane_join():
    # US101-17_1: a lane joins on the right at s = 84 m. The ego, lagging its reference, stands
    # at s = 85.3 in the joining lane while its waypoint is at 88.8: its rear corners are before
    # the join, off the road, and the road constraint must say so.
    sc = _load("USA_US101-17_1_T-1")
    g, present = sc.road.corridor.grid, sc.road.corridor.present
    join = g[np.argmax(present[0])]  # where lane 0 begins
    assert 80.0 < join < 90.0
    s_ego, s_way = join + 1.3, join + 4.8
    p, th = sc.road.point(s_ego, sc.road.lane_offset(0, s_ego))
    x = np.array([*p, th, 0.0])
    from scenarios.scenario import Scenario

    # the footprint sticks out of the corridor before the join (onto the on-ramp's lanelet 9,
    # off the route: CommonRoad's road, so not off-road for the metric, `CommonRoadScenario.road_excess`)
    assert Scenario.road_excess(sc, x) > 1.0 and sc.road_excess(x) == 0.0
    q, th_q = sc.road.point(s_way, sc.road.lane_offset(0, s_way))
    reference = np.tile([*q, th_q, 10.0], (3, 1))
    road = next(c for c in sc.constraints_at(0, reference, x) if type(c).__name__ == "RoadBoundaryConstraint")
    assert road(x, np.zeros(2), 1)[1] > 0  # below the lower bound: refused
    # the same ego well past the join, in its lane, is inside
    p2, th2 = sc.road.point(join + 12.0, sc.road.lane_offset(0, join + 12.0))
    x2 = np.array([*p2, th2, 0.0])
    q2, th_q2 = sc.road.point(join + 13.0, sc.road.lane_offset(0, join + 13.0))
    road2 = next(c for c in sc.constraints_at(0, np.tile([*q2, th_q2, 10.0], (3, 1)), x2)
                 if type(c).__name__ == "RoadBoundaryConstraint")
    assert np.all(road2(x2, np.zeros(2), 1) < 0)


def test_the_reference_makes_for_the_goal_lane_and_arrives_in_its_window():
    """The reference followed exactly, step by step (the ego's next state its reference's next
    waypoint, at that waypoint's speed), reaches every shipped file's goal by CommonRoad's own
    test within the episode, and ends on the lanelets."""
    from enkmp.verify import goal_reached

    for f in sorted(DATA.glob("*.xml")):
        sc = _load(f.stem)
        bare = copy.copy(sc)
        bare.vehicles = ()  # the reference's own rule, without a leader to follow
        x, states = np.array(sc.x0, dtype=float), [np.array(sc.x0, dtype=float)]
        for k in range(sc.steps):
            x = bare.reference_at(k, x, 1)[1]
            states.append(x)
        states = np.array(states)
        assert goal_reached(sc, states) is not None, f.stem
        assert sc.road_excess(states[-1]) == 0, f.stem  # the episode ends on the lanelets


def test_a_goal_outside_the_corridor_is_named_in_a_warning(tmp_path):
    text = (DATA / "USA_US101-15_1_T-1.xml").read_text()
    goal = text.index("<goalState>")
    moved = text[:goal] + text[goal:].replace("<x>68.9031</x>", "<x>98.9031</x>", 1)  # 30 m east: about 20 m off the road
    path = tmp_path / "USA_US101-15_1_T-1.xml"
    path.write_text(moved)
    with pytest.warns(crio.CommonRoadWarning, match="goal's position lies outside the route's corridor"):
        sc = scenarios.load(str(path))
    assert sc.config["commonroad"]["goal_lane"] is None
    with warnings.catch_warnings(record=True) as caught:  # the shipped file has no such warning
        warnings.simplefilter("always", crio.CommonRoadWarning)
        assert scenarios.load(str(DATA / "USA_US101-15_1_T-1.xml")).config["commonroad"]["goal_lane"] == 1
    assert caught and not [w for w in caught if "goal's position" in str(w.message)]


def test_a_start_lane_that_becomes_an_off_ramp_puts_the_frame_on_the_goals_lane():
    """US101-22_1: the ego starts on an on-ramp (lanelet 21, nobody's neighbour) whose lane
    goes on as an auxiliary lane (20) and leaves as an off-ramp (19); the goal (lanelet 28)
    lies four lanes over on the main road. The frame follows the goal's lane, the route's
    lanelets (the on-ramp among them) join the corridor, and the off-ramp is off the route."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", crio.CommonRoadWarning)
        sc = scenarios.load(str(DATA / "USA_US101-22_1_T-1.xml"))
    messages = [str(w.message) for w in caught]
    assert sc.config["commonroad"]["goal_lane"] is not None
    assert not [m for m in messages if "goal's position" in m]
    assert [m for m in messages if "lanelets 19 are off the route" in m]
    cr, _ = sc.commonroad
    for lanelet_id in (28, 21):  # the goal's lanelet and the on-ramp the ego starts on
        lt = cr.lanelet_network.find_lanelet_by_id(lanelet_id)
        s_mid, e_mid = sc.road.project(np.asarray(lt.center_vertices)[len(lt.center_vertices) // 2])
        right, left = sc.road.bounds(s_mid)
        assert right < e_mid < left, lanelet_id
    s0, e0 = sc.road.project(sc.x0[:2])
    assert sc.road.bounds(s0)[0] < e0 < sc.road.bounds(s0)[1]


def test_uncertain_obstacle_states_count_at_their_middle():
    """BMW's A9-3_1 (dt 0.2 s) gives obstacles' positions as rectangles and speeds as
    intervals: each counts at the rectangle's centre and the interval's middle, on enkmp's
    0.1 s steps, and the obstacles are named in a warning."""
    with pytest.warns(crio.CommonRoadWarning, match=r"obstacles 3536, .* have uncertain states"):
        sc = scenarios.load(str(DATA / "DEU_A9-3_1_T-1.xml"))
    cr, _ = sc.commonroad
    ob = cr.obstacle_by_id(3536)
    st = ob.prediction.trajectory.state_list[4]  # file step 5
    centre = st.position.center
    i = [v.obstacle_id for v in sc.vehicles].index(3536)
    x = sc.obstacles_at(2 * st.time_step)[i]  # enkmp step 10 is the file's step 5
    np.testing.assert_allclose(x[:2], [centre.x, centre.y], atol=1e-9)
    assert x[3] == pytest.approx((st.velocity.start + st.velocity.end) / 2)
    assert sc.config["model"] == "bicycle"  # its sidecar: the ego's 28 m/s is beyond the network's range


def test_uncertain_obstacles_occupy_their_state_sets_as_commonroads_checker_sees_them():
    """An uncertain pose occupies more than the car's shape: commonroad-io's occupancy rectangle
    of the state set. The collision constraint's footprint covers every such rectangle of the
    obstacle, and a run's collisions are judged on each step's own, so `enkmp verify` agrees
    with enkmp on an ego that trails obstacle 3583 of DEU_A9-3_1 by 0.3 m behind its own shape
    (inside the occupancy at most steps: a collision to both), by 0.4 m (inside at a few steps,
    which the largest rectangle would not tell apart) and by 0.55 m (outside: to neither)."""
    from enkmp.verify import checker_obstacles, verify_episode

    with pytest.warns(crio.CommonRoadWarning, match=r"uncertain states .* largest of its occupancy rectangles"):
        sc = scenarios.load(str(DATA / "DEU_A9-3_1_T-1.xml"))
    i = [v.obstacle_id for v in sc.vehicles].index(3583)
    own = sc.commonroad[0].obstacle_by_id(3583).obstacle_shape
    for k in range(0, 37):
        seen = checker_obstacles(sc, k)[i]
        assert sc.vehicles[i].shape_at(k) == pytest.approx(tuple(seen[3:]))  # the checker's own rectangle at k
        assert seen[3] <= sc.vehicles[i].length and seen[4] <= sc.vehicles[i].width  # the constraint's covers it
        assert seen[3] > own.length + 0.5 and seen[4] > own.width + 0.5
    counts = []
    for gap, collides in ((0.3, True), (0.4, True), (0.55, False)):
        states = []
        for k in range(0, 37):
            o = sc.obstacles_at(k)[i]
            back = own.length / 2 + gap + sc.ego_length / 2
            states.append([o[0] - back * np.cos(o[2]), o[1] - back * np.sin(o[2]), o[2], o[3]])
        report = verify_episode(sc, np.array(states))
        assert report["agree"] and (report["collisions"] > 0) == collides, (gap, report["collisions"], report["cr_collisions"])
        counts.append(report["collisions"])
    assert counts[0] > counts[1]  # 0.4 m behind: inside only the steps whose occupancy reaches that far back
