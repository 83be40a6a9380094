"""The members' spread of the iterative scheme in closed loop (overtake, H = 60, N = 200,
100 steps, seed 3), as a fraction of the prior's std: median and 5th percentile over the
controls of every plan."""
import numpy as np

import scenarios
import solvers
from enkmp.closed_loop import closed_loop


class Spy:
    def __init__(self, planner):
        self.planner, self.spreads = planner, []

    def plan(self, problem):
        plan = self.planner.plan(problem)
        prior = np.sqrt(np.diag(np.linalg.inv(problem.input_weight)))
        self.spreads.append(plan.info["control_spread"] / prior)
        return plan

    def __getattr__(self, name):
        return getattr(self.planner, name)


sc = scenarios.load("overtake")
for opts in ({}, {"init_spread": 0.25}, {"init_spread": 0.25, "r_eta": 0.001}):
    spy = Spy(solvers.make("enks", scheme="iterative", ensemble=200, **opts))
    closed_loop(sc, spy, steps=100, seed=3, horizon=60)
    s = np.array(spy.spreads)
    print(opts, "median (a, delta):", np.round(np.median(s, axis=(0, 1)), 3), "p5:", np.round(np.percentile(s, 5, axis=(0, 1)), 3))
