"""The sampling planners (mppi, random_shooting) sample within the rate limits (`Problem.du_max`)."""
import copy
import dataclasses

import numpy as np
import pytest

import enkmp
import solvers
from enkmp.closed_loop import RATE_TOLERANCE
from solvers.mppi import limit_rates_torch

H = 20
SAMPLERS = {"mppi": {"ensemble": 30}, "random_shooting": {"ensemble": 50}}
# the wheel turned to 0.1 rad at the step before: the problem wants it straight sooner than the
# steering rate (0.4 rad/s, 0.04 rad a step) lets it
U_PREV = np.array([0.0, 0.1])


@pytest.fixture(scope="module")
def comfort(overtake):
    config = copy.deepcopy(overtake.config)
    config["comfort"] = {"lat_accel_max": 4.0, "steer_rate_max": 0.4, "jerk_max": 5.0}
    return type(overtake)(config)


@pytest.fixture(scope="module")
def limited(comfort):
    problem = comfort.problem_at(0, comfort.x0, H, None, u_prev=U_PREV)
    assert problem.rate_limited and np.allclose(problem.du_max, [0.5, 0.04])
    return problem


def planner(name, seed, **options):
    p = solvers.make(name, horizon=H, **dict(SAMPLERS[name], **options))
    p.reset(seed)
    return p


def padded(actions):
    """(..., H, nu) library sequences as (..., H+1, nu) with u_H = u_{H-1}, for `rate_excess`."""
    return np.concatenate([actions, actions[..., -1:, :]], axis=-2)


def seeds(name):
    return range(2 if name == "mppi" else 3)  # mppi's solves are the slow ones


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_plans_keep_the_rate_limits_from_u_prev(name, limited):
    for seed in seeds(name):
        plan = planner(name, seed).plan(limited)
        assert limited.rate_excess(plan.controls).max() <= 1e-9, (name, seed)
        assert np.all(np.abs(plan.controls[0] - U_PREV) <= limited.du_max + 1e-9), (name, seed, plan.controls[0])


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_without_du_max_the_plans_break_the_limits(name, limited):
    """The same problem without rate limits: the plans jump (so the test above needs the projection)."""
    free = dataclasses.replace(limited, du_max=None)
    for seed in seeds(name):
        plan = planner(name, seed).plan(free)
        # past the closed loop's tolerance (5 % of the limit), at t = 0 against u_prev
        excess = limited.rate_excess(plan.controls) / limited.du_max
        assert excess[0].max() > RATE_TOLERANCE, (name, seed, plan.controls[0])


def test_mppi_costs_and_averages_rate_feasible_samples(limited):
    """Inside pytorch_mppi: the perturbed sequences it rolled out and the nominal sequence its
    update averaged from them keep the rates, u_0 against u_prev (not only the final plan,
    which `limit_rates` passes through once more)."""
    p = planner("mppi", 0)
    p.plan(limited)
    ctrl = p._ctrl
    samples, nominal = ctrl.perturbed_action.numpy(), ctrl.U.numpy()
    assert samples.shape == (SAMPLERS["mppi"]["ensemble"], H, 2)
    assert limited.rate_excess(padded(samples)).max() <= 1e-12
    assert limited.rate_excess(padded(nominal)).max() <= 1e-9
    assert np.all(samples >= limited.u_min) and np.all(samples <= limited.u_max)
    # the projection binds: without it, the samples would start around the zero nominal
    assert np.any(np.isclose(samples[:, 0, 1], U_PREV[1] - limited.du_max[1]))


def test_mppi_warm_start_takes_this_problems_u_prev(comfort, limited):
    """The next solve shifts the library's nominal sequence; after a fallback the control last
    applied is not the plan's u_0, and the samples follow the new u_prev, not the old one."""
    p = planner("mppi", 1)
    first = p.plan(limited)
    u_prev = np.array([-0.4, -0.1])  # say the fallback braked and steered the other way
    x1 = comfort.plant_step(comfort.x0, u_prev)
    second = comfort.problem_at(1, x1, H, solvers.shift(first.controls), u_prev=u_prev)
    plan = p.plan(second)
    assert second.rate_excess(plan.controls).max() <= 1e-9
    samples = p._ctrl.perturbed_action.numpy()
    assert second.rate_excess(padded(samples)).max() <= 1e-12
    assert np.all(np.abs(samples[:, 0] - u_prev) <= second.du_max + 1e-12)


def test_mppi_float32_keeps_the_rate_limits(limited):
    p = planner("mppi", 0, dtype="float32")
    plan = p.plan(limited)
    assert limited.rate_excess(plan.controls).max() <= 1e-9
    samples = p._ctrl.perturbed_action
    assert str(samples.dtype) == "torch.float32"
    assert limited.rate_excess(padded(samples.double().numpy())).max() <= 1e-6


def test_torch_projection_is_limit_rates(limited):
    import torch

    rng = np.random.default_rng(0)
    actions = rng.uniform(-6.0, 4.0, size=(7, H + 1, 2))
    for problem in (limited, dataclasses.replace(limited, u_prev=None),
                    dataclasses.replace(limited, du_max=np.array([np.inf, 0.04])),
                    dataclasses.replace(limited, du_max=None)):
        t = lambda a: None if a is None else torch.tensor(a, dtype=torch.float64)  # noqa: E731
        got = limit_rates_torch(t(actions), t(problem.u_min), t(problem.u_max), t(problem.du_max), t(problem.u_prev))
        np.testing.assert_array_equal(got.numpy(), solvers.limit_rates(problem, actions))


def test_random_shooting_status_ignores_the_rounding_of_the_projection():
    """limit_rates sets u_t to u_{t-1} - du_max, whose change rounds a few ulps past du_max: a
    problem whose only constraints are the bounds and rates has feasible candidates only."""
    from conftest import tracking_problem

    problem = dataclasses.replace(tracking_problem(H=20, box=2.0, input_weight=0.01),
                                  du_max=np.array([0.3]), u_prev=np.array([1.7]))
    for seed in range(3):
        plan = planner("random_shooting", seed).plan(problem)
        assert 0 < problem.rate_excess(plan.controls).max() <= 1e-15  # the rounding is there
        assert plan.status == "ok" and plan.info["violation"] == 0.0


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_closed_loop_never_rejects_a_sampled_plan_for_its_rates(name, comfort):
    ep = enkmp.closed_loop(comfort, planner(name, 0), steps=4, horizon=H, seed=0)
    assert not any("rate limit" in s for s in ep.status), ep.status
    changes = np.diff(np.vstack([comfort.u_initial, ep.controls]), axis=0)
    applied = np.array([f != "brake" for f in ep.fallback])  # an emergency brake may break the jerk limit
    assert np.all(np.abs(changes[applied]) <= comfort.du_max + 1e-9)
    assert np.all(np.abs(changes[:, 1]) <= comfort.du_max[1] + 1e-9)
