"""Checks every registered planner must pass, whatever its algorithm."""
import dataclasses

import numpy as np
import pytest

import solvers
from conftest import FeatureBound, tracking_problem, untuned

PLANNERS = solvers.available()
SEEDED = [name for name in PLANNERS if solvers.stochastic(name)]
DETERMINISTIC = [name for name in PLANNERS if not solvers.stochastic(name)]


def _make(name):
    """The planner with its code defaults where tuning chose others: these checks are about
    the algorithm, on small problems far from the scenario it was tuned for."""
    options = untuned(name)
    if solvers.takes(name, "ensemble"):
        options["ensemble"] = 100
    return solvers.make(name, **options)


def wall(H, limit):
    """position <= limit at every step (a state-only constraint: not imposed at t = 0)."""
    return FeatureBound(H, nz=3, index=0, limit=limit, nx=2)


def _resolved(planner, problem, solves=10):
    """The plan after `solves` solves of one problem, each warm-started from the last
    (what a receding-horizon loop gives a sampling planner on a problem that holds still)."""
    planner.reset(0)
    p = problem
    for _ in range(solves):
        plan = planner.plan(p)
        p = dataclasses.replace(problem, warm_start=np.clip(plan.controls, problem.u_min, problem.u_max))
    return plan


@pytest.mark.parametrize("name", PLANNERS)
def test_respects_a_tight_obstacle_and_the_bounds(name):
    # the double integrator is drawn to 1 m; a wall where it stands binds every planner
    free = tracking_problem(H=20, box=2.0, input_weight=0.1)
    walled = dataclasses.replace(free, constraints=(wall(20, 0.0),))
    assert _resolved(_make(name), free).states[:, 0].max() > 0.03  # without the wall it goes past it
    plan = _resolved(_make(name), walled)
    raw = np.asarray(plan.info.get("raw_controls", plan.controls))
    assert np.all(np.abs(plan.controls) <= 2.0 + 1e-9)
    assert float(walled.violation(walled.rollout(plan.controls), plan.controls)) <= 0.01
    assert np.all(np.isfinite(raw))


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


@pytest.mark.parametrize("name", SEEDED)
def test_same_seed_same_plan_other_seed_other_plan(name, linear_problem):
    a, b, c = _make(name), _make(name), _make(name)
    a.reset(3)
    b.reset(3)
    c.reset(4)
    plan = a.plan(linear_problem).controls
    np.testing.assert_array_equal(plan, b.plan(linear_problem).controls)
    assert not np.array_equal(plan, c.plan(linear_problem).controls)


def test_the_deterministic_planners_are_those_without_random_numbers():
    assert set(DETERMINISTIC) == {"ipopt", "sqp_rti", "ieks"}
    for name in PLANNERS:  # the run's seed goes to `reset`; no planner takes it as an option
        assert not solvers.takes(name, "seed"), name


@pytest.mark.parametrize("name", DETERMINISTIC)
def test_a_deterministic_planner_gives_one_plan_for_every_seed(name, linear_problem):
    a, b = _make(name), _make(name)
    a.reset(3)
    b.reset(4)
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
