"""Fig. 1 of the paper: the ego vehicle (blue) and the two obstacle vehicles (green, red)
on the curved road, their footprints drawn at intervals with a light-to-dark gradient from
past to future.

What differs: our road, vehicles and speeds (the paper gives none); the ego vehicle is the
EnKS planner at N = 200, H = 40 by default; the trajectories are drawn as lines too.
"""
from __future__ import annotations

import numpy as np

from enkmp.metrics import realized_obstacles
from paper_figures.common import EV_COLOUR, OV_COLOURS, ensure, pyplot, save, scenario_of, spec, run_main


def _footprint(ax, x, y, psi, length, width, colour, alpha):
    from matplotlib.patches import Polygon

    c, s = np.cos(psi), np.sin(psi)
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.add_patch(Polygon(pts, closed=True, facecolor=colour, edgecolor="k", linewidth=0.3, alpha=alpha))


def draw_road(ax, sc, s_max=None):
    s = np.linspace(0, s_max or sc.road.length, 1500)
    half = sc.road.half_width
    for offset, style in [(-half, "k-"), (half, "k-")] + [
            (sc.road.lane_offset(i) + sc.road.lane_width / 2, "k--") for i in range(sc.road.lanes - 1)]:
        p, _ = sc.road.point(s, np.full_like(s, offset))
        ax.plot(p[:, 0], p[:, 1], style, linewidth=0.8 if style == "k-" else 0.5)


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, planner: str = "enks",
         horizon: int = 40, ensemble: int = 200, snapshots: int = 10):
    plt = pyplot()
    record = ensure(store, [spec(planner, horizon, ensemble, steps)], workers, progress)[0]
    series = store.series(record["key"])
    sc = scenario_of(record)
    X = series["states"]
    obstacles = realized_obstacles(sc, len(X), series.get("obstacles"))  # the run's record (idm vehicles reacted)
    s_end, _ = sc.road.project(X[-1, :2])
    fig, ax = plt.subplots(figsize=(10, 6))
    draw_road(ax, sc, min(sc.road.length, s_end + 60))
    ax.plot(X[:, 0], X[:, 1], color=EV_COLOUR, linewidth=1.0, label=f"ego ({record['planner']})")
    for i, v in enumerate(sc.vehicles):
        ax.plot(obstacles[:, i, 0], obstacles[:, i, 1], color=OV_COLOURS[i % 4], linewidth=0.8, linestyle=":",
                label=f"obstacle vehicle {i + 1} ({v.speed:g} m/s)")
    for j, idx in enumerate(np.linspace(0, len(X) - 1, snapshots).astype(int)):
        alpha = 0.15 + 0.85 * j / max(1, snapshots - 1)  # light (past) to dark (future)
        _footprint(ax, *X[idx, :3], sc.ego_length, sc.ego_width, EV_COLOUR, alpha)
        for i, v in enumerate(sc.vehicles):
            _footprint(ax, *obstacles[idx, i, :3], v.length, v.width, OV_COLOURS[i % 4], alpha)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Trajectories, {record['planner']}, H = {horizon}, {len(X) - 1} steps (light: past, dark: future)")
    ax.legend(loc="upper left", fontsize=8)
    return save(fig, out, "fig1_trajectories")


def main(argv=None):
    run_main(make, __doc__, argv)


if __name__ == "__main__":
    main()
