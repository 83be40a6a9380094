"""CommonRoad import, export and independent verification (the commonroad extra)."""
import json
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

pytest.importorskip("commonroad", reason="needs the commonroad extra: pip install -e '.[commonroad]'")
pytest.importorskip("commonroad_dc", reason="needs the commonroad extra: pip install -e '.[commonroad]'")
pytest.importorskip("vehiclemodels", reason="needs the commonroad extra: pip install -e '.[commonroad]'")

import scenarios  # noqa: E402
import solvers  # noqa: E402
from enkmp import closed_loop, metrics  # noqa: E402
from enkmp_cli import main  # noqa: E402
from enkmp.verify import footprint_excess, verify_episode  # noqa: E402
from scenarios import commonroad as crio  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("cr") / "overtake.xml"
    assert main(["export-commonroad", "overtake", str(path)]) == 0
    return path


# --- a CommonRoad file written with commonroad-io's own API ------------------------------------
LANE = 3.5


def _centre_line(s):
    """Analytic centre line (the middle of a 2-lane road): 60 m straight, an 80 m left arc of
    radius 150 m, then straight; returns points (n, 2) and headings (n,)."""
    R, s1, s2 = 150.0, 60.0, 140.0
    s = np.asarray(s, dtype=float)
    a = np.clip(s - s1, 0, s2 - s1) / R  # angle turned so far
    on_arc = np.column_stack([s1 + R * np.sin(a), R * (1 - np.cos(a))])
    before = np.column_stack([s, np.zeros_like(s)])
    after = on_arc + (s - s2).clip(0)[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    p = np.where((s < s1)[:, None], before, after)
    return p, a


def _offset(s, e):
    p, th = _centre_line(s)
    return p + np.asarray(e, dtype=float)[..., None] * np.column_stack([-np.sin(th), np.cos(th)])


def _write_cr(path, successors_of_first=None, lanes=2, obstacles=((20.0, 0, 8.0), (60.0, 1, 10.0)), initial_time_step=0,
              problem_id=1, extras=None):
    """Write a two-lane road (one lanelet per lane over the whole curve, or two sections when
    `successors_of_first` asks for a fork) with obstacles (s, lane, speed) over time steps 0..199
    and a planning problem (benchmark ID ZAM_test-1) starting at `initial_time_step` to `path`;
    `extras(scenario, problems)` may add to them before they are written."""
    from commonroad.common.common_lanelet import LaneletType
    from commonroad.common.file_writer import CommonRoadFileWriter
    from commonroad.common.util import FileFormat, Interval
    from commonroad.common.writer.file_writer_interface import OverwriteExistingFile
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, ScenarioID
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.trajectory import Trajectory

    sc = Scenario(dt=0.1, scenario_id=ScenarioID(map_name="test"))
    s = np.linspace(0.0, 240.0, 481)
    split = 241 if successors_of_first else len(s)
    centre = lambda i: (i - (lanes - 1) / 2) * LANE  # noqa: E731
    for i in range(lanes):
        left, right = centre(i) + LANE / 2, centre(i) - LANE / 2
        adj = dict(adjacent_left=10 * (i + 2) if i + 1 < lanes else None,
                   adjacent_left_same_direction=True if i + 1 < lanes else None,
                   adjacent_right=10 * i if i > 0 else None, adjacent_right_same_direction=True if i > 0 else None,
                   lanelet_type={LaneletType.COUNTRY})
        part = s[:split]
        succ = [] if not successors_of_first else ([100, 200] if i == 0 else [300 + i])
        sc.lanelet_network.add_lanelet(Lanelet(_offset(part, np.full_like(part, left)), _offset(part, np.full_like(part, centre(i))),
                                               _offset(part, np.full_like(part, right)), 10 * (i + 1), successor=succ, **adj))
        if successors_of_first:
            rest = s[split - 1:]
            targets = [100, 200] if i == 0 else [300 + i]
            for t in targets:
                sc.lanelet_network.add_lanelet(Lanelet(_offset(rest, np.full_like(rest, left)),
                                                       _offset(rest, np.full_like(rest, centre(i))),
                                                       _offset(rest, np.full_like(rest, right)), t, predecessor=[10 * (i + 1)],
                                                       lanelet_type={LaneletType.COUNTRY}))
    for m, (s0, lane, v) in enumerate(obstacles):
        k = np.arange(0, 200)
        sk = s0 + v * 0.1 * k
        p, th = _centre_line(sk)
        p = _offset(sk, np.full_like(sk, centre(lane)))
        init = InitialState(time_step=0, position=p[0], orientation=float(th[0]), velocity=v, acceleration=0.0,
                            yaw_rate=0.0, slip_angle=0.0)
        states = [CustomState(time_step=int(j), position=p[j], orientation=float(th[j]), velocity=v) for j in k[1:]]
        shape = RectObstacleShape(width=1.8, length=4.5)
        sc.add_objects(DynamicObstacle(1000 + m, ObstacleType.CAR, shape, init, TrajectoryPrediction(Trajectory(1, states), shape)))
    p0 = _offset(np.array([5.0]), np.array([centre(0)]))[0]
    init = InitialState(time_step=initial_time_step, position=p0, orientation=0.0, velocity=10.0, acceleration=0.0,
                        yaw_rate=0.0, slip_angle=0.0)
    goal = GoalRegion([CustomState(time_step=Interval(initial_time_step, 150 + initial_time_step))])
    problems = PlanningProblemSet([PlanningProblem(problem_id, init, goal)])
    if extras is not None:
        extras(sc, problems)
    CommonRoadFileWriter(sc, problems, author="test", affiliation="test",
                         source="test", tags=set(), decimal_precision=8, file_format=FileFormat.XML).write_to_file(
        str(path), OverwriteExistingFile.ALWAYS)
    return path


def _rewrite_dt(path, dt):
    """The file at `path` with its time step size rewritten to `dt` (its states untouched), as a
    user copies a scenario and edits its timeStepSize."""
    text = path.read_text()
    assert text.count('timeStepSize="0.1"') == 1
    path.write_text(text.replace('timeStepSize="0.1"', f'timeStepSize="{dt}"'))
    return path


def _file_states(k_file, s0, lane, v):
    """Positions (n, 2) of a `_write_cr` obstacle at the file's time steps k_file."""
    sk = s0 + v * 0.1 * np.asarray(k_file, dtype=float)
    return _offset(sk, np.full_like(sk, (lane - 0.5) * LANE))


# --- round trip --------------------------------------------------------------------------------
def test_overtake_round_trip_keeps_road_vehicles_start_and_metrics(overtake, exported):
    back = scenarios.load(str(exported))
    # The road: every point of the original centre line lies on the imported one.
    s = np.linspace(0.0, overtake.road.length, 50_001)
    p, _ = overtake.road.point(s)
    s_back, e_back = back.road.project(p)
    assert np.max(np.abs(e_back)) < 0.01
    assert np.max(np.abs(s_back - s - crio.LEAD_IN)) < 0.01  # the lead-in before s = 0
    assert back.road.lanes == overtake.road.lanes and abs(back.road.lane_width - overtake.road.lane_width) < 1e-6
    # The vehicles, over the episode and the last horizon, and the initial state.
    k = np.arange(overtake.steps + overtake.horizon + 1)
    assert np.max(np.abs(back.obstacles_at(k) - overtake.obstacles_at(k))) < 1e-6
    assert [(v.length, v.width, v.lane) for v in back.vehicles] == [(v.length, v.width, v.lane) for v in overtake.vehicles]
    np.testing.assert_allclose(back.x0, overtake.x0, atol=1e-9)
    assert (back.steps, back.dt, back.horizon, back.d_min) == (overtake.steps, overtake.dt, overtake.horizon, overtake.d_min)
    assert _settings(back.config) == _settings(overtake.config)
    # A 100-step EnKS run on each gives the same metrics (the paper's barrier: with the tuned,
    # sharper one the 1e-10 m differences of the fitted road grow to 0.5 % of the cost in 100 steps)
    from conftest import untuned

    summaries = []
    for scenario in (overtake, back):
        planner = solvers.make("enks", ensemble=50, **untuned("enks"))
        episode = closed_loop(scenario, planner, steps=100, seed=3)
        summaries.append(metrics.summarize(episode))
    a, b = summaries
    for name in ("collisions", "margin_violations", "off_road", "failures", "not_ok", "steps"):
        assert a[name] == b[name], name
    for name in ("total_cost", "min_obstacle_distance_m", "max_violation"):
        assert b[name] == pytest.approx(a[name], rel=1e-6, abs=1e-9), name


def _settings(config):
    """A scenario config less what the CommonRoad file itself carries (and the randomized
    family, whose ranges name the TOML's own fields)."""
    out = {k: v for k, v in config.items() if k not in ("road", "obstacles", "commonroad", "family")}
    out["ego"] = {k: v for k, v in config["ego"].items() if k not in ("s", "lane", "speed")}
    return out


def test_an_export_carries_its_settings_in_the_sidecar(tmp_path):
    text = (resources.files("scenarios") / "data" / "overtake.toml").read_text()
    for old, new in [('name = "overtake"', 'name = "mine"\nvehicle = "commonroad:2"'), ("horizon = 40", "horizon = 30"),
                     ("steps = 500", "steps = 200"), ("input = [1.0, 20.0]", "input = [2.0, 40.0]"), ("d_min = 1.0", "d_min = 1.5")]:
        assert old in text
        text = text.replace(old, new, 1)
    toml = tmp_path / "mine.toml"
    toml.write_text(text)
    original = scenarios.load(str(toml))
    assert main(["export-commonroad", str(toml), str(tmp_path / "mine.xml")]) == 0
    back = scenarios.load(str(tmp_path / "mine.xml"))
    assert _settings(back.config) == _settings(original.config)
    assert (back.horizon, back.steps, back.d_min, back.ego_length) == (30, 200, 1.5, crio.vehicle_parameters("commonroad:2")["length"])


def test_import_config_is_json_and_names_the_file(exported):
    back = scenarios.load(str(exported))
    text = json.dumps(back.config)
    assert crio.hashlib.sha256(exported.read_bytes()).hexdigest() in text
    assert back.config["commonroad"]["fit_tolerance_m"] == crio.FIT_TOL


# --- a scenario built with commonroad-io -------------------------------------------------------
def test_commonroad_built_scenario_loads_and_runs_with_every_planner(tmp_path):
    path = _write_cr(tmp_path / "curve.xml")
    sc = scenarios.load(str(path))
    # The fitted road follows the analytic one within the fitting tolerance.
    s = np.linspace(0, 240, 2401)
    _, e = sc.road.project(_centre_line(s)[0])
    assert np.max(np.abs(e)) <= crio.FIT_TOL
    assert sc.road.length == pytest.approx(240.0, abs=0.1)
    assert sc.road.lanes == 2 and sc.road.lane_width == pytest.approx(LANE, abs=1e-6)
    # The obstacles are the file's trajectories, exactly, and vanish after their last state.
    for m, (s0, lane, v) in enumerate([(20.0, 0, 8.0), (60.0, 1, 10.0)]):
        k = np.array([0, 7, 50])
        sk = s0 + v * 0.1 * k
        expected = _offset(sk, np.full_like(sk, (lane - 0.5) * LANE))
        np.testing.assert_allclose(sc.obstacles_at(k)[:, m, :2], expected, atol=1e-6)
    assert np.all(np.abs(sc.obstacles_at(250)[:, :2]) > 1e5)
    assert sc.steps == math.floor((sc.road.length - sc.config["ego"]["s"]) / (14.0 * 0.1) + 1e-9) - 40
    np.testing.assert_allclose(sc.x0, [5.0, -LANE / 2, 0.0, 10.0], atol=1e-9)
    for name in solvers.available():
        options = {"ensemble": 20} if solvers.takes(name, "ensemble") else {}
        episode = closed_loop(sc, solvers.make(name, **options), steps=3, horizon=10)
        assert np.all(np.isfinite(episode.states)), name
        assert episode.obstacle_gap.shape == (4, 2)
        assert not episode.failed.all(), name


def _turn_off(scenario, problems):
    """A lanelet 500 that leaves lanelet 10's end at a right angle to its left (an intersection)."""
    from commonroad.scenario.lanelet import Lanelet

    first = scenario.lanelet_network.find_lanelet_by_id(10)
    c = np.asarray(first.center_vertices)
    d = (c[-1] - c[-2]) / np.hypot(*(c[-1] - c[-2]))
    n = np.array([-d[1], d[0]])
    along = np.linspace(0.0, 30.0, 16)[:, None]
    centre = c[-1] + LANE * n + along * n  # heads off along the normal: 90 degrees to the lane
    scenario.lanelet_network.add_lanelet(Lanelet(centre - LANE / 2 * d, centre, centre + LANE / 2 * d, 500,
                                                 predecessor=[10]))
    first.successor.append(500)


def test_fork_without_divergence_is_followed_and_intersection_is_refused_with_exit_2(tmp_path, capsys):
    # Two successors drawn over the same lane (a fork that does not diverge): the route goes on.
    sc = scenarios.load(str(_write_cr(tmp_path / "fork.xml", successors_of_first=True)))
    assert sc.config["commonroad"]["road"] == "corridor" and sc.road.length > 200
    # A successor turning off at a right angle: an intersection, refused naming it.
    path = _write_cr(tmp_path / "turn.xml", successors_of_first=True, extras=_turn_off)
    with pytest.raises(scenarios.ScenarioError, match="lanelet 10 leads into an intersection"):
        scenarios.load(str(path))
    capsys.readouterr()
    assert main(["run", "--scenario", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "successors" in err and "intersection" in err


def test_single_lane_road_is_a_corridor_and_a_corner_is_refused(tmp_path):
    one = scenarios.load(str(_write_cr(tmp_path / "one.xml", lanes=1, obstacles=())))
    assert one.config["commonroad"]["road"] == "corridor" and one.road.lanes == 1
    s = np.linspace(5.0, 200.0, 40)
    right, left = one.road.bounds(s)
    np.testing.assert_allclose(left - right, LANE, atol=0.02)  # the lanelet's own width
    # A route with a right-angle corner: no chain of arcs of radius >= 10 m follows it.
    from commonroad.common.common_lanelet import LaneletType
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.file_writer import CommonRoadFileWriter
    from commonroad.common.util import FileFormat
    from commonroad.common.writer.file_writer_interface import OverwriteExistingFile
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.scenario import Scenario, ScenarioID

    _, pps = CommonRoadFileReader(str(_write_cr(tmp_path / "base.xml", obstacles=()))).open()
    sc = Scenario(dt=0.1, scenario_id=ScenarioID(map_name="corner"))
    pts = lambda e: np.array([[0.0, e], [50.0 - e, e], [50.0 - e, 100.0]])  # noqa: E731
    for i in (0, 1):
        c = i * LANE - LANE / 2
        sc.lanelet_network.add_lanelet(Lanelet(pts(c + LANE / 2), pts(c), pts(c - LANE / 2), 10 * (i + 1),
                                               adjacent_left=20 if i == 0 else None, adjacent_left_same_direction=True if i == 0 else None,
                                               adjacent_right=10 if i == 1 else None, adjacent_right_same_direction=True if i == 1 else None,
                                               lanelet_type={LaneletType.COUNTRY}))
    bad = tmp_path / "corner.xml"
    CommonRoadFileWriter(sc, pps, author="t", affiliation="t", source="t", tags=set(),
                         file_format=FileFormat.XML).write_to_file(str(bad), OverwriteExistingFile.ALWAYS)
    with pytest.raises(scenarios.ScenarioError, match="the route bends tighter than a 10 m radius"):
        scenarios.load(str(bad))


# --- verification ------------------------------------------------------------------------------
def _lane_states(scenario, lane, T=100, speed=14.0):
    """(T+1, 4) states along a lane centre at constant speed, heading along the road."""
    s = 5.0 + speed * scenario.dt * np.arange(T + 1)
    p, th = scenario.road.point(s, np.full_like(s, scenario.road.lane_offset(lane)))
    return np.column_stack([p, th, np.full_like(s, speed)])


def test_checker_agrees_on_an_episode_without_contact(overtake):
    report = verify_episode(overtake, _lane_states(overtake, lane=1))
    assert report["agree"] and report["touching_steps"] == []
    assert (report["collisions"], report["cr_collisions"], report["off_road"], report["cr_off_road"]) == (0, 0, 0, 0)
    episode = closed_loop(overtake, solvers.make("random_shooting", ensemble=30), steps=40)
    report = verify_episode(overtake, episode.states)
    summary = metrics.summarize(episode)
    assert report["agree"]
    assert (report["collisions"], report["off_road"]) == (summary["collisions"], summary["off_road"])


def test_checker_agrees_on_a_contact_made_on_purpose(overtake):
    states = _lane_states(overtake, lane=1)
    k = np.arange(20, 31)
    ob = overtake.obstacles_at(k)[:, 0]  # the first slow vehicle
    # 4 m behind its centre: 0.5 m of overlap, less than the 0.7 m it drives in a step.
    states[k, :3] = ob[:, :3] + np.column_stack([-4.0 * np.cos(ob[:, 2]), -4.0 * np.sin(ob[:, 2]), np.zeros(len(k))])
    report = verify_episode(overtake, states)
    assert report["collisions"] == report["cr_collisions"] == 11
    assert report["agree"] and report["collision_steps"] == []


def test_checker_agrees_on_an_off_road_excursion_made_on_purpose(overtake):
    states = _lane_states(overtake, lane=1)
    k = np.arange(40, 50)
    s, _ = overtake.road.project(states[k, :2])
    p, th = overtake.road.point(s, np.full_like(s, overtake.road.half_width + 0.5))
    states[k, :3] = np.column_stack([p, th])
    report = verify_episode(overtake, states)
    assert report["off_road"] == report["cr_off_road"] == 10
    assert report["agree"] and report["off_road_steps"] == []


class _Shifted:
    """A scenario whose own footprint gaps are off by `delta` m, as rounding could make them."""

    def __init__(self, base, delta):
        self.base, self.delta = base, delta

    def __getattr__(self, name):
        return getattr(self.base, name)

    def footprint_gaps(self, x, k):
        return self.base.footprint_gaps(x, k) + self.delta


def test_touching_within_tolerance_is_not_a_disagreement(overtake):
    from enkmp.verify import TOUCH_TOL

    states = _lane_states(overtake, lane=0, T=0)
    ob = overtake.obstacles_at(0)[0]
    states[0, :3] = [ob[0] - 4.5, ob[1], 0.0]  # nose to tail with the first vehicle, on the straight
    assert overtake.footprint_gaps(states[0], 0)[0] == 0.0
    exact = verify_episode(overtake, states)
    assert exact["agree"] and exact["collisions"] == exact["cr_collisions"] == 1  # both count touching as contact
    rounded = verify_episode(_Shifted(overtake, TOUCH_TOL / 1000), states)
    assert rounded["agree"] and rounded["touching_steps"] == [0] and rounded["collision_steps"] == []
    wrong = verify_episode(_Shifted(overtake, 1e-6), states)
    assert not wrong["agree"] and wrong["collision_steps"] == [0]


def _stored_run(db, scenario, steps=15, horizon=40):
    """The key of a short random-shooting run on `scenario`, put in the results store `db`."""
    from enkmp.store import ResultsStore
    from enkmp.sweep import RunSpec, execute

    spec = RunSpec(scenario.name, scenario.config, scenario.source, "random_shooting", horizon=horizon, ensemble=20,
                   steps=steps)
    with ResultsStore(db) as store:
        return store.put(*execute(spec))


def _series(db, key):
    from enkmp.store import ResultsStore

    with ResultsStore(db) as store:
        return store.series(key)


def test_verify_and_export_commands_read_a_stored_run(tmp_path, capsys):
    from commonroad.common.solution import CommonRoadSolutionReader

    toml = tmp_path / "bmw.toml"  # a solution names the ego's vehicle type: the ego drives as the BMW 320i
    toml.write_text((resources.files("scenarios") / "data" / "overtake.toml").read_text()
                    .replace('name = "overtake"', 'name = "overtake"\nvehicle = "commonroad:2"', 1))
    bmw = scenarios.load(str(toml))
    db = tmp_path / "runs.db"
    key = _stored_run(db, bmw)
    states = _series(db, key)["states"]
    report = verify_episode(bmw, states)
    assert main(["verify", "--db", str(db), "--all"]) == (0 if report["agree"] else 1)
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith(key[:12])]
    assert len(row) == 1
    assert f"{report['collisions']:>9} / {report['cr_collisions']:<7}  {report['off_road']:>8} / {report['cr_off_road']:<6}" in row[0]
    assert ("agree" if report["agree"] else "DISAGREE") in row[0]
    out_xml = tmp_path / "o.xml"
    assert main(["export-commonroad", str(toml), str(out_xml), "--db", str(db), "--run", key]) == 0
    assert "to ZAM_enkmp-1, planning problem 90000" in capsys.readouterr().out
    solution = CommonRoadSolutionReader.open(str(tmp_path / "o.solution.xml"))
    # A TOML-made scenario's solution names the made-up benchmark ID and planning problem of its export.
    pps = solution.planning_problem_solutions[0]
    assert (str(solution.scenario_id), pps.planning_problem_id, pps.vehicle_type.value) == ("ZAM_enkmp-1", 90000, 2)
    assert (str(solution.scenario_id), pps.planning_problem_id) == (str(crio.to_commonroad(bmw)[0].scenario_id),
                                                                   next(iter(crio.to_commonroad(bmw)[1].planning_problem_dict)))
    got = np.array([[*st.position, st.orientation, st.velocity] for st in pps.trajectory.state_list])
    np.testing.assert_allclose(got, states, atol=1e-9)
    assert [st.time_step for st in pps.trajectory.state_list] == list(range(len(states)))
    capsys.readouterr()
    assert main(["verify", "--db", str(db), "--run", "nosuchkey"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# --- enkmp's time against the file's -----------------------------------------------------------
OBSTACLES = ((20.0, 0, 8.0), (60.0, 1, 10.0))  # _write_cr's: (s, lane, speed)


def test_a_file_at_0_2_s_is_read_on_enkmps_clock_by_the_import_and_by_verify(tmp_path, capsys):
    from enkmp.verify import checker_obstacles

    path = _rewrite_dt(_write_cr(tmp_path / "slow.xml"), 0.2)
    sc = scenarios.load(str(path))
    assert (sc.dt, sc.config["commonroad"]["dt"]) == (0.1, 0.2)
    # The import: the file's time step j (0.2 j s) is enkmp's step 2 j (0.1 s each).
    for m, obstacle in enumerate(OBSTACLES):
        j = np.array([0, 5, 30, 99])
        np.testing.assert_allclose(sc.obstacles_at(2 * j)[:, m, :2], _file_states(j, *obstacle), atol=1e-6)
    # verify: the checker's rectangles are enkmp's obstacles at every step, on the file's time
    # steps (even k) and between them (odd k, interpolated as the import does).
    for k in range(0, 61):
        theirs = checker_obstacles(sc, k)
        np.testing.assert_allclose(theirs[:, :3], sc.obstacles_at(k)[:, :3], atol=1e-9, err_msg=f"step {k}")
        np.testing.assert_array_equal(theirs[:, 3:], [[4.5, 1.8], [4.5, 1.8]])
    # A contact made on purpose, 4 m behind the first vehicle at steps 21..31: both count it.
    states = _lane_states(sc, lane=1, T=40)
    k = np.arange(21, 32)
    ob = sc.obstacles_at(k)[:, 0]
    states[k, :3] = ob[:, :3] + np.column_stack([-4.0 * np.cos(ob[:, 2]), -4.0 * np.sin(ob[:, 2]), np.zeros(len(k))])
    report = verify_episode(sc, states)
    assert report["collisions"] == report["cr_collisions"] == 11
    assert report["agree"] and report["collision_steps"] == []
    assert report["time"] == {"dt": 0.1, "file_dt": 0.2, "initial_time_step": 0, "interpolated": True}


def test_a_file_whose_planning_problem_starts_at_time_step_30(tmp_path):
    from enkmp.verify import checker_obstacles

    path = _write_cr(tmp_path / "late.xml", initial_time_step=30)
    path.write_text(path.read_text().replace("<type>car</type>", "<type>truck</type>", 1))
    sc = scenarios.load(str(path))
    assert sc.config["commonroad"]["initial_time_step"] == 30
    assert [v.obstacle_type for v in sc.vehicles] == ["truck", "car"]  # the file's types, kept
    # enkmp's step k is the file's time step 30 + k: the import reads the trajectories from there on.
    for m, obstacle in enumerate(OBSTACLES):
        k = np.array([0, 7, 50, 169])
        np.testing.assert_allclose(sc.obstacles_at(k)[:, m, :2], _file_states(30 + k, *obstacle), atol=1e-6)
        assert sc.vehicles[m].s == pytest.approx(obstacle[0] + obstacle[2] * 3.0, abs=crio.FIT_TOL)  # its state at 30
    assert np.all(np.abs(sc.obstacles_at(170)[:, :2]) > 1e5)  # the file's last time step, 199, is enkmp's 169
    for k in (0, 13, 100, 169, 170):
        theirs, mine = checker_obstacles(sc, k), sc.obstacles_at(k)
        present = np.abs(mine[:, 0]) < 1e5
        np.testing.assert_allclose(theirs[present, :3], mine[present, :3], atol=1e-9)
        assert np.all(np.isnan(theirs[~present]))
    states = _lane_states(sc, lane=1, T=10)  # 4 m behind the first vehicle at step 5: both count the contact
    ob = sc.obstacles_at(5)[0]
    states[5, :3] = ob[:3] - [4.0 * np.cos(ob[2]), 4.0 * np.sin(ob[2]), 0.0]
    report = verify_episode(sc, states)
    assert report["collisions"] == report["cr_collisions"] == 1 and report["agree"]
    # Both at once: a file at 0.2 s whose problem starts at 30: enkmp's step k is 30 + k / 2.
    both = scenarios.load(str(_rewrite_dt(_write_cr(tmp_path / "both.xml", initial_time_step=30), 0.2)))
    for k in (0, 1, 2, 17, 60):
        np.testing.assert_allclose(checker_obstacles(both, k)[:, :3], both.obstacles_at(k)[:, :3], atol=1e-9)
    np.testing.assert_allclose(both.obstacles_at(40)[0, :2], _file_states([50], *OBSTACLES[0])[0], atol=1e-6)


def test_the_goals_time_window_is_read_from_the_planning_problems_initial_time_step(tmp_path):
    """A goal window of file steps 50..90 on a problem that starts at 30: the episode runs 60
    of enkmp's 0.1 s steps (120 when the file's dt is 0.2 s), and a state is in the window from
    enkmp's step 20 (40) on, by CommonRoad's own test: the initial time step and both dts count,
    in the import's episode length and in `goal_reached`."""
    from commonroad.common.util import Interval
    from commonroad.planning.goal import GoalRegion
    from commonroad.scenario.state import CustomState

    from enkmp.verify import goal_reached

    def window(sc, problems):
        for problem in problems.planning_problem_dict.values():
            problem.goal = GoalRegion([CustomState(time_step=Interval(50, 90))])

    late = scenarios.load(str(_write_cr(tmp_path / "late.xml", initial_time_step=30, extras=window)))
    both = scenarios.load(str(_rewrite_dt(_write_cr(tmp_path / "both.xml", initial_time_step=30, extras=window), 0.2)))
    for sc, steps, first in ((late, 60, 20), (both, 120, 40)):
        assert sc.config["steps"] == steps
        assert goal_reached(sc, np.tile(sc.x0, (steps + 1, 1))) == first  # the time-only goal: in its window
        assert goal_reached(sc, np.tile(sc.x0, (first, 1))) is None  # before it


# --- solutions -----------------------------------------------------------------------------------
def test_a_solution_to_an_imported_file_names_its_benchmark_id_and_planning_problem(tmp_path, capsys):
    from commonroad.common.solution import CommonRoadSolutionReader

    path = _rewrite_dt(_write_cr(tmp_path / "late.xml", initial_time_step=30, problem_id=7), 0.2)
    crio.sidecar_of(path).write_text('vehicle = "commonroad:2"\nsteps = 11\nhorizon = 10\n')
    sc = scenarios.load(str(path))
    db = tmp_path / "runs.db"
    key = _stored_run(db, sc, steps=11, horizon=10)
    series = _series(db, key)
    out = tmp_path / "out" / "late.xml"
    assert main(["verify", "--db", str(db), "--all", "--scenario", str(path)]) in (0, 1)
    assert "enkmp step k is file time step 30 + k * 0.1 / 0.2 (obstacles interpolated" in capsys.readouterr().out
    assert main(["export-commonroad", str(path), str(out), "--db", str(db), "--run", key]) == 0
    assert f"to ZAM_test-1, planning problem 7 (of the source file {path})" in capsys.readouterr().out
    solution = CommonRoadSolutionReader.open(str(tmp_path / "out" / "late.solution.xml"))
    pps = solution.planning_problem_solutions[0]
    assert (str(solution.scenario_id), pps.planning_problem_id, pps.vehicle_type.value) == ("ZAM_test-1", 7, 2)
    # On the file's own time steps: from its initial time step 30, one per 0.2 s (every second state).
    states = pps.trajectory.state_list
    assert [st.time_step for st in states] == list(range(30, 36))
    got = np.array([[*st.position, st.orientation, st.velocity, st.steering_angle] for st in states])
    np.testing.assert_allclose(got[:, :4], series["states"][::2], atol=1e-9)
    np.testing.assert_allclose(got[:, 4], series["controls"][::2, 1], atol=1e-12)
    np.testing.assert_allclose(got[0, :4], sc.x0, atol=1e-9)  # the planning problem's initial state
    # A file whose dt is no whole multiple of the run's: the driven states are not on its time steps.
    with pytest.raises(scenarios.ScenarioError, match=r"dt = 0.15 s is not a whole multiple of the run's dt = 0.1 s"):
        crio.solution_of(series["states"], series["controls"], solution.scenario_id, 0.1, 2, 7, 30, file_dt=0.15)


def test_a_solution_names_no_vehicle_type_the_ego_was_not(tmp_path, overtake, capsys):
    raw = tomllib.loads((resources.files("scenarios") / "data" / "overtake.toml").read_text())
    raw["model"] = "bicycle"  # the NN model was trained for one wheelbase
    for n in (1, 2, 3, 4):
        assert crio.vehicle_type_of(scenarios.Scenario(scenarios.parse(dict(raw, vehicle=f"commonroad:{n}")))) == n
    # The same figures typed in, without naming the vehicle: still the Vanagon.
    vanagon = crio.vehicle_parameters("commonroad:3")
    typed = dict(raw, ego=dict(raw["ego"], **vanagon))
    assert crio.vehicle_type_of(scenarios.Scenario(scenarios.parse(typed))) == 3
    # The BMW's size, driven with a longer wheelbase, is not the BMW.
    longer = dict(raw, vehicle="commonroad:2", disturbance=dict(raw.get("disturbance", {}), wheelbase_factor=1.1))
    with pytest.raises(scenarios.ScenarioError, match="none of CommonRoad's types"):
        crio.vehicle_type_of(scenarios.Scenario(scenarios.parse(longer)))
    with pytest.raises(scenarios.ScenarioError, match=r"length 4.5 m, width 1.8 m, lf 1.35 m, lr 1.35 m\) is none"):
        crio.vehicle_type_of(overtake)
    # The command refuses such a run's solution, with one line, and writes nothing.
    db = tmp_path / "runs.db"
    key = _stored_run(db, overtake, steps=3)
    capsys.readouterr()
    assert main(["export-commonroad", "overtake", str(tmp_path / "x" / "o.xml"), "--db", str(db), "--run", key]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vehicle = \"commonroad:N\"" in err[0]
    assert not (tmp_path / "x").exists()


# --- what the importer cannot honour -------------------------------------------------------------
def _unhonoured_extras(sc, problems):
    """A traffic sign (and a speed limit, which is read), a traffic light, a stop line, a solid marking between the two lanes, a
    pedestrian, a second planning problem and a lanelet off the route."""
    import copy

    from commonroad.common.common_lanelet import LaneletType, LineMarking, StopLine
    from commonroad.planning.planning_problem import PlanningProblem
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.traffic_light import TrafficLight, TrafficLightCycle, TrafficLightCycleElement, TrafficLightState
    from commonroad.scenario.traffic_sign import TrafficSign, TrafficSignElement, TrafficSignIDGermany

    net = sc.lanelet_network
    right, left = net.find_lanelet_by_id(10), net.find_lanelet_by_id(20)
    right.line_marking_left_vertices = left.line_marking_right_vertices = LineMarking.SOLID
    right.stop_line = StopLine(right.left_vertices[100], right.right_vertices[100], LineMarking.SOLID)
    net.add_traffic_sign(TrafficSign(500, [TrafficSignElement(TrafficSignIDGermany.MAX_SPEED, ["20"])], {10},
                                     np.array([30.0, -4.0])), {10})  # read: a speed limit (`speed_limits`)
    net.add_traffic_sign(TrafficSign(501, [TrafficSignElement(TrafficSignIDGermany.YIELD, [])], {10},
                                     np.array([40.0, -4.0])), {10})
    cycle = TrafficLightCycle([TrafficLightCycleElement(TrafficLightState.GREEN, 10),
                               TrafficLightCycleElement(TrafficLightState.RED, 10)])
    net.add_traffic_light(TrafficLight(600, np.array([100.0, -4.0]), cycle), {10})
    net.add_lanelet(Lanelet(left.left_vertices + [0, 50], left.center_vertices + [0, 50], left.right_vertices + [0, 50], 77,
                            lanelet_type={LaneletType.COUNTRY}))
    ob = sc.obstacle_by_id(1001)
    sc.remove_obstacle(ob)
    sc.add_objects(DynamicObstacle(1001, ObstacleType.PEDESTRIAN, ob.obstacle_shape, ob.initial_state, ob.prediction))
    first = problems.planning_problem_dict[1]
    problems.add_planning_problem(PlanningProblem(2, copy.deepcopy(first.initial_state), first.goal))


UNHONOURED = ("planning problems 2 are ignored", "traffic lights 600 are ignored",
              "traffic signs 501 (YIELD) are ignored", "stop lines on lanelets 10 are ignored",
              "solid lane markings between lanelets 10|20 are ignored", "obstacles 1001 (pedestrian) are not road vehicles",
              "lanelets 77 are off the route")


def test_what_the_import_cannot_honour_is_named_in_a_warning(tmp_path, exported, capsys):
    import warnings

    path = _write_cr(tmp_path / "busy.xml", extras=_unhonoured_extras)
    with pytest.warns(crio.CommonRoadWarning) as caught:
        sc = scenarios.load(str(path))
    messages = [str(w.message) for w in caught if issubclass(w.category, crio.CommonRoadWarning)]
    assert len(messages) == len(UNHONOURED)
    for text, message in zip(UNHONOURED, messages):
        assert message.startswith(f"scenario {path}: {text}"), message
    assert [f"scenario {path}: {note}" for note in sc.config["commonroad"]["warnings"]] == messages
    # The commands print each as one line.
    capsys.readouterr()
    assert main(["export-commonroad", str(path), str(tmp_path / "again.xml")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == len(UNHONOURED) and all(line.startswith("enkmp: warning: scenario ") for line in err)
    # A file with none of these, and enkmp's own export, load without a warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error", crio.CommonRoadWarning)
        for clean in (_write_cr(tmp_path / "clean.xml"), exported):
            assert scenarios.load(str(clean)).config["commonroad"]["warnings"] == []


# --- a CommonRoad vehicle's parameters ---------------------------------------------------------
def test_a_scenario_can_name_a_commonroad_vehicle(tmp_path):
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

    raw = tomllib.loads((resources.files("scenarios") / "data" / "overtake.toml").read_text())
    raw["vehicle"] = "commonroad:2"
    sc = scenarios.Scenario(scenarios.parse(raw))
    p = parameters_vehicle2()
    assert (sc.ego_length, sc.ego_width, sc.plant.lf, sc.plant.lr) == (p.l, p.w, p.a, p.b)
    raw["vehicle"] = "commonroad:7"
    with pytest.raises(scenarios.ScenarioError, match="field vehicle"):
        scenarios.parse(raw)
    raw["vehicle"], raw["ego"]["speed"] = "commonroad:2", 40.0
    with pytest.raises(scenarios.ScenarioError, match="training range"):
        scenarios.Scenario(scenarios.parse(raw))


def test_export_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    assert main(["export-commonroad", "nosuch", str(tmp_path / "x.xml")]) == 2
    assert main(["export-commonroad", "overtake", str(tmp_path)]) == 2  # a directory
    assert main(["export-commonroad", "overtake", str(tmp_path / "y.xml"), "--db", str(tmp_path / "r.db"), "--run", "nokey"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("enkmp: error: ") for line in err)
    assert list(tmp_path.iterdir()) == []


def test_a_sidecar_sets_the_nmpc_settings_and_not_the_road(tmp_path):
    path = _write_cr(tmp_path / "curve.xml")
    side = crio.sidecar_of(path)
    assert side.name == "curve.enkmp.toml"
    side.write_text('horizon = 20\nsteps = 30\nvehicle = "commonroad:2"\n[weights]\ninput = [2.0, 10.0]\n[safety]\nd_min = 1.5\n')
    sc = scenarios.load(str(path))
    assert (sc.horizon, sc.steps, sc.d_min, sc.ego_width) == (20, 30, 1.5, crio.vehicle_parameters("commonroad:2")["width"])
    np.testing.assert_array_equal(np.diag(sc.input_weight), [2.0, 10.0])
    assert sc.config["commonroad"]["sidecar_sha256"] == crio.hashlib.sha256(side.read_bytes()).hexdigest()
    side.write_text('[road]\nlanes = 3\n')
    with pytest.raises(scenarios.ScenarioError, match="field road comes from the CommonRoad file"):
        scenarios.load(str(path))


def test_an_imported_scenario_is_verified_against_its_own_file(overtake, exported):
    back = scenarios.load(str(exported))
    assert back.commonroad is not None
    states = _lane_states(overtake, lane=1)
    k = np.arange(40, 50)
    s, _ = overtake.road.project(states[k, :2])
    p, th = overtake.road.point(s, np.full_like(s, overtake.road.half_width + 0.5))
    states[k, :3] = np.column_stack([p, th])
    mine, theirs = verify_episode(overtake, states), verify_episode(back, states)
    for name in ("cr_collisions", "cr_off_road", "collisions", "off_road", "agree"):
        assert mine[name] == theirs[name], name
    assert theirs["off_road"] == 10


def test_a_yawed_corner_off_the_road_counts_for_both(overtake):
    # On the first straight, the centre 5 cm inside the road constraint's limit, heading 0.2 rad
    # to the left: the front-left corner is off the road. enkmp's road excess looks at the
    # corners, as the checker does (it once looked at the centre and missed this).
    e = overtake.e_max - 0.05
    p, th = overtake.road.point(np.array([50.0]), np.array([e]))
    states = np.array([[p[0, 0], p[0, 1], th[0] + 0.2, 14.0]])
    report = verify_episode(overtake, states)
    assert (report["off_road"], report["cr_off_road"]) == (1, 1) and report["agree"]
    corner = e + 2.25 * math.sin(0.2) + 0.9 * math.cos(0.2) - overtake.road.half_width
    assert overtake.road_excess(states[0]) == pytest.approx(corner, abs=1e-9)
    assert footprint_excess(overtake, states[0]) == pytest.approx(corner, abs=1e-9)


def test_a_shorter_export_loads_back_with_its_own_episode_length(tmp_path):
    assert main(["export-commonroad", "overtake", str(tmp_path / "short.xml"), "--steps", "60"]) == 0
    back = scenarios.load(str(tmp_path / "short.xml"))
    assert back.steps == 60
    assert np.all(np.abs(back.obstacles_at(60 + back.horizon)[:, :2]) < 1e4)  # still there at the last prediction


def test_an_exports_goal_is_reached_by_an_ego_that_keeps_the_reference_speed(overtake):
    """The export's goal: the road from where the ego gets at 90 % of the reference speed by the
    episode's end, at any step of it. Keeping the reference speed reaches it, half of it does not."""
    from enkmp.verify import goal_reached

    steps = 200
    s0 = overtake.config["ego"]["s"]

    def along(speed):
        s = s0 + speed * overtake.dt * np.arange(steps + 1)
        p, th = overtake.road.point(s, overtake.road.lane_offset(0, s))
        return np.column_stack([p, th, np.full(len(s), speed)])

    reached = goal_reached(overtake, along(overtake.reference_speed))
    assert reached is not None and reached >= 0.85 * steps
    assert goal_reached(overtake, along(0.5 * overtake.reference_speed)) is None


def test_a_speed_limit_on_the_corridor_caps_the_reference_speed_ahead_of_it(tmp_path):
    """A MAX_SPEED sign on a lanelet of the road (commonroad-io's TrafficSignInterpreter reads
    it) holds the reference speed to its value over the lanelet's stretch, from the moment
    that stretch comes within the horizon's reach (H dt v ahead); signs of other kinds are
    named in the warning and not obeyed."""
    from commonroad.scenario.traffic_sign import TrafficSign, TrafficSignElement, TrafficSignIDGermany

    def limit(sc, problems):
        sc.lanelet_network.add_traffic_sign(
            TrafficSign(700, [TrafficSignElement(TrafficSignIDGermany.MAX_SPEED, ["9.5"])], {20}, np.array([5.0, 4.0])),
            {20})

    import warnings

    free = scenarios.load(str(_write_cr(tmp_path / "free.xml")))
    with warnings.catch_warnings():
        warnings.simplefilter("error", crio.CommonRoadWarning)  # a speed limit read is no warning
        sc = scenarios.load(str(_write_cr(tmp_path / "limited.xml", extras=limit)))
    assert free.config["commonroad"]["speed_limits"] == []
    ((lo, hi, v),) = sc.config["commonroad"]["speed_limits"]  # lanelet 20 (the left lane), whole road
    assert v == 9.5 and lo == pytest.approx(0.0, abs=0.5) and hi > 200.0
    assert free.reference_speed > 9.5 and sc.reference_speed == free.reference_speed  # the nominal speed is the file's
    for k, s_ego in ((0, 10.0), (5, 60.0)):
        assert free.reference_speed_at(k, s_ego, 12.0) > 9.5
        assert sc.reference_speed_at(k, s_ego, 12.0) == 9.5
    problem = sc.problem_at(0, sc.x0, 10)
    np.testing.assert_array_equal(problem.reference[:, 3], 9.5)
    # ahead: a limit from s = 100 m on reaches the reference once s + H dt v >= 100
    sc.config["commonroad"]["speed_limits"] = [[100.0, 200.0, 5.0]]
    reach = sc.horizon * sc.dt * 10.0
    assert sc.speed_limit_ahead(100.0 - reach - 1.0, 10.0) == math.inf
    assert sc.speed_limit_ahead(100.0 - reach + 1.0, 10.0) == 5.0 and sc.speed_limit_ahead(201.0, 10.0) == math.inf
    # the reach is the run's horizon, which need not be the file's
    longer = 2 * sc.horizon
    assert sc.speed_limit_ahead(100.0 - reach - 1.0, 10.0, horizon=longer) == 5.0
    s_ego = 100.0 - reach - 1.0
    p, th = sc.road.point(s_ego, sc.road.lane_offset(0, s_ego))
    x = np.array([*p, th, 10.0])
    assert sc.reference_at(0, x)[0, 3] > 5.0 and np.all(sc.reference_at(0, x, longer)[:, 3] == 5.0)


def test_a_footprint_over_an_island_or_a_notch_is_off_the_road():
    """`outside_extent`, enkmp's off-road figure against the lanelets' union: a car inside is
    0; over an island of the union (every point of the outside part touches the union) or
    across a V-shaped gore with its corners on the road it is positive; past the edge it is
    the distance of the farthest corner."""
    import shapely

    car = np.array([[-2.5, -1.2], [2.5, -1.2], [2.5, 1.2], [-2.5, 1.2]])
    road = shapely.Polygon([(-10, -10), (10, -10), (10, 10), (-10, 10)])
    assert crio.outside_extent(road, car) == 0.0
    island = shapely.Polygon(road.exterior.coords, [[(-1.5, -1.0), (1.5, -1.0), (1.5, 1.0), (-1.5, 1.0)]])
    assert crio.outside_extent(island, car) == pytest.approx(2 * 6.0 / 10.0)
    gore = road.difference(shapely.Polygon([(-1.0, 1.2), (1.0, 1.2), (0.0, -0.5)]))  # its tip between the corners
    assert crio.outside_extent(gore, car) > 0.3
    assert crio.outside_extent(road, car + [9.0, 0.0]) == pytest.approx(1.5)


def test_a_country_without_a_sign_catalogue_reads_no_speed_limits():
    """commonroad-io knows no traffic signs for an unlisted country: no limits, and the import
    goes on (speed_limits returns its three empty lists)."""
    from types import SimpleNamespace

    cr = SimpleNamespace(lanelet_network=None, scenario_id=SimpleNamespace(country_id="XYZ"))
    assert crio.speed_limits(cr, [1, 2], road=None) == ([], [], [])
