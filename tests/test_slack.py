"""L1-slacked (exact-penalty) constraints of the gradient planners (`slack` of ipopt and sqp_rti):
the least violation where the hard problem is infeasible, the hard plan where it is feasible."""
import dataclasses

import numpy as np
import pytest

import solvers
from conftest import FeatureBound, tracking_problem
from enkmp.sweep import RunSpec

from test_ipopt_mppi import ReachAtTheEnd as Reach  # x_0 >= target at t = H  # noqa: E402

WEIGHT = 1e4  # the suggested weight (docs/planners.md)
PLANNERS = [("ipopt", {"build": "sx"}), ("ipopt", {"build": "mx"}), ("ipopt", {"build": "codegen"}), ("sqp_rti", {})]
IDS = ["ipopt-sx", "ipopt-mx", "ipopt-codegen", "sqp_rti"]


def _unreachable(H=20, target=5.0, cap=0.8):
    """A double integrator at rest, the reference at the start (the cost pulls back), inputs in
    [-1, 1] and the constraint u_t <= cap at every t, asked to be at `target` m at t = H:
    about 1.6 m is reachable, so no control sequence is feasible."""
    p = tracking_problem(H=H, box=1.0, input_weight=0.01)
    return dataclasses.replace(p, reference=np.zeros_like(p.reference),
                               constraints=(Reach(H, target), FeatureBound(H, 3, 2, cap, nx=2)))


def _least_violation(p, target=5.0, cap=0.8):
    """The least total violation sum_t,j max(g, 0) over the control box, by an LP (scipy's
    HiGHS): x_H = c' u for the linear model from rest, variables (u, s_reach, s_cap)."""
    from scipy.optimize import linprog

    H = p.horizon
    c = np.array([p.rollout(np.eye(H + 1)[t][:, None])[-1, 0] for t in range(H + 1)])  # dx_H / du_t
    n = H + 1
    # target - c'u <= s_reach;  u_t - cap <= s_cap,t
    A = np.zeros((1 + n, 2 * n + 1))
    A[0, :n], A[0, n] = -c, -1.0
    A[1:, :n], A[1:, n + 1:] = np.eye(n), -np.eye(n)
    b = np.concatenate([[-target], np.full(n, cap)])
    bounds = [(-1.0, 1.0)] * n + [(0, None)] * (n + 1)
    lp = linprog(np.concatenate([np.zeros(n), np.ones(n + 1)]), A_ub=A, b_ub=b, bounds=bounds, method="highs")
    assert lp.status == 0
    return lp.fun


def _total_violation(p, plan):
    g = p.constraint_values(plan.states, plan.controls)
    return float(np.where(p.binding, np.maximum(g, 0.0), 0.0).sum())


@pytest.fixture
def private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ENKMP_CACHE", str(tmp_path))  # the codegen build compiles into a private cache


@pytest.mark.parametrize("name, options", PLANNERS, ids=IDS)
def test_slack_gives_the_least_violation_where_the_hard_problem_is_infeasible(name, options, private_cache):
    p = _unreachable()
    least = _least_violation(p)
    reachable = p.rollout(np.full((21, 1), 0.8))[-1, 0]
    assert least == pytest.approx(5.0 - reachable, abs=1e-9) and least > 3.0  # the cap binds, the reach is short
    hard = solvers.make(name, **options).plan(p)
    assert hard.status != "ok", hard.status
    plan = solvers.make(name, slack=WEIGHT, **options).plan(p)
    assert plan.status == "ok", plan.status
    tol = 1e-6 if name == "ipopt" else 1e-4
    assert _total_violation(p, plan) == pytest.approx(least, abs=tol)
    assert p.violation(plan.states, plan.controls) == pytest.approx(least, abs=tol)  # one positive slack: its max
    assert plan.info["max_slack"] == pytest.approx(least, abs=tol)
    np.testing.assert_allclose(plan.controls[:-1, 0], 0.8, atol=10 * tol)  # at the cap, never past it
    # a weight far below the cost's pull gives up on the constraint: the weight is what decides
    weak = solvers.make(name, slack=1e-3, **options).plan(p)
    assert weak.status == "ok" and p.violation(weak.states, weak.controls) > least + 1.0


def test_ipopt_starts_the_slacks_at_the_violation_of_the_initial_point():
    p = dataclasses.replace(_unreachable(), warm_start=np.full((21, 1), 0.9))  # past the cap, short of the target
    planner = solvers.make("ipopt", slack=WEIGHT, build="mx")
    key, nlp = planner._nlp(p)
    x0 = planner.start(p, key, nlp)["x0"]
    states, controls = nlp.shooting.unpack(x0[:nlp.n_w])
    g = p.constraint_values(states, controls)  # (H+1, 2): the reach, the cap
    expected = np.where(p.binding, np.maximum(g, 0.0), 0.0)
    assert expected[-1, 0] > 3.0 and expected[:, 1].min() == pytest.approx(0.1)
    sigma = x0[nlp.n_w:]  # the NLP's slack variables are the penalties w s, in the rows' layout
    np.testing.assert_allclose(sigma[:21], WEIGHT * expected[:, 0], rtol=1e-12)
    np.testing.assert_allclose(sigma[21:], WEIGHT * expected[:, 1], rtol=1e-12)


