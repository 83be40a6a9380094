"""smoother="ienks" (Gauss-Newton in the ensemble's subspace) against exact answers: the
linear-Gaussian optimum, the batched measurement map, Ipopt's optimum on a nonlinear problem."""
import dataclasses

import numpy as np
import pytest

import enkmp
from enkmp.closed_loop import judge
import solvers
from conftest import gaussian_optimum, qp_optimum, tracking_problem, untuned
from solvers.virtual_system import VirtualSystem
from test_enks import _off_road_start


def _ienks(**options):
    """The iterative smoother with its code defaults where tuning chose others."""
    return solvers.make("enks", **{**untuned("enks", smoother="ienks"), "smoother": "ienks", **options})


def test_one_iteration_reaches_the_linear_gaussian_optimum_once_the_directions_span():
    """Linear model, no barrier: J is quadratic, so one Gauss-Newton step is exact once the
    N - 1 perturbations span the (H+1) nu controls; with fewer it is the best point of their
    span, and the error falls as N grows."""
    p = tracking_problem(15)
    u_qp = qp_optimum(p)
    np.testing.assert_allclose(u_qp, gaussian_optimum(p), atol=1e-6)
    n = (p.horizon + 1) * p.nu
    errors = {}
    for N in (4, 9, 13, n + 1, 3 * n):
        e = []
        for seed in range(3):
            planner = _ienks(ensemble=N, bound_barrier=False, cold_passes=1)
            planner.reset(seed)
            e.append(np.abs(planner.plan(p).controls - u_qp).max())
        errors[N] = float(np.mean(e))
    assert errors[n + 1] < 1e-7 and errors[3 * n] < 1e-9, errors
    assert errors[4] > errors[9] > errors[13] > 1e-3, errors  # a subspace: not yet the optimum
    # from any warm start: the step is to the optimum, not only by the measurements' pull
    warm = dataclasses.replace(p, warm_start=np.random.default_rng(1).normal(0, 1, (p.horizon + 1, p.nu)))
    for N in (n + 5, 3 * n):  # the orthonormalised directions, and their Gram matrix (solvers.enks.GRAM_RATIO)
        np.testing.assert_allclose(_ienks(ensemble=N, bound_barrier=False).plan(warm).controls, u_qp, atol=1e-7)
    # iterations in fresh subspaces converge there too
    planner = _ienks(ensemble=9, bound_barrier=False, cold_passes=40)
    assert np.abs(planner.plan(p).controls - u_qp).max() < 1e-4


def test_the_perturbation_size_does_not_matter_for_a_linear_model():
    p = tracking_problem(10)
    u_qp = qp_optimum(p)
    for eps in (1e-4, 1e-2, 1.0):
        plan = _ienks(ensemble=40, bound_barrier=False, cold_passes=1, perturbation=eps).plan(p)
        np.testing.assert_allclose(plan.controls, u_qp, atol=1e-7)


