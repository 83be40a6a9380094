"""Where one EnKS planning step spends its time, part by part, measured in one process.

The parts are the step's calls into the pieces it is made of, each wrapped in a timer
(benchmark-side only: `solvers/` is not changed). A part's time excludes the timed parts it
calls:

- set-up:        building the virtual system (barrier constants, observations) per step;
- draws:         the Gaussian draws (control prior w_t, eq. 17, and perturbations v_t, eq. 20);
- model passes:  the NN model's H forward passes on N members (eq. 17) - the floor;
- measurements:  the measurement map h(z) for every t (reference rows and barriers, eq. 10-11);
- gains:         the per-step gain solves (innovations, anomalies, P_t^{-1} A_t', eq. 21-23);
- rollout:       the final plan's rollout and cost under the model (`Plan.from_controls`);
- updates, rest: the ensemble updates Z += D_t (G_t Z), the backward accumulation of the
                 smoothed means, clipping and bookkeeping (the step minus the parts above).

Run:

    python -m benchmarks.enks_profile [--repeat 30] [--dtype float64] [--options passes=2]

Each part's time is its mean over the faster half of `--repeat` warm steps (the step after
the mid-episode overtake state, the step `benchmarks.enks_overhead` times), so the parts add
up to "step"; one BLAS/torch thread. "bare step" is the median of the same step without
timers, timed alternately with the instrumented one, so the timers' own cost shows.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

import solvers
import solvers.base
import solvers.enks
from benchmarks.common import warm_step_problem
from benchmarks.enks_overhead import paired_medians, parse_options
from enkmp.threads import pin

PARTS = ("set-up", "draws", "model passes", "measurements", "gains", "rollout")


class _Timed:
    """Accumulates seconds per part for the current step, each part's own: the time of the
    timed parts it calls is charged to them, not to it."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self._inner = []  # per open timed call: the seconds spent in timed calls inside it

    def wrap(self, part, fn):
        seconds, inner = self.seconds, self._inner

        def timed(*args, **kwargs):
            inner.append(0.0)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                seconds[part] += elapsed - inner.pop()
                if inner:
                    inner[-1] += elapsed
        return timed


class _TimedModel:
    """The planner's model with its `step` timed as "model passes" (the floor's work);
    everything else passes through."""

    def __init__(self, model, timer):
        self._model = model
        self.step = timer.wrap("model passes", model.step)

    def __getattr__(self, name):
        return getattr(self._model, name)


def instrument(planner, timer):
    """Wrap the parts of `planner.plan` in `timer`; returns a function that undoes it."""
    VS = solvers.enks.VirtualSystem
    plan_cls = solvers.base.Plan
    original_from_controls = plan_cls.__dict__["from_controls"]

    class TimedVirtualSystem(VS):
        __init__ = timer.wrap("set-up", VS.__init__)
        predict = timer.wrap("measurements", VS.predict)
        predict_all = timer.wrap("measurements", VS.predict_all)

    model_of = planner._model
    wrapped = {"_normal": "draws", "_gain": "gains"}
    for name, part in wrapped.items():
        setattr(planner, name, timer.wrap(part, getattr(planner, name)))
    planner._model = lambda model: _TimedModel(model_of(model), timer)
    solvers.enks.VirtualSystem = TimedVirtualSystem
    plan_cls.from_controls = classmethod(timer.wrap("rollout", original_from_controls.__func__))

    def undo():
        for name in (*wrapped, "_model"):
            del planner.__dict__[name]
        solvers.enks.VirtualSystem = VS
        plan_cls.from_controls = original_from_controls
    return undo


def profile(N: int, H: int, repeat: int, dtype: str = "float64", options: dict | None = None) -> dict:
    """Seconds per part, each its mean over the faster half of the steps (and "step", the
    instrumented total over the same steps; "bare", the median step without timers,
    measured alternately with it)."""
    def warmed():
        made = solvers.make("enks", horizon=H, ensemble=N, dtype=dtype, **(options or {}))
        made.reset(0)
        return made

    planner, bare = warmed(), warmed()
    _, problem, _ = warm_step_problem(planner, H)
    for made in (planner, bare):
        for _ in range(3):
            made.plan(problem)  # warm-up: caches, the float32 model copy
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
    parser.add_argument("--options", default="", help="further enks options, e.g. passes=2,fixed_draws=true")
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
