"""Fig. 2 of the paper: (a) acceleration and (b) steering profiles of the gradient solver
and of EnKS at N = 50, 100, 200, with their bounds; (c) the distance from the ego vehicle to
each obstacle vehicle for EnKS at N = 200, with the safety margin.

What differs: the gradient solver is our Ipopt; the distance in (c) is between the
vehicles' footprints (rectangles), with d_min = 1 m as the margin.
"""
from __future__ import annotations

from paper_figures.common import OV_COLOURS, PAPER_ENSEMBLES, ensure, label, pyplot, save, scenario_of, spec, time_axis, run_main


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, horizon: int = 40,
         ensembles=PAPER_ENSEMBLES):
    plt = pyplot()
    specs = [spec("ipopt", horizon, None, steps)] + [spec("enks", horizon, N, steps) for N in ensembles]
    records = ensure(store, specs, workers, progress)
    sc = scenario_of(records[0])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for r in records:
        u = store.series(r["key"])["controls"]
        t = time_axis(len(u), sc.dt)
        style = dict(linewidth=1.4, color="k") if r["config"]["planner"] == "ipopt" else dict(linewidth=0.9)
        axes[0].plot(t, u[:, 0], label=label(r), **style)
        axes[1].plot(t, u[:, 1], label=label(r), **style)
    for ax, i, name in ((axes[0], 0, "acceleration (m/s$^2$)"), (axes[1], 1, "steering angle (rad)")):
        for bound in (sc.u_min[i], sc.u_max[i]):
            ax.axhline(bound, color="gray", linestyle="--", linewidth=0.8)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    axes[0].set_title("(a) acceleration, with bounds")
    axes[1].set_title("(b) steering, with bounds")
    best = records[-1]
    gap = store.series(best["key"])["obstacle_gap"]
    t = time_axis(len(gap), sc.dt)
    for i in range(gap.shape[1]):
        axes[2].plot(t, gap[:, i], color=OV_COLOURS[i % 4], label=f"to obstacle vehicle {i + 1}")
    axes[2].axhline(sc.d_min, color="gray", linestyle="--", linewidth=0.8, label=f"safety margin {sc.d_min:g} m")
    axes[2].set_ylim(0, min(40.0, max(5.0, float(gap.max()))))
    axes[2].set_xlabel("time (s)")
    axes[2].set_ylabel("distance between footprints (m)")
    axes[2].set_title(f"(c) distances, {label(best)}")
    axes[2].legend(fontsize=7)
    fig.suptitle(f"Controls and constraint satisfaction, H = {horizon}")
    return save(fig, out, "fig2_controls")


def main(argv=None):
    run_main(make, __doc__, argv)


if __name__ == "__main__":
    main()
