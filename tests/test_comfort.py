"""Comfort and actuator limits ([comfort]): the lateral-acceleration constraint, the rate
limits a `Problem` carries (u_prev, du_max), how the closed loop judges and falls back under
them. The planners' own treatment is tested in test_rate_*.py."""
import copy

import numpy as np
import pytest

import enkmp
import scenarios
import solvers
from enkmp import metrics
from enkmp.closed_loop import RATE_TOLERANCE, judge
from scenarios.constraints import LateralAccelerationConstraint
from solvers import Plan, Problem

COMFORT = {"lat_accel_max": 4.0, "steer_rate_max": 0.4, "jerk_max": 5.0}


def with_comfort(scenario, **comfort):
    config = copy.deepcopy(scenario.config)
    config["comfort"] = dict(COMFORT, **comfort)
    return type(scenario)(config)


@pytest.fixture(scope="module")
def comfy(overtake):
    return with_comfort(overtake)


def test_the_table_sets_per_step_rate_limits_and_a_constraint(overtake, comfy):
    assert overtake.du_max is None and overtake.lat_accel_max is None
    np.testing.assert_allclose(comfy.du_max, [5.0 * comfy.dt, 0.4 * comfy.dt])
    p = comfy.problem_at(0, comfy.x0, 20)
    np.testing.assert_array_equal(p.u_prev, [0.0, 0.0])  # the wheel straight before step 0
    np.testing.assert_allclose(p.du_max, comfy.du_max)
    assert any(isinstance(c, LateralAccelerationConstraint) for c in p.constraints)
    assert p.binding[0, -2:].all()  # it depends on delta: binding at t = 0 too
    # one rate free: inf there, and no limit for it
    only_steer = with_comfort(overtake, jerk_max=None)
    assert np.isinf(only_steer.du_max[0]) and only_steer.du_max[1] == pytest.approx(0.04)


@pytest.mark.parametrize("field, value", [("lat_accel_max", -1.0), ("steer_rate_max", 0.0), ("jerk_max", "fast"),
                                          ("speed_max", 3.0)])
def test_bad_comfort_fields_are_named(overtake, field, value):
    config = copy.deepcopy(overtake.config)
    config["comfort"] = {field: value}
    with pytest.raises(scenarios.ScenarioError, match=f"comfort.{field}"):
        scenarios.parse(config)


def test_lateral_acceleration_is_the_bicycles_v_times_yaw_rate(comfy):
    """The constraint's a_lat equals v psi' of the model it is declared for, in all three forms."""
    lf, lr = comfy.config["ego"]["lf"], comfy.config["ego"]["lr"]
    g = LateralAccelerationConstraint(10, lf, lr, 4.0)
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.normal(size=(11, 3)), rng.uniform(0, 30, 11)])
    u = np.column_stack([rng.normal(size=11), rng.uniform(-0.5, 0.5, 11)])
    yaw_rate = comfy.plant.derivative(x, u)[..., 2]
    a_lat = x[:, 3] * yaw_rate
    out = g(x, u, np.arange(11))
    np.testing.assert_allclose(out[:, 0], a_lat - 4.0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], -a_lat - 4.0, rtol=1e-12, atol=1e-12)
    import casadi
    import torch

    xs, us = casadi.SX.sym("x", 4), casadi.SX.sym("u", 2)
    f = casadi.Function("g", [xs, us], [g.casadi(xs, us, 3)])
    np.testing.assert_allclose(np.asarray(f(x[3], u[3])).ravel(), out[3], rtol=1e-12)
    np.testing.assert_allclose(g.torch(torch.tensor(x), torch.tensor(u), torch.arange(11)).numpy(), out, rtol=1e-12)


def test_rate_excess_links_t0_to_the_last_control(comfy):
    p = comfy.problem_at(0, comfy.x0, 5, u_prev=np.array([0.0, 0.2]))
    U = np.zeros((6, 2))
    U[:, 1] = 0.2
    assert p.rate_excess(U).max() <= 0  # holding the wheel breaks no limit
    U[0, 1] = 0.2 - 0.05  # 0.05 rad away from u_prev in one step: the limit is 0.04
    excess = p.rate_excess(U)
    assert excess[0, 1] == pytest.approx(0.01) and excess[1, 1] == pytest.approx(0.01)
    assert np.isneginf(Problem(**{**vars(p), "u_prev": None}).rate_excess(U)[0]).all()
    assert p.violation(p.rollout(U), U) >= 0.01 - 1e-12
    limited = solvers.limit_rates(p, np.tile([[9.0, -9.0]], (6, 1)))
    assert (np.abs(p.control_changes(limited)) <= p.du_max + 1e-12).all()
    np.testing.assert_allclose(limited[:, 1], [0.16, 0.12, 0.08, 0.04, 0.0, -0.04], atol=1e-15)
    np.testing.assert_allclose(limited[:, 0], np.minimum(0.5 * np.arange(1, 7), 3.0))


