"""Rate limits (`Problem.du_max`) in the estimation planners: the virtual system's rate rows,
phi(+-(u_t - u_{t-1}) / du_max - 1), measured at every step against the previous control
(u_prev at t = 0), in `enks`, `particle` and `ieks`."""
import copy
import dataclasses

import numpy as np
import pytest

import scenarios
import solvers
from enkmp.closed_loop import RATE_TOLERANCE
from solvers import lq
from solvers.virtual_system import VirtualSystem
from test_ieks import _exact_gauss_newton_step

H = 20
U_PREV = np.array([0.0, -0.1])  # the wheel at -0.1 rad: the road bends left, the plans want +0.07 at once, 4 steps away


@pytest.fixture(scope="module")
def comfort():
    """`overtake` with the [comfort] limits: |delta'| <= 0.4 rad/s, |a'| <= 5 m/s^3, i.e.
    du_max = [0.5, 0.04] per step of 0.1 s."""
    sc = scenarios.load("overtake")
    config = copy.deepcopy(sc.config)
    config["comfort"] = {"lat_accel_max": 4.0, "steer_rate_max": 0.4, "jerk_max": 5.0}
    return type(sc)(config)


@pytest.fixture(scope="module")
def limited(comfort):
    p = comfort.problem_at(0, comfort.x0, H, u_prev=U_PREV)
    np.testing.assert_allclose(p.du_max, [0.5, 0.04])
    return p


def planner_is_stochastic(name):
    return solvers.make(name, horizon=H).stochastic


def _excess(p, plan):
    """The worst rate excess, as a fraction of the limit, of what the barrier made: the
    smoothed mean before enks's and particle's projection onto the rates (`raw_controls`,
    clipped to the bounds; ieks's plan itself), which `judge` would hold to RATE_TOLERANCE."""
    controls = np.clip(plan.info.get("raw_controls", plan.controls), p.u_min, p.u_max)
    return float((p.rate_excess(controls) / p.du_max).max())


@pytest.mark.parametrize("name", ["enks", "particle"])
def test_the_plan_is_projected_onto_the_rates(limited, name):
    planner = solvers.make(name, horizon=H, ensemble=50)
    planner.reset(0)
    plan = planner.plan(limited)
    assert float(limited.rate_excess(plan.controls).max()) <= 1e-12
    assert _excess(limited, plan) > 0.05  # at N = 50 the barrier alone leaves the rates broken: the projection acts


# enks: Algorithm 1 (one pass) at N = 100 left the acceleration's changes 30-75 % over the
# limit on this problem (seeds 0-2; 16-40 % at N = 300): one linear update per step does
# not pull a broad ensemble under a hinge. Three ES-MDA passes do (-0.19 to -0.40).
# particle: at N = 200 the weights collapse onto a few ancestries (the prior proposes each
# u_t without regard to u_{t-1}, and only some 15 % of the steering draws land within 0.04
# of their ancestor's), and the plan is close to one particle's trajectory: measured 0.09,
# -0.11, -0.21, -0.04 (seeds 0-3), so its bound is looser; at N = 500 every seed held the
# 5 % (-0.03 to -0.13), at 5x the time.
PLANNERS = {
    "enks": (dict(ensemble=100, passes=3), RATE_TOLERANCE),
    "particle": (dict(ensemble=200), 0.15),
    "ieks": ({}, RATE_TOLERANCE),
}


@pytest.mark.parametrize("name", list(PLANNERS))
def test_the_rate_rows_hold_the_plan_within_the_limits(name, limited):
    """With the rate rows the plan's changes stay within RATE_TOLERANCE of each limit (a
    looser bound for the particle planner at N = 200, above), u_0 against u_prev included;
    without them (du_max None, the same problem otherwise) the same planner breaks the
    limits many times over, so the test fails if the rows are dropped."""
    free = dataclasses.replace(limited, du_max=None)
    options, bound = PLANNERS[name]
    for seed in (0, 1) if planner_is_stochastic(name) else (0,):
        planner = solvers.make(name, horizon=H, **options)
        planner.reset(seed)
        plan = planner.plan(limited)
        assert plan.status == "ok"
        assert _excess(limited, plan) <= bound, (seed, _excess(limited, plan))
        planner.reset(seed)
        unlimited = planner.plan(free)
        assert _excess(limited, unlimited) > 1.0, (seed, _excess(limited, unlimited))


@pytest.mark.parametrize("name, options", [("enks", {"ensemble": 40, "dtype": "float32"}),
                                           ("enks", {"ensemble": 40, "passes": 2}),
                                           ("particle", {"ensemble": 60, "smoother": "backward_simulation"}),
                                           ("ieks", {})])
