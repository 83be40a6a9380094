"""`enks` with scheme="iterative": the iterative ensemble smoother of the virtual system
(`EnKS._plan_iterative`) against exact answers on the linear-Gaussian problem, and its
options, names and closed loop."""
import dataclasses

import numpy as np
import pytest

import solvers
from conftest import qp_optimum, tracking_problem
from enkmp.closed_loop import closed_loop
from solvers.virtual_system import VirtualSystem


def _iterative(**options):
    return solvers.make("enks", scheme="iterative", bound_barrier=False, **options)


def _plan(problem, seed=0, **options):
    planner = _iterative(**options)
    planner.reset(seed)
    return planner.plan(problem)


def _posterior_covariance(p):
    """(A'A + blockdiag(Q))^{-1} for the linear problem's whitened residuals e(U) = A U + b:
    the exact posterior covariance of the controls (A from exact differences: e is affine)."""
    planner = _iterative(ensemble=10)
    vs = VirtualSystem(p, planner.alpha, planner.beta, planner.r_eta, False)
    H1, nu = p.horizon + 1, p.nu
    n = H1 * nu
    basis = np.concatenate([np.zeros((1, n)), np.eye(n)]).reshape(n + 1, H1, nu).transpose(1, 0, 2)
    _, E = planner._objective(p, vs, p.model, np.ascontiguousarray(basis), {})
    A = E[:, 1:] - E[:, :1]
    return np.linalg.inv(A.T @ A + np.kron(np.eye(H1), p.input_weight))


def test_exact_once_the_ensemble_spans_the_controls():
    """Linear model, no barriers: e(U) is affine, so the ensemble's regression is exact and
    the damped steps converge to the optimum of the subspace the draws span (the damping
    falls tenfold per step taken: one undamped step would be exact at once). With N - 1 >= n
    anomalies that is every control: the exact optimum. With fewer the error shrinks as N
    grows (the subspace grows): the N - 1 < n case is not exact, so the test fails if the
    step is taken in anything but the anomalies' row space with the exact prior."""
    p = tracking_problem(H=15)  # n = 16 controls
    u_qp = qp_optimum(p)
    scale = np.sqrt(np.mean(u_qp ** 2))
    n = p.horizon + 1
    for seed in (0, 1):
        for N in (n + 1, 3 * n):  # N - 1 = n: the smallest full ensemble; 3n: the row-space projection matters
            plan = _plan(p, seed, ensemble=N, iterations=6)
            np.testing.assert_allclose(plan.controls, u_qp, atol=1e-6 * scale)
            assert plan.info["steps_taken"] == 6
    first = _plan(p, 0, ensemble=n + 1, iterations=1).controls
    assert np.abs(first - u_qp).max() > 0.1 * scale  # one step at lambda = 1 is damped
    errors = [np.mean([np.sqrt(np.mean((_plan(p, s, ensemble=N, iterations=6).controls - u_qp) ** 2))
                       for s in range(4)]) for N in (3, 6, 11)]
    assert errors[0] > errors[1] > errors[2] > 1e-3 * scale, (errors, scale)


def test_the_spread_is_the_posterior_spread():
    """The transform leaves anomalies whose covariance is the posterior's in their subspace,
    W (P + G'G)^{-1} W' with the exact prior P: with N - 1 >= n, the exact posterior
    (A'A + Q)^{-1}, whatever `init_spread` the draws had, and after any number of iterations
    (here 0.62-0.79 of the prior's std: the velocity is weighted so that the data inform
    every control; a stencil would leave 1e-6, no transform the draws' spread). `relaxation`
    g mixes C_post and the draws' C_0: g = 1 keeps the draws' spread, g = 0.5 lies between."""
    p = dataclasses.replace(tracking_problem(H=15), state_weight=np.diag([1.0, 50.0]))
    exact = np.sqrt(np.diag(_posterior_covariance(p)))
    prior = np.sqrt(1.0 / p.input_weight[0, 0])
    assert exact[:-1].max() < 0.8 * prior and exact.min() > 0.5 * prior  # informed, not collapsed
    for init_spread in (1.0, 0.3):
        for K in (1, 3):
            spread = _plan(p, 0, ensemble=40, iterations=K, init_spread=init_spread).info["control_spread"][:, 0]
            np.testing.assert_allclose(spread, exact, rtol=1e-8)
    draws = _plan(p, 0, ensemble=40, iterations=2, relaxation=1.0, init_spread=0.3).info["control_spread"][:, 0]
    assert np.abs(draws / (0.3 * prior) - 1).max() < 0.5 and np.abs(draws / exact - 1).min() > 0.3
    half = _plan(p, 0, ensemble=40, iterations=2, relaxation=0.5, init_spread=0.3).info["control_spread"][:, 0]
    assert np.all(half < exact) and np.all(half > draws)  # 0.3 prior < between < posterior, control by control


