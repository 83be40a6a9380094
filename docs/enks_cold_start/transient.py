"""The cold-start transient: cost of the first STEPS steps of overtake at H = 60 against
Ipopt's, per seed, for a few iterative-scheme settings.

    TABLE1_DB=<Table I's store> python docs/enks_cold_start/transient.py 200 12,13,15,18

Output: transient.txt (run as two calls, the r_eta rows second; the same code)."""
import os
import sys

import numpy as np

import scenarios
import solvers
from enkmp.closed_loop import closed_loop
from enkmp.store import ResultsStore

STEPS = 60
N = int(sys.argv[1]) if len(sys.argv) > 1 else 200
with ResultsStore(os.environ.get("TABLE1_DB", "table1.db")) as s:  # Table I's store (README)
    ip = [r for r in s.runs(steps=500, horizon=60) if r["planner"] == "ipopt"][0]
    ref = float(np.sum(np.asarray(s.series(ip["key"])["stage_cost"])[:STEPS]))
sc = scenarios.load("overtake")
variants = {"K3": {}, "sp0.5": {"init_spread": 0.5}, "sp0.5+cold20": {"init_spread": 0.5, "cold_iterations": 20},
            "cold20": {"cold_iterations": 20},
            "r_eta0.003": {"r_eta": 0.003}, "r_eta0.001": {"r_eta": 0.001},
            "r_eta0.001+sp0.25": {"r_eta": 0.001, "init_spread": 0.25}}
seeds = [int(x) for x in sys.argv[2].split(",")] if len(sys.argv) > 2 else [12, 13, 15, 18]
print(f"Ipopt's first {STEPS} steps: {ref:.1f}; N = {N}")
for name, opts in variants.items():
    out = []
    for seed in seeds:
        ep = closed_loop(sc, solvers.make("enks", scheme="iterative", ensemble=N, **opts), steps=STEPS, seed=seed, horizon=60)
        out.append((float(np.sum(ep.stage_cost)) / ref, sum(f not in (None, "", "none") for f in ep.fallback)))
    print(name, " ".join(f"{r:.3f}/{f}" for r, f in out), f"mean {np.mean([r for r, _ in out]):.3f}", flush=True)
