"""Driving metrics against hand-computed values on short synthetic trajectories."""
import numpy as np
import pytest

import scenarios
from enkmp.closed_loop import Episode
from enkmp.metrics import (COMFORT, comfort_metrics, driving_metrics, kinematics, min_rear_time_to_collision,
                           min_time_to_collision, summarize)

DT = 0.1


def _straight(obstacles=""):
    text = f"""name = "straight"
steps = 20
[road]
segments = [[1000.0, 0.0]]
[ego]
reference_speed = 10.0
{obstacles}"""
    return scenarios.Scenario(scenarios.parse(__import__("tomllib").loads(text)))


def _states(v, psi=None, x0=0.0, y=-1.85):
    """States along the x axis (the straight road's direction) with speeds v (T+1,)."""
    v = np.asarray(v, dtype=float)
    x = x0 + np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * DT)])
    psi = np.zeros_like(v) if psi is None else np.asarray(psi, dtype=float)
    return np.column_stack([x, np.full_like(v, y), psi, v])


def test_longitudinal_acceleration_and_jerk_by_hand():
    # v: 10, 10.1, 10.3, 10.3 -> a = 1, 2, 0 m/s^2 -> jerk = 10, -20 m/s^3
    kin = kinematics(_states([10.0, 10.1, 10.3, 10.3]), DT)
    np.testing.assert_allclose(kin["lon_accel"], [1.0, 2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(kin["lon_jerk"], [10.0, -20.0], atol=1e-9)
    m = comfort_metrics(_states([10.0, 10.1, 10.3, 10.3]), DT)
    assert m["max_abs_lon_jerk"] == pytest.approx(20.0)
    # intervals 1 (jerk 10 > 4.13) and 2 (jerk -20) break the bounds; interval 0 (a = 1) does not
    assert m["uncomfortable_steps"] == 2
    # a = 1 then 1.5 m/s^2: a longitudinal jerk of 5 m/s^3 breaks 4.13 although the jerk magnitude is inside 8.37
    m = comfort_metrics(_states([10.0, 10.1, 10.25]), DT)
    assert m["max_abs_lon_jerk"] == pytest.approx(5.0) and m["uncomfortable_steps"] == 1


def test_lateral_acceleration_is_speed_times_yaw_rate():
    # at 10 m/s turning 0.02 rad per step: yaw rate 0.2 rad/s, a_lat = 2 m/s^2 (inside 4.89)
    psi = 0.02 * np.arange(6)
    m = comfort_metrics(_states(np.full(6, 10.0), psi), DT)
    assert m["max_abs_lat_accel"] == pytest.approx(2.0)
    assert m["uncomfortable_steps"] == 0 and m["max_abs_lon_jerk"] == pytest.approx(0.0)
    # 0.06 rad per step: 0.6 rad/s, a_lat = 6 m/s^2 > 4.89 on all five intervals; the heading wraps through pi
    psi = np.pi - 0.12 + 0.06 * np.arange(6)
    psi = (psi + np.pi) % (2 * np.pi) - np.pi
    m = comfort_metrics(_states(np.full(6, 10.0), psi), DT)
    assert m["max_abs_lat_accel"] == pytest.approx(6.0) and m["uncomfortable_steps"] == 5


@pytest.mark.parametrize("v, bad", [
    ([10.0, 10.0 + 0.1 * COMFORT["max_lon_accel"] * 1.01, None], 2),          # just above +2.40 m/s^2, twice
    ([10.0, 10.0 + 0.1 * COMFORT["max_lon_accel"] * 0.99, None], 0),          # just inside
    ([10.0, 10.0 + 0.1 * COMFORT["min_lon_accel"] * 1.01, None], 2),          # just below -4.05 m/s^2, twice
])
def test_acceleration_bounds_are_nuplans(v, bad):
    v[2] = v[1] + (v[1] - v[0])  # the same acceleration again: no jerk
    assert comfort_metrics(_states(v), DT)["uncomfortable_steps"] == bad


def test_yaw_rate_bound():
    # at 1 m/s (a_lat small) a yaw rate of 1.0 rad/s > 0.95 breaks the bound; 0.9 does not
    for rate, bad in ((1.0, 3), (0.9, 0)):
        psi = rate * DT * np.arange(4)
        assert comfort_metrics(_states(np.ones(4), psi), DT)["uncomfortable_steps"] == bad


def test_progress_along_the_road():
    sc = _straight()
    states = _states(np.full(11, 8.0))  # 10 steps at 8 m/s: 8 m of road
    m = driving_metrics(states, sc)
    assert m["progress_m"] == pytest.approx(8.0)
    assert m["progress_ratio"] == pytest.approx(8.0 / (10.0 * 10 * DT))
    assert m["min_ttc_s"] is None  # no vehicles


def test_time_to_collision_with_the_vehicle_ahead_in_the_lane():
    # ego from x = 0 at 10 m/s; a vehicle 30 m ahead at 5 m/s, same lane, both 4.5 m long:
    # bumper gap at step k: 30 + 0.5 k - 1.0 k - 4.5 = 25.5 - 0.5 k, closing 5 m/s -> TTC 5.1 - 0.1 k
    sc = _straight("[[obstacles]]\ns = 30.0\nlane = 0\nspeed = 5.0\n")
    states = _states(np.full(11, 10.0))
    assert min_time_to_collision(states, sc) == pytest.approx((25.5 - 0.5 * 10) / 5.0)
    # slower ego: never closing
    assert min_time_to_collision(_states(np.full(11, 4.0)), sc) is None
    # a vehicle in the other lane is not ahead in the ego's lane
    other = _straight("[[obstacles]]\ns = 30.0\nlane = 1\nspeed = 5.0\n")
    assert min_time_to_collision(states, other) is None
    # an oncoming vehicle in the ego's lane closes at the sum of the speeds
    head_on = _straight('[[obstacles]]\ns = 60.0\nlane = 0\nspeed = 5.0\nbehaviour = "oncoming"\n')
    assert min_time_to_collision(states, head_on) == pytest.approx((55.5 - 1.5 * 10) / 15.0)
    # only the nearest vehicle ahead counts: a far, fast-closing parked car behind a near one does not
    two = _straight("[[obstacles]]\ns = 30.0\nlane = 0\nspeed = 9.0\n"
                    '[[obstacles]]\ns = 60.0\nlane = 0\nbehaviour = "parked"\n')
    assert min_time_to_collision(states, two) == pytest.approx((25.5 - 0.1 * 10) / 1.0)


def test_rear_time_to_collision_with_the_vehicle_behind_in_the_lane():
    # ego from x = 30 at 10 m/s; a vehicle at s = 0 at 15 m/s behind it in its lane, both 4.5 m long:
    # bumper gap at step k: 30 + 1.0 k - 1.5 k - 4.5 = 25.5 - 0.5 k, closing 5 m/s -> TTC 5.1 - 0.1 k
    sc = _straight("[[obstacles]]\ns = 0.0\nlane = 0\nspeed = 15.0\n")
    states = _states(np.full(11, 10.0), x0=30.0)
    assert min_rear_time_to_collision(states, sc) == pytest.approx((25.5 - 0.5 * 10) / 5.0)
    assert min_time_to_collision(states, sc) is None  # it is behind, not ahead
    # a slower vehicle behind never closes; one behind in the other lane is not in the ego's lane
    assert min_rear_time_to_collision(states, _straight("[[obstacles]]\ns = 0.0\nlane = 0\nspeed = 8.0\n")) is None
    assert min_rear_time_to_collision(states, _straight("[[obstacles]]\ns = 0.0\nlane = 1\nspeed = 15.0\n")) is None
    # only the nearest vehicle behind counts: a far, faster one behind a near, slower one does not
    two = _straight("[[obstacles]]\ns = 40.0\nlane = 0\nspeed = 11.0\n[[obstacles]]\ns = 0.0\nlane = 0\nspeed = 30.0\n")
    ahead_of_both = _states(np.full(11, 10.0), x0=60.0)  # gap to the near one 15.5 - 0.1 k, closing 1 m/s
    assert min_rear_time_to_collision(ahead_of_both, two) == pytest.approx((15.5 - 0.1 * 10) / 1.0)
    m = driving_metrics(states, sc)
    assert m["min_rear_ttc_s"] == pytest.approx(4.1) and m["traffic_max_decel"] == 0.0  # scripted: nobody brakes


def _episode(states, gaps, failed=None, controls=None):
    T = len(states) - 1
    controls = np.zeros((T, 2)) if controls is None else controls
    return Episode(scenario="s", planner="p", horizon=5, seed=0, d_min=1.0, states=states, controls=controls,
                   references=np.zeros((T, 4)), stage_cost=np.ones(T), planned_cost=np.ones(T),
                   plan_violation=np.zeros(T), solve_time=np.full(T, 0.01), status=("ok",) * T,
                   obstacle_gap=gaps, road_excess=np.zeros(T + 1),
                   failed=np.zeros(T, bool) if failed is None else failed, fallback=("",) * T, plan_info=({},) * T)


def test_summarize_adds_the_driving_metrics_with_the_scenario():
    sc = _straight("[[obstacles]]\ns = 30.0\nlane = 0\nspeed = 5.0\n")
    states = _states(np.full(11, 10.0))
    ep = _episode(states, np.full((11, 1), 5.0))
    plain = summarize(ep)
    assert "progress_m" not in plain and plain["success"] == 1 and plain["total_cost"] == 10.0
    full = summarize(ep, sc)
    assert full["progress_m"] == pytest.approx(10.0) and full["min_ttc_s"] == pytest.approx(4.1)
    assert full["uncomfortable_steps"] == 0 and full["max_abs_lat_accel"] == 0.0
    for key in ("progress_m", "progress_ratio", "min_ttc_s", "max_abs_lon_jerk", "max_abs_lat_accel"):
        assert type(full[key]) is float, key
    assert type(full["uncomfortable_steps"]) is int and type(full["success"]) is int
    # a margin violation (closer than d_min) or a failure is not a success
    assert summarize(_episode(states, np.full((11, 1), 0.5)))["success"] == 0
    failed = np.zeros(10, bool)
    failed[3] = True
    assert summarize(_episode(states, np.full((11, 1), 5.0), failed))["success"] == 0


def test_control_smoothness_by_hand():
    states = _states(np.full(5, 10.0))
    controls = np.array([[0.0, 0.1], [1.0, -0.1], [1.0, 0.2], [0.5, 0.2]])
    m = summarize(_episode(states, np.full((5, 1), 5.0), controls=controls))
    # |du| for a: 1, 0, 0.5; for delta: 0.2, 0.3, 0
    assert m["mean_abs_du_0"] == pytest.approx(0.5) and m["mean_abs_du_1"] == pytest.approx(0.5 / 3)
