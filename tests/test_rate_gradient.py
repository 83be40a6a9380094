"""Rate limits (`Problem.du_max`, u_0 bound to `Problem.u_prev`) as hard linear rows of the
gradient planners ipopt and sqp_rti, on `overtake` with [comfort] limits: the plans keep them
where they bind, at t = 0 against u_prev too, also with slacked constraints, and one build
serves every step's limits and u_prev."""
import copy
import dataclasses

import numpy as np
import pytest

import scenarios
import solvers
from conftest import tracking_problem  # a double integrator, one input
from solvers.ipopt import Shooting, structure_key

H = 20
COMFORT = {"lat_accel_max": 4.0, "steer_rate_max": 0.4, "jerk_max": 5.0}  # du_max = [0.5, 0.04] at dt = 0.1
# At k = 0 (12 m/s, the reference moving to the passing lane on the left) the last control
# steered right, at the lateral-acceleration limit (~0.075 rad at 12 m/s); the free plan
# accelerates at 3 m/s^2 and steers left at once.
U_PREV = np.array([0.0, -0.07])
SQP = {"qp_max_iter": 20_000}  # warm QPs with the rate rows took up to ~9,000 ADMM iterations here
HARD = {"ipopt": {"build": "mx"}, "sqp_rti": SQP}
PLANNERS = [(name, {**options, **slack}) for name, options in HARD.items() for slack in ({}, {"slack": 1e4})]
IDS = ["ipopt", "ipopt-slack", "sqp_rti", "sqp_rti-slack"]
TOL = {"ipopt": 1e-6, "sqp_rti": 1e-5}  # OSQP meets its rows to its eps (1e-5)


@pytest.fixture(scope="module")
def comfort():
    sc = scenarios.load("overtake")
    config = copy.deepcopy(sc.config)
    config["comfort"] = dict(COMFORT)
    return type(sc)(config)


def _start(sc, u_prev=U_PREV):
    return sc.problem_at(0, np.array(sc.x0, dtype=float), H, u_prev=u_prev)


_UNLIMITED = {}


def _unlimited(name, problem):
    """The hard plans of `problem` by `name` without rate limits and without u_prev (its rate
    rows at t = 1..H kept), once per planner for every parametrisation."""
    if name not in _UNLIMITED:
        _UNLIMITED[name] = [solvers.make(name, **HARD[name]).plan(dataclasses.replace(problem, **change))
                            for change in ({"du_max": None}, {"u_prev": None})]
    return _UNLIMITED[name]


def _cache(planner):
    return planner._nlps._items if hasattr(planner, "_nlps") else planner._qps._items


@pytest.mark.parametrize("name, options", PLANNERS, ids=IDS)
def test_the_plan_keeps_the_rate_limits_where_they_bind(name, options, comfort):
    p, tol = _start(comfort), TOL[name]
    du = p.du_max
    np.testing.assert_allclose(du, [0.5, 0.04])
    # the same problem without the rows: the plan breaks the limits, at t = 0 against u_prev and later;
    # without u_prev (no row at t = 0) u_0 lies far from U_PREV: the check on plan.u below is one on that row
    free, loose = _unlimited(name, p)
    excess = p.rate_excess(free.controls)
    assert free.status == "ok" and excess[0].min() > 0.05 and excess[1:].max() > 0.01, excess.max(axis=1)
    assert loose.status == "ok" and dataclasses.replace(p, u_prev=None).rate_excess(loose.controls).max() <= tol
    assert np.all(np.abs(loose.u - U_PREV) > du + 0.05), loose.u

    planner = solvers.make(name, **options)
    plan = planner.plan(p)
    assert plan.status == "ok", plan.status
    assert p.rate_excess(plan.controls).max() <= tol
    assert np.all(np.abs(plan.u - U_PREV) <= du + tol), plan.u
    assert p.violation(plan.states, plan.controls) <= tol
    # u_0 at the edge of its rate window, on the side the free plan goes to: the t = 0 rows bind
    np.testing.assert_allclose(plan.u, U_PREV + du * np.sign(free.u - U_PREV), atol=tol)
    # the next steps, the planner's own prediction as the measured state: warm starts (OSQP
    # and Ipopt from the shifted multipliers, the rate rows' included), each within the rates
    # of its own u_prev
    for k in range(1, 4):
        p = comfort.problem_at(k, plan.states[1], H, warm_start=solvers.shift(plan.controls), u_prev=plan.u)
        plan = planner.plan(p)
        assert plan.status == "ok" and not plan.info["cold_start"], (k, plan.status)
        assert p.rate_excess(plan.controls).max() <= tol, k
    assert len(_cache(planner)) == 1  # one build for the episode


@pytest.mark.parametrize("name, options", [(name, {**options, "slack": 1e-3}) for name, options in HARD.items()],
                         ids=list(HARD))
def test_a_weak_slack_leaves_the_rate_limits_hard(name, options, comfort):
    # a weight far below the cost's pull gives the slacked constraints up; rows slacked with
    # it would give the rates up too (the free plan's u_0 is 2.5 m/s^2 past the jerk limit)
    p = _start(comfort)
    plan = solvers.make(name, **options).plan(p)
    assert plan.status == "ok", plan.status
    assert plan.info["max_slack"] > 1.0  # the slacked constraints given up (by ~5 here)
    assert p.rate_excess(plan.controls).max() <= TOL[name]


