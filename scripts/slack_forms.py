"""The gradient planners' two forms on the suite: hard state constraints against L1-slacked
ones (`slack`, weight `enkmp.suite.SLACK_WEIGHT`), for ipopt (with the suite's 1 s CPU
budget per step) and sqp_rti, on every suite entry's eval variants, seed 0 (and every seed
the suite runs on the disturbed entry), at the suite's H = 40 and 150 steps.

    python scripts/slack_forms.py STORE [--workers 2] [--variants 2] [--horizons 40] [--steps 150] [--families a,b]
                                  [--plant bicycle|single_track] [--own-start]

With ``--own-start`` every form also runs with ``after_rejection="own"`` (rows
``<form>+own-start``): after a rejected plan the solver continues its own last solution
instead of starting from the plan that was applied, and the last columns pair each such row
with the same form's default start. Only the runs whose default start rejected a plan are run
that way: on the others the two take the same steps (the planner is passed its own plan
shifted at every step), and the default start's run stands for both.

Costs and safety only: runs share the cores, so no time is reported. Prints, per entry and
planner form: the runs, the safe runs (no collision, margin violation or off-road step) and
the clean ones (no rejected plan), each with its 95 % Wilson interval (`enkmp.suite.verdicts`),
the rejected plans (summed, and the largest in one run), the off-road and collision steps, and
the median paired cost ratio to the pair (the hard form of the same planner; the same form's
default start for a ``+own-start`` row), how many runs differ from the pair in cost or rejected
plans, and the median ratio over the runs where either rejected a plan (elsewhere an own-start
form takes the same steps as its pair, but for Ipopt's CPU cap beside other runs).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np


def main(argv=None) -> None:
    from enkmp import suite
    from enkmp.store import ResultsStore
    from enkmp.sweep import run_sweep
    from enkmp.threads import pin

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--variants", type=int, default=suite.DEFAULT_VARIANTS)
    p.add_argument("--horizons", default="40")
    p.add_argument("--steps", type=int, default=suite.DEFAULT_STEPS)
    p.add_argument("--families", default=None, help="comma-separated suite entries (default: all)")
    p.add_argument("--plant", choices=suite.PLANTS, default="bicycle",
                   help="the scripted families' plant (default bicycle: the documented runs predate the dynamic default)")
    p.add_argument("--own-start", action="store_true",
                   help='every form also with after_rejection="own" (its own solution continued after a rejected plan)')
    args = p.parse_args(argv)
    pin(1)
    horizons = tuple(int(h) for h in args.horizons.split(","))
    entries = suite.SUITE if args.families is None else tuple(e for e in suite.SUITE if e.name in args.families.split(","))
    runs = suite.suite_specs(["ipopt", "sqp_rti"], entries, variants=args.variants, seeds=suite.DEFAULT_SEEDS,
                             horizons=horizons, steps=args.steps, plant=args.plant)
    start, load = time.time(), os.getloadavg()[0]
    with ResultsStore(args.store) as store:
        run_sweep([r.spec for r in runs], store, workers=args.workers, progress=True)
        rows = {r["key"]: r for r in store.runs()}
        copied = set()
        if args.own_start:
            # a run without a rejected plan passes the planner its own plan shifted at every
            # step, so "own" takes the same steps there (tests/test_sqp_rti.py): only the runs
            # whose default start rejected a plan are run again, the others stand for both
            own = [dataclasses.replace(r, spec=dataclasses.replace(r.spec, options=dict(r.spec.options,
                                                                                         after_rejection="own")))
                   for r in runs]
            rerun = [o for o, r in zip(own, runs) if rows[r.spec.key]["failures"] > 0]
            run_sweep([r.spec for r in rerun], store, workers=args.workers, progress=True)
            rows = {r["key"]: r for r in store.runs()}
            for o, r in zip(own, runs):
                if rows[r.spec.key]["failures"] == 0:
                    rows[o.spec.key], copied = rows[r.spec.key], copied | {o.spec.key}
            runs += own
    if copied:
        print(f"{len(copied)} own-start runs not run: their default start rejected no plan, so they stand for both")
    print(f"{len(runs) - len(copied)} runs; wall {time.time() - start:.0f} s; load {load:.2f} before, {os.getloadavg()[0]:.2f} after; "
          f"code {rows[runs[0].spec.key]['config']['code'][:12]}; machine {rows[runs[0].spec.key]['machine']}")
    groups: dict = {}
    for r in runs:
        label = suite.planner_label(r.spec.planner, r.spec.options)
        for entry in (r.entry, "all"):
            groups.setdefault((entry, r.spec.horizon, r.spec.planner), {}).setdefault(label, []).append(
                (r.variant, r.spec.seed, rows[r.spec.key]))
    print("| entry | H | form | runs | safe [95 % Wilson] | clean [95 % Wilson] | rejected plans (sum / max) | "
          "off-road steps | collision steps | cost ratio to the pair, median | runs unlike the pair | "
          "cost ratio to the pair where either rejected a plan, median |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (entry, H, planner), forms in sorted(groups.items(), key=lambda kv: kv[0][0] == "all"):  # stable: "all" last
        by_run = {label: {(v, s): row for v, s, row in items} for label, items in forms.items()}
        for label, items in forms.items():
            # the pair: a slacked form's is the hard form; an own-start form's, the same form's default start
            pair = by_run[label.removesuffix("+own-start") if label.endswith("+own-start") else planner]
            rs = [row for _, _, row in items]
            cells = []
            for verdict in ("safe", "clean"):
                ok = sum(suite.verdicts(r)[verdict] for r in rs)
                lo, hi = suite.wilson_interval(ok, len(rs))
                cells.append(f"{ok / len(rs):.2f} [{lo:.2f}, {hi:.2f}]")
            pairs = [(row, pair[(v, s)]) for v, s, row in items if pair[(v, s)]["total_cost"] > 0]
            ratios = [row["total_cost"] / other["total_cost"] for row, other in pairs]
            unlike = sum(row["total_cost"] != other["total_cost"] or row["failures"] != other["failures"]
                         for row, other in pairs)
            rejecting = [row["total_cost"] / other["total_cost"] for row, other in pairs
                         if row["failures"] or other["failures"]]
            print(f"| {entry} | {H} | {label} | {len(rs)} | {cells[0]} | {cells[1]} | "
                  f"{sum(r['failures'] for r in rs)} / {max(r['failures'] for r in rs)} | "
                  f"{sum(r['off_road'] for r in rs)} | {sum(r['collisions'] for r in rs)} | "
                  f"{np.median(ratios):.3f} | {unlike} of {len(pairs)} | "
                  f"{f'{np.median(rejecting):.3f} ({len(rejecting)} runs)' if rejecting else '---'} |")

if __name__ == "__main__":
    main()
