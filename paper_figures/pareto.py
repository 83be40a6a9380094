"""Beyond the paper: closed-loop cost against time per planning step, for every planner and
ensemble size, one panel per horizon: which planner wins at which compute budget.

Not in the paper. The points are Table I's rows: the cost is the mean over the seeds with its
95 % bootstrap interval as an error bar (one run, no bar, for a deterministic planner), the
time is the first seed's run, timed alone (the table's default; `compare --time-every-seed`
gives the table means over seeds, this figure still the first seed's). A planner's points are joined in
order of N.
"""
from __future__ import annotations

from enkmp.store import timed_alone
from paper_figures.common import PAPER_HORIZONS, ensure, pyplot, save, seed_list, run_main
from paper_figures.table1 import rows, specs


def points(store, steps: int = 500, workers: int = 1, progress: bool = True, horizons=PAPER_HORIZONS,
           seeds=(0,), **grid) -> dict:
    """{H: {method: [(N, mean step in ms, mean cost, lo, hi), ...] in order of N}}: Table I's
    rows over `seeds` (running what is missing; the first seed's runs re-timed alone where
    they were not), and under "not_alone" how many of the times shown are still not alone."""
    every = specs(steps, horizons=horizons, seeds=tuple(seeds), **grid)
    timed = [s for s in every if s.seed == seeds[0]]
    records = ensure(store, every, workers, progress, timed=timed)
    by_key = {r["key"]: r for r in records}
    out: dict = {H: {} for H in horizons}
    out["not_alone"] = sum(not timed_alone(by_key[s.key]) for s in timed)  # times taken beside other work
    for row in rows(records, [by_key[s.key] for s in timed]):
        method = row["method"].split(" (N =")[0]  # one line per method, its N as labels
        mean, lo, hi = row["total_cost"]
        out[row["horizon"]].setdefault(method, []).append((row["ensemble"], 1e3 * row["time_s"], mean, lo, hi))
    for H in horizons:
        for pts in out[H].values():
            pts.sort(key=lambda p: p[0] or 0)
    return out


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, horizons=PAPER_HORIZONS,
         seeds=(0,), **grid):
    plt = pyplot()
    data = points(store, steps, workers, progress, horizons, seeds, **grid)
    fig, axes = plt.subplots(1, len(horizons), figsize=(6 * len(horizons), 4.8), squeeze=False, layout="constrained")
    markers = {"Optimization (Ipopt)": "s", "EnKS": "o", "Particle": "^", "MPPI": "D", "Random shooting": "x",
               "SQP-RTI (OSQP)": "P"}
    for ax, H in zip(axes[0], horizons):
        for method, pts in data[H].items():
            t = [p[1] for p in pts]
            c = [p[2] for p in pts]
            err = [[p[2] - p[3] for p in pts], [p[4] - p[2] for p in pts]]
            ax.errorbar(t, c, yerr=err, marker=markers.get(method, "o"), label=method, linewidth=0.8, capsize=2)
            for (N, ti, ci, _, _) in pts:
                if N:
                    ax.annotate(f"{N}", (ti, ci), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("mean time per planning step (ms)")
        ax.set_ylabel("total closed-loop cost")
        ax.set_title(f"H = {H} (labels: N)")
        ax.legend(fontsize=8)
    seeds = tuple(seeds)
    over = f"seed {seeds[0]}" if len(seeds) == 1 else f"mean [95 % interval] over seeds {seed_list(seeds)}"
    alone = "timed alone" if not data["not_alone"] else f"{data['not_alone']} TIMES NOT TIMED ALONE"
    fig.suptitle(f"Cost against compute: lower left is better\n(cost: {over}; time: seed {seeds[0]}, {alone})",
                 fontsize=10)
    return save(fig, out, "pareto")


def main(argv=None):
    run_main(make, __doc__, argv)


if __name__ == "__main__":
    main()
