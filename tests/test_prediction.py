"""What the planner is told about the other vehicles: the lane-constant-velocity prediction
against the truth and against the straight-line constant-velocity one (`scenarios.traffic`)."""
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import scenarios
from scenarios import ScenarioError

H = 40


def _with(name, prediction):
    sc = scenarios.load(name)
    return scenarios.Scenario(scenarios.parse(dict(sc.config, prediction=prediction)))


def _lateral(sc, states):
    """(T, M) lateral offsets of predicted [px, py, ...] states from the road's centre line."""
    return sc.road.project(states[..., :2])[1]


def test_lane_keep_on_a_curve_is_predicted_exactly_and_the_straight_line_leaves_the_lane():
    exact, lane, cv = (_with("s_bend", p) for p in ("exact", "lane_constant_velocity", "constant_velocity"))
    k = 60  # every vehicle is on the first bend (R = 120 m from s = 60 m) for the whole horizon
    s_now = exact.obstacle_arc(k)
    assert np.all((s_now > 60) & (s_now + 8 * H * exact.dt < 180))
    assert all(v.behaviour == "lane_keep" for v in exact.vehicles)
    truth = exact.obstacles_at(k + np.arange(H + 1))
    np.testing.assert_allclose(lane.predicted_obstacles(k, H), truth, rtol=0, atol=1e-9)
    n_lane = exact.road.lane_offset(0)
    np.testing.assert_allclose(_lateral(lane, lane.predicted_obstacles(k, H)), n_lane, atol=1e-9)
    # the straight line along today's heading departs from the arc: about L^2 / (2 R) across
    off = np.abs(_lateral(cv, cv.predicted_obstacles(k, H)) - n_lane)  # (H+1, M)
    assert np.all(off[0] < 1e-9) and np.all(np.diff(off, axis=0) > 0) and np.all(off[-1] > 2.0)