def test_damped_steps_lower_the_objective(overtake, near_car):
    """With barriers (15 m behind overtake's first car, H = 15: live collision rows) every step
    taken lowers J (a step is taken only if it does); at least one is taken, and the plan is
    the last one's."""
    p = overtake.problem_at(0, near_car, horizon=15)
    for seed in (0, 1):
        plan = _plan(p, seed, ensemble=40, iterations=5)
        info = plan.info
        assert info["steps_taken"] >= 1 and info["objective"] < info["objective_start"]
        J = solvers.make("enks", scheme="iterative", ensemble=10, bound_barrier=False)
        vs = VirtualSystem(p, J.alpha, J.beta, J.r_eta, False)
        value = J._objective(p, vs, p.model, info["raw_controls"][:, None, :], {})[0][0]
        np.testing.assert_allclose(value, info["objective"], rtol=1e-10)


def test_options_names_and_refusals():
    assert solvers.make("enks", ensemble=50, scheme="iterative").name == "enks[ensemble=50,iterations=3,scheme=iterative]"
    planner = solvers.make("enks", ensemble=50, scheme="iterative", iterations=3)
    assert planner.name == "enks[ensemble=50,iterations=3,scheme=iterative]" and planner.iterations == 3
    spelled = solvers.key_options("enks", solvers.options_of("enks", scheme="iterative"))
    assert spelled == solvers.key_options("enks", solvers.options_of("enks", scheme="iterative", iterations=3))
    # an option of the other scheme would change nothing: refused, naming the option
    for options, word in (({"iterations": 2}, "iterations"), ({"relaxation": 0.5}, "relaxation")):
        with pytest.raises(ValueError, match=word):
            solvers.make("enks", **options)
    for options, word in (({"passes": 2}, "passes"), ({"return_covariance": True}, "return_covariance"),
                          ({"iterations": 0}, "iterations"), ({"relaxation": 1.5}, "relaxation")):
        with pytest.raises(ValueError, match=word):
            solvers.make("enks", scheme="iterative", **options)
    with pytest.raises(ValueError, match="scheme"):
        solvers.make("enks", scheme="ienks")
    # Algorithm 1's tuned record is Algorithm 1's: it does not apply to the iterative scheme
    assert solvers.tuned("enks", {"scheme": "iterative"}, 60) == {}
    assert solvers.tuned("enks", {}, 60) and solvers.tuned("enks", {}, 60) == solvers.tuned("enks", {"scheme": "sequential"}, 60)


def test_closed_loop_overtake_and_seeds(overtake):
    """40 steps of `overtake` at H = 20, N = 40: no rejected plan, no collision, the same
    run for a seed and another for another seed."""
    def run(seed):
        return closed_loop(overtake, solvers.make("enks", horizon=20, ensemble=40, scheme="iterative"),
                           steps=40, seed=seed, horizon=20)
    first, again, other = run(3), run(3), run(4)
    assert not first.failed.any() and first.obstacle_gap.min() > 0
    np.testing.assert_array_equal(first.controls, again.controls)
    assert not np.allclose(first.controls, other.controls)
    assert sum(i["steps_taken"] for i in first.plan_info) > len(first.plan_info)  # more than one step per plan


