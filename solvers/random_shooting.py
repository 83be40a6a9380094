"""Random-shooting MPC: the simplest sampling planner, a floor every other must beat."""
from __future__ import annotations

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_integer, check_number, limit_rates, own_violation


class RandomShooting:
    """Random-shooting MPC (Nagabandi, Kahn, Fearing and Levine, ICRA 2018, sec. IV-C).

    Draws `ensemble` control sequences uniformly within the bounds, adds the shifted
    previous plan (``problem.warm_start``) as one more candidate, and, when the problem is
    rate-limited (``problem.du_max``), projects every candidate onto the bounds and the rate
    limits (`limit_rates`, u_0 against ``problem.u_prev``), so each is a sequence the car
    can follow. It rolls them all out through ``problem.model`` in one batch and returns
    the one with the lowest

        score = problem.cost(states, controls) + penalty * problem.violation(states, controls),

    the violation of a rate-limited problem taken as 0 where it is at most RATE_ROUNDING
    (`solvers.base.own_violation`).
    The status is "infeasible" when even the best candidate violates a constraint.

    ensemble: N, the number of random sequences (>= 1).
    penalty:  weight on the largest constraint violation (cost units per unit of g).
    """

    stochastic = True  # plans depend on the seed of `reset`

    def __init__(self, ensemble: int = 200, penalty: float = 1e6):
        self.ensemble = check_integer("random_shooting", "ensemble", ensemble, 1)
        self.penalty = check_number("random_shooting", "penalty", penalty, strict=False)
        self.name = stable_name("random_shooting", RandomShooting, ("ensemble",), ensemble=self.ensemble,
                                penalty=self.penalty)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def plan(self, problem: Problem) -> Plan:
        H, nu = problem.horizon, problem.nu
        controls = self._rng.uniform(problem.u_min, problem.u_max, size=(self.ensemble, H + 1, nu))
        if problem.warm_start is not None:
            controls = np.concatenate([problem.warm_start[None], controls], axis=0)
        if problem.rate_limited:
            # only then: without rate limits limit_rates would clip a warm start that leaves
            # the bounds, which this planner has always scored as it was given
            controls = limit_rates(problem, controls)
        states = problem.rollout(controls)
        violation = own_violation(problem, states, controls)
        score = problem.cost(states, controls) + self.penalty * violation
        score = np.where(np.isfinite(score), score, np.inf)
        best = int(np.argmin(score))
        status = "ok" if violation[best] <= 0 else "infeasible"
        if not np.isfinite(score[best]):
            status = "nan"
        return Plan(
            u=controls[best, 0].copy(),
            controls=controls[best],
            states=states[best],
            cost=float(problem.cost(states[best], controls[best])),
            status=status,
            info={
                "violation": float(violation[best]),
                "chose_warm_start": problem.warm_start is not None and best == 0,
                "candidates": int(controls.shape[0]),
            },
        )