def test_the_batched_measurement_map_equals_the_per_step_one(overtake):
    """`VirtualSystem.predict_all` (one call for every t, member-last storage) against
    `predict` at each t, raw and whitened, with the t = 0 state-only rows left out."""
    x = np.array(overtake.x0, dtype=float) - [0, 2.4, 0, 0]  # near the edge: the road rows are state-only
    p = overtake.problem_at(30, x, horizon=12)
    vs = VirtualSystem(p, 1.0, 20.0, 0.01)
    rng = np.random.default_rng(0)
    X = p.x0 + rng.normal(0, [2.0, 1.0, 0.1, 1.0], (13, 7, 4))
    U = rng.normal(0, 0.2, (13, 7, 2))
    raw, white = vs.predict_all(X, U), vs.predict_all(X, U, whitened=True, buffers={})
    for t in range(13):
        h = vs.predict(np.concatenate([X[t], U[t]], axis=-1), t)
        rows = vs.rows(t)
        np.testing.assert_allclose(raw[t][:, rows], h, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(white[t][:, rows], (h - vs.observation(t)) / vs.noise_at(t), rtol=1e-12, atol=1e-12)
    assert not vs.used0.all()
    np.testing.assert_array_equal(white[0][:, ~vs.used0], 0.0)


def test_the_line_search_never_raises_the_objective(overtake):
    """Each iteration keeps the iterate unless a step length lowers J; the plan's J is at most
    the warm start's, however bad the warm start is."""
    p = overtake.problem_at(0, overtake.x0, horizon=20)
    bad = np.tile([1.5, 0.3], (21, 1))  # full throttle, hard left: through the barriers
    warm = dataclasses.replace(p, warm_start=bad)
    vs = VirtualSystem(warm, 1.0, 20.0, 0.01)
    planner = _ienks(ensemble=30, passes=1)

    def objective(controls):
        states = np.array(warm.rollout(controls))
        e = vs.predict_all(states[:, None, :], controls[:, None, :], whitened=True)
        v = controls @ np.linalg.inv(vs.control_chol).T
        return 0.5 * float(np.sum(e * e) + np.sum(v * v))

    start = objective(np.clip(bad, p.u_min, p.u_max))
    # a cold start at H = 60, N = 50: full Gauss-Newton steps in 49 of 122 directions
    # overshoot (without the line search J grew to ~1e9 and the plan left the road by 18 m)
    cold = overtake.problem_at(0, overtake.x0, horizon=60)
    plan = _ienks(ensemble=50).plan(cold)
    assert judge(cold, plan.controls)[3] is None  # an acceptable plan
    for seed in range(5):
        planner.reset(seed)
        plan = planner.plan(warm)
        assert plan.info["objective"] <= start
        np.testing.assert_allclose(objective(plan.controls), plan.info["objective"], rtol=1e-9)
        assert plan.info["step"] in (1.0, 0.5, 0.25, 0.1)
    # from a good warm start (Ipopt's plan) with a coarse bundle some steps are worse at every
    # length: then the iterate stays (measured: seeds 3 and 4 of 5)
    optimal = dataclasses.replace(p, warm_start=solvers.make("ipopt").plan(p).controls)
    steps = []
    for seed in range(5):
        planner = _ienks(ensemble=30, perturbation=0.3)
        planner.reset(seed)
        plan = planner.plan(optimal)
        assert plan.info["objective"] <= objective(optimal.warm_start) + 1e-9
        steps.append(plan.info["step"])
    assert 0.0 in steps, steps


def test_control_box_bites():
    """The box is active (the unconstrained optimum goes to 0.96): the bound barrier keeps the
    iterate inside it, where the clip alone would sit on it, at a cost near the
    box-constrained optimum (the bounded QP; measured 1.08x: the soft barrier keeps a
    distance from the bound)."""
    tight = tracking_problem(15, 0.5)
    u_box = qp_optimum(tight, bounded=True)
    assert qp_optimum(tracking_problem(15, 1e3)).max() > 0.9  # what the box takes away
    best = float(tight.cost(tight.rollout(u_box), u_box))
    plan = _ienks(ensemble=40, beta=20.0).plan(tight)
    assert plan.controls.max() < 0.45 and plan.cost < 1.1 * best, (plan.controls.max(), plan.cost, best)
    clipped = _ienks(ensemble=40, bound_barrier=False).plan(tight)  # the projection alone
    assert clipped.controls.max() == 0.5


class NonAffineSpeedCap:
    """v <= limit + 0.1 sin(psi) + 0.05 t, a constraint that is not an `AffineFeatureConstraint`
    (evaluated through its own __call__ with an array t)."""

    ng = 1

    def __init__(self, limit):
        self.limit = limit

    def __call__(self, x, u, t):
        return (x[..., 3] - self.limit - 0.1 * np.sin(x[..., 2]) - 0.05 * np.asarray(t))[..., None]


def test_the_batched_map_calls_other_constraints_with_an_array_t(overtake):
    p = dataclasses.replace(overtake.problem_at(30, overtake.x0, horizon=6),
                            constraints=overtake.problem_at(30, overtake.x0, horizon=6).constraints
                            + (NonAffineSpeedCap(12.0),))
    vs = VirtualSystem(p, 1.0, 20.0, 0.01)
    assert vs.other
    rng = np.random.default_rng(1)
    X = p.x0 + rng.normal(0, [1.0, 1.0, 0.1, 2.0], (7, 5, 4))
    U = rng.normal(0, 0.2, (7, 5, 2))
    h = vs.predict_all(X, U)
    for t in range(7):
        np.testing.assert_allclose(h[t][:, vs.rows(t)], vs.predict(np.concatenate([X[t], U[t]], -1), t), rtol=1e-12)


def test_a_non_finite_bundle_is_an_error_not_a_silent_step():
    from conftest import LinearModel

    class NaNModel(LinearModel):
        def step(self, x, u):
            out = super().step(x, u)
            if len(out) > 4:  # only the bundle, not the line search's candidates
                out[3, 0] = np.nan
            return out
    p = dataclasses.replace(tracking_problem(10), model=NaNModel([[1, 0.1], [0, 1]], [[0.005], [0.1]]))
    for N in (10, 12, 40):  # the subspace, the orthonormalised and the Gram branch (n = 11)
        with pytest.raises(FloatingPointError, match="non-finite"):
            _ienks(ensemble=N).plan(p)


def test_a_step_length_that_fails_is_not_taken_but_a_shorter_one_is():
    from conftest import LinearModel

    class FragileModel(LinearModel):  # NaN beyond |u| = 0.6, where the full step goes (0.96)
        def step(self, x, u):
            out = super().step(x, u)
            out[np.abs(np.asarray(u)[..., 0]) > 0.6] = np.nan
            return out
    p = dataclasses.replace(tracking_problem(10), model=FragileModel([[1, 0.1], [0, 1]], [[0.005], [0.1]]))
    plan = _ienks(ensemble=40, bound_barrier=False, cold_passes=1, perturbation=1e-3).plan(p)
    assert plan.info["step"] == 0.5 and np.all(np.isfinite(plan.states)), plan.info


def test_one_planner_serves_several_horizons_and_sizes(overtake):
    """The work arrays kept between plans follow the problem's shape."""
    short, long = (overtake.problem_at(0, overtake.x0, horizon=H) for H in (8, 20))
    planner = _ienks(ensemble=30)
    for p in (short, long, short):
        planner.reset(2)
        fresh = _ienks(ensemble=30)
        fresh.reset(2)
        np.testing.assert_array_equal(planner.plan(p).controls, fresh.plan(p).controls)


@pytest.mark.parametrize("H", [40, 60])
@pytest.mark.parametrize("N", [50, 200])
def test_closed_loop_overtake(N, H, overtake):
    """The code defaults, 120 steps: no collision, margin violation or rejected plan, and past
    the first vehicle (Algorithm 1 brakes through most of N = 50, H = 60: test_enks.py)."""
    ep = enkmp.closed_loop(overtake, _ienks(ensemble=N), steps=120, horizon=H, seed=0)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["margin_violations"] == 0 and m["off_road"] == 0, m
    assert m["failures"] == 0, m
    s, _ = overtake.road.project(ep.states[-1, :2])
    assert s > overtake.road.project(overtake.obstacles_at(120)[0, :2])[0]


def test_cold_starts_iterate_more(overtake):
    p = overtake.problem_at(0, overtake.x0, horizon=10)
    planner = _ienks(ensemble=30, passes=2, cold_passes=6)
    plan = planner.plan(p)
    assert plan.info["passes"] == 6
    warm = overtake.problem_at(1, overtake.plant_step(overtake.x0, plan.u), horizon=10,
                               warm_start=solvers.shift(plan.controls))
    assert planner.plan(warm).info["passes"] == 2


def test_no_update_from_what_the_plan_cannot_change(overtake):
    """Ego 0.3 m past the road edge (test_enks.py's case): the plan stays in the box and
    brings the car back on the road."""
    x = _off_road_start(overtake)
    p = overtake.problem_at(0, x, horizon=20)
    for seed in range(3):
        planner = _ienks(ensemble=100)
        planner.reset(seed)
        plan = planner.plan(p)
        g = p.constraint_values(plan.states, plan.controls)
        assert g[3:].max() < 0.0, (seed, g[3:].max())


@pytest.mark.parametrize("N", [30, 200])  # the subspace and the full-span branch at H = 20 (n = 42)
def test_float32_plans_like_float64(overtake, N):
    """Different arithmetic, the same draws: the float32 plan (tuned perturbation, the bundle
    rounded against the iterate) stays near the float64 one."""
    problem = overtake.problem_at(40, overtake.x0, horizon=20)
    p64 = solvers.make("enks", ensemble=N).plan(problem)
    p32 = solvers.make("enks", ensemble=N, dtype="float32").plan(problem)
    # measured (a cold start, 5 iterations): cost within 0.3 % at N = 30, 0.01 % at N = 200,
    # where the plans also agree to 0.022 (in 30 random directions of 42 they need not)
    assert p32.states.dtype == np.float64 and abs(p32.cost - p64.cost) < 0.005 * p64.cost, (p32.cost, p64.cost)
    if N == 200:
        assert np.abs(p32.controls - p64.controls).max() < 0.05


def test_float32_differences_are_taken_before_the_product():
    """Large innovations, small anomalies: S'W formed as E [-sum w; W] in float32 would
    cancel e_0 across N members; the step from float32 measurements (and float32 directions,
    as the planner's buffers hold them) must match float64 arithmetic on the same numbers."""
    rng = np.random.default_rng(3)
    N, n, M = 60, 20, 60  # many more directions than controls: the Gram branch, float64 only
    e0 = rng.normal(0, 1e4, M)
    Em = (e0[:, None] + np.concatenate([np.zeros((M, 1)), rng.normal(0, 1e-2, (M, N - 1))], axis=1)).astype(np.float32)
    W = np.concatenate([np.zeros((1, n)), rng.standard_normal((N - 1, n))]).astype(np.float32)
    v, L = rng.standard_normal(n), np.eye(2)
    planner = _ienks(ensemble=N)
    step32 = planner._gauss_newton_step(Em, W.copy(), v, L)
    step64 = planner._gauss_newton_step(Em.astype(np.float64), W.astype(np.float64), v, L)
    np.testing.assert_allclose(step32, step64, rtol=1e-6, atol=1e-9 * np.abs(step64).max())