def test_rate_limited_plans_are_projected(overtake):
    """Under rate limits the plan's changes are projected onto them, u_0 against u_prev included."""
    p = overtake.problem_at(0, overtake.x0, horizon=15, u_prev=np.array([0.0, -0.1]))
    p = dataclasses.replace(p, du_max=np.array([0.5, 0.04]))
    plan = solvers.make("enks", horizon=15, ensemble=40, scheme="iterative").plan(p)
    assert float(p.rate_excess(plan.controls).max()) <= 1e-12
    raw = np.clip(plan.info["raw_controls"], p.u_min, p.u_max)
    assert float(p.rate_excess(raw).max()) > 0.01  # the projection acts: the barrier alone does not hold them


def test_causal_localisation_regresses_each_step_on_its_past():
    """`localisation="causal"`: on the linear problem the per-step regression recovers the
    true sensitivities, which are zero on every later control, so the steps reach the exact
    optimum as soon as each step's past is spanned; with N - 1 < n the localised step, which
    may leave the draws' span, is closer to the optimum than the global one; and
    `_causal_regression` keeps no sensitivity to a future control."""
    from solvers.enks import _causal_regression

    p = tracking_problem(H=15)
    u_qp = qp_optimum(p)
    scale = np.sqrt(np.mean(u_qp ** 2))
    n = p.horizon + 1
    plan = _plan(p, 0, ensemble=n + 1, iterations=6, localisation="causal")
    np.testing.assert_allclose(plan.controls, u_qp, atol=1e-6 * scale)
    errors = {loc: np.mean([np.sqrt(np.mean((_plan(p, s, ensemble=8, iterations=6, localisation=loc).controls
                                             - u_qp) ** 2)) for s in range(4)]) for loc in ("none", "causal")}
    assert errors["causal"] < 0.75 * errors["none"], errors  # measured: 0.24 against 0.40 of the optimum's scale
    rng = np.random.default_rng(0)
    G = _causal_regression(rng.standard_normal((4 * 3, 10)), rng.standard_normal((4 * 2, 10)), 3, 2)
    for t in range(4):
        assert np.all(G[t * 3:(t + 1) * 3, (t + 1) * 2:] == 0) and np.any(G[t * 3:(t + 1) * 3, :(t + 1) * 2] != 0)
    with pytest.raises(ValueError, match="localisation"):
        solvers.make("enks", localisation="causal")
    with pytest.raises(ValueError, match="localisation"):
        solvers.make("enks", scheme="iterative", localisation="gaspari")


def _planar_problem(H=8):
    """Two double integrators (x and y) with coupled inputs: nu = 2, a non-diagonal Q, so the
    (H+1, nu) orderings, the block-diagonal prior and the causal blocks meet an exact answer."""
    from conftest import LinearModel
    from solvers import Problem

    dt = 0.1
    A = np.kron(np.eye(2), [[1, dt], [0, 1]])
    B = np.kron(np.eye(2), [[0.5 * dt * dt], [dt]])
    ref = np.zeros((H + 1, 4))
    ref[:, 0], ref[:, 2] = 1.0, -0.5
    return Problem(model=LinearModel(A, B, dt), x0=np.zeros(4), reference=ref, state_weight=np.diag([1.0, 0.1, 2.0, 0.1]),
                   input_weight=np.array([[0.5, 0.2], [0.2, 0.3]]), u_min=np.full(2, -1e3), u_max=np.full(2, 1e3))


@pytest.mark.parametrize("localisation", ["none", "causal"])
def test_two_inputs_and_a_coupled_prior_meet_the_exact_answers(localisation):
    p = _planar_problem()
    u_qp = qp_optimum(p)
    n = (p.horizon + 1) * p.nu
    plan = _plan(p, 0, ensemble=n + 1, iterations=6, localisation=localisation)
    np.testing.assert_allclose(plan.controls, u_qp, atol=1e-6 * np.abs(u_qp).max())
    if localisation == "none":  # the subspace transform is exact with N - 1 >= n
        exact = np.sqrt(np.diag(_posterior_covariance(p))).reshape(p.horizon + 1, p.nu)
        np.testing.assert_allclose(plan.info["control_spread"], exact, rtol=1e-8)


