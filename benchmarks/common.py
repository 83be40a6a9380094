"""Fixed inputs the benchmarks share, so every planner is timed on the same problem."""
from __future__ import annotations

import numpy as np

import scenarios

MID_EPISODE_STEP = 40


def mid_episode_problem(horizon: int, scenario_name: str = "overtake"):
    """The overtake problem at step 40, with the ego 12 m behind the first slow vehicle,
    in the passing lane at the reference speed: every constraint is active in the horizon."""
    sc = scenarios.load(scenario_name)
    s_obstacle = sc.obstacle_arc(MID_EPISODE_STEP)[0]
    p, heading = sc.road.point(s_obstacle - 12.0, sc.road.lane_offset(sc.lane_change["passing_lane"]))
    x = np.array([p[0], p[1], heading, sc.reference_speed])
    return sc, sc.problem_at(MID_EPISODE_STEP, x, horizon=horizon)


def next_step_problem(sc, problem, plan):
    """The problem one step after `problem` in closed loop: the plant moved by the plan's
    first control, and the plan shifted by one step as warm start, as `enkmp.closed_loop`
    builds it. A warm planner is timed on this (its steady state), not on a cold start."""
    from solvers import shift

    x1 = sc.plant_step(problem.x0, plan.controls[0])
    return sc.problem_at(MID_EPISODE_STEP + 1, x1, horizon=problem.horizon, warm_start=shift(plan.controls))



def warm_step_problem(planner, horizon: int, scenario_name: str = "overtake"):
    """(scenario, problem, previous plan): the step after the mid-episode one, warm started
    from `planner`'s own plan of the mid-episode problem (shifted), as in closed loop. What
    the planning-step benchmarks time: a warm-started planner spends 499 of 500 steps of an
    episode there, and a cold start (no warm start: `ieks` then iterates up to
    `cold_passes` times, `sqp_rti` to convergence) once."""
    sc, problem = mid_episode_problem(horizon, scenario_name)
    if hasattr(planner, "prepare"):
        planner.prepare(problem)
    previous = planner.plan(problem)
    return sc, next_step_problem(sc, problem, previous), previous


def provenance_line(load_before: float) -> str:
    """The line a timing benchmark ends with, so that its numbers name their run: the machine,
    the code digest (`enkmp.provenance.code_digest`: solvers, scenarios and enkmp, not
    benchmarks/ itself), the numerical libraries, the threads in force and the machine's
    1-minute load before and after (a figure is "alone" only where both stay near one job)."""
    import os

    from enkmp.provenance import code_digest, library_versions, machine
    from enkmp.threads import current

    libraries = ", ".join(f"{k} {v}" for k, v in library_versions().items() if k in ("numpy", "torch", "pytorch_mppi"))
    threads = ", ".join(f"{k} {v}" for k, v in sorted(current().items()))
    return (f"# {machine()}; code {code_digest()[:12]}; {libraries}; threads: {threads}; "
            f"1-minute load {load_before:.2f} before, {os.getloadavg()[0]:.2f} after")
