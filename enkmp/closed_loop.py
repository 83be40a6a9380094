"""The closed loop, written once: the CLI, sweeps, benchmarks and figures all go through it."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from solvers import Plan, Planner, shift


@dataclass(frozen=True)
class Episode:
    """Everything one closed-loop run recorded. T = steps, M = obstacle vehicles.

    states:         (T+1, 4) plant states x_0..x_T.
    controls:       (T, 2) the controls applied (the planner's, or the fallback's).
    references:     (T, 4) r_k, the first reference waypoint of each step's problem.
    stage_cost:     (T,) (x_k - r_k)' R (x_k - r_k) + u_k' Q u_k of the applied step.
    planned_cost:   (T,) the cost the plan promised over its horizon (NaN on failure).
    plan_violation: (T,) the largest constraint violation of the plan's own prediction.
    solve_time:     (T,) wall-clock seconds of `planner.plan` (s).
    status:         (T,) the plan's status, or "failed: <why>" when the fallback was used.
    obstacle_gap:   (T+1, M) distance between the ego footprint and each obstacle's (m).
    road_excess:    (T+1,) how far the ego sticks out beyond the road edge (m).
    failed:         (T,) True where the fallback was applied instead of a plan.
    plan_info:      (T,) the scalar entries of each plan's ``info`` (iterations, ...); {} on failure.
    """

    scenario: str
    planner: str
    horizon: int
    seed: int
    d_min: float
    states: np.ndarray
    controls: np.ndarray
    references: np.ndarray
    stage_cost: np.ndarray
    planned_cost: np.ndarray
    plan_violation: np.ndarray
    solve_time: np.ndarray
    status: tuple
    obstacle_gap: np.ndarray
    road_excess: np.ndarray
    failed: np.ndarray
    plan_info: tuple

    @property
    def steps(self) -> int:
        return len(self.controls)


def _check_plan(plan, nu: int, horizon: int) -> str | None:
    """Why a returned plan cannot be applied, or None."""
    if not isinstance(plan, Plan):
        return f"returned {type(plan).__name__}, not a Plan"
    u = np.asarray(plan.u, dtype=float)
    if u.shape != (nu,):
        return f"u has shape {u.shape}, expected ({nu},)"
    if not np.all(np.isfinite(u)):
        return "non-finite control"
    controls = np.asarray(plan.controls, dtype=float)
    if controls.shape != (horizon + 1, nu) or not np.all(np.isfinite(controls)):
        return "controls missing, misshapen or non-finite"
    return None


def closed_loop(scenario, planner: Planner, steps: int | None = None, seed: int = 0, horizon: int | None = None,
                time_limit: float | None = None, progress: bool = False) -> Episode:
    """Run `planner` on `scenario` in closed loop and record every step.

    At step k: build ``scenario.problem_at(k, x, horizon, warm_start)`` with the previous
    plan shifted as warm start, time ``planner.plan``, apply ``plan.u`` (clipped to the
    bounds, as an actuator would) to the plant. A planner that raises, returns a
    non-finite or misshapen plan or a status other than "ok", or (with `time_limit`
    seconds) takes too long, is recorded as a failed step ("failed: <why>") and the
    scenario's fallback (brake, wheel straight) is applied; the episode goes on.
    A planner's optional ``prepare(problem)`` runs once, untimed, before the first step.

    steps:   episode length (default: the scenario's).
    seed:    passed to ``planner.reset`` before the first step (untimed).
    horizon: H (default: the scenario's).
    """
    steps = scenario.steps if steps is None else steps
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"closed_loop: steps must be an integer >= 1, got {steps!r}")
    H = scenario.horizon if horizon is None else horizon
    if not isinstance(H, (int, np.integer)) or H < 1:
        raise ValueError(f"closed_loop: horizon must be an integer >= 1, got {H!r}")
    planner.reset(seed)
    if hasattr(planner, "prepare"):  # untimed set-up that depends on the problem's structure
        planner.prepare(scenario.problem_at(0, np.asarray(scenario.x0, dtype=float), H))
    nx, nu, M = scenario.plant.nx, scenario.plant.nu, len(scenario.vehicles)
    states = np.empty((steps + 1, nx))
    controls, references = np.empty((steps, nu)), np.empty((steps, nx))
    stage_cost, planned_cost, plan_violation, solve_time = (np.full(steps, np.nan) for _ in range(4))
    gaps, excess = np.empty((steps + 1, M)), np.empty(steps + 1)
    status, failed, plan_info = [], np.zeros(steps, dtype=bool), []

    x, warm = np.array(scenario.x0, dtype=float), None
    states[0], gaps[0], excess[0] = x, scenario.footprint_gaps(x, 0), scenario.road_excess(x)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=planner.name, unit="step", leave=False, dynamic_ncols=True)
    for k in range(steps):
        problem = scenario.problem_at(k, x, H, warm)
        start = time.perf_counter()
        try:
            plan = planner.plan(problem)
            why = _check_plan(plan, nu, H)
        except Exception as exc:  # noqa: BLE001 - any planner error is a recorded failure, never a crash
            plan, why = None, f"{type(exc).__name__}: {exc}"
        solve_time[k] = time.perf_counter() - start
        if why is None and time_limit is not None and solve_time[k] > time_limit:
            why = f"timeout ({solve_time[k]:.3g} s > {time_limit:g} s)"
        if why is None and plan.status != "ok":
            why = f"status {plan.status}"
        scalars = {}
        if plan is not None and isinstance(getattr(plan, "info", None), dict):
            scalars = {key: v for key, v in plan.info.items() if isinstance(v, (bool, int, float, str, np.number))}
        plan_info.append(scalars)
        if why is None:
            u = np.clip(np.asarray(plan.u, dtype=float), problem.u_min, problem.u_max)
            status.append(str(plan.status))
            planned_cost[k] = plan.cost
            plan_violation[k] = float(problem.violation(plan.states, plan.controls)) if plan.states is not None else np.nan
            warm = shift(np.clip(plan.controls, problem.u_min, problem.u_max))
        else:
            u = scenario.fallback(x)
            status.append(f"failed: {why}")
            failed[k] = True
            warm = None
        e = x - problem.reference[0]
        stage_cost[k] = e @ problem.state_weight @ e + u @ problem.input_weight @ u
        controls[k], references[k] = u, problem.reference[0]
        x = scenario.plant_step(x, u)
        states[k + 1], gaps[k + 1], excess[k + 1] = x, scenario.footprint_gaps(x, k + 1), scenario.road_excess(x)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{np.nansum(stage_cost):.0f}", gap=f"{gaps[:k + 2].min(initial=np.inf):.2f}m",
                            refresh=False)
    if bar is not None:
        bar.close()
    return Episode(scenario=scenario.name, planner=planner.name, horizon=int(H), seed=int(seed), d_min=scenario.d_min,
                   states=states, controls=controls, references=references, stage_cost=stage_cost,
                   planned_cost=planned_cost, plan_violation=plan_violation, solve_time=solve_time,
                   status=tuple(status), obstacle_gap=gaps, road_excess=excess, failed=failed,
                   plan_info=tuple(plan_info))