def test_a_member_the_model_cannot_take_stops_the_iterations_and_says_so():
    """A model that returns NaN beyond |u| > 50 (a member far out in the prior's tail when
    the prior is wide): the plan keeps the last good iterate and counts the members."""
    p = tracking_problem(H=10, input_weight=1e-4)  # prior std 100

    class Fragile:
        nx, nu, dt = 2, 1, 0.1

        def step(self, x, u):
            bad = np.abs(np.asarray(u)[..., 0]) > 50
            return np.where(bad[..., None], np.nan, p.model.step(x, u))

    q = dataclasses.replace(p, model=Fragile())
    plan = _plan(q, 0, ensemble=20, iterations=3)
    assert plan.info["nonfinite_members"] > 0 and plan.info["steps_taken"] == 0
    np.testing.assert_array_equal(plan.controls, np.zeros_like(plan.controls))  # the start, untouched


def test_correlated_draws_keep_the_prior_marginals_and_correlate_as_an_ar1():
    from solvers.enks import _correlated

    white = np.random.default_rng(0).standard_normal((40000, 30, 2))
    assert _correlated(white, 0.0) is white
    z = _correlated(white, 0.8)
    np.testing.assert_allclose(z.var(axis=0), 1.0, atol=0.03)  # every step, every input
    for lag in (1, 4):
        r = np.mean([np.corrcoef(z[:, t, i], z[:, t + lag, i])[0, 1] for t in (0, 10, 25) for i in (0, 1)])
        assert abs(r - 0.8 ** lag) < 0.02, (lag, r)
    assert abs(np.corrcoef(z[:, 5, 0], z[:, 5, 1])[0, 1]) < 0.02  # the inputs stay independent


def test_correlated_draws_change_the_subspace_not_the_answer():
    """draw_correlation only changes which subspace the draws span: with N - 1 >= n the
    iterates reach the exact optimum and the exact posterior spread all the same; with
    N - 1 < n on a problem whose optimum is smooth (a tracking error decaying over the
    horizon), correlated draws come closer to it than independent ones at every N, and
    closer as N grows (8 seeds each)."""
    p = tracking_problem(H=15)
    u_qp = qp_optimum(p)
    scale = np.sqrt(np.mean(u_qp ** 2))
    n = p.horizon + 1
    plan = _plan(p, 0, ensemble=n + 1, iterations=6, draw_correlation=0.9)
    np.testing.assert_allclose(plan.controls, u_qp, atol=1e-6 * scale)
    exact = np.sqrt(np.diag(_posterior_covariance(p)))
    np.testing.assert_allclose(plan.info["control_spread"][:, 0], exact, rtol=1e-8)

    def error(N, rho):
        return np.mean([np.sqrt(np.mean((_plan(p, s, ensemble=N, iterations=6, draw_correlation=rho).controls
                                         - u_qp) ** 2)) for s in range(8)]) / scale

    white = [error(N, 0.0) for N in (3, 6, 11)]
    smooth = [error(N, 0.9) for N in (3, 6, 11)]
    assert all(c < 0.9 * w for c, w in zip(smooth, white)), (smooth, white)
    assert smooth[0] > smooth[1] > smooth[2] > 1e-3, smooth


