"""Checks every registered planner must pass, whatever its algorithm."""
import numpy as np
import pytest

import solvers

PLANNERS = solvers.available()


def _make(name):
    return solvers.make(name, ensemble=100) if "ensemble" in _options(name) else solvers.make(name)


def _options(name):
    import inspect

    return inspect.signature(solvers._resolve(name)).parameters


@pytest.mark.parametrize("name", PLANNERS)
def test_plan_shapes_and_bounds(name, linear_problem):
    planner = _make(name)
    planner.reset(0)
    plan = planner.plan(linear_problem)
    H = linear_problem.horizon
    assert plan.controls.shape == (H + 1, 1) and plan.states.shape == (H + 1, 2) and plan.u.shape == (1,)
    assert np.all(plan.controls >= linear_problem.u_min - 1e-9) and np.all(plan.controls <= linear_problem.u_max + 1e-9)
    np.testing.assert_allclose(plan.states, linear_problem.rollout(plan.controls), atol=1e-9)
    assert plan.cost == pytest.approx(float(linear_problem.cost(plan.states, plan.controls)))
    assert isinstance(plan.status, str)


@pytest.mark.parametrize("name", PLANNERS)
def test_same_seed_same_plan(name, linear_problem):
    a, b = _make(name), _make(name)
    a.reset(3)
    b.reset(3)
    np.testing.assert_array_equal(a.plan(linear_problem).controls, b.plan(linear_problem).controls)


@pytest.mark.parametrize("name", PLANNERS)
def test_beats_the_naive_plan(name, linear_problem):
    planner = _make(name)
    planner.reset(0)
    plan = planner.plan(linear_problem)
    zero = np.zeros((linear_problem.horizon + 1, 1))
    naive = float(linear_problem.cost(linear_problem.rollout(zero), zero))
    assert plan.cost < naive


@pytest.mark.parametrize("name", PLANNERS)
def test_plans_on_overtake(name, overtake):
    planner = _make(name)
    planner.reset(0)
    problem = overtake.problem_at(0, overtake.x0)
    plan = planner.plan(problem)
    assert np.all(np.isfinite(plan.controls)) and plan.controls.shape == (problem.horizon + 1, 2)
    assert np.all(plan.controls >= problem.u_min - 1e-9) and np.all(plan.controls <= problem.u_max + 1e-9)
