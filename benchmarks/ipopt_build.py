"""Ipopt's builds of the same NLP (`solvers.ipopt.Ipopt`'s ``build``) against each other, one
warm planning step each, timed alternately in one process.

Every build gets the same step (`overtake` one step after its mid-episode state, every
constraint active, warm started from the "sx" build's plan of the mid-episode state
shifted, as in closed loop: `benchmarks.common`), the tuned options and one thread. Each
planner is prepared (its NLP built, and for "codegen" compiled or loaded from the cache:
the "prepare" column, untimed for the step) and solves the mid-episode problem itself, so
that its previous solution and multipliers (the dual warm start) are its own; that state
is saved and put back before every timed call, so every call starts from the same
state. The builds are called in turn `--repeat` times so that load on a noisy machine
hits them alike. Prints median warm-step times, Ipopt's iterations, the plan's cost and
each build's time over "sx"'s, and checks that the costs agree to 1e-6 (relative). Run:

    python -m benchmarks.ipopt_build [--repeat 10] [--horizons 40,60] [--builds sx,mx,codegen] [--fresh-cache]

"codegen"'s prepare compiles only where its cache (`solvers.ipopt.cache_dir`) does not hold
the library yet; ``--fresh-cache`` uses an empty temporary cache, so its column shows the
compile that a machine does once.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

import solvers
from benchmarks.common import mid_episode_problem, next_step_problem
from enkmp.provenance import machine
from enkmp.threads import pin
from solvers.ipopt import BUILDS, cache_dir

COST_RTOL = 1e-6


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t]


def _builds(text: str) -> list[str]:
    builds = [t.strip() for t in text.split(",") if t.strip()]
    for b in builds:
        if b not in BUILDS:
            raise argparse.ArgumentTypeError(f"unknown build {b!r}; builds are {', '.join(BUILDS)}")
    return builds


def measure_builds(horizon: int, builds: list[str], repeat: int) -> list[dict]:
    """One row per build: prepare (s), median warm step (s), iterations, cost, status."""
    sc, mid = mid_episode_problem(horizon)
    planners, prepare = {}, {}
    for b in builds:
        planner = solvers.make("ipopt", build=b)
        planner.reset(0)
        start = time.perf_counter()
        planner.prepare(mid)
        prepare[b] = time.perf_counter() - start
        planners[b] = planner
    first = planners[builds[0]].plan(mid)
    problem = next_step_problem(sc, mid, first)  # one problem for every build
    saved = {builds[0]: planners[builds[0]]._last}
    for b in builds[1:]:
        planners[b].plan(mid)
        saved[b] = planners[b]._last
    times, plans = {b: [] for b in builds}, {}
    for b in builds:  # warm-up: first-call costs
        planners[b]._last = saved[b]
        planners[b].plan(problem)
    for _ in range(repeat):
        for b in builds:
            planners[b]._last = saved[b]  # the state after the mid-episode solve, every time
            start = time.perf_counter()
            plans[b] = planners[b].plan(problem)
            times[b].append(time.perf_counter() - start)
    return [{"build": b, "made": planners[b]._nlp(problem)[1].build, "prepare": prepare[b],
             "step": float(np.median(times[b])), "iterations": plans[b].info["iterations"],
             "cost": plans[b].cost, "status": plans[b].status} for b in builds]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--horizons", type=_ints, default=[40, 60])
    parser.add_argument("--builds", type=_builds, default=list(BUILDS))
    parser.add_argument("--fresh-cache", action="store_true", help="compile 'codegen' into an empty temporary cache")
    args = parser.parse_args(argv)
    pin(1)
    if not args.fresh_cache:
        return run(args)
    before = os.environ.get("ENKMP_CACHE")
    with tempfile.TemporaryDirectory(prefix="enkmp-cache-") as tmp:
        os.environ["ENKMP_CACHE"] = tmp
        try:
            return run(args)
        finally:
            if before is None:
                del os.environ["ENKMP_CACHE"]
            else:
                os.environ["ENKMP_CACHE"] = before


def run(args) -> None:
    """Time every build at every H and print the table."""
    print(f"machine: {machine()}; 1 thread; {args.repeat} repeats; codegen cache {cache_dir()}; "
          f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    base = args.builds[0] if "sx" not in args.builds else "sx"
    print(f"\n| H | build | prepare (s) | warm step (ms) | / {base} | Ipopt iterations | cost | status |")
    print("|---:|---|---:|---:|---:|---:|---:|---|")
    disagree = []
    for H in args.horizons:
        rows = measure_builds(H, args.builds, args.repeat)
        ref = next(r for r in rows if r["build"] == base)
        for r in rows:
            made = r["build"] if r["made"] == r["build"] else f"{r['build']} (made {r['made']})"
            print(f"| {H} | {made} | {r['prepare']:.2f} | {r['step'] * 1e3:.1f} | {r['step'] / ref['step']:.2f} | "
                  f"{r['iterations']} | {r['cost']:.9g} | {r['status']} |")
            if abs(r["cost"] - ref["cost"]) > COST_RTOL * abs(ref["cost"]):
                disagree.append((H, r["build"], r["cost"], ref["cost"]))
    print(f"\nload average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if disagree:
        print(f"costs disagree beyond {COST_RTOL:g} (relative): {disagree}")
        raise SystemExit(1)
    print(f"costs agree to {COST_RTOL:g} (relative) with {base}'s at every H")


if __name__ == "__main__":
    main()
