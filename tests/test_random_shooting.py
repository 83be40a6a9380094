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
