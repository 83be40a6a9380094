"""Issue 22's check on a store of recorded-file runs (`enkmp compare --suite --families commonroad`):
every run checked by CommonRoad's drivability checker against enkmp's own counts
(`enkmp.verify.verify_episode`, as `enkmp verify` does), and why each run of `sqp_rti` and
`enks` (Algorithm 1) missed its goal, file by file: CommonRoad's goal test (`GoalRegion.is_reached`)
taken condition by condition (the time window, then position, speed and heading added one at a
time) over the states on the file's own time steps.

    python scripts/recorded_goals.py STORE.db [--out DIR]

prints the verify summary and the per-file table as markdown (and writes them to DIR/goals.md
and DIR/verify.json with --out). Reads only; the runs must be in the store.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import warnings
from pathlib import Path

import numpy as np


def _files():
    from enkmp import suite

    return suite.recorded_files()


def _scenario_for(config, cache):
    import scenarios

    sha = config["commonroad"]["sha256"]
    if sha not in cache:
        for path in _files():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sc = scenarios.load(str(path))
            cache[sc.config["commonroad"]["sha256"]] = sc
    return cache[sha]


def _goal_parts(goal_state):
    """The goal state's conditions as prefixes: time, + position, + velocity, + orientation."""
    names = ["time_step"] + [n for n in ("position", "velocity", "orientation") if getattr(goal_state, n, None) is not None]
    out = []
    for i in range(1, len(names) + 1):
        part = copy.deepcopy(goal_state)
        for n in names[i:]:
            setattr(part, n, None)
        out.append((names[i - 1], part))
    return out


def goal_reason(sc, states, report) -> str:
    """Why the run at `states` did or did not meet CommonRoad's success on its file."""
    from commonroad.planning.goal import GoalRegion
    from commonroad.scenario.state import CustomState

    from enkmp.verify import whole_file_steps

    unsafe = []
    if report["cr_collisions"]:
        unsafe.append(f"collision x{report['cr_collisions']}")
    if report["cr_off_road"]:
        unsafe.append(f"off-road x{report['cr_off_road']}")
    if report["goal_reached_step"] is not None:
        k = report["goal_reached_step"]
        return f"success (goal at step {k})" if not unsafe else f"goal at step {k}, but {', '.join(unsafe)}"
    cr, problems = sc.commonroad
    problem = problems.planning_problem_dict[sc.config["commonroad"]["planning_problem_id"]]
    on_file = whole_file_steps(sc, sc.commonroad, len(states))

    def state(k, j):
        x = states[k]
        return CustomState(time_step=j, position=np.array(x[:2]), orientation=float(x[2]), velocity=float(x[3]))

    best = None
    for goal_state in problem.goal.state_list:
        held = list(on_file)
        for name, part in _goal_parts(goal_state):
            region = GoalRegion([part])
            now = [(k, j) for k, j in held if region.is_reached(state(k, j))]
            if not now:
                if name == "time_step":
                    why = f"the window (file steps {goal_state.time_step.start}-{goal_state.time_step.end}) is past the episode"
                elif name == "position":
                    shape = goal_state.position
                    try:
                        import shapely

                        near = min(shape.shapely_object.distance(shapely.Point(states[k][:2])) for k, _ in held)
                        why = f"not in the region in the window (nearest {near:.1f} m)"
                    except AttributeError:
                        why = "not in the region in the window"
                else:
                    interval = getattr(goal_state, name)
                    got = [float(states[k][3] if name == "velocity" else states[k][2]) for k, _ in held]
                    label = "speed" if name == "velocity" else "heading"
                    why = (f"in the region in the window, {label} {min(got):.2f} to {max(got):.2f} outside "
                           f"[{float(interval.start):.2f}, {float(interval.end):.2f}]")
                rank = ["time_step", "position", "velocity", "orientation"].index(name)
                if best is None or rank > best[0]:
                    best = (rank, why)
                break
            held = now
    return "; ".join(unsafe + [best[1] if best else "goal not reached"])


def main(argv=None) -> int:
    import solvers

    from enkmp import suite
    from enkmp.store import ResultsStore
    from enkmp.verify import verify_episode

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("db")
    ap.add_argument("--out", default=None)
    ap.add_argument("--seeds", type=int, default=3, help="seeds the suite ran (its keys are made for 0..S-1)")
    args = ap.parse_args(argv)
    cache, rows = {}, []
    # each run's row label from the suite's own specs (a stored config spells out every option,
    # so its options are no row's); run with the code the runs were made with (PYTHONPATH)
    entry = [e for e in suite.SUITE if e.family == suite.RECORDED]
    labels = {r.spec.key: suite.planner_label(r.spec.planner, r.spec.options)
              for r in suite.suite_specs(solvers.available(), entry, variants=len(_files()), seeds=args.seeds,
                                         slacked=False)}
    with ResultsStore(args.db) as store:
        records = [r for r in store.runs() if "commonroad" in r["config"]["scenario"]]
        for n, r in enumerate(records, 1):
            sc = _scenario_for(r["config"]["scenario"], cache)
            series = store.series(r["key"])
            states = np.asarray(series["states"], dtype=float)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                report = verify_episode(sc, states)
            label = labels.get(r["key"], r["config"]["planner"] + "?")
            rows.append({"key": r["key"], "file": sc.name, "label": label, "seed": r["seed"], "agree": report["agree"],
                         "collisions": [report["collisions"], report["cr_collisions"]],
                         "off_road": [report["off_road"], report["cr_off_road"]],
                         "reason": goal_reason(sc, states, report)})
            print(f"\r{n}/{len(records)} runs checked", end="", flush=True)
    print()
    agree = sum(r["agree"] for r in rows)
    lines = [f"`enkmp verify` on {len(rows)} runs: {agree} agree; collisions agree on "
             f"{sum(r['collisions'][0] == r['collisions'][1] for r in rows)}, off-road steps on "
             f"{sum(r['off_road'][0] == r['off_road'][1] for r in rows)}."]
    for r in rows:
        if not r["agree"]:
            lines.append(f"- DISAGREE {r['file']} {r['label']} seed {r['seed']}: collisions enkmp/cr {r['collisions']}, "
                         f"off-road {r['off_road']}")
    shown = [("sqp_rti", 0), ("enks", 0), ("enks", 1)]
    lines += ["", "| file | " + " | ".join(f"`{p}`" + (f" seed {s}" if p != "sqp_rti" else "") for p, s in shown) + " |",
              "|---" * (len(shown) + 1) + "|"]
    by = {(r["file"], r["label"], r["seed"]): r["reason"] for r in rows}
    for f in sorted({r["file"] for r in rows}):
        lines.append(f"| {f} | " + " | ".join(by.get((f, p, s), "not run") for p, s in shown) + " |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for name, body in (("goals.md", text + "\n"), ("verify.json", json.dumps(rows, indent=1))):
            tmp = out / (name + ".tmp")
            tmp.write_text(body)
            os.replace(tmp, out / name)
    return 0 if agree == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
