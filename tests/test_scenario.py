"""Scenarios: the built-in overtake, TOML files, and rejection of bad fields."""
import shutil
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import scenarios
from scenarios import ScenarioError

BUILTIN_FILE = Path(str(resources.files("scenarios") / "data" / "overtake.toml"))


def _write(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


def _edited(tmp_path, old, new):
    text = BUILTIN_FILE.read_text()
    assert old in text
    return _write(tmp_path, text.replace(old, new, 1))


def test_overtake_is_the_papers_setting(overtake):
    assert overtake.steps == 500 and overtake.dt == 0.1 and len(overtake.vehicles) == 2
    # the ego starts behind both obstacle vehicles, in their lane, faster than they are
    s_ego, e_ego = overtake.road.project(overtake.x0[:2])
    for v in overtake.vehicles:
        assert v.lane == overtake.config["ego"]["lane"] and v.s > s_ego and v.speed < overtake.reference_speed
    # the road curves
    assert any(seg[1] != 0 for seg in overtake.road.segments)


def test_a_copy_of_the_builtin_file_loads_the_same(tmp_path, overtake):
    copy = tmp_path / "mine.toml"
    shutil.copy(BUILTIN_FILE, copy)
    mine = scenarios.load(copy)
    assert mine.config == overtake.config and mine.source == str(copy)
    np.testing.assert_array_equal(mine.x0, overtake.x0)


def test_problem_at(overtake):
    p = overtake.problem_at(10, overtake.x0, horizon=60)
    assert p.horizon == 60 and p.reference.shape == (61, 4) and p.ng == 2 + 2
    assert np.all(p.reference[:, 3] == overtake.reference_speed)
    # waypoints are spaced by the reference speed along the road
    s, _ = overtake.road.project(p.reference[:, :2])
    np.testing.assert_allclose(np.diff(s), overtake.reference_speed * overtake.dt, atol=1e-9)
    with pytest.raises(ValueError, match="horizon"):
        overtake.problem_at(0, overtake.x0, horizon=0)
    with pytest.raises(ValueError, match="finite"):
        overtake.problem_at(0, np.array([0, 0, np.nan, 1.0]))


def test_obstacles_keep_lane_and_speed(overtake):
    obs = overtake.obstacles_at(np.arange(0, 300, 10))
    s, e = overtake.road.project(obs[..., :2])
    speeds = np.array([v.speed for v in overtake.vehicles])
    np.testing.assert_allclose(np.diff(s, axis=0), np.broadcast_to(speeds * 1.0, (29, 2)), atol=1e-6)  # 10 steps = 1 s
    np.testing.assert_allclose(e, overtake.road.lane_offset(0), atol=1e-9)


def test_reference_changes_lane_to_pass(overtake):
    ref = overtake.reference_at(0, overtake.x0, 60)
    _, e = overtake.road.project(ref[:, :2])
    lanes = set(np.round(e / overtake.road.lane_width + 0.5).astype(int))
    assert lanes == {1}  # passing lane while the first vehicle is near
    far = overtake.reference_at(400, overtake.road.point(700.0, -1.85)[0].tolist() + [0.0, 14.0], 10)
    _, e_far = overtake.road.project(far[:, :2])
    np.testing.assert_allclose(e_far, -1.85, atol=1e-9)  # home lane once everything is passed


@pytest.mark.parametrize("old, new, field", [
    ("lane_width = 3.7", "lane_width = -1.0", "road.lane_width"),
    ("lane_width = 3.7", "lane_widht = 3.7", "road.lane_widht"),
    ("steps = 500", "steps = 2.5", "steps"),
    ("steps = 500", "steps = 500\nbogus = 1", "bogus"),
    ("d_min = 1.0", "d_min = -1.0", "safety.d_min"),
    ("u_min = [-5.0, -0.5]", "u_min = [-5.0]", "bounds.u_min"),
    ("u_min = [-5.0, -0.5]", "u_min = [-5.0, 0.9]", "bounds.u_min[1]"),
    ("u_max = [3.0, 0.5]", "u_max = [3.0, 0.9]", "bounds.u_max[1]"),  # outside the NN training range
    ("u_min = [-5.0, -0.5]", "u_min = [-5.0, 0.1]", "bounds.u_min[1] = 0.1 must let the steering be 0"),
    ("u_max = [3.0, 0.5]", "u_max = [3.0, -0.1]", "bounds.u_max[1] = -0.1 must let the steering be 0"),
    ("u_max = [3.0, 0.5]", "u_max = [-1.0, 0.5]", "bounds.u_max[0] = -1.0 must be at least 0"),
    ("state = [1.0, 1.0, 5.0, 1.0]", "state = [1.0, -1.0, 5.0, 1.0]", "weights.state"),
    ("s = 40.0\nlane = 0", "s = 40.0\nlane = 5", "obstacles[0].lane"),
    ("speed = 9.0", "speed = 'fast'", "obstacles[1].speed"),
    ("[400.0, 0.0]]", "[1.0, 0.0]]", "road.segments"),
    ("[100.0, 0.0], [250.0, 200.0]", "[100.0, 0.0], [250.0, 2.0]", "road.segments"),
    ("model = \"nn\"", "model = \"missing.npz\"", "model"),
])
def test_bad_fields_are_rejected_by_name(tmp_path, old, new, field):
    with pytest.raises(ScenarioError, match=rf"field {re_escape(field)}"):
        scenarios.load(_edited(tmp_path, old, new))


def re_escape(text):
    import re

    return re.escape(text)


def test_not_toml_and_missing(tmp_path):
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenarios.load(_write(tmp_path, "this is = = not toml"))
    with pytest.raises(ScenarioError, match="no such built-in scenario"):
        scenarios.load("nowhere")


def test_defaults_fill_a_minimal_file(tmp_path):
    sc = scenarios.load(_write(tmp_path, 'name = "empty road"\nsteps = 20\n[road]\nsegments = [[1000.0, 0.0]]\n'))
    assert sc.steps == 20 and sc.vehicles == () and sc.problem_at(0, sc.x0).ng == 2
    assert sc.prediction == "exact" and sc.config["disturbance"]["wheelbase_factor"] == 1.0
    assert tomllib.loads(BUILTIN_FILE.read_text())["name"] == "overtake"


@pytest.mark.parametrize("text, field", [
    ("", "name"),                                              # an empty file
    ("# nothing but a comment\n", "name"),
    ('name = "x"\n', "road.segments"),                         # a name but no road
    ('name = "x"\n[road]\nlanes = 2\n', "road.segments"),
    ('steps = 20\n[road]\nsegments = [[1000.0, 0.0]]\n', "name"),
])
def test_a_scenario_must_name_itself_and_its_road(tmp_path, text, field):
    with pytest.raises(ScenarioError, match=rf"field {re_escape(field)} is required"):
        scenarios.load(_write(tmp_path, text))


VEHICLE = """name = "v"
steps = 20
[road]
segments = [[1000.0, 0.0]]
[[obstacles]]
s = 30.0
lane = 1
{extra}
"""


@pytest.mark.parametrize("extra, field", [
    ('behaviour = "teleport"', "obstacles[0].behaviour"),
    ('behaviour = "lane_change"\ntarget_lane = 1', "obstacles[0].target_lane"),     # no change at all
    ('behaviour = "lane_change"\ntarget_lane = 2', "obstacles[0].target_lane"),     # no such lane
    ('behaviour = "lane_change"\ntarget_lane = 0\nduration = 0.0', "obstacles[0].duration"),
    ('behaviour = "lane_change"\ntarget_lane = 0\nstart_time = -1.0', "obstacles[0].start_time"),
    ('target_lane = 1', "obstacles[0].target_lane"),                                   # only for lane changes
    ('start_time = 2.0', "obstacles[0].start_time"),
    ('behaviour = "parked"\nspeed = 5.0', "obstacles[0].speed"),                    # a parked car stands
    ('behaviour = "parked"\noffset = 2.0', "obstacles[0].offset"),                  # centre outside its lane
    ('offset = -1.0', "obstacles[0].offset"),                                          # only for parked cars
    ('[disturbance]\nprocess_noise_std = [0.1, 0.1, 0.0]', "disturbance.process_noise_std"),
    ('[disturbance]\nwheelbase_factor = 0.1', "disturbance.wheelbase_factor"),
    ('[disturbance]\ntyre_limit = -1.0', "disturbance.tyre_limit"),
    ('[family]\nranges = { "obstacles.0.s" = [50.0, 40.0] }', "family.ranges"),
    ('[family]\nranges = { "obstacles.3.s" = [40.0, 50.0] }', "family.ranges"),
    ('[family]\nranges = { "obstacles.0.behaviour" = [0.0, 1.0] }', "family.ranges"),
])
def test_bad_behaviours_and_tables_are_rejected_by_name(tmp_path, extra, field):
    with pytest.raises(ScenarioError, match=rf"field {re_escape(field)}"):
        scenarios.load(_write(tmp_path, VEHICLE.format(extra=extra)))


def test_bad_prediction_is_rejected(tmp_path):
    with pytest.raises(ScenarioError, match="field prediction"):
        scenarios.load(_write(tmp_path, 'prediction = "psychic"\n' + VEHICLE.format(extra="")))


def test_parked_speed_may_be_zero_or_absent(tmp_path):
    for extra in ('behaviour = "parked"', 'behaviour = "parked"\nspeed = 0.0'):
        sc = scenarios.load(_write(tmp_path, VEHICLE.format(extra=extra)))
        assert sc.vehicles[0].speed == 0.0


def test_an_oncoming_vehicle_keeps_the_collision_constraint_right(overtake):
    """The superellipse is symmetric under (l, w) -> (-l, -w): a heading turned by pi gives the
    same constraint, so an oncoming vehicle's heading (road + pi) changes nothing in it."""
    from scenarios.constraints import CollisionConstraint

    rng = np.random.default_rng(4)
    poses = rng.normal(size=(5, 2, 3)) * [10, 3, 0.3]
    turned = poses.copy()
    turned[..., 2] += np.pi
    axes = overtake._axes
    x = np.column_stack([rng.normal(size=(40, 2)) * 8, rng.normal(size=(40, 2))])
    u = np.zeros((40, 2))
    for t in range(5):
        np.testing.assert_allclose(CollisionConstraint(turned, axes)(x, u, t), CollisionConstraint(poses, axes)(x, u, t),
                                   atol=1e-12)


def test_obstacles_out_of_the_egos_reach_drop_out_of_the_collision_constraint(overtake):
    """`Scenario.within_reach`: no plan within the input bounds, rolled out on the plant (the
    kinematic bicycle: exact) or on the planners' NN model (within REACH_SLACK), comes closer
    to a left-out (step, vehicle) pair than its constraint reaches; a left-out pair is a
    constant, inactive output with zero gradient; the structure stays."""
    from scenarios.constraints import INACTIVE_FEATURE, CollisionConstraint

    rng = np.random.default_rng(7)
    H, M = 30, 6
    x0 = overtake.x0
    axes = np.tile(overtake._axes[:1], (M, 1))
    poses = np.zeros((H + 1, M, 3))
    poses[:, :, 0] = x0[0] + np.array([-60.0, -25.0, 12.0, 40.0, 1e3, 1e6])  # behind, ahead, far, absent
    poses[:, :, 1] = x0[1] + np.array([0.0, 3.5, 0.0, -3.5, 0.0, 1e6])
    flat_out = np.tile([overtake.u_max[0], 0.0], (H, 1))  # full acceleration, straight: the farthest reach
    flat_out.setflags(write=False)
    x = x0
    for t in range(H):
        x = overtake.plant_step(x, flat_out[t])
    poses[:, 1, :2] = x[:2]  # a vehicle standing where that plan ends: in reach at t = H, however far
    active = overtake.within_reach(x0, poses, axes)
    assert active[-1, 1]
    assert not active[0, 2] and active[1:, 2].all()  # 12 m ahead: out of reach at t = 0 only
    assert not active[:, 4].any() and not active[:, 5].any() and active[-1, 3] and not active[0, 3]
    # every plan within the bounds (bang-bang and random, on the plant) stays out of the left-out pairs' reach
    full, culled = CollisionConstraint(poses, axes), CollisionConstraint(poses, axes, active)
    for trial in range(200):
        if trial == 0:
            u = flat_out
        else:
            u = rng.uniform(overtake.u_min, overtake.u_max, size=(H, 2))
            if trial % 2:  # bang-bang in acceleration: the plans that get farthest
                u[:, 0] = rng.choice([overtake.u_min[0], overtake.u_max[0]], size=H)
        for step in (overtake.plant_step, overtake.model.step):
            x = x0
            for t in range(H):
                x = step(x, u[t])
                g = full(x, u[min(t + 1, H - 1)], t + 1)
                assert np.all(g[~active[t + 1]] < 0), (step, t)  # never violated where it was left out
    x = np.column_stack([rng.normal(size=(50, 2)) * 30 + x0[:2], rng.normal(size=(50, 2))])
    for t in range(H + 1):
        g, g_full = culled(x, np.zeros((50, 2)), t), full(x, np.zeros((50, 2)), t)
        on = active[t]
        np.testing.assert_allclose(g[:, on], g_full[:, on])  # the kept pairs are the full constraint's
        constant = -(INACTIVE_FEATURE ** 4 - 1) * axes[~on, 1] / 4
        np.testing.assert_allclose(g[:, ~on], np.broadcast_to(constant, g[:, ~on].shape))  # constants
    assert culled.structure_token() == full.structure_token()  # one built NLP for both
    problem = overtake.problem_at(0, x0)
    assert any(type(c).__name__ == "CollisionConstraint" for c in problem.constraints)
