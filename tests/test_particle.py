"""The particle filter/smoother planner: exact references, log-domain weights, closed loop."""
import dataclasses

import numpy as np
import pytest

import enkmp
import solvers
from conftest import untuned, gaussian_optimum, tracking_problem
from solvers.particle import effective_sample_size, normalise_log, systematic_resample



def _particle(**options):
    """The planner with its code defaults where tuning chose others (`conftest.untuned`)."""
    return solvers.make("particle", **dict(untuned("particle"), **options))

def _linear_problem(H=8):
    return tracking_problem(H)


@pytest.mark.parametrize("smoother", ["ffbs", "backward_simulation"])
def test_linear_gaussian_smoothed_means_match_the_exact_smoother(smoother):
    p = _linear_problem()
    exact = gaussian_optimum(p)
    errors = {}
    for N in (500, 2000):
        e = []
        for seed in range(3):
            planner = _particle(ensemble=N, bound_barrier=False, smoother=smoother)
            planner.reset(seed)
            e.append(np.sqrt(np.mean((planner.plan(p).info["raw_controls"] - exact) ** 2)))
        errors[N] = float(np.mean(e))
    scale = np.sqrt(np.mean(exact ** 2))
    # Monte-Carlo error ~ N^(-1/2): measured 34 % and 12 % (FFBS), 43 % and 18 % (backward
    # simulation) of the controls' size at N = 500 and 2000
    assert errors[2000] < 0.2 * scale, (errors, scale)
    assert errors[2000] < errors[500] / 1.4, (errors, scale)


def test_weights_normalise_without_underflow():
    logw = np.array([-1e6, -1e6 - 1.0, -1e6 - 50.0])
    w = normalise_log(logw)
    assert np.isclose(w.sum(), 1.0) and np.all(np.isfinite(w)) and w[0] > w[1] > w[2] > 0
    # a problem whose residuals are enormous: every likelihood underflows in the linear domain
    p = dataclasses.replace(_linear_problem(), reference=np.full((9, 2), 1e4))
    plan = _particle(ensemble=200, bound_barrier=False).plan(p)
    assert np.all(np.isfinite(plan.controls)) and np.all(plan.info["ess"] >= 1.0 - 1e-9)


def test_systematic_resampling():
    rng = np.random.default_rng(0)
    w = np.array([0.5, 0.25, 0.125, 0.125])
    counts = np.bincount(systematic_resample(w, rng), minlength=4)
    np.testing.assert_array_equal(counts, [2, 1, 0, 1] if counts[2] == 0 else [2, 1, 1, 0])
    big = rng.dirichlet(np.ones(50))
    idx = systematic_resample(big, rng)
    # systematic resampling keeps each count within one of N w_i
    assert np.all(np.abs(np.bincount(idx, minlength=50) - 50 * big) < 1.0 + 1e-9)


def test_effective_sample_size_of_known_weights():
    assert effective_sample_size(np.full(8, 1 / 8)) == pytest.approx(8.0)
    assert effective_sample_size(np.array([1.0, 0, 0, 0])) == pytest.approx(1.0)
    assert effective_sample_size(np.array([0.5, 0.5, 0, 0])) == pytest.approx(2.0)


def test_ess_follows_how_informative_the_measurements_are(overtake):
    # an almost flat likelihood leaves the weights uniform: ESS = N at every step
    flat = dataclasses.replace(_linear_problem(), state_weight=np.diag([1e-8, 1e-8]))
    ess = _particle(ensemble=100, bound_barrier=False, resample_threshold=0.0).plan(flat).info["ess"]
    np.testing.assert_allclose(ess, 100.0, rtol=1e-3)
    # a sharp one concentrates them
    sharp = dataclasses.replace(_linear_problem(), state_weight=np.diag([1e4, 1e4]))
    plan = _particle(ensemble=100, bound_barrier=False, resample_threshold=0.0).plan(sharp)
    assert plan.info["ess"].shape == (sharp.horizon + 1,) and plan.info["min_ess"] < 10
    assert plan.info["min_ess"] == pytest.approx(plan.info["ess"].min())
    real = _particle(ensemble=100).plan(overtake.problem_at(0, overtake.x0)).info["ess"]
    assert real.shape == (41,) and np.all((real >= 1 - 1e-9) & (real <= 100 + 1e-9))


def test_closed_loop_overtake(overtake):
    ep = enkmp.closed_loop(overtake, _particle(ensemble=200), steps=120, horizon=40)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["off_road"] == 0 and m["failures"] == 0, m
    s, _ = overtake.road.project(ep.states[-1, :2])
    assert s > overtake.road.project(overtake.obstacles_at(120)[0, :2])[0]


def test_options():
    with pytest.raises(ValueError, match="smoother"):
        _particle(smoother="rts")
    with pytest.raises(ValueError, match="resample_threshold"):
        _particle(resample_threshold=2.0)
    assert solvers.make("particle", ensemble=50, smoother="backward_simulation").name == \
        "particle[ensemble=50,smoother=backward_simulation]"
