"""Fig. 3 of the paper: the stage cost over the simulation for the gradient solver and for
EnKS at N = 50, 100, 200; (a) H = 40, (b) H = 60.

What differs: the gradient solver (our Ipopt) succeeds at H = 60, so it has a curve there;
the stage cost is (x_k - r_k)' R (x_k - r_k) + u_k' Q u_k of the applied step with our weights.
"""
from __future__ import annotations

from paper_figures.common import PAPER_ENSEMBLES, PAPER_HORIZONS, ensure, label, pyplot, save, spec, time_axis, run_main


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, horizons=PAPER_HORIZONS,
         ensembles=PAPER_ENSEMBLES):
    plt = pyplot()
    fig, axes = plt.subplots(1, len(horizons), figsize=(6 * len(horizons), 4), squeeze=False)
    for ax, H, letter in zip(axes[0], horizons, "abcd"):
        specs = [spec("ipopt", H, None, steps)] + [spec("enks", H, N, steps) for N in ensembles]
        for r in ensure(store, specs, workers, progress):
            cost = store.series(r["key"])["stage_cost"]
            style = dict(linewidth=1.4, color="k") if r["config"]["planner"] == "ipopt" else dict(linewidth=0.9)
            ax.plot(time_axis(len(cost), r["config"]["scenario"]["dt"]), cost, label=f"{label(r)}: total {r['total_cost']:,.0f}", **style)
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("stage cost")
        ax.set_title(f"({letter}) H = {H}")
        ax.legend(fontsize=7)
    fig.suptitle("Stage cost over the simulation")
    return save(fig, out, "fig3_cost")


def main(argv=None):
    run_main(make, __doc__, argv)


if __name__ == "__main__":
    main()
