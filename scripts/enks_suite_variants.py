"""Issue 23 under the suite's conditions: Algorithm 1 against its ensemble variants at about
equal compute, on the suite's *tune* split (`enkmp.suite.suite_training`: the scripted
families' tune draws on the dynamic plant with the comfort limits; never the eval variants
the suite reports), H = 40, 150 steps, seeds 0..S-1. Costs and verdicts only (no times:
run it beside other work if need be).

    python scripts/enks_suite_variants.py STORE.db [--variants 7] [--skip 7] [--seeds 3] [--workers 2]
        [--suite-tuned] [--with NAME=JSON_OPTIONS ...]

Prints, per configuration: runs, safe runs, clean runs, rejected plans per run (mean, 95 %
bootstrap over runs), the median total cost, and the rollouts per plan that make the compute
comparable (N for Algorithm 1, N x passes for ES-MDA, K (N + 1) + 4 K for the iterative scheme).
"""
import argparse
import json
import os
import time

import numpy as np

from enkmp import suite
from enkmp.store import ResultsStore
from enkmp.sweep import RunSpec, run_sweep
from enkmp.threads import pin

# (label, options, N, rollouts per plan)
CONFIGS = [
    ("Algorithm 1, N = 200", {}, 200, 200),
    ("ES-MDA passes = 2, N = 100", {"passes": 2}, 100, 200),
    ("iterative K = 3, N = 50", {"scheme": "iterative"}, 50, 3 * 51 + 12),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("db")
    ap.add_argument("--variants", type=int, default=7)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--skip", type=int, default=7,
                    help="tune variants left out first (default 7: the ones `enkmp tune --conditions suite "
                         "--variants 4 --rescore-variants 3` chose the suite-tuned record on)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--with", dest="extra", action="append", default=[],
                    help="LABEL=JSON options (with \"ensemble\" and \"rollouts\" keys), e.g. the suite-tuned barrier")
    ap.add_argument("--suite-tuned", action="store_true",
                    help="add Algorithm 1 and ES-MDA with the shipped suite-tuned barrier (solvers/tuned/suite/enks.json)")
    args = ap.parse_args()
    pin(1)
    configs = list(CONFIGS)
    for item in args.extra:
        label, _, text = item.rpartition("=")  # the JSON holds no "=", a label may
        options = json.loads(text)
        N, rollouts = options.pop("ensemble"), options.pop("rollouts")
        configs.append((label, options, N, rollouts))
    if args.suite_tuned:
        tuned = suite.suite_tuned("enks")
        configs += [("Algorithm 1 suite-tuned, N = 200", dict(tuned), 200, 200),
                    ("ES-MDA passes = 2 suite-tuned, N = 100", dict(tuned, passes=2), 100, 200)]
    training = suite.suite_training(args.skip + args.variants)[args.skip:]
    specs = {label: [RunSpec(name, config, source, "enks", dict(options), 40, N, seed, 150)
                     for name, config, source in training for seed in range(args.seeds)]
             for label, options, N, _ in configs}
    start = time.time()
    with ResultsStore(args.db) as store:
        run_sweep([s for group in specs.values() for s in group], store, workers=args.workers, progress=True)
        rows = {r["key"]: r for r in store.runs()}
    print(f"wall {time.time() - start:.0f} s, load {os.getloadavg()}; variants: {', '.join(n for n, _, _ in training)}; "
          f"seeds 0-{args.seeds - 1}")
    print("| configuration | rollouts per plan | runs | safe | clean | rejected plans per run [95 % bootstrap] | "
          "median total cost |")
    print("|---|---|---|---|---|---|---|")
    for label, _, _, rollouts in configs:
        got = [rows[s.key] for s in specs[label]]
        safe = sum(int(r["collisions"] == 0 and r["margin_violations"] == 0 and r["off_road"] == 0) for r in got)
        clean = sum(int(r["failures"] == 0) for r in got)
        rejected = np.array([r["failures"] for r in got], dtype=float)
        lo, hi = suite.bootstrap_interval(rejected, np.mean, 0)
        print(f"| {label} | {rollouts} | {len(got)} | {safe} | {clean} | {rejected.mean():.1f} [{lo:.1f}, {hi:.1f}] | "
              f"{np.median([r['total_cost'] for r in got]):.1f} |")


if __name__ == "__main__":
    main()