def _capped(H=20):
    """The LQ tracking problem of conftest with the speed capped at 0.4 m/s: feasible, the cap
    binding over most of the horizon. (A cap on the position, which holds it at the cap from
    some step on, is degenerate enough that OSQP does not meet 1e-7 in 20,000 iterations,
    hard or slacked.)"""
    return dataclasses.replace(tracking_problem(H=H, box=2.0, input_weight=0.01),
                               constraints=(FeatureBound(H, 3, 1, 0.4, nx=2),))


def _next(p, plan):
    return dataclasses.replace(p, x0=plan.states[1], warm_start=solvers.shift(plan.controls))


@pytest.mark.parametrize("name, options", [("ipopt", {"build": "mx", "tol": 1e-10}),
                                           ("sqp_rti", {"eps_abs": 1e-7, "eps_rel": 1e-7, "qp_max_iter": 100_000})],
                         ids=["ipopt", "sqp_rti"])
def test_slack_above_the_largest_multiplier_is_the_hard_plan(name, options):
    p0 = _capped()
    hard = solvers.make(name, **options)
    plans = [hard.plan(p0)]
    if name == "ipopt":
        _, nlp = hard._nlp(p0)
        multipliers = hard._last[4][nlp.shooting.n_eq:]
    else:
        _, qp = hard._qp(p0)
        multipliers = hard._last[3][qp.shooting.n_eq:qp.shooting.n_eq + qp.shooting.n_ineq]
    largest = np.abs(multipliers).max()
    assert plans[0].status == "ok" and largest > 0.1  # the cap binds
    plans.append(hard.plan(_next(p0, plans[0])))  # a warm step, from the shifted solution and multipliers
    tol = 1e-6 if name == "ipopt" else 1e-4
    for weight in (2 * largest, WEIGHT):
        slacked = solvers.make(name, slack=weight, **options)
        first = slacked.plan(p0)
        second = slacked.plan(_next(p0, first))
        assert not second.info["cold_start"]
        for plan, reference in zip((first, second), plans):
            assert plan.status == "ok", plan.status
            np.testing.assert_allclose(plan.controls, reference.controls, atol=tol)
            assert plan.info["max_slack"] < tol
    # below the largest multiplier the penalty is not exact: the plan buys cost with violation
    soft = solvers.make(name, slack=0.5 * largest, **options).plan(p0)
    assert soft.status == "ok" and soft.info["max_slack"] > 1e-3
    assert p0.violation(soft.states, soft.controls) == pytest.approx(soft.info["max_slack"], abs=tol)


def _following(sc, gap=20.0, H=20):
    """`overtake` at step 40 with the ego `gap` m behind the first slow vehicle in its lane at
    the reference speed, and a reference that drives on in that lane at that speed: the
    collision constraint binds (the plan slows and edges aside)."""
    k = 40
    s = sc.obstacle_arc(k)[0] - gap
    point, heading = sc.road.point(s, sc.road.lane_offset(0))
    p = sc.problem_at(k, np.array([point[0], point[1], heading, sc.reference_speed]), horizon=H)
    reference = p.reference.copy()
    for t in range(H + 1):
        reference[t, :2], reference[t, 2] = sc.road.point(s + sc.reference_speed * sc.dt * t, sc.road.lane_offset(0))
    return dataclasses.replace(p, reference=reference)


@pytest.mark.parametrize("name", ["ipopt", "sqp_rti"])
def test_slack_is_the_hard_plan_on_a_scenario_step_with_an_active_constraint(name, overtake):
    p = _following(overtake)
    options = {"build": "mx"} if name == "ipopt" else {}
    hard = solvers.make(name, **options)
    reference = hard.plan(p)
    assert reference.status == "ok"
    if name == "ipopt":
        _, nlp = hard._nlp(p)
        assert np.abs(hard._last[4][nlp.shooting.n_eq:]).max() > 1.0  # a constraint binds
    plan = solvers.make(name, slack=WEIGHT, **options).plan(p)
    assert plan.status == "ok"
    np.testing.assert_allclose(plan.controls, reference.controls, atol=1e-4)
    assert plan.info["max_slack"] < 1e-6 and p.violation(plan.states, plan.controls) < 1e-6


@pytest.mark.parametrize("name", ["ipopt", "sqp_rti"])
def test_slack_option(name, overtake):
    for value in (-1.0, -1e-12, np.nan, np.inf, "1e4", True):
        with pytest.raises(ValueError, match=f"{name}: slack must be a finite number >= 0, got"):
            solvers.make(name, slack=value)
    assert solvers.make(name, slack=0).name == solvers.make(name, slack=0.0).name == solvers.make(name).name == name
    assert solvers.make(name, slack=10000).name == solvers.make(name, slack=1e4).name == f"{name}[slack=10000.0]"
    keys = [solvers.key_options(name, solvers.options_of(name, slack=value)) for value in (0, 0.0, np.float64(0))]
    assert all(k == keys[0] and type(k["slack"]) is float for k in keys)
    assert solvers.key_options(name, solvers.options_of(name))["slack"] == 0.0
    spec = RunSpec("overtake", overtake.config, overtake.source, name, {"slack": 0}, 20, None, 0, 5)
    assert spec.key == dataclasses.replace(spec, options={"slack": 0.0}).key
    assert spec.key != dataclasses.replace(spec, options={"slack": 1e4}).key

