"""Figures of merit of an `Episode`: what Table I reports, and the safety figures beside it."""
from __future__ import annotations

import numpy as np

from .closed_loop import Episode


def summarize(episode: Episode) -> dict:
    """One flat dict of plain floats and ints (JSON-ready).

    total_cost:              sum of the applied stage costs (the paper's Table I figure).
    mean/median/p95/max_solve_time_s: wall-clock time of `plan` per step.
    min_obstacle_distance_m: the smallest footprint-to-footprint distance (None: no obstacles).
    collisions:              states at which some footprints overlap.
    margin_violations:       states closer than d_min to some obstacle vehicle.
    off_road:                states with the ego partly beyond the road edge.
    max_violation:           the largest shortfall of the closed loop against its
                             constraints (m): d_min - distance, or the road excess.
    max_plan_violation:      the largest violation the planner's own predictions showed.
    failures:                steps whose plan was not applied (`enkmp.closed_loop.judge`: one rule
                             for every planner), of which
    fallback_previous:       the last applied plan, shifted, was applied instead, and
    fallback_brake:          the scenario's safe control (braking) was.
    not_ok:                  steps whose status was anything but "ok" (failures included).
    """
    t = episode.solve_time
    gap = episode.obstacle_gap
    closest = gap.min(axis=1) if gap.shape[1] else np.full(len(gap), np.inf)
    shortfall = np.maximum(episode.d_min - closest, 0.0)
    return {
        "planner": episode.planner,
        "scenario": episode.scenario,
        "horizon": episode.horizon,
        "seed": episode.seed,
        "steps": episode.steps,
        "total_cost": float(np.sum(episode.stage_cost)),
        "mean_solve_time_s": float(np.mean(t)),
        "median_solve_time_s": float(np.median(t)),
        "p95_solve_time_s": float(np.percentile(t, 95)),
        "max_solve_time_s": float(np.max(t)),
        "min_obstacle_distance_m": float(closest.min()) if gap.shape[1] else None,
        "collisions": int(np.sum(closest <= 0.0)),
        "margin_violations": int(np.sum(closest < episode.d_min)),
        "off_road": int(np.sum(episode.road_excess > 0.0)),
        "max_violation": float(max(shortfall.max(), episode.road_excess.max())),
        "max_plan_violation": float(np.nanmax(episode.plan_violation)) if np.any(np.isfinite(episode.plan_violation)) else None,
        "failures": int(np.sum(episode.failed)),
        "fallback_previous": int(sum(f == "previous" for f in episode.fallback)),
        "fallback_brake": int(sum(f == "brake" for f in episode.fallback)),
        "not_ok": int(sum(s != "ok" for s in episode.status)),
    }
