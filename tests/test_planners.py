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


# Algorithm 1 at its tuned settings (N = 100, seed 1) has 9 of 40 plans rejected here, for
# predicted violations of the soft lateral-acceleration and road barriers (its rates are
# projected like the sampling planners'). The particle smoother at its code defaults (its
# tuned settings since a7af032) has 4 rejected (9 with the previous record), stops and backs
# the car (-4.8 m/s) and applies an acceleration step of 5 m/s^2, past the jerk limit.
# Issue 23. strict: the test fails the day they pass, so this must go.
COMFORT_FAILS = {"enks": "9 of 40 plans rejected: the soft barriers leave predicted violations (issue 23)",
                 "particle": "it stops and backs the car, with an applied acceleration step of 5 m/s^2"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(reason=COMFORT_FAILS[n], strict=True))
                                  if n in COMFORT_FAILS else n for n in PLANNERS])
def test_every_planner_drives_the_lane_change_within_the_comfort_limits(name, overtake):
    """The paper's overtake with [comfort] limits: from step 0 the reference is in the passing
    lane (the slow car is 40 m ahead), so the steering rate and the jerk limit bind at once.
    Every planner's plans must be applied (the closed loop rejects a plan that breaks a rate
    by more than RATE_TOLERANCE, or the lateral acceleration), not replaced by the fallback,
    and the car it drives must keep the limits."""
    import copy

    import enkmp
    from enkmp import metrics

    config = copy.deepcopy(overtake.config)
    config["comfort"] = {"lat_accel_max": 4.0, "steer_rate_max": 0.4, "jerk_max": 4.0}
    comfy = type(overtake)(config)
    options = {"ensemble": 100} if solvers.takes(name, "ensemble") else {}
    ep = enkmp.closed_loop(comfy, solvers.make(name, horizon=20, **options), steps=40, horizon=20, seed=1)
    rate_failures = [s for s in ep.status if "rate limit" in s]
    assert len(rate_failures) <= 2, rate_failures  # at most a stray step of soft-barrier rounding
    assert ep.failed.sum() <= 4, [s for s in ep.status if s.startswith("failed")]
    changes = np.abs(np.diff(np.vstack([comfy.u_initial, ep.controls]), axis=0))
    assert (changes <= comfy.du_max * (1 + 0.05) + 1e-12).all()
    assert changes[:, 1].max() > 0.5 * comfy.du_max[1]  # the steering rate was needed
    kin = metrics.kinematics(ep.states, comfy.dt)
    assert np.abs(kin["lat_accel"]).max() <= 4.0 * 1.05
