"""The real-time-iteration planner (sqp_rti) against exact QPs, Ipopt's optima and the closed loop."""
import dataclasses

import numpy as np
import pytest

import enkmp
import solvers
from conftest import qp_optimum, tracking_problem
from test_ipopt_mppi import Cap, _next_problem, _past_the_road_edge

TIGHT = dict(eps_abs=1e-7, eps_rel=1e-7, qp_max_iter=100_000, cold_iter=0)


def _lq(H=20):
    return tracking_problem(H, box=0.5, input_weight=0.01)


def test_one_rti_step_is_the_qp_optimum_from_any_start():
    # linear model, quadratic cost: the Gauss-Newton QP is the problem itself, whatever
    # the linearisation point
    p = _lq()
    exact = qp_optimum(p, bounded=True)
    assert np.isclose(exact.max(), 0.5, atol=1e-6)  # the box is active
    rng = np.random.default_rng(0)
    planner = solvers.make("sqp_rti", cold_max_iter=1, **TIGHT)  # the cold start's first QP alone
    starts = [p, dataclasses.replace(p, warm_start=rng.uniform(-0.5, 0.5, (21, 1)))]
    for problem in starts:
        planner.reset(0)
        plan = planner.plan(problem)
        assert plan.status == "ok" and plan.info["sqp_iterations"] == 1 and plan.info["cold_start"]
        np.testing.assert_allclose(plan.controls, exact, atol=1e-4)
        converged = solvers.make("sqp_rti", **TIGHT).plan(problem)  # the second step finds nothing left to do
        assert converged.info["sqp_iterations"] == 2 and converged.info["cold_step"] < 1e-6
        np.testing.assert_allclose(converged.controls, exact, atol=1e-4)
    # from the previous solution of another problem, shifted (the states then miss x0 and
    # the dynamics: the QP closes those gaps in one step)
    planner.reset(0)
    other = planner.plan(dataclasses.replace(p, x0=np.array([-2.0, 1.0])))
    plan = planner.plan(dataclasses.replace(p, warm_start=solvers.shift(other.controls)))
    np.testing.assert_allclose(plan.controls, exact, atol=1e-4)


