"""Beyond the paper: closed-loop cost against time per planning step, for every planner and
ensemble size, one panel per horizon: which planner wins at which compute budget.

Not in the paper. The points are the Table I runs; a planner's points are joined in order of N.
"""
from __future__ import annotations

from paper_figures.common import PAPER_HORIZONS, ensure, label, pyplot, save, run_main
from paper_figures.table1 import specs


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, horizons=PAPER_HORIZONS, **grid):
    plt = pyplot()
    records = ensure(store, specs(steps, horizons=horizons, **grid), workers, progress)
    fig, axes = plt.subplots(1, len(horizons), figsize=(6 * len(horizons), 4.5), squeeze=False)
    markers = {"ipopt": "s", "enks": "o", "particle": "^", "mppi": "D", "random_shooting": "x", "sqp_rti": "P"}
    for ax, H in zip(axes[0], horizons):
        by_method = {}  # one line per Table I method (EnKS and EnKS, Algorithm 1 apart)
        for r in records:
            if r["horizon"] == H:
                by_method.setdefault(label(r).split(" (N =")[0], []).append(r)
        for method, rs in by_method.items():
            rs = sorted(rs, key=lambda r: r["ensemble"] or 0)
            t = [r["mean_solve_time_s"] * 1e3 for r in rs]
            c = [r["total_cost"] for r in rs]
            marker = "v" if "Algorithm 1" in method else markers.get(rs[0]["config"]["planner"], "o")
            ax.plot(t, c, marker=marker, label=method, linewidth=0.8)
            for r, ti, ci in zip(rs, t, c):
                if r["ensemble"]:
                    ax.annotate(f"{r['ensemble']}", (ti, ci), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("mean time per planning step (ms)")
        ax.set_ylabel("total closed-loop cost")
        ax.set_title(f"H = {H} (labels: N)")
        ax.legend(fontsize=8)
    fig.suptitle("Cost against compute: lower left is better")
    return save(fig, out, "pareto")


def main(argv=None):
    run_main(make, __doc__, argv)


if __name__ == "__main__":
    main()
