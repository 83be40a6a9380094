"""The gradient baseline (ipopt) against an exact QP, its failure path, and the MPPI peer."""
import dataclasses
import os
import re
import shutil

import numpy as np
import pytest

import enkmp
import scenarios
import solvers
from conftest import qp_optimum, tracking_problem
from solvers.constraints import AffineFeatureConstraint


def _lq_problem(H=20, box=0.5):
    return tracking_problem(H, box, input_weight=0.01)


def test_ipopt_matches_the_qp_with_box_bounds():
    p = _lq_problem()
    u_qp = qp_optimum(p, bounded=True)
    assert np.isclose(u_qp.max(), 0.5, atol=1e-6)  # the box is active
    plan = solvers.make("ipopt", tol=1e-10).plan(p)
    assert plan.status == "ok" and plan.info["iterations"] > 0
    np.testing.assert_allclose(plan.controls, u_qp, atol=1e-6)


class ReachAtTheEnd(AffineFeatureConstraint):
    """x_0 >= target at t = H only (g = target - x_0); nothing before."""

    ng = 1

    def __init__(self, H, target):
        F, f = np.zeros((H + 1, 3, 1)), np.full((H + 1, 1), -1.0)
        F[H, 0, 0], f[H, 0] = -1.0, target
        super().__init__(F, f, nx=2)

    def from_features(self, q, xp):
        return q


def test_ipopt_reports_an_infeasible_problem():
    p = dataclasses.replace(_lq_problem(H=10, box=0.1), constraints=(ReachAtTheEnd(10, 5.0),))
    plan = solvers.make("ipopt", max_iter=200).plan(p)
    assert plan.status != "ok" and plan.info["ipopt_status"] == plan.status
    assert np.all(np.isfinite(plan.controls))


def _next_problem(p, plan, x0=None):
    """The problem one step later on a stationary reference: x0 the plan's x1 (or `x0`)."""
    return dataclasses.replace(p, x0=plan.states[1] if x0 is None else x0, warm_start=solvers.shift(plan.controls))


