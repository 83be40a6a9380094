import numpy as np

import solvers


def test_warm_start_is_a_candidate(linear_problem):
    """Given a better plan as warm start than random draws can find, it is returned."""
    import dataclasses

    good = np.clip(np.concatenate([np.full(5, 2.0), np.full(5, -2.0), np.zeros(11)]), -2, 2)[:, None]
    problem = dataclasses.replace(linear_problem, warm_start=good)
    planner = solvers.make("random_shooting", ensemble=5)
    planner.reset(0)
    plan = planner.plan(problem)
    assert plan.info["chose_warm_start"]
    np.testing.assert_array_equal(plan.controls, good)


def test_infeasible_best_is_flagged(linear_problem):
    import dataclasses

    class Never:
        ng = 1

        def __call__(self, x, u, t):
            return np.ones(np.broadcast_shapes(x.shape[:-1], u.shape[:-1]) + (1,))

    problem = dataclasses.replace(linear_problem, constraints=(Never(),))
    planner = solvers.make("random_shooting", ensemble=10)
    assert planner.plan(problem).status == "infeasible"


def test_mppi_says_infeasible_when_its_plan_breaks_a_constraint_and_ok_when_not(linear_problem):
    """MPPI's constraints are soft (a penalty): its status says whether the plan it returns
    meets them, as random shooting's does."""
    import dataclasses

    class Never:
        ng = 1

        def __call__(self, x, u, t):
            return np.ones(np.broadcast_shapes(x.shape[:-1], u.shape[:-1]) + (1,))

        def torch(self, x, u, t):
            import torch

            return torch.ones(tuple(x.shape[:-1]) + (1,), dtype=x.dtype)

    planner = solvers.make("mppi", ensemble=20)
    planner.reset(0)
    plan = planner.plan(linear_problem)
    assert plan.status == "ok" and plan.info["violation"] == 0.0
    planner.reset(0)
    plan = planner.plan(dataclasses.replace(linear_problem, constraints=(Never(),)))
    assert plan.status == "infeasible" and plan.info["violation"] == 1.0
