"""Ipopt's runs of the own-start comparison that rejected a plan with the default start, run
again with the default start into a fresh store: the noise floor under the 1 s CPU cap.

    PYTHONPATH=<worktree of 44dbf73> python docs/suite/own_start/ipopt_repeat.py OWNSTART_STORE REPEAT_STORE

(the keys hold the code digest: with other code the first store has none of these runs).
Ran beside a two-worker Table I run, so under more load than the runs it repeats."""
import sys
from enkmp import suite
from enkmp.store import ResultsStore
from enkmp.sweep import run_sweep
from enkmp.threads import pin
pin(1)
runs = suite.suite_specs(["ipopt"], suite.SUITE, variants=2, seeds=suite.DEFAULT_SEEDS, horizons=(40,), steps=150,
                         plant="single_track")
with ResultsStore(sys.argv[1]) as st:
    old = {r["key"]: r for r in st.runs()}
todo = [r for r in runs if old[r.spec.key]["failures"] > 0]
print(len(todo), "runs")
with ResultsStore(sys.argv[2]) as st:
    run_sweep([r.spec for r in todo], st, workers=1, progress=True)
    new = {r["key"]: r for r in st.runs()}
for r in todo:
    a, b = old[r.spec.key], new[r.spec.key]
    print(r.entry, r.variant, suite.planner_label(r.spec.planner, r.spec.options),
          "rejected", a["failures"], "->", b["failures"], "cost ratio %.3f" % (b["total_cost"] / a["total_cost"]),
          "concurrent", a["concurrent"], b["concurrent"])
