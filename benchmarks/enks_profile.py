"""Where one EnKS planning step spends its time, part by part, measured in one process.

The parts are the step's calls into the pieces it is made of, each wrapped in a timer
(benchmark-side only: `solvers/` is not changed):

- set-up:        building the virtual system (barrier constants, observations) per step;
- draws:         the Gaussian draws (control prior w_t, eq. 17, and perturbations v_t, eq. 20);
- model passes:  the NN model's H forward passes on N members (eq. 17) - the floor;
- measurements:  the measurement map h(z) for every t (reference rows and barriers, eq. 10-11);
- gains:         the per-step gain solves (innovations, anomalies, P_t^{-1} A_t', eq. 21-23);
- rollout:       the final plan's rollout and cost under the model (`Plan.from_controls`);
- updates, rest: the ensemble updates Z += D_t (G_t Z), the backward accumulation of the
                 smoothed means, clipping and bookkeeping (the step minus the parts above).

Run:

    python -m benchmarks.enks_profile [--repeat 30] [--dtype float64] [--options update=sqrt]

Each part's time is its mean over the faster half of `--repeat` steps of the mid-episode
overtake problem (the problem `benchmarks.enks_overhead` times), so the parts add up to
"step"; one BLAS/torch thread. "bare step" is the median of the same step without timers,
timed alternately with the instrumented one, so the timers' own cost shows.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

import solvers
import solvers.base
import solvers.enks
from benchmarks.common import mid_episode_problem
from benchmarks.enks_overhead import paired_medians, parse_options
from enkmp.threads import pin

PARTS = ("set-up", "draws", "model passes", "measurements", "gains", "rollout")


class _Timed:
    """Accumulates seconds per part for the current step."""

    def __init__(self):
        self.seconds = defaultdict(float)

    def wrap(self, part, fn):
        seconds = self.seconds

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[part] += time.perf_counter() - start
        return timed


class _TimedModel:
    """The planner's model with its `step` timed; everything else passes through."""

    def __init__(self, model, timer):
        self._model, self.step = model, timer.wrap("model passes", model.step)

    def __getattr__(self, name):
        return getattr(self._model, name)


def instrument(planner, timer):
    """Wrap the parts of `planner.plan` in `timer`; returns a function that undoes it."""
    VS = solvers.enks.VirtualSystem
    plan_cls = solvers.base.Plan
    original_from_controls = plan_cls.__dict__["from_controls"]

    class TimedVirtualSystem(VS):
        def __init__(self, *args, **kwargs):
            start = time.perf_counter()
            super().__init__(*args, **kwargs)
            timer.seconds["set-up"] += time.perf_counter() - start

        def predict(self, *args, **kwargs):
            start = time.perf_counter()
            try:
                return super().predict(*args, **kwargs)
            finally:
                timer.seconds["measurements"] += time.perf_counter() - start

    model_of = planner._model
    planner._normal = timer.wrap("draws", planner._normal)
    planner._gain = timer.wrap("gains", planner._gain)
    planner._model = lambda model: _TimedModel(model_of(model), timer)
    solvers.enks.VirtualSystem = TimedVirtualSystem
    plan_cls.from_controls = classmethod(timer.wrap("rollout", original_from_controls.__func__))

    def undo():
        for name in ("_normal", "_gain", "_model"):
            del planner.__dict__[name]
        solvers.enks.VirtualSystem = VS
        plan_cls.from_controls = original_from_controls
    return undo


def profile(N: int, H: int, repeat: int, dtype: str = "float64", options: dict | None = None) -> dict:
    """Seconds per part, each its mean over the faster half of the steps (and "step", the
    instrumented total over the same steps; "bare", the median step without timers,
    measured alternately with it)."""
    _, problem = mid_episode_problem(H)

    def warmed():
        made = solvers.make("enks", ensemble=N, dtype=dtype, **(options or {}))
        made.reset(0)
        for _ in range(3):
            made.plan(problem)  # warm-up: caches, the float32 model copy
        return made

    planner, bare = warmed(), warmed()
    timer = _Timed()
    samples = defaultdict(list)

    def instrumented():
        timer.seconds.clear()
        undo = instrument(planner, timer)
        try:
            start = time.perf_counter()
            planner.plan(problem)
            total = time.perf_counter() - start
        finally:
            undo()
        for part in PARTS:
            samples[part].append(timer.seconds.get(part, 0.0))
        samples["updates, rest"].append(total - sum(timer.seconds.values()))
        samples["step"].append(total)

    _, bare_median = paired_medians(instrumented, lambda: bare.plan(problem), repeat)
    # the parts' means over the faster half of the steps: they add up to that half's mean
    # step, and a step slowed by the machine's other work does not skew the shares
    total = np.asarray(samples["step"])
    faster = total <= np.median(total)
    out = {part: float(np.mean(np.asarray(values)[faster])) for part, values in samples.items()}
    out["bare"] = bare_median
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--options", default="", help="further enks options, e.g. update=sqrt,passes=2")
    parser.add_argument("--sizes", default="200x60,200x40", help="NxH pairs, comma-separated")
    args = parser.parse_args(argv)
    pin(1)  # one BLAS/torch thread, as every enkmp run
    options = parse_options(args.options)
    columns = (*PARTS, "updates, rest")
    print(f"ms per part [{args.dtype}{',' + args.options if args.options else ''}]")
    print(f"{'N':>4} {'H':>3} " + " ".join(f"{c:>13}" for c in columns) + f" {'step':>8} {'bare step':>10}")
    for size in args.sizes.split(","):
        N, H = (int(v) for v in size.lower().split("x"))
        p = profile(N, H, args.repeat, args.dtype, options)
        parts = " ".join(f"{p[c] * 1e3:>7.2f} ({p[c] / p['step']:>3.0%})" for c in columns)
        print(f"{N:>4} {H:>3} {parts} {p['step'] * 1e3:>8.2f} {p['bare'] * 1e3:>10.2f}")


if __name__ == "__main__":
    main()
