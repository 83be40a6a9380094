"""Recorded CommonRoad scenarios (NGSIM US-101, B471) on the roads their lanelets describe."""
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
    assert len(files) >= 12
    for f in files:
        sc = _load(f.stem)
        info = sc.config["commonroad"]
        assert info["road"] == "corridor", f.stem
        assert info["benchmark_id"] == f.stem
        s0, e0 = sc.road.project(sc.x0[:2])
        right, left = sc.road.bounds(s0)
        assert right < e0 < left, f.stem  # the ego starts inside the corridor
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


def test_goal_sets_reference_speed_and_episode_length():
    from commonroad.common.file_reader import CommonRoadFileReader

    sc = _load("USA_US101-5_1_T-1")
    _, pps = CommonRoadFileReader(str(DATA / "USA_US101-5_1_T-1.xml")).open()
    goal = pps.planning_problem_dict[min(pps.planning_problem_dict)].goal.state_list[0]
    assert sc.reference_speed == pytest.approx((goal.velocity.start + goal.velocity.end) / 2)
    assert sc.steps == min(goal.time_step.end - sc.config["commonroad"]["initial_time_step"], sc.steps)
    assert sc.config["commonroad"]["goal_end_step"] == goal.time_step.end


def test_static_obstacle_is_a_standing_vehicle():
    sc = _load("C-DEU_B471-1_4_T-1")  # one static obstacle, no dynamic one
    assert len(sc.vehicles) == 1 and sc.vehicles[0].speed == 0.0
    a, b = sc.obstacles_at(0), sc.obstacles_at(300)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a[:, :2]) < 1e5)  # present, not parked far away
    # it is in the planner's collision constraint
    problem = sc.problem_at(0, sc.x0)
    assert any(type(c).__name__ == "CollisionConstraint" for c in problem.constraints)


def test_verify_agrees_on_a_car_straddling_neighbouring_lanelets(us101):
    # along the seam between two lanes, where the recorded lanelets leave slivers between them
    s = np.linspace(30.0, 150.0, 61)
    n = (us101.road.lane_offset(1, s) + us101.road.lane_offset(2, s)) / 2
    p, th = us101.road.point(s, n)
    states = np.column_stack([p, th, np.full_like(s, 12.0)])
    report = verify_episode(us101, states)
    assert report["cr_off_road"] == 0 and report["off_road"] == 0 and report["agree"]


def test_past_the_last_lanelet_is_off_road_for_enkmp_and_for_the_checker(us101):
    end = us101.road.length
    s = np.linspace(end - 30.0, end + 20.0, 26)
    n = us101.road.lane_offset(2, s)
    p, th = us101.road.point(s, n)
    states = np.column_stack([p, th, np.full_like(s, 12.0)])
    excess = np.array([us101.road_excess(x) for x in states])
    assert excess[0] == 0 and excess[-1] > 10.0
    report = verify_episode(us101, states)
    assert report["off_road"] > 0 and report["cr_off_road"] > 0 and report["agree"]


def test_a_planner_drives_a_recorded_file_and_verify_agrees(us101):
    episode = closed_loop(us101, solvers.make("enks", ensemble=50), steps=20, seed=0)
    assert np.all(np.isfinite(episode.states))
    report = verify_episode(us101, episode.states)
    assert report["agree"], report
    assert report["collisions"] == report["cr_collisions"]


def test_a_start_closer_than_the_margin_gets_the_margin_it_allows(us101):
    # the recorded ego starts 0.94 m from a neighbour: the default 1 m margin is broken at step 0
    info = us101.config["commonroad"]
    assert info["start_margin_m"] < 1.0 and us101.d_min == pytest.approx(0.5 * info["start_margin_m"], abs=1e-3)
    problem = us101.problem_at(0, us101.x0)
    collision = next(c for c in problem.constraints if type(c).__name__ == "CollisionConstraint")
    assert np.max(collision(us101.x0, np.zeros(2), 0)) < 0  # the start keeps the margin it is given
    other = _load("USA_US101-15_1_T-1")  # a start with room: the default margin stays
    assert other.d_min == 1.0 and other.config["commonroad"]["d_min_from_start"] is None


def test_suite_entry_runs_the_recorded_files_each_to_its_own_end(tmp_path):
    from enkmp import suite
    from enkmp.store import ResultsStore

    entry = next(e for e in suite.SUITE if e.family == suite.RECORDED)
    runs = suite.suite_specs(["sqp_rti"], (entry,), variants=2, seeds=1, steps=150, slacked=False)
    assert [r.variant for r in runs] == [p.name[:-4] for p in suite.recorded_files()[:2]]
    assert all(r.spec.steps is None for r in runs)  # the file's own episode, not the suite's 150 steps
    with ResultsStore(tmp_path / "rec.db") as store:
        suite.run_suite(["sqp_rti"], (entry,), variants=1, seeds=1, store=store, steps=150, progress=False,
                        slacked=False)
        records, _ = suite.suite_records(runs[:1], store)
        driven = len(store.series(runs[0].spec.key)["states"]) - 1
    sc = _load(runs[0].variant)
    assert records[0]["entry"] == "commonroad" and np.isfinite(records[0]["total_cost"])
    assert driven == sc.steps == 50  # B471-1_3: to its goal's last time step, not the suite's 150