def test_without_u_prev_u0_is_free_and_the_rest_is_held(comfort, name, options):
    """No u_prev: the rate rows are not measured at t = 0 (u_0 may jump), but are at t >= 1;
    a limit on the steering alone (the acceleration free); the variants run (float32, ES-MDA,
    backward simulation)."""
    base = comfort.problem_at(0, comfort.x0, 8, u_prev=U_PREV)
    p = dataclasses.replace(base, u_prev=None, du_max=np.array([np.inf, 0.04]))
    planner = solvers.make(name, horizon=8, **options)
    planner.reset(0)
    plan = planner.plan(p)
    assert plan.status == "ok" and np.isinf(p.rate_excess(plan.controls)[0]).all()
    assert np.isinf(p.rate_excess(plan.controls)[:, 0]).all()
    assert p.rate_excess(plan.controls)[1:, 1].max() / 0.04 <= RATE_TOLERANCE  # measured -0.30 to -0.62


def test_the_steering_limit_binds_at_t0(limited):
    """u_prev is chosen so that the limit binds at t = 0: unlimited, ieks turns the wheel back
    by more than 0.04 at once; limited, by the limit (within the tolerance)."""
    free = solvers.make("ieks", horizon=H).plan(dataclasses.replace(limited, du_max=None))
    assert abs(free.controls[0, 1] - U_PREV[1]) > 1.5 * limited.du_max[1]
    plan = solvers.make("ieks", horizon=H).plan(limited)
    change = abs(plan.controls[0, 1] - U_PREV[1])
    assert 0.5 * limited.du_max[1] < change <= (1 + RATE_TOLERANCE) * limited.du_max[1]


@pytest.mark.parametrize("options", [{}, {"passes": 2}], ids=["algorithm1", "passes=2"])
def test_the_ensemble_space_form_equals_the_literal_update(comfort, options):
    """`_smooth_fast` (the rate rows at t read stored[t-1]; T_t corrects u_{t-1} through the
    backward accumulation) against `_smooth_full` (every block updated literally), on the
    rate-limited problem; and the rows do change the plan."""
    p = comfort.problem_at(0, comfort.x0, horizon=10, u_prev=U_PREV)
    fast = solvers.make("enks", ensemble=60, **options).plan(p)
    full = solvers.make("enks", ensemble=60, return_covariance=True, **options).plan(p)
    np.testing.assert_allclose(full.info["raw_controls"], fast.info["raw_controls"], atol=1e-9)
    np.testing.assert_allclose(full.info["u0_spread"], fast.info["u0_spread"], rtol=1e-8)
    free = solvers.make("enks", ensemble=60, **options).plan(dataclasses.replace(p, du_max=None))
    assert np.abs(free.info["raw_controls"] - fast.info["raw_controls"]).max() > 0.1


def test_the_rate_rows_are_the_normalised_barrier(limited):
    """h's last 2 n_rate rows at step t are phi(d - 1), phi(-d - 1), d = (u_t - u_{t-1}) / du_max,
    with u_{-1} = u_prev; noise sqrt(r_eta); measured at t = 0 only with a u_prev; a free input
    (inf) has none; `predict_all` reads each trajectory's own u_{t-1}."""
    alpha, beta, r_eta = 2.0, 20.0, 0.01
    phi = lambda s: np.logaddexp(0.0, beta * s) / alpha  # noqa: E731
    vs = VirtualSystem(limited, alpha, beta, r_eta)
    plain = VirtualSystem(dataclasses.replace(limited, du_max=None), alpha, beta, r_eta)
    assert vs.rate_size == 4 and vs.size == plain.size + 4 and vs.size_at(0) == plain.size_at(0) + 4
    np.testing.assert_array_equal(vs.noise_std[-4:], np.sqrt(r_eta))
    rng = np.random.default_rng(0)
    X = rng.normal(0, 1, (H + 1, 5, 4))
    U = rng.normal(0, 0.05, (H + 1, 5, 2))
    before = np.concatenate([np.broadcast_to(U_PREV, (1, 5, 2)), U[:-1]])
    d = (U - before) / limited.du_max
    expected = np.concatenate([phi(d - 1), phi(-d - 1)], axis=-1)
    np.testing.assert_allclose(vs.predict_all(X, U)[..., -4:], expected, rtol=1e-12)
    np.testing.assert_allclose(vs.predict_all(X, U)[..., :-4], plain.predict_all(X, U), rtol=1e-12)
    for t in (0, 3):
        xu = np.concatenate([X[t], U[t]], axis=-1)
        got = vs.predict(xu, t, u_before=U[t - 1] if t else None)
        np.testing.assert_allclose(got[:, -4:], expected[t], rtol=1e-12)
        np.testing.assert_allclose(got[:, :-4], plain.predict(xu, t), rtol=1e-12)
    np.testing.assert_allclose(vs.rate_log_likelihood(U[2], U[3]), -0.5 * (expected[3] ** 2).sum(-1) / r_eta,
                               rtol=1e-12)
    f32 = VirtualSystem(limited, alpha, beta, r_eta, dtype=np.float32)
    xu = np.concatenate([X[3], U[3]], axis=-1).astype(np.float32)
    got = f32.predict(xu, 3, u_before=U[2].astype(np.float32))
    assert got.dtype == np.float32 and f32.rate_barrier(U[2], U[3]).dtype == np.float32  # no promotion
    np.testing.assert_allclose(got[:, -4:], expected[3], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="u_before"):
        vs.predict(np.concatenate([X[1], U[1]], axis=-1), 1)
    no_prev = VirtualSystem(dataclasses.replace(limited, u_prev=None), alpha, beta, r_eta)
    assert no_prev.size == vs.size and no_prev.size_at(0) == plain.size_at(0)  # no u_{-1}: none at t = 0
    one = VirtualSystem(dataclasses.replace(limited, du_max=np.array([np.inf, 0.04])), alpha, beta, r_eta)
    assert one.rate_size == 2
    np.testing.assert_allclose(one.predict_all(X, U)[..., -2:], expected[..., [1, 3]], rtol=1e-12)