def test_every_consumer_sees_the_same_lane_prediction():
    """Reference module and collision constraint under lane_constant_velocity are those under
    exact where the two predictions agree (lane-keeping traffic), and the road coordinates
    the reference reads are the predicted poses' own."""
    exact, lane = _with("s_bend", "exact"), _with("s_bend", "lane_constant_velocity")
    k = 60
    s, n, ds = lane._predicted_road(k, H)
    s_true, n_true, ds_true = exact._predicted_road(k, H)
    np.testing.assert_allclose(s, s_true, atol=1e-9)
    np.testing.assert_allclose(n, n_true, atol=1e-9)
    np.testing.assert_allclose(ds, ds_true, atol=1e-12)
    s_back, n_back = lane.road.project(lane.predicted_obstacles(k, H)[..., :2])
    np.testing.assert_allclose(s_back, s, atol=1e-6)
    np.testing.assert_allclose(n_back, n, atol=1e-6)
    x = exact.obstacles_at(k)[0] + np.array([-15.0, 0.0, 0.0, 5.0])  # behind the first vehicle
    a, b = exact.problem_at(k, x, horizon=H), lane.problem_at(k, x, horizon=H)
    np.testing.assert_allclose(b.reference, a.reference, atol=1e-9)
    rng = np.random.default_rng(3)
    xs = np.column_stack([x[:2] + rng.normal(size=(50, 2)) * 10, rng.normal(size=(50, 2))])
    us = np.zeros((50, 2))
    for t in (0, H // 2, H):
        np.testing.assert_allclose(b.constraints[0](xs, us, t), a.constraints[0](xs, us, t), atol=1e-9)


def test_an_oncoming_vehicle_is_predicted_towards_decreasing_arc_length():
    lane = _with("oncoming", "lane_constant_velocity")
    i = next(j for j, v in enumerate(lane.vehicles) if v.behaviour == "oncoming")
    v = lane.vehicles[i]
    k = 0
    told = lane.predicted_obstacles(k, H)[:, i]
    s, n = lane.road.project(told[:, :2])
    np.testing.assert_allclose(np.diff(s), -v.speed * lane.dt, atol=1e-9)
    np.testing.assert_allclose(n, lane.road.lane_offset(v.lane), atol=1e-9)
    _, th, kappa = lane.road.frame(s)
    assert np.any(kappa != 0)  # on a bend, where the heading turns with the road
    np.testing.assert_allclose(np.angle(np.exp(1j * (told[:, 2] - th - np.pi))), 0.0, atol=1e-9)
    np.testing.assert_allclose(told, lane.obstacles_at(k + np.arange(H + 1))[:, i], atol=1e-9)  # oncoming is lane-constant
    assert lane._predicted_road(k, H)[2][i] == -v.speed


def test_a_vehicle_in_mid_lane_change_keeps_its_current_lateral_offset():
    lane = _with("cut_in", "lane_constant_velocity")
    v = lane.vehicles[0]
    assert v.behaviour == "lane_change"
    k = round(v.start_time / lane.dt) + 15  # the change is under way
    s_now, n_now, ds_now, dn_now = (a[0] for a in lane.traffic.road_coordinates(k))
    lanes = sorted(lane.road.lane_offset([v.lane, v.target_lane]))
    assert lanes[0] + 0.5 < n_now < lanes[1] - 0.5 and abs(dn_now) > 0.1
    told = lane.predicted_obstacles(k, H)[:, 0]
    s, n = lane.road.project(told[:, :2])
    np.testing.assert_allclose(n, n_now, atol=1e-9)
    np.testing.assert_allclose(s, s_now + ds_now * lane.dt * np.arange(H + 1), atol=1e-9)
    _, th, kappa = lane.road.frame(s)
    np.testing.assert_allclose(told[:, 2], th, atol=1e-12)  # along the road, not across it
    np.testing.assert_allclose(told[:, 3], (1 - kappa * n) * ds_now, atol=1e-12)
    truth = lane.obstacles_at(k + np.arange(H + 1))[:, 0]
    assert abs(_lateral(lane, truth)[-1] - n_now) > 1.0  # the truth finishes the change; the prediction does not


def test_the_scenario_file_names_the_prediction_and_an_unknown_one_is_refused(tmp_path):
    text = Path(str(resources.files("scenarios") / "data" / "s_bend.toml")).read_text()
    path = tmp_path / "s.toml"
    path.write_text('prediction = "lane_constant_velocity"\n' + text)
    assert scenarios.load(path).prediction == "lane_constant_velocity"
    path.write_text('prediction = "lane_constant_speed"\n' + text)
    with pytest.raises(ScenarioError, match="field prediction.*'lane_constant_velocity'"):
        scenarios.load(path)
    with pytest.raises(ValueError, match="prediction = 'psychic'"):
        scenarios.load("s_bend").traffic.predicted_states(0, np.arange(3), "psychic")


def test_a_commonroad_import_refuses_the_lane_prediction(tmp_path):
    """A CommonRoad file's obstacles follow recorded tracks, not the fitted road's lanes."""
    pytest.importorskip("commonroad", reason="needs the commonroad extra: pip install -e '.[commonroad]'")
    from scenarios import commonroad as crio

    sc = _with("overtake", "lane_constant_velocity")
    path = tmp_path / "overtake.xml"
    crio.write_commonroad(sc, path, steps=60)
    crio.write_sidecar(sc, path, steps=60)
    with pytest.raises(ScenarioError, match="field prediction = 'lane_constant_velocity'"):
        scenarios.load(str(path))
    crio.sidecar_of(path).write_text(crio.sidecar_of(path).read_text().replace("lane_constant_velocity", "exact"))
    back = scenarios.load(str(path))
    with pytest.raises(ValueError, match="prediction = 'lane_constant_velocity'"):
        back.traffic.predicted_states(0, np.arange(3), "lane_constant_velocity")
