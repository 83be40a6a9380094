"""asv benchmarks: one planning step of every planner, and closed-loop quality.

Parameters are strings, as asv shows them. ENKMP_BENCH_FULL=1 runs the closed loop over
the paper's 500 steps (default 50); ENKMP_BENCH_SMOKE=1 shrinks the grid to one point per
class for a quick check that everything runs (CI uses it).
"""
import os

import solvers
from benchmarks.common import mid_episode_problem, next_step_problem
from enkmp.threads import pin

pin(1)  # every benchmark process: one BLAS/torch thread, as every enkmp run

SMOKE = os.environ.get("ENKMP_BENCH_SMOKE") == "1"
FULL = os.environ.get("ENKMP_BENCH_FULL") == "1"
SAMPLING = [p for p in solvers.available() if solvers.takes(p, "ensemble")]
GRADIENT = [p for p in solvers.available() if not solvers.takes(p, "ensemble")]
HORIZONS = ["40"] if SMOKE else ["40", "60"]
ENSEMBLES = ["50"] if SMOKE else ["50", "100", "200"]
STEPS = 10 if SMOKE else (500 if FULL else 50)


def _planner(name, horizon, ensemble=None):
    """(planner, problem, scenario): the planner set up and warmed up on the mid-episode
    problem, and the scenario that made it (a next step must come from the same model object)."""
    planner = solvers.make(name, horizon=int(horizon), **({"ensemble": int(ensemble)} if ensemble else {}))
    sc, problem = mid_episode_problem(int(horizon))
    planner.reset(0)
    if hasattr(planner, "prepare"):
        planner.prepare(problem)
    planner.plan(problem)  # warm-up: caches, first-call costs
    return planner, problem, sc


class SamplingPlanStep:
    """One warm planning step: the step after the fixed mid-episode state of `overtake`, from
    the planner's own plan of that state shifted, as in closed loop (the steady state; a cold
    start happens once per episode)."""

    params = (SAMPLING, HORIZONS, ENSEMBLES)
    param_names = ["planner", "horizon", "ensemble"]
    number = 1
    repeat = (3, 10, 30.0)
    timeout = 300

    def setup(self, planner, horizon, ensemble):
        self.planner, problem, sc = _planner(planner, horizon, ensemble)
        self.problem = next_step_problem(sc, problem, self.planner.plan(problem))

    def time_plan_step(self, planner, horizon, ensemble):
        self.planner.plan(self.problem)

    def peakmem_plan_step(self, planner, horizon, ensemble):
        self.planner.plan(self.problem)


class GradientPlanStep:
    """One solve of each planner without an ensemble (ipopt, sqp_rti, ieks) from the same state,
    cold (no warm start), its NLP/QP built in setup."""

    params = (GRADIENT, HORIZONS)
    param_names = ["planner", "horizon"]
    number = 1
    repeat = (2, 5, 60.0)
    timeout = 600

    def setup(self, planner, horizon):
        self.planner, self.problem, _ = _planner(planner, horizon)

    def time_plan_step(self, planner, horizon):
        self.planner.plan(self.problem)

    def peakmem_plan_step(self, planner, horizon):
        self.planner.plan(self.problem)


class WarmGradientPlanStep(GradientPlanStep):
    """One warm solve of each planner without an ensemble: the step after the mid-episode
    state, from the previous plan shifted (and the previous duals), as in closed loop.
    For sqp_rti this is the step it is deployed for (one SQP iteration from a good start);
    `GradientPlanStep` times its cold path. Same grid and repeats as `GradientPlanStep`."""

    def setup(self, planner, horizon):
        self.planner, problem, sc = _planner(planner, horizon)
        self.previous = self.planner.plan(problem)  # the step before, whose plan and duals the timed one starts from
        self.problem = next_step_problem(sc, problem, self.previous)


class ClosedLoop:
    """Closed-loop quality on `overtake` over STEPS steps (seed 0); larger is worse."""

    params = (SAMPLING + GRADIENT, HORIZONS, ENSEMBLES)
    param_names = ["planner", "horizon", "ensemble"]
    timeout = 3600

    def setup(self, planner, horizon, ensemble):
        import enkmp
        import scenarios

        takes_ensemble = solvers.takes(planner, "ensemble")
        if not takes_ensemble and ensemble != ENSEMBLES[0]:
            raise NotImplementedError(f"{planner} has no ensemble size: it runs under the first N only")
        made = solvers.make(planner, horizon=int(horizon), **({"ensemble": int(ensemble)} if takes_ensemble else {}))
        episode = enkmp.closed_loop(scenarios.load("overtake"), made, steps=STEPS, seed=0, horizon=int(horizon))
        self.summary = enkmp.metrics.summarize(episode)

    def track_total_cost(self, planner, horizon, ensemble):
        return self.summary["total_cost"]

    track_total_cost.unit = "cost"

    def track_failures(self, planner, horizon, ensemble):
        return self.summary["failures"]

    track_failures.unit = "steps"

    def track_collisions(self, planner, horizon, ensemble):
        return self.summary["collisions"]

    track_collisions.unit = "steps"