def test_the_ieks_step_is_the_gauss_newton_step_with_rate_rows(comfort):
    """The augmented smoother (state [x_t; u_{t-1}]) on the rate-limited problem, H = 8: the
    banded KKT step and the adjoint gradient equal the dense Gauss-Newton step and gradient
    of the whole horizon's Jacobian (whose rate rows couple u_{t-1} and u_t); a warm start
    that breaks the limits, so that the rate rows are active."""
    base = comfort.problem_at(20, comfort.x0, horizon=8, u_prev=U_PREV)
    U = np.tile([0.8, 0.05], (9, 1)) + np.random.default_rng(3).normal(0, 0.05, (9, 2))
    p = dataclasses.replace(base, warm_start=U)
    assert (p.rate_excess(U) > 0).any()
    planner = solvers.make("ieks", horizon=8)
    vs = VirtualSystem(p, planner.alpha, planner.beta, planner.r_eta, planner.bound_barrier)
    exact, exact_grad = _exact_gauss_newton_step(p, vs, U)
    X = np.array(p.rollout(U))
    AB, (HtH, g) = planner._linearise(p, vs, X, U)
    assert AB.shape == (8, p.nx + 2 * p.nu, p.nx + p.nu)
    Q = p.input_weight
    np.testing.assert_allclose(lq.solve(AB, HtH, g, U, Q), exact, atol=1e-5 * np.abs(exact).max())
    np.testing.assert_allclose(lq.gradient(AB, g, U, Q).ravel(), exact_grad,
                               atol=1e-6 * np.abs(exact_grad).max())


def test_the_particle_backward_factor_includes_the_rate_term(limited):
    """The backward pass's pairwise factor between particle i at t and j at t+1 is the
    transition kernel plus the rate rows' log-likelihood of u_{t+1}^j - u_t^i."""
    planner = solvers.make("particle", horizon=H, ensemble=6)
    vs = VirtualSystem(limited, planner.alpha, planner.beta, planner.r_eta)
    rng = np.random.default_rng(1)
    xu = rng.normal(0, 0.05, (H + 1, 6, 6))
    predicted = rng.normal(0, 1, (H + 1, 6, 4))
    t, later = 4, np.array([5, 0, 2])
    got = planner._log_pairwise(vs, xu, predicted, t, later)
    kernel = planner._log_kernel(vs, xu[t + 1, later, :4], predicted[t + 1])
    for i in range(6):
        for m, j in enumerate(later):
            rate = vs.rate_barrier(xu[t, i, 4:], xu[t + 1, j, 4:])
            assert got[i, m] == pytest.approx(kernel[i, m] - 0.5 * np.sum(rate ** 2) / planner.r_eta, rel=1e-12)


def test_the_backward_rate_term_matters_when_the_kernel_is_wide(limited, monkeypatch):
    """With a wide smoothing kernel (kernel_width 1) the backward pass mixes ancestries, and
    only the rate term in the pairwise factor keeps the smoothed controls within the
    limits: measured -0.13, -0.13, -0.27, -0.04 with it (seeds 0-3, N = 200), 0.52, -0.11,
    -0.19, 0.19 with the kernel alone. (With the tuned narrow kernel the pass traces each
    particle's ancestry and the forward weights carry the rate term.) The barrier is pinned to
    the one this was measured with, the particle planner's record before a7af032 (beta 2.05,
    r_eta 0.0091): at its code defaults, tuned since, the kernel alone left 0.04 at seed 0."""
    def plan():
        planner = solvers.make("particle", horizon=H, ensemble=200, kernel_width=1.0, beta=2.049556711852902,
                               r_eta=0.009056622835549632)
        planner.reset(0)
        return planner.plan(limited)

    assert _excess(limited, plan()) <= RATE_TOLERANCE
    kernel_only = lambda self, vs, xu, predicted, t, later: self._log_kernel(  # noqa: E731
        vs, xu[t + 1, later, :vs.problem.nx], predicted[t + 1])
    monkeypatch.setattr(solvers.particle.ParticlePlanner, "_log_pairwise", kernel_only)
    assert _excess(limited, plan()) > 0.2