@pytest.mark.parametrize("du_max, why", [([0.1], "shape"), ([0.1, 0.0], "du_max\\[1\\] = 0.0"),
                                         ([np.nan, 0.1], "du_max\\[0\\] = nan")])
def test_bad_rate_limits_are_refused(comfy, du_max, why):
    p = comfy.problem_at(0, comfy.x0, 5)
    with pytest.raises(ValueError, match=f"Problem.du_max.*{why}"):
        Problem(**{**vars(p), "du_max": du_max})
    with pytest.raises(ValueError, match="Problem.u_prev"):
        Problem(**{**vars(p), "u_prev": [0.0]})


def test_a_last_control_outside_the_bounds_is_refused(comfy):
    """u_prev is an actuator's last control: outside the bounds, u_0 could not meet both its
    rate limit and the bounds, and the problem names the input and the value."""
    p = comfy.problem_at(0, comfy.x0, 5)
    at_edge = p.u_max.copy()
    assert np.array_equal(Problem(**{**vars(p), "u_prev": at_edge}).u_prev, at_edge)  # the bound itself is fine
    beyond = at_edge + np.array([0.0, 0.1])
    with pytest.raises(ValueError, match=r"Problem.u_prev: u_prev\[1\] = 0.6 outside the bounds \[-0.5, 0.5\]"):
        Problem(**{**vars(p), "u_prev": beyond})


def test_the_judge_holds_rates_within_their_tolerance(comfy):
    p = comfy.problem_at(0, comfy.x0, 5, u_prev=np.array([0.0, 0.0]))
    U = np.zeros((6, 2))
    U[0, 1] = 0.04 * (1 + RATE_TOLERANCE / 2)  # within the tolerance
    assert judge(p, U)[3] is None
    U[0, 1] = 0.04 * (1 + 2 * RATE_TOLERANCE)
    why = judge(p, U)[3]
    assert why is not None and "rate limit" in why and "t = 0" in why


class Swerve:
    """Steers hard at once: a plan the road allows and the steering rate does not."""

    name = "swerve"

    def reset(self, seed):
        pass

    def plan(self, problem):
        controls = np.zeros((problem.horizon + 1, 2))
        controls[0, 1], controls[1, 1] = 0.06, -0.06  # a flick: 0.06 rad in one step, 0.12 in the next
        return Plan.from_controls(problem, controls)


def test_the_closed_loop_rejects_rate_breaking_plans_and_brakes_within_the_rates(overtake, comfy):
    ep = enkmp.closed_loop(overtake, Swerve(), steps=4)  # no rate limit: the plan is applied
    assert not ep.failed.any()
    ep = enkmp.closed_loop(comfy, Swerve(), steps=4)
    assert ep.failed.all() and "rate limit" in ep.status[0]
    changes = np.diff(np.vstack([comfy.u_initial, ep.controls]), axis=0)
    assert (np.abs(changes[:, 1]) <= comfy.du_max[1] + 1e-12).all()  # the wheel within the steering rate
    assert ep.controls[0, 0] == comfy.u_min[0]  # an emergency brake: comfort's jerk limit gives way


class Never:
    """Every plan fails: the episode is the fallback's alone."""

    name = "never"

    def reset(self, seed):
        pass

    def plan(self, problem):
        raise RuntimeError("no plan")


def test_the_fallback_stops_the_car_and_never_reverses_it(comfy):
    ep = enkmp.closed_loop(comfy, Never(), steps=40)
    assert ep.failed.all()
    assert ep.states[:, 3].min() >= 0.0 and ep.states[-1, 3] == pytest.approx(0.0, abs=1e-9)
    changes = np.diff(np.vstack([comfy.u_initial, ep.controls]), axis=0)
    assert (np.abs(changes[:, 1]) <= comfy.du_max[1] + 1e-12).all()


def test_fallback_returns_the_wheel_to_straight_no_faster_than_the_rate(comfy):
    u = comfy.fallback(comfy.x0, np.array([2.0, 0.3]))
    assert u[1] == pytest.approx(0.3 - 0.04) and u[0] == comfy.u_min[0]  # brakes at once, even from +2
    assert comfy.fallback(comfy.x0, np.array([-4.0, 0.01]))[1] == 0.0


def test_the_metric_measures_what_the_constraint_bounds(comfy):
    """Driven at a constant steering angle, the plant's lateral acceleration (the metric, by
    finite differences of its states) matches the constraint's value to O(dt)."""
    x, delta = np.array(comfy.x0, dtype=float), 0.02
    states = [x]
    for _ in range(30):
        x = comfy.plant_step(x, np.array([0.0, delta]))
        states.append(x)
    states = np.array(states)
    lat = metrics.kinematics(states, comfy.dt)["lat_accel"]
    lf, lr = comfy.config["ego"]["lf"], comfy.config["ego"]["lr"]
    g = LateralAccelerationConstraint(0, lf, lr, 0.0)
    predicted = g(states[:-1], np.array([0.0, delta]), 0)[:, 0]
    np.testing.assert_allclose(lat, predicted, rtol=2e-3)
