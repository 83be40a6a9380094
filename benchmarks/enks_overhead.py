"""How close one EnKS planning step comes to its unavoidable work, measured in one process.

The floor is H sequential forward passes of the NN model on N samples: any sampling
planner over this model must do them. The ratio step / floor is what the EnKS adds on
top (measurements, gains, updates, the line search, the final rollout). The step timed is
the warm one (`benchmarks.common.warm_step_problem`): the step after the mid-episode one,
from the planner's own previous plan, as in closed loop. Run:

    python -m benchmarks.enks_overhead [--repeat 30] [--dtype float64] [--options passes=2]

Target (issue 11): ratio <= 1.25 at N = 200, H = 60 in float64. Times are medians.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

import solvers
from benchmarks.common import provenance_line, warm_step_problem
from enkmp.threads import pin

PAPER_S = {(50, 40): 0.158, (100, 40): 0.242, (200, 40): 0.366, (50, 60): 0.250, (100, 60): 0.385, (200, 60): 0.561}


def paired_medians(a, b, repeat: int) -> tuple[float, float]:
    """Median wall time of a() and of b(), called alternately so that load on a noisy
    machine hits both alike."""
    ta, tb = [], []
    for _ in range(repeat):
        for fn, times in ((a, ta), (b, tb)):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
    return float(np.median(ta)), float(np.median(tb))


def floor(model, x0, N: int, H: int, rng):
    x = np.broadcast_to(x0, (N, x0.size)).astype(model.dtype if hasattr(model, "dtype") else float)
    u = rng.uniform(-0.3, 0.3, (H, N, 2)).astype(x.dtype)

    def run():
        xs = x
        for t in range(H):
            xs = model.step(xs, u[t])
        return xs
    return run


def parse_options(text: str) -> dict:
    """"passes=2,beta=5.0" -> {"passes": 2, "beta": 5.0}
    (integers, then floats, where they parse)."""
    options = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"enks_overhead: --options items must be key=value, got {item!r}")
        options[key.strip()] = _number(value.strip())
    return options


def _number(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--options", default="", help="further enks options, e.g. passes=2")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    pin(1)  # one BLAS/torch thread, as every enkmp run
    options = parse_options(args.options)
    rng = np.random.default_rng(0)
    print(f"{'N':>4} {'H':>3} {'EnKS step (ms)':>15} {'floor (ms)':>11} {'ratio':>6} {'paper (ms)':>11}  [{args.dtype}{',' + args.options if args.options else ''}]")
    for H in (40, 60):
        for N in (50, 100, 200):
            planner = solvers.make("enks", horizon=H, ensemble=N, dtype=args.dtype, **options)
            planner.reset(0)
            _, problem, _ = warm_step_problem(planner, H)
            for _ in range(3):
                planner.plan(problem)  # warm-up: caches, the float32 model copy
            model = planner._model(problem.model)
            step, base = paired_medians(lambda: planner.plan(problem), floor(model, problem.x0, N, H, rng), args.repeat)
            print(f"{N:>4} {H:>3} {step * 1e3:>15.2f} {base * 1e3:>11.2f} {step / base:>6.2f} {PAPER_S[(N, H)] * 1e3:>11.0f}")
    print(provenance_line(load_before))


if __name__ == "__main__":
    main()
