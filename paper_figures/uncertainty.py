"""Beyond the paper: the EnKS plan at one step of the closed loop, with the smoothed
trajectory's uncertainty (the paper's remark after eq. 22: the covariances the default path
skips), drawn as a two-standard-deviation tube in position and bands on the controls.

Not in the paper. The covariances are those of `enks` (the paper's Algorithm 1), taken at
one step of the stored run (N = 200, H = 40 by default, its tuned settings): its state there
is re-planned with ``return_covariance=True`` (the same planner, seeded).
"""
from __future__ import annotations

import numpy as np

from enkmp.metrics import realized_obstacles
from paper_figures.common import EV_COLOUR, OV_COLOURS, ensure, pyplot, save, scenario_of, spec, run_main
from paper_figures.fig1_trajectories import draw_road


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, horizon: int = 40,
         ensemble: int = 200, step: int | None = None):
    import solvers

    plt = pyplot()
    record = ensure(store, [spec("enks", horizon, ensemble, steps)], workers, progress)[0]
    series = store.series(record["key"])
    sc = scenario_of(record)
    gaps = series["obstacle_gap"].min(axis=1)
    k = int(np.argmin(gaps[:-1])) if step is None else int(step)  # the closest approach, by default
    x = series["states"][k]
    if sc.reactive:  # idm vehicles: the traffic as the run had it at step k
        sc.replay_traffic(series["states"][:k + 1])
    problem = sc.problem_at(k, x, horizon)
    planner = solvers.make("enks", horizon=horizon, ensemble=ensemble, return_covariance=True)
    planner.reset(k)
    plan = planner.plan(problem)
    P = plan.info["covariance"]
    block = problem.nx + problem.nu
    mean = plan.info["smoothed_states"]
    pos_cov = np.array([P[t * block:t * block + 2, t * block:t * block + 2] for t in range(horizon + 1)])
    u_std = np.sqrt(np.array([np.diag(P[t * block + problem.nx:(t + 1) * block, t * block + problem.nx:(t + 1) * block])
                              for t in range(horizon + 1)]))

    fig, axes = plt.subplots(1, 2, figsize=(14, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    ax = axes[0]
    s0, _ = sc.road.project(x[:2])
    draw_road(ax, sc)
    from matplotlib.patches import Ellipse

    for t in range(0, horizon + 1, 2):
        lam, vec = np.linalg.eigh(pos_cov[t])
        angle = np.degrees(np.arctan2(vec[1, 1], vec[0, 1]))
        ax.add_patch(Ellipse(mean[t, :2], 4 * np.sqrt(max(lam[1], 0)), 4 * np.sqrt(max(lam[0], 0)), angle=angle,
                             facecolor=EV_COLOUR, alpha=0.15, edgecolor="none"))
    ax.plot(mean[:, 0], mean[:, 1], color=EV_COLOUR, linewidth=1, label="smoothed mean (2 std ellipses)")
    ax.plot(plan.states[:, 0], plan.states[:, 1], "k--", linewidth=0.8, label="plan rolled out through the model")
    if sc.reactive:  # what idm vehicles did over the horizon is the run's record (up to its last step)
        obstacles = realized_obstacles(sc, len(series["states"]), series.get("obstacles"))[k:k + horizon + 1]
    else:
        obstacles = sc.obstacles_at(k + np.arange(horizon + 1))
    for i in range(obstacles.shape[1]):
        ax.plot(obstacles[:, i, 0], obstacles[:, i, 1], ":", color=OV_COLOURS[i % 4], label=f"obstacle vehicle {i + 1}")
    pts = np.concatenate([mean[:, :2], obstacles[..., :2].reshape(-1, 2)])
    # a window of the panel's shape (about 2 : 1) around the plan and the obstacles, so that
    # equal axes fill the panel instead of shrinking it to the points' own shape
    (x0, y0), (x1, y1) = pts.min(axis=0) - 10, pts.max(axis=0) + 10
    half_h = max(y1 - y0, (x1 - x0) / 2.0) / 2.0
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    ax.set_xlim(cx - 2.0 * half_h, cx + 2.0 * half_h)
    ax.set_ylim(cy - half_h, cy + half_h)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"EnKS plan at step {k} (N = {ensemble}, H = {horizon})")
    ax.legend(fontsize=7)
    t = np.arange(horizon + 1) * sc.dt
    raw = plan.info["raw_controls"]
    for i, (name, colour) in enumerate((("a (m/s$^2$)", "tab:blue"), ("delta (rad x 10)", "tab:orange"))):
        scale = 10.0 if i == 1 else 1.0
        axes[1].plot(t, raw[:, i] * scale, color=colour, label=name)
        axes[1].fill_between(t, (raw[:, i] - 2 * u_std[:, i]) * scale, (raw[:, i] + 2 * u_std[:, i]) * scale,
                             color=colour, alpha=0.2)
    axes[1].set_xlabel("time into the horizon (s)")
    axes[1].set_title("smoothed controls, 2 std bands")
    axes[1].legend(fontsize=7)
    return save(fig, out, "uncertainty")


def main(argv=None):
    run_main(make, __doc__, argv)


if __name__ == "__main__":
    main()
