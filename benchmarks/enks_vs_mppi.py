"""EnKS against MPPI, one planning step each, timed alternately in one process.

Both planners get the same step (`overtake` one step after its mid-episode state, every
constraint active, warm started from the planner's own plan of the mid-episode state as in
closed loop: `benchmarks.common.warm_step_problem`), the same N and H, the same dtype and
one BLAS/torch thread; each is warmed up,
then the two are called in turn `--repeat` times so that load on a noisy machine hits
both alike. Prints medians and the ratio EnKS / MPPI (target, issue 11: <= 1 at
N = 200, H = 40, float64). Run:

    python -m benchmarks.enks_vs_mppi [--repeat 30] [--dtype float64] [--ensembles 50,100,200] [--horizons 40,60]
                                      [--options scheme=iterative]

`--options` sets EnKS options (`benchmarks.enks_overhead.parse_options`), e.g. a variant.
"""
from __future__ import annotations

import argparse
import os

import solvers
from benchmarks.common import provenance_line, warm_step_problem
from benchmarks.enks_overhead import paired_medians, parse_options
from enkmp.threads import pin


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--ensembles", type=_ints, default=[50, 100, 200])
    parser.add_argument("--horizons", type=_ints, default=[40, 60])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--options", type=parse_options, default={}, help="EnKS options, e.g. scheme=iterative")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    pin(args.threads)
    print(f"{'N':>4} {'H':>3} {'EnKS (ms)':>10} {'MPPI (ms)':>10} {'EnKS/MPPI':>10}  "
          f"[{args.dtype}, {args.threads} thread(s), EnKS options {args.options or 'tuned'}]")
    for H in args.horizons:
        for N in args.ensembles:
            planners = [solvers.make("enks", horizon=H, ensemble=N, dtype=args.dtype, **args.options),
                        solvers.make("mppi", horizon=H, ensemble=N, dtype=args.dtype)]
            problems = []
            for planner in planners:
                planner.reset(0)
                problems.append(warm_step_problem(planner, H)[1])
                for _ in range(3):
                    planner.plan(problems[-1])  # warm-up: caches, model copies, the library's controller
            enks, mppi = paired_medians(lambda: planners[0].plan(problems[0]), lambda: planners[1].plan(problems[1]),
                                        args.repeat)
            print(f"{N:>4} {H:>3} {enks * 1e3:>10.2f} {mppi * 1e3:>10.2f} {enks / mppi:>10.2f}")
    print(provenance_line(load_before))


if __name__ == "__main__":
    main()