@pytest.mark.parametrize("box", [1e3, 0.5])
def test_ipopt_dual_warm_start_starts_from_the_next_problems_multipliers(box):
    # LQ tracking: the shifted problem is the tail of this one plus one step at the end, so
    # its true multipliers equal the shifted ones away from the horizon's tail
    H = 40
    p0 = tracking_problem(H=H, box=box, input_weight=0.01)
    planner = solvers.make("ipopt", tol=1e-10, dual_warm_start=True)
    plan = planner.plan(p0)
    p1 = _next_problem(p0, plan)
    key, nlp = planner._nlp(p1)
    start = planner.start(p1, key, nlp)
    exact = solvers.make("ipopt", tol=1e-10)
    exact.plan(p1)
    lam_x, lam_g = exact._last[3:]
    head = slice(0, 2 * (H // 2))  # the x0 row and the dynamics rows of the first half
    assert np.abs(lam_g[:2]).max() > 1.0  # the x0 row's multiplier is not trivially zero
    np.testing.assert_allclose(start["lam_g0"][head], lam_g[head], atol=1e-3)  # interior point: mu ~ tol
    n_x = 2 * (H + 1)
    if box < 1:
        assert np.abs(lam_x[n_x:n_x + 3]).min() > 1e-2  # the box binds at the start
    np.testing.assert_allclose(start["lam_x0"][n_x:n_x + H // 2], lam_x[n_x:n_x + H // 2], atol=1e-3)


def test_ipopt_dual_warm_start_leaves_a_cold_start_alone():
    # with no multipliers to start from, the dual warm start is the plain start
    p = tracking_problem(H=20, box=0.5, input_weight=0.01)
    plain, dual = (solvers.make("ipopt", dual_warm_start=d).plan(p) for d in (False, True))
    assert dual.info["iterations"] == plain.info["iterations"]
    np.testing.assert_array_equal(dual.controls, plain.controls)


def test_ipopt_primal_start_begins_at_the_measured_state():
    p0 = tracking_problem(H=10, box=1e3, input_weight=0.01)
    planner = solvers.make("ipopt", tol=1e-10)
    plan = planner.plan(p0)
    p1 = _next_problem(p0, plan, x0=plan.states[1] + [0.05, -0.1])  # the plant drifted off the prediction
    key, nlp = planner._nlp(p1)
    states, controls = nlp.shooting.unpack(planner.start(p1, key, nlp)["x0"])
    np.testing.assert_array_equal(states[0], p1.x0)
    np.testing.assert_allclose(states[1:-1], plan.states[2:], atol=1e-8)
    np.testing.assert_allclose(states[-1], p1.model.step(plan.states[-1], plan.controls[-1]), atol=1e-8)
    np.testing.assert_allclose(controls, solvers.shift(plan.controls), atol=1e-12)


def test_ipopt_cold_start_begins_without_the_inequality_constraints():
    """overtake's first step at H = 60: from the zero-control rollout (12 m/s, which ends about
    10 m behind the slow car) Ipopt ends in a poor local optimum; from the constraint-free solution it reaches the one that
    sqp_rti and ieks find (measured 713.1 against 151.4)."""
    import scenarios

    sc = scenarios.load("overtake")
    p = sc.problem_at(0, np.asarray(sc.x0, dtype=float), 60)
    free, plain = solvers.make("ipopt"), solvers.make("ipopt", free_start=False)
    a, b = free.plan(p), plain.plan(p)
    assert a.status == "ok" and a.info["cold_start"] and a.info["free_iterations"] > 0
    assert a.info["objective"] < 0.5 * b.info["objective"], (a.info["objective"], b.info["objective"])
    rti = solvers.make("sqp_rti").plan(p)
    assert abs(rti.cost - a.cost) < 1e-3 * a.cost, (rti.cost, a.cost)


def test_ipopt_starts_from_the_applied_plan_after_its_own_was_rejected():
    """The closed loop applied something else (the previous plan shifted, after rejecting
    this planner's plan): the next solve starts from that warm start, primal only, not from
    its own rejected solution and multipliers; when its plan was applied, it continues it."""
    import dataclasses

    p0 = tracking_problem(H=10, box=1e3, input_weight=0.01)
    planner = solvers.make("ipopt", tol=1e-10)
    plan = planner.plan(p0)
    applied = np.full_like(plan.controls, 0.3)  # what the closed loop applied instead
    p1 = dataclasses.replace(_next_problem(p0, plan), warm_start=solvers.shift(applied))
    key, nlp = planner._nlp(p1)
    start = planner.start(p1, key, nlp)
    states, controls = nlp.shooting.unpack(start["x0"])
    assert "lam_g0" not in start
    np.testing.assert_allclose(controls, p1.warm_start, atol=1e-12)
    np.testing.assert_allclose(states, p1.rollout(p1.warm_start), atol=1e-12)
    own = planner.start(_next_problem(p0, plan), key, nlp)
    assert "lam_g0" in own and np.allclose(nlp.shooting.unpack(own["x0"])[1], solvers.shift(plan.controls))


def test_ipopt_after_rejection_own_continues_its_own_solution():
    """``after_rejection="own"``: after the closed loop applied something else, the next solve
    still starts from this planner's own solution shifted, multipliers too (a solver that is
    never reset); "applied" starts cold from the applied plan (the constraint-free solve
    first). On this convex problem both reach its one optimum."""
    p0 = tracking_problem(H=10, box=1e3, input_weight=0.01)
    own, applied = solvers.make("ipopt", tol=1e-10, after_rejection="own"), solvers.make("ipopt", tol=1e-10)
    plan = own.plan(p0)
    applied.plan(p0)
    p1 = dataclasses.replace(_next_problem(p0, plan), warm_start=solvers.shift(np.full_like(plan.controls, 0.3)))
    key, nlp = own._nlp(p1)
    start = own.start(p1, key, nlp)
    assert "lam_g0" in start
    np.testing.assert_allclose(nlp.shooting.unpack(start["x0"])[1], solvers.shift(plan.controls), atol=1e-12)
    a, b = own.plan(p1), applied.plan(p1)
    assert not a.info["cold_start"] and b.info["cold_start"]
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-5)  # one convex problem: one optimum
    with pytest.raises(ValueError, match="after_rejection"):
        solvers.make("ipopt", after_rejection="mine")


def test_ipopt_non_finite_solution_falls_back_to_the_warm_start_as_given(monkeypatch):
    p0 = tracking_problem(H=10, box=0.5, input_weight=0.01)
    warm = np.linspace(-0.4, 0.4, 11)[:, None]
    p = dataclasses.replace(p0, warm_start=warm)
    planner = solvers.make("ipopt")
    _, nlp = planner._nlp(p)
    n = nlp.shooting.n_eq + 11
    monkeypatch.setattr(nlp, "solver", _NaNSolver(n, nlp.shooting.n_eq + nlp.shooting.n_ineq))
    plan = planner.plan(p)
    assert plan.status == "Invalid_Number_Detected"
    np.testing.assert_array_equal(plan.controls, warm)


class _NaNSolver:
    """Stands in for the CasADi solver: returns NaNs, as an Ipopt that met a NaN does."""

    def __init__(self, n, m):
        self.n, self.m = n, m

    def __call__(self, **args):
        return {"x": np.full(self.n, np.nan), "lam_x": np.zeros(self.n), "lam_g": np.zeros(self.m), "f": np.nan}

    def stats(self):
        return {"return_status": "Invalid_Number_Detected", "success": False, "iter_count": 3}


class Cap:
    """A user's own constraint with only the documented forms (no casadi_param): the state
    entry x_i <= cap_t, cap_t = cap + slope t, so its data differ per step."""

    ng = 1

    def __init__(self, cap, slope=0.0, index=0):
        self.cap, self.slope, self.index = cap, slope, index

    def __call__(self, x, u, t):
        return np.asarray(x)[..., self.index:self.index + 1] - (self.cap + self.slope * np.asarray(t))[..., None]

    def casadi(self, x, u, t):
        return x[self.index] - (self.cap + self.slope * t)

    def torch(self, x, u, t):
        import torch

        return x[..., self.index:self.index + 1] - (self.cap + self.slope * torch.as_tensor(t, dtype=x.dtype))[..., None]


def _capped_qp(p, cap, slope):
    import cvxpy as cp

    H, A, B = p.horizon, p.model.A, p.model.B
    U, X = cp.Variable((H + 1, 1)), cp.Variable((H + 1, 2))
    cons = [X[0] == p.x0, U >= p.u_min, U <= p.u_max]
    cons += [X[t + 1] == A @ X[t] + B @ U[t] for t in range(H)]
    cons += [X[t, 0] <= cap + slope * t for t in range(1, H + 1)]
    obj = sum(cp.quad_form(X[t] - p.reference[t], p.state_weight) + cp.quad_form(U[t], p.input_weight) for t in range(H + 1))
    cp.Problem(cp.Minimize(obj), cons).solve(solver=cp.OSQP, eps_abs=1e-11, eps_rel=1e-11, max_iter=1_000_000)
    return U.value


def test_ipopt_takes_a_constraint_with_only_a_casadi_form():
    p0 = tracking_problem(H=20, box=2.0, input_weight=0.01)
    planner = solvers.make("ipopt", tol=1e-10)
    for cap, slope in ((0.6, 0.0), (0.4, 0.01)):  # a new object with other data: a new NLP, not the cached one
        p = dataclasses.replace(p0, constraints=(Cap(cap, slope),))
        plan = planner.plan(p)
        assert plan.status == "ok"
        assert plan.states[:, 0].max() == pytest.approx(cap + slope * plan.states[:, 0].argmax(), abs=1e-6)  # binds
        np.testing.assert_allclose(plan.controls, _capped_qp(p, cap, slope), atol=1e-5)
    # each such object is a new NLP built inside the timed plan: not compiled (seconds), the MX build
    assert planner.build == "codegen" and planner._build_for(p) == "mx"
    assert planner._build_for(p0) == "codegen"


class CapFeature(AffineFeatureConstraint):
    """x_0 <= cap with cap a constant baked into `from_features`, not part of theta."""

    ng = 1

    def __init__(self, H, cap):
        F = np.zeros((H + 1, 3, 1))
        F[:, 0, 0] = 1.0
        super().__init__(F, np.zeros((H + 1, 1)), nx=2)
        self.cap = cap

    def from_features(self, q, xp):
        return q - self.cap


def test_ipopt_rebuilds_for_a_parametric_constraint_with_other_constants():
    p0 = tracking_problem(H=20, box=2.0, input_weight=0.01)
    planner = solvers.make("ipopt", tol=1e-10)
    for cap in (0.6, 0.4):
        plan = planner.plan(dataclasses.replace(p0, constraints=(CapFeature(20, cap),)))
        assert plan.status == "ok" and plan.states[:, 0].max() == pytest.approx(cap, abs=1e-6)


def _past_the_road_edge(sc, excess=0.3):
    """The scenario's x0 moved across the road until its side sticks out by `excess` m."""
    x = np.array(sc.x0, dtype=float)
    s, _ = sc.road.project(x[:2])
    x[:2], _ = sc.road.point(s, -(sc.e_max + excess))
    return x


def test_ipopt_does_not_impose_state_only_constraints_at_t0(overtake):
    x = _past_the_road_edge(overtake)
    assert overtake.road_excess(x) == pytest.approx(0.3, abs=1e-9)
    p = overtake.problem_at(0, x, horizon=20)
    plan = solvers.make("ipopt").plan(p)
    assert plan.status == "ok", plan.status
    assert p.violation(plan.states, plan.controls) < 1e-6
    assert p.constraint_values(plan.states, plan.controls)[0].max() > 0.29  # t = 0 still violates, as given


def test_closed_loop_goes_on_when_ipopt_fails(tmp_path):
    # one lane, a stopped car 20 m ahead of an ego doing 14 m/s: no plan keeps d_min
    (tmp_path / "wall.toml").write_text(
        "name = \"wall\"\nsteps = 4\nhorizon = 20\n[road]\nlanes = 1\nsegments = [[400.0, 0.0]]\n"
        "[ego]\nspeed = 14.0\n[lane_change]\npassing_lane = 0\n[[obstacles]]\ns = 20.0\nspeed = 0.0\n")
    sc = scenarios.load(tmp_path / "wall.toml")
    ep = enkmp.closed_loop(sc, solvers.make("ipopt", max_iter=25), seed=0)
    m = enkmp.metrics.summarize(ep)
    assert m["steps"] == 4 and m["failures"] > 0
    failed = ep.failed
    # judged by what it predicts, like every planner; Ipopt's own verdict is kept beside it
    assert all(s.startswith("failed: predicted violation") and "(status " in s for s, f in zip(ep.status, failed) if f)
    assert np.all(ep.controls[failed][:, 0] < 0)  # the fallback brakes


@pytest.mark.parametrize("H", [40, 60])
def test_ipopt_closed_loop_overtake(H, overtake):
    ep = enkmp.closed_loop(overtake, solvers.make("ipopt"), steps=15, horizon=H)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["off_road"] == 0 and m["failures"] == 0, m
    assert m["margin_violations"] == 0


def test_mppi_closed_loop_overtake(overtake):
    ep = enkmp.closed_loop(overtake, solvers.make("mppi", ensemble=200), steps=120, horizon=40)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["off_road"] == 0 and m["failures"] == 0, m
    s, _ = overtake.road.project(ep.states[-1, :2])
    assert s > overtake.road.project(overtake.obstacles_at(120)[0, :2])[0]  # past the first vehicle


def test_mppi_leaves_torch_global_state_alone(overtake):
    import torch

    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    solvers.make("mppi", ensemble=50).plan(overtake.problem_at(0, overtake.x0, horizon=10))
    assert torch.equal(before, torch.random.get_rng_state())


def test_option_validation():
    with pytest.raises(ValueError, match="hessian"):
        solvers.make("ipopt", hessian="newton")
    with pytest.raises(ValueError, match="temperature"):
        solvers.make("mppi", temperature=0.0)
    with pytest.raises(ValueError, match="ensemble"):
        solvers.make("ipopt", ensemble=200)
    assert solvers.make("ipopt", hessian="limited-memory").name == "ipopt[hessian=limited-memory]"


def _nn_steps(planner, overtake, H=15):
    """Two planning steps of `overtake` with the NN model at a short horizon: a cold solve and
    the next, warm (primal and dual) one, as in closed loop, with the ego 15 m behind the first
    slow car, so that its collision rows are live (within the ego's reach) in both."""
    from benchmarks.common import MID_EPISODE_STEP, next_step_problem
    from scenarios.nn_model import NNModel

    k = MID_EPISODE_STEP
    car = overtake.obstacles_at(k)[0]
    x = np.array([*(car[:2] - 15.0 * np.array([np.cos(car[2]), np.sin(car[2])])), car[2], overtake.x0[3]])
    p0 = overtake.problem_at(k, x, horizon=H)
    assert isinstance(p0.model, NNModel)  # NNModel.load(): the 2 x 128 tanh MLP
    planner.prepare(p0)
    first = planner.plan(p0)
    p1 = next_step_problem(overtake, p0, first)
    for p in (p0, p1):
        collision = next(c for c in p.constraints if type(c).__name__ == "CollisionConstraint")
        assert np.any(collision.F[:, :2] != 0)  # some (step, vehicle) pair is a live constraint
    return first, planner.plan(p1)


def _assert_same_plans(plans, reference):
    for plan, ref in zip(plans, reference):
        assert plan.status == ref.status == "ok"
        np.testing.assert_allclose(plan.controls, ref.controls, rtol=0, atol=1e-6)
        np.testing.assert_allclose(plan.info["shooting_states"], ref.info["shooting_states"], rtol=0, atol=1e-6)
        assert plan.cost == pytest.approx(ref.cost, rel=1e-6)


def test_ipopt_mx_build_solves_the_same_nlp_as_sx(overtake):
    sx, mx = solvers.make("ipopt", build="sx"), solvers.make("ipopt", build="mx")
    reference = _nn_steps(sx, overtake)
    assert reference[1].info["iterations"] < reference[0].info["iterations"]  # the second one is warm
    _assert_same_plans(_nn_steps(mx, overtake), reference)
    key, nlp = mx._nlp(overtake.problem_at(0, overtake.x0, horizon=15))
    assert nlp.build == "mx" and nlp.shooting.step.is_a("MXFunction")
    assert sx._nlp(overtake.problem_at(0, overtake.x0, horizon=15))[1].shooting.step.is_a("SXFunction")


@pytest.mark.skipif(shutil.which(os.environ.get("CC") or "gcc") is None, reason="no C compiler")
def test_ipopt_codegen_build_compiles_once_and_solves_the_same_nlp(overtake, tmp_path, monkeypatch):
    import subprocess

    monkeypatch.setenv("ENKMP_CACHE", str(tmp_path))
    reference = _nn_steps(solvers.make("ipopt", build="sx"), overtake)
    planner = solvers.make("ipopt", build="codegen")
    _assert_same_plans(_nn_steps(planner, overtake), reference)
    assert planner._nlp(overtake.problem_at(0, overtake.x0, horizon=15))[1].build == "codegen"
    assert len(list((tmp_path / "ipopt").glob("nlp_*.so"))) == 1
    compiles = []
    run = subprocess.run
    monkeypatch.setattr(subprocess, "run", lambda cmd, **kw: compiles.append(cmd) or run(cmd, **kw))
    _assert_same_plans(_nn_steps(solvers.make("ipopt", build="codegen"), overtake), reference)  # a new planner
    assert not [c for c in compiles if "-o" in c]  # loaded from the cache, not compiled again


def test_ipopt_codegen_build_without_a_compiler_is_the_mx_build(overtake, tmp_path, monkeypatch):
    monkeypatch.setenv("ENKMP_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    planner = solvers.make("ipopt", build="codegen")
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        plans = _nn_steps(planner, overtake)
    assert planner._nlp(overtake.problem_at(0, overtake.x0, horizon=15))[1].build == "mx"
    _assert_same_plans(plans, _nn_steps(solvers.make("ipopt", build="mx"), overtake))


def test_ipopt_build_option():
    for bad in ("fast", "SX", None, 1):
        with pytest.raises(ValueError, match=f"build.*{re.escape(repr(bad))}"):
            solvers.make("ipopt", build=bad)
    assert solvers.make("ipopt").name == "ipopt" and solvers.make("ipopt").build == "codegen"  # the fastest
    assert solvers.make("ipopt", build="mx").name == "ipopt[build=mx]"
    assert solvers.make("ipopt", build="sx").name == "ipopt[build=sx]"


def test_every_planner_computes_in_float64_by_default():
    for name in solvers.available():
        if solvers.takes(name, "dtype"):
            assert solvers.defaults(name)["dtype"] == "float64", name


def test_structure_key_shares_builds_across_steps_and_not_across_baked_constants(overtake):
    from solvers.ipopt import structure_key

    x = np.array(overtake.x0, dtype=float)
    # other step data (obstacle poses, road anchors), same constants: one build serves both
    assert structure_key(overtake.problem_at(0, x, 20)) == structure_key(overtake.problem_at(7, x, 20))
    assert all(c.structure_token() is not None for c in overtake.problem_at(0, x, 20).constraints)  # the cheap path
    p0 = tracking_problem(H=20, box=2.0, input_weight=0.01)

    def keys(make):
        return {structure_key(dataclasses.replace(p0, constraints=(make(cap),))) for cap in (0.6, 0.4, 0.6)}

    class DeclaredCap(CapFeature):
        baked = ("cap",)

    def factory(cap):  # a constant in a closure: only the graph shows it
        class Closure(CapFeature):
            def from_features(self, q, xp):
                return q - cap
        return Closure(20, 0.0)

    class Listed(CapFeature):
        baked = ("caps",)

        def __init__(self, H, cap):
            super().__init__(H, cap)
            self.caps = [cap]  # unhashable: the graph decides

    assert CapFeature(20, 0.6).structure_token() is None  # declares nothing: the graph names the cap
    for make in (lambda cap: CapFeature(20, cap), lambda cap: DeclaredCap(20, cap), factory, lambda cap: Listed(20, cap)):
        assert len(keys(make)) == 2  # the baked cap is part of the key, however it is baked


def test_ipopt_dual_warm_start_shifts_the_constraint_rows_too():
    # a state-only cap x_0 <= 0.6 that binds on a stretch of the horizon: its multipliers
    # move one step earlier with the problem, like the dynamics rows'
    H = 40
    p0 = dataclasses.replace(tracking_problem(H=H, box=2.0, input_weight=0.01), constraints=(CapFeature(H, 0.6),))
    planner = solvers.make("ipopt", tol=1e-10, dual_warm_start=True)
    p1 = _next_problem(p0, planner.plan(p0))
    key, nlp = planner._nlp(p1)
    start = planner.start(p1, key, nlp)
    exact = solvers.make("ipopt", tol=1e-10)
    exact.plan(p1)
    lam_g = exact._last[4]
    rows = slice(2 * (H + 1), 2 * (H + 1) + H // 2)  # the cap's rows t = 0..H/2 - 1
    assert np.abs(lam_g[rows]).max() > 0.5 and np.abs(lam_g[rows]).min() < 1e-6  # it binds from mid-head on
    # the LQ tail's truncation reaches into the head at the 1e-3 level: a relative match
    np.testing.assert_allclose(start["lam_g0"][rows], lam_g[rows], rtol=5e-3, atol=1e-6)
