"""The Problem/Plan contract: validation that names the field, and the shared cost formula."""
import numpy as np
import pytest

import solvers
from solvers import Plan, Problem
from conftest import double_integrator


def _kwargs(**over):
    H = 5
    kw = dict(model=double_integrator(), x0=np.zeros(2), reference=np.ones((H + 1, 2)), state_weight=np.eye(2),
              input_weight=np.eye(1), u_min=np.array([-1.0]), u_max=np.array([1.0]))
    kw.update(over)
    return kw


@pytest.mark.parametrize("over, field", [
    (dict(x0=np.zeros(3)), "x0"),
    (dict(x0=np.array([0.0, np.nan])), "x0"),
    (dict(reference=np.ones((6, 3))), "reference"),
    (dict(reference=np.ones((1, 2))), "reference"),
    (dict(reference=np.full((6, 2), np.inf)), "reference"),
    (dict(state_weight=np.eye(3)), "state_weight"),
    (dict(state_weight=np.array([[1.0, 0.5], [0.0, 1.0]])), "state_weight"),
    (dict(state_weight=np.diag([1.0, -1.0])), "state_weight"),
    (dict(input_weight=np.array([[-0.1]])), "input_weight"),
    (dict(u_min=np.array([2.0])), "u_min"),
    (dict(u_max=np.array([1.0, 2.0])), "u_max"),
    (dict(u_max=np.array([np.nan])), "u_max"),
    (dict(warm_start=np.zeros((5, 1))), "warm_start"),
    (dict(warm_start=np.full((6, 1), np.nan)), "warm_start"),
    (dict(constraints=(object(),)), "constraints"),
    (dict(model=object()), "model"),
])
def test_bad_problem_names_the_field(over, field):
    with pytest.raises(ValueError, match=rf"Problem\.{field}"):
        Problem(**_kwargs(**over))


def test_problem_is_immutable():
    p = Problem(**_kwargs())
    with pytest.raises(ValueError):
        p.x0[0] = 1.0  # read-only array
    with pytest.raises(AttributeError):
        p.x0 = np.ones(2)


def test_cost_is_eq7_and_batched():
    rng = np.random.default_rng(0)
    R = np.array([[2.0, 0.3], [0.3, 1.0]])
    p = Problem(**_kwargs(state_weight=R, input_weight=np.array([[0.5]])))
    X, U = rng.normal(size=(3, 6, 2)), rng.normal(size=(3, 6, 1))
    expected = [sum((X[i, t] - 1) @ R @ (X[i, t] - 1) + 0.5 * U[i, t, 0] ** 2 for t in range(6)) for i in range(3)]
    np.testing.assert_allclose(p.cost(X, U), expected, rtol=1e-12)
    np.testing.assert_allclose(p.cost(X[1], U[1]), expected[1], rtol=1e-12)


def test_violation_covers_bounds_and_constraints():
    class AboveHalf:
        ng = 1

        def __call__(self, x, u, t):
            return x[..., :1] - 0.5  # x_0 <= 0.5

    p = Problem(**_kwargs(constraints=(AboveHalf(),)))
    U = np.zeros((6, 1))
    X = np.zeros((6, 2))
    assert p.violation(X, U) == 0.0
    U[3] = 1.25
    assert p.violation(X, U) == pytest.approx(0.25)
    X[2, 0] = 0.9
    assert p.violation(X, U) == pytest.approx(0.4)


def test_rollout_and_plan_from_controls():
    p = Problem(**_kwargs())
    U = np.full((6, 1), 0.5)
    plan = Plan.from_controls(p, U)
    assert plan.states.shape == (6, 2) and plan.u.shape == (1,)
    x = np.zeros(2)
    for t in range(5):
        x = p.model.step(x, U[t])
    np.testing.assert_allclose(plan.states[-1], x)
    assert plan.cost == pytest.approx(float(p.cost(plan.states, U)))
    assert Plan.from_controls(p, np.full((6, 1), np.nan)).status == "nan"


def test_registry():
    assert "random_shooting" in solvers.available()
    with pytest.raises(ValueError, match="unknown name 'nope'"):
        solvers.make("nope")
    with pytest.raises(ValueError, match="unknown option 'bogus'"):
        solvers.make("random_shooting", bogus=1)
    with pytest.raises(ValueError, match="ensemble"):
        solvers.make("random_shooting", ensemble=0)
    assert solvers.make("random_shooting", ensemble=50).name == "random_shooting[ensemble=50]"


def test_shift_repeats_the_last_control():
    U = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(solvers.shift(U), [[2, 3], [4, 5], [4, 5]])


def test_every_flag_option_refuses_a_string():
    # `-o flag=False` that is not JSON arrives as the string "False", which bool() reads as True
    flags = [(name, key) for name in solvers.available()
             for key, value in solvers.code_defaults(name).items() if isinstance(value, bool)]
    assert len(flags) >= 6
    for name, key in flags:
        with pytest.raises(ValueError, match=f"{name}: {key} must be true or false, got 'False'"):
            solvers.make(name, **{key: "False"})
        assert solvers.make(name, **{key: 0}) is not None  # the store's canonical 0/1 spelling