def test_the_shifted_multipliers_warm_start_the_qp():
    H = 40
    p0 = _lq(H)
    warm, cold = solvers.make("sqp_rti", **TIGHT), solvers.make("sqp_rti", warm_start=False, **TIGHT)
    plans = [planner.plan(p0) for planner in (warm, cold)]
    p1 = _next_problem(p0, plans[0])
    key, qp = warm._qp(p1)
    y0 = qp.shift_duals(warm._last[3], p1)
    nexts = [planner.plan(_next_problem(p0, plan)) for planner, plan in zip((warm, cold), plans)]  # each its own
    assert not any(plan.info["cold_start"] for plan in nexts)
    iterations = [plan.info["qp_iterations"] for plan in nexts]
    assert iterations[0] < iterations[1], iterations
    # the shifted multipliers are the next QP's own, away from the horizon's tail (as for Ipopt)
    y1, head = warm._last[3], slice(0, 2 * (H // 2))
    assert np.abs(y1[:2]).max() > 1.0
    np.testing.assert_allclose(y0[head], y1[head], atol=1e-3)
    bounds = slice(qp.m - (H + 1), qp.m - (H + 1) + H // 2)
    assert np.abs(y1[bounds][:3]).min() > 1e-2  # the box binds at the start
    np.testing.assert_allclose(y0[bounds], y1[bounds], atol=1e-3)


class Pendulum:
    """theta' = omega, omega' = -g sin(theta) + u, explicit Euler: a small nonlinear model."""

    nx, nu, dt = 2, 1, 0.1

    def step(self, x, u):
        x, u = np.asarray(x), np.asarray(u)
        th, om = x[..., 0], x[..., 1]
        return np.stack([th + self.dt * om, om + self.dt * (-9.81 * np.sin(th) + u[..., 0])], axis=-1)

    def casadi_step(self, x, u):
        import casadi as ca

        return ca.vertcat(x[0] + self.dt * x[1], x[1] + self.dt * (-9.81 * ca.sin(x[0]) + u[0]))

    def torch_step(self, x, u):
        import torch

        th, om = x[..., 0], x[..., 1]
        return torch.stack([th + self.dt * om, om + self.dt * (-9.81 * torch.sin(th) + u[..., 0])], dim=-1)


def test_sqp_iterations_converge_to_ipopts_solution_on_a_nonlinear_problem():
    H = 20
    ref = np.zeros((H + 1, 2))
    ref[:, 0] = 1.2
    p = solvers.Problem(model=Pendulum(), x0=np.zeros(2), reference=ref, state_weight=np.diag([1.0, 0.01]),
                        input_weight=np.array([[0.01]]), u_min=np.array([-12.0]), u_max=np.array([12.0]),
                        constraints=(Cap(1.0, index=1),))  # omega <= 1, a user's casadi-only constraint
    ipopt = solvers.make("ipopt", tol=1e-10).plan(p)
    assert ipopt.status == "ok" and ipopt.states[:, 1].max() == pytest.approx(1.0, abs=1e-6)  # it binds
    errors = []
    for iterations in (1, 4, 40):  # a cold start: its SQP iterations (with the exact Hessian after the first)
        plan = solvers.make("sqp_rti", cold_max_iter=iterations, cold_tol=1e-9, **TIGHT).plan(p)
        assert plan.status == "ok"
        errors.append(np.abs(plan.controls - ipopt.controls).max())
    assert errors[0] > 0.1 and errors[1] < errors[0] and errors[2] < 1e-4, errors
    assert p.violation(plan.states, plan.controls) < 1e-5
    # a warm step: max_iter Gauss-Newton iterations from the rough cold plan shifted
    p1 = _next_problem(p, solvers.make("sqp_rti", cold_max_iter=1, **TIGHT).plan(p))
    exact = solvers.make("ipopt", tol=1e-10).plan(p1)
    errors = []
    for iterations in (1, 40):
        planner = solvers.make("sqp_rti", max_iter=iterations, tol=1e-9, cold_max_iter=1, **TIGHT)
        planner.plan(p)
        plan = planner.plan(p1)
        assert plan.status == "ok" and not plan.info["cold_start"]
        errors.append(np.abs(plan.controls - exact.controls).max())
    assert errors[0] > 1e-2 and errors[1] < 1e-4, errors


def test_the_cold_start_converges_to_ipopts_optimum_on_overtake(overtake):
    # the first step of overtake: the zero-control rollout runs into the slow vehicle, and
    # one constrained QP after the constraint-free steps is not the NLP's optimum
    p = overtake.problem_at(0, overtake.x0, horizon=20)
    ipopt = solvers.make("ipopt", tol=1e-10).plan(p)
    assert ipopt.status == "ok"
    one = solvers.make("sqp_rti", cold_max_iter=1).plan(p)
    assert one.status == "ok" and np.abs(one.controls - ipopt.controls).max() > 1e-3
    plan = solvers.make("sqp_rti").plan(p)
    assert plan.status == "ok" and plan.info["cold_start"] and plan.info["cold_step"] < 1e-6
    assert plan.info["sqp_iterations"] <= 3 + 10  # cold_iter free steps, then a few exact-Hessian ones
    np.testing.assert_allclose(plan.controls, ipopt.controls, rtol=0, atol=1e-6)
    np.testing.assert_allclose(plan.states, ipopt.states, rtol=0, atol=1e-6)
    assert plan.cost == pytest.approx(ipopt.cost, rel=1e-9)
    assert p.violation(plan.states, plan.controls) < 1e-9


def test_sqp_rti_starts_cold_again_after_a_fallback(overtake):
    planner = solvers.make("sqp_rti")
    p0 = overtake.problem_at(0, overtake.x0, horizon=20)
    first = planner.plan(p0)
    x1 = overtake.plant_step(p0.x0, first.u)
    applied = overtake.problem_at(1, x1, horizon=20, warm_start=solvers.shift(first.controls))
    braked = overtake.problem_at(1, x1, horizon=20)  # the closed loop braked: no warm start
    previous = overtake.problem_at(1, x1, horizon=20, warm_start=solvers.shift(solvers.shift(first.controls)))
    state = planner._last
    assert first.info["cold_start"] and not planner.plan(applied).info["cold_start"]  # the real-time iteration
    for problem in (braked, previous):  # the plan was rejected and an older one applied instead: not its own
        planner._last = state
        plan = planner.plan(problem)
        assert plan.status == "ok" and plan.info["cold_start"] and plan.info["cold_step"] < 1e-6
    planner._last = None  # as after a plan that was not "ok"
    assert planner.plan(applied).info["cold_start"]


@pytest.mark.parametrize("H", [40, 60])
def test_sqp_rti_closed_loop_overtake(H, overtake):
    # at H = 60 the zero-control rollout of the cold start runs through the slow vehicles
    ep = enkmp.closed_loop(overtake, solvers.make("sqp_rti"), steps=30, horizon=H)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["off_road"] == 0 and m["failures"] == 0, m
    assert set(ep.status) == {"ok"} and all(i["sqp_iterations"] == 1 for i in ep.plan_info[1:])
    assert not any(i["cold_start"] for i in ep.plan_info[1:])
    cold = ep.plan_info[0]  # the cold start first reaches for the reference, then converges
    assert cold["cold_start"] and cold["cold_step"] < 1e-6 and 4 < cold["sqp_iterations"] <= 3 + 10


def test_after_rejection_changes_nothing_on_a_run_without_a_rejected_plan(overtake):
    """Without a rejected plan the closed loop passes the planner its own plan shifted at every
    step, so "own" takes the same steps: scripts/slack_forms.py --own-start runs the own-start
    form only where the default start rejected a plan."""
    eps = [enkmp.closed_loop(overtake, solvers.make("sqp_rti", after_rejection=form), steps=30, horizon=40)
           for form in ("applied", "own")]
    assert all(enkmp.metrics.summarize(ep)["failures"] == 0 for ep in eps)
    np.testing.assert_array_equal(eps[0].controls, eps[1].controls)


def test_sqp_rti_closed_loop_cut_in_does_not_brake_off_the_road():
    # before the converged cold start: at H = 40 a rejected plan at step 34 led to a brake at
    # step 38, and from there on every cold QP failed (primal infeasible or at its iteration
    # limit): 115 failures, 113 brakes, 110 steps off the road over the 150 steps
    import scenarios

    ep = enkmp.closed_loop(scenarios.load("cut_in"), solvers.make("sqp_rti"), steps=60, horizon=40)
    m = enkmp.metrics.summarize(ep)
    assert m["off_road"] == 0 and m["collisions"] == 0 and m["failures"] <= 1, m
    assert "brake" not in ep.fallback


def test_sqp_rti_plans_back_onto_the_road(overtake):
    x = _past_the_road_edge(overtake)
    p = overtake.problem_at(0, x, horizon=20)
    plan = solvers.make("sqp_rti").plan(p)
    assert plan.status == "ok", plan.status
    assert p.violation(plan.states, plan.controls) < 1e-2


def test_sqp_rti_options():
    for key, value in (("max_iter", 0), ("qp_max_iter", 1.5), ("eps_abs", 0.0), ("eps_rel", -1.0), ("tol", np.nan),
                       ("warm_start", "yes"), ("cold_iter", -1), ("cold_max_iter", 0), ("cold_max_iter", 2.0),
                       ("cold_tol", -1e-6), ("cold_tol", np.inf), ("cold_qp_max_iter", 0), ("cold_polish", "no")):
        with pytest.raises(ValueError, match=key):
            solvers.make("sqp_rti", **{key: value})
    assert solvers.make("sqp_rti").name == "sqp_rti"
    assert solvers.make("sqp_rti", max_iter=3).name == "sqp_rti[max_iter=3]"
    assert (solvers.make("sqp_rti", cold_max_iter=5, cold_tol=1e-8, cold_qp_max_iter=9, cold_polish=False).name
            == "sqp_rti[cold_max_iter=5,cold_polish=False,cold_qp_max_iter=9,cold_tol=1e-08]")
    assert not solvers.takes("sqp_rti", "ensemble")


def test_after_rejection_own_goes_on_with_the_real_time_iteration(monkeypatch):
    """After the closed loop applied something else (the previous plan shifted, or the brake:
    no warm start), "applied" (the default) starts cold from what was applied; "own" takes
    its warm step from its own last point shifted, with its shifted multipliers."""
    p0 = _lq()
    for applied in (np.full((21, 1), 0.3), None):  # a fallback plan, then the brake
        for form in ("applied", "own"):
            planner = solvers.make("sqp_rti", after_rejection=form, **TIGHT)
            plan = planner.plan(p0)
            last_y = planner._last[3]
            p1 = dataclasses.replace(_next_problem(p0, plan),
                                     warm_start=None if applied is None else solvers.shift(applied))
            starts = []
            iterate = planner._iterate
            monkeypatch.setattr(planner, "_iterate", lambda problem, qp, point, y, *a, **k:
                                starts.append((point, y)) or iterate(problem, qp, point, y, *a, **k))
            nxt = planner.plan(p1)
            (states, controls), y = starts[0]
            if form == "own":
                assert not nxt.info["cold_start"] and nxt.info["sqp_iterations"] == 1
                np.testing.assert_allclose(controls, solvers.shift(plan.controls), atol=1e-12)
                key, qp = planner._qp(p1)
                np.testing.assert_allclose(y, qp.shift_duals(last_y, p1), atol=1e-12)
                assert np.abs(y).max() > 0
            else:
                assert nxt.info["cold_start"] and not np.any(y)
                np.testing.assert_allclose(controls, np.zeros((21, 1)) if applied is None else p1.warm_start,
                                           atol=1e-12)
    with pytest.raises(ValueError, match="after_rejection"):
        solvers.make("sqp_rti", after_rejection=1)