def test_the_cache_key_names_the_rate_structure_not_its_values(comfort):
    p = _start(comfort)
    later = comfort.problem_at(5, np.array(comfort.x0, dtype=float) + [30.0, 0.5, 0.0, 1.0], H, u_prev=[1.0, 0.02])
    same = [p, dataclasses.replace(p, du_max=p.du_max / 2), dataclasses.replace(p, u_prev=[0.3, 0.0]), later]
    assert len({structure_key(q) for q in same}) == 1
    free = dataclasses.replace(p, du_max=None)
    assert structure_key(free) == structure_key(p)[:3]  # without rate limits: the key of before
    other = [free, dataclasses.replace(p, u_prev=None), dataclasses.replace(p, du_max=[np.inf, 0.04]),
             dataclasses.replace(p, du_max=[0.5, np.inf])]
    assert len({structure_key(q) for q in [p] + other}) == 5


def test_rate_rows_only_where_limited():
    p = tracking_problem(H=H, box=1.0, input_weight=0.01)
    counts = {}
    for tag, q in (("none", p), ("inf", dataclasses.replace(p, du_max=[np.inf])),
                   ("no u_prev", dataclasses.replace(p, du_max=[0.1])),
                   ("u_prev", dataclasses.replace(p, du_max=[0.1], u_prev=[0.0]))):
        counts[tag] = Shooting(q).n_rate
        ipopt, sqp = solvers.make("ipopt", build="mx"), solvers.make("sqp_rti")
        nlp, qp = ipopt._nlp(q)[1], sqp._qp(q)[1]
        assert nlp.solver.size_out("g")[0] == nlp.shooting.n_eq + nlp.shooting.n_ineq + counts[tag]
        assert qp.m == qp.shooting.n_eq + qp.shooting.n_ineq + (H + 1) + counts[tag]
    assert counts == {"none": 0, "inf": 0, "no u_prev": H, "u_prev": H + 1}


@pytest.mark.parametrize("name, options", list(HARD.items()), ids=list(HARD))
def test_one_build_takes_each_problems_limits_and_u_prev(name, options, comfort):
    planner = solvers.make(name, **options)
    assert planner.plan(_start(comfort)).status == "ok"
    # other limits and another u_prev, the same structure: the same build, which must read them
    # from the problem (with the first problem's values u_0 would be [0.5, -0.03] or beyond)
    u_prev = np.array([0.2, 0.0])
    p = dataclasses.replace(_start(comfort, u_prev), du_max=_start(comfort).du_max / 2)
    plan = planner.plan(p)
    assert plan.status == "ok" and len(_cache(planner)) == 1
    tol = TOL[name]
    assert p.rate_excess(plan.controls).max() <= tol
    np.testing.assert_allclose(plan.u, u_prev + p.du_max, atol=tol)  # [0.45, 0.02]: both rows at t = 0 bind


def _rated_optimum(p):
    """The exact optimum of a linear `p` with its control box and rate rows, by cvxpy."""
    import cvxpy as cp

    H, A, B = p.horizon, p.model.A, p.model.B
    U, X = cp.Variable((H + 1, p.nu)), cp.Variable((H + 1, p.nx))
    cons = [X[0] == p.x0] + [X[t + 1] == A @ X[t] + B @ U[t] for t in range(H)]
    cons += [U >= p.u_min, U <= p.u_max, cp.abs(U[1:] - U[:-1]) <= p.du_max, cp.abs(U[0] - p.u_prev) <= p.du_max]
    obj = sum(cp.quad_form(X[t] - p.reference[t], p.state_weight) + cp.quad_form(U[t], p.input_weight)
              for t in range(H + 1))
    cp.Problem(cp.Minimize(obj), cons).solve(solver=cp.OSQP, eps_abs=1e-12, eps_rel=1e-12, max_iter=1_000_000)
    return U.value


@pytest.mark.parametrize("name, options", [("ipopt", {"build": "mx", "tol": 1e-10}),
                                           ("sqp_rti", {"eps_abs": 1e-7, "eps_rel": 1e-7, "qp_max_iter": 100_000,
                                                        "cold_iter": 0})], ids=["ipopt", "sqp_rti"])
def test_a_linear_problem_with_rate_limits_reaches_its_exact_optimum(name, options):
    # a double integrator from rest to 1 m, the last control braking hard (u_prev = -0.8): the
    # optimum first ramps the acceleration up at the rate limit
    p = dataclasses.replace(tracking_problem(H=H, box=1.0, input_weight=0.01), du_max=[0.1], u_prev=[-0.8])
    exact = _rated_optimum(p)
    assert p.rate_excess(exact).max() <= 1e-8 and np.abs(exact[0, 0] - p.u_prev[0] - 0.1) <= 1e-8  # binding at t = 0
    plan = solvers.make(name, **options).plan(p)
    assert plan.status == "ok"
    np.testing.assert_allclose(plan.controls, exact, atol=1e-4)