def test_draw_correlation_is_the_iterative_schemes_and_named():
    planner = solvers.make("enks", ensemble=50, scheme="iterative", draw_correlation=0.9)
    assert planner.name == "enks[ensemble=50,draw_correlation=0.9,iterations=3,scheme=iterative]"
    assert solvers.make("enks", ensemble=50, scheme="iterative", draw_correlation=0.0).name == \
        "enks[ensemble=50,iterations=3,scheme=iterative]"
    with pytest.raises(ValueError, match="draw_correlation"):
        solvers.make("enks", draw_correlation=0.5)  # Algorithm 1's draws are its prior: not this option
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="draw_correlation"):
            solvers.make("enks", scheme="iterative", draw_correlation=bad)
    with pytest.raises(ValueError, match="draw_correlation"):  # its whitening assumes independent draws
        solvers.make("enks", scheme="iterative", localisation="causal", draw_correlation=0.5)


def test_cold_iterations_apply_to_a_plan_without_a_warm_start():
    """The first plan (no warm start: zero controls, far from the optimum) takes
    cold_iterations, a warm-started one `iterations`; on the linear problem the cold plan with
    more iterations comes closer to the optimum; cold_iterations equal to iterations is the
    default planner, one name and one key."""
    p = tracking_problem(H=15)
    u_qp = qp_optimum(p)
    n = p.horizon + 1
    cold = _plan(p, 0, ensemble=n + 1, iterations=1, cold_iterations=6)
    plain = _plan(p, 0, ensemble=n + 1, iterations=1)
    assert cold.info["iterations"] == 6 and plain.info["iterations"] == 1
    assert np.abs(cold.controls - u_qp).max() < 1e-3 * np.abs(plain.controls - u_qp).max()
    warm = _plan(dataclasses.replace(p, warm_start=np.zeros((n, 1))), 0, ensemble=n + 1, iterations=1,
                 cold_iterations=6)
    assert warm.info["iterations"] == 1
    np.testing.assert_array_equal(warm.controls, plain.controls)  # the same start, the same one iteration
    same = solvers.make("enks", scheme="iterative", cold_iterations=3)
    assert same.name == solvers.make("enks", scheme="iterative").name and same.cold_iterations is None
    assert solvers.key_options("enks", solvers.options_of("enks", scheme="iterative", cold_iterations=3)) == \
        solvers.key_options("enks", solvers.options_of("enks", scheme="iterative"))
    with pytest.raises(ValueError, match="cold_iterations"):
        solvers.make("enks", cold_iterations=5)
    with pytest.raises(ValueError, match="cold_iterations"):
        solvers.make("enks", scheme="iterative", cold_iterations=0)


def test_the_posterior_root_survives_a_stiff_barriers_round_off():
    """(P + G'G)^{-1/2} with G'G of 1e18 and rank one (a stiff barrier's sensitivities): the
    eigenvalues of P + G'G below P's smallest are round-off, and the root raises them to it,
    so it stays finite and no wider than P's own inverse root; on a well-conditioned matrix
    it is the exact inverse root."""
    from solvers.enks import _inverse_root

    rng = np.random.default_rng(0)
    n = 40
    P = np.diag(rng.uniform(1.0, 2.0, n))
    g = rng.standard_normal((1, n)) * 1e9
    M = P + g.T @ g
    assert np.linalg.eigvalsh(M)[0] < 0.5  # round-off below P's floor of 1 (some below zero)
    root = _inverse_root(M, np.linalg.eigvalsh(P)[0])
    assert np.all(np.isfinite(root))
    assert np.linalg.norm(root, 2) <= 1.0 / np.sqrt(np.linalg.eigvalsh(P)[0]) * (1 + 1e-12)  # no spread above P's
    # the floor itself: an eigenvalue below it (here 1e-3 and -1e-3 where P's smallest is 1) is
    # raised to it, one above it is left alone
    vec = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    for low in (1e-3, -1e-3):
        lam = np.array([low, 4.0, 9.0])
        np.testing.assert_allclose(_inverse_root((vec * lam) @ vec.T, 1.0), (vec / np.sqrt([1.0, 4.0, 9.0])) @ vec.T,
                                   atol=1e-12)
    A = rng.standard_normal((n, n))
    well = P + A.T @ A
    r = _inverse_root(well, np.linalg.eigvalsh(P)[0])
    np.testing.assert_allclose(r @ well @ r, np.eye(n), atol=1e-10)
