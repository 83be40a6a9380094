"""The CommonRoad commands of `enkmp` (the optional extra): `export-commonroad` and `verify`.

    enkmp export-commonroad overtake out/overtake.xml [--db results.db --run KEY]
    enkmp verify [--db results.db] [--run KEY ... | --all] [--scenario FILE.xml]

Bad input exits 2 with one line, and nothing is written then; `verify` exits 1 when the
checker and enkmp's metrics disagree on some run, 0 when they agree on all. What an imported
CommonRoad file holds that enkmp does not honour is printed as ``enkmp: warning: ...`` lines.
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path

from .common import UsageError, positive_int, writable_target


def _usage(exc) -> Exception:
    return UsageError(str(exc))


def _load(spec: str):
    """`scenarios.load(spec)`, its CommonRoad warnings printed as one ``enkmp: warning:`` line each."""
    import scenarios
    from scenarios.commonroad import CommonRoadWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CommonRoadWarning)
        try:
            scenario = scenarios.load(spec)
        except ValueError as exc:
            raise _usage(exc) from None
    for w in caught:
        if issubclass(w.category, CommonRoadWarning):
            print(f"enkmp: warning: {' '.join(str(w.message).split())}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return scenario


def _solution_path(out: str) -> Path:
    path = Path(out)
    return path.with_name(f"{path.stem}.solution{path.suffix or '.xml'}")


def _open_store(db: str):
    from enkmp.store import ResultsStore, StoreError

    if not Path(db).is_file():
        raise _usage(f"--db: no results store {db}")
    try:
        return ResultsStore(db)
    except StoreError as exc:
        raise _usage(exc) from None


def _run_record(store, key: str) -> dict:
    records = store.runs(key=key)
    if not records:
        raise _usage(f"--run: no run {key} in {store.path}")
    return records[0]


def _scenario_of_run(record: dict, given):
    """The scenario a stored run drove on: rebuilt from its config, or `given` (checked)."""
    import scenarios

    config = record["config"]["scenario"]
    if "commonroad" in config:
        if given is None:
            raise _usage(f"run {record['key'][:12]}: drove on a CommonRoad file; pass it with --scenario FILE.xml")
        if getattr(given, "config", {}).get("commonroad", {}).get("sha256") != config["commonroad"]["sha256"]:
            raise _usage(f"run {record['key'][:12]}: --scenario {given.source} is not the file the run drove on (sha256 differs)")
        return given
    if given is not None and given.config != config:
        raise _usage(f"run {record['key'][:12]}: drove on scenario {config.get('name')!r}, not on --scenario {given.source}")
    try:
        return given or scenarios.Scenario(scenarios.parse(config, f"results store run {record['key'][:12]}"),
                                           f"results store run {record['key'][:12]}")
    except ValueError as exc:
        raise _usage(exc) from None


def cmd_export_commonroad(args) -> int:
    from scenarios.commonroad import solution_for, write_commonroad, write_sidecar, write_solution

    writable_target(args.out, "OUT")
    scenario = _load(args.scenario)
    states = controls = solution = obstacles = None
    steps = args.steps
    if args.run:
        solution_file = Path(args.solution) if args.solution else _solution_path(args.out)
        writable_target(str(solution_file), "--solution")
        with _open_store(args.db) as store:
            record = _run_record(store, args.run)
            _scenario_of_run(record, scenario)
            series = store.series(record["key"])
        states, controls = series["states"], series["controls"]
        steps = len(states) - 1
        if scenario.reactive:  # idm vehicles reacted to the ego: their trajectory is the run's record
            if "obstacles" not in series:
                raise _usage(f"run {args.run[:12]}: stored without its obstacle states, which an export of a scenario "
                             "with idm vehicles needs (rerun it)")
            obstacles = series["obstacles"]
        try:  # before anything is written: a run whose solution cannot be written writes nothing
            solution = solution_for(scenario, states, controls)
        except ValueError as exc:
            raise _usage(exc) from None
    try:
        cr, problems = write_commonroad(scenario, args.out, steps, obstacles)
    except ValueError as exc:
        raise _usage(exc) from None
    side = write_sidecar(scenario, args.out, steps)
    k_end = len(obstacles) - 1 if obstacles is not None else (scenario.steps if steps is None else steps) + scenario.horizon
    print(f"wrote {args.out}: {len(cr.lanelet_network.lanelets)} lanelets ({scenario.road.lanes} lanes x "
          f"{len(cr.lanelet_network.lanelets) // scenario.road.lanes} sections), {len(cr.dynamic_obstacles)} dynamic "
          f"obstacles over time steps 0..{k_end}, planning problem {next(iter(problems.planning_problem_dict))} "
          f"(dt = {scenario.dt} s)")
    print(f"wrote {side}: the NMPC settings the CommonRoad file cannot carry (weights, bounds, d_min, H, steps, ego)")
    if solution is not None:
        write_solution(solution, solution_file)
        pps = solution.planning_problem_solutions[0]
        written = pps.trajectory.state_list
        against = (f"the source file {scenario.source}" if getattr(scenario, "commonroad", None) is not None
                   else f"{args.out}; a made-up benchmark ID")
        print(f"wrote {solution_file}: the ego's {len(states)} driven states of run {args.run[:12]} as a solution to "
              f"{solution.scenario_id}, planning problem {pps.planning_problem_id} (of {against}): "
              f"{len(written)} states at time steps {written[0].time_step}..{written[-1].time_step}, KS trajectory, "
              f"CommonRoad vehicle type {pps.vehicle_type.value}, cost function SM1")
    return 0


def cmd_verify(args) -> int:
    from enkmp.verify import verify_episode

    if not args.all and not args.run:
        raise _usage("verify: name runs with --run KEY (repeatable) or check every run with --all")
    given = _load(args.scenario) if args.scenario else None
    store = _open_store(args.db)
    rows = []
    with store:
        records = store.runs() if args.all else [_run_record(store, k) for k in args.run]
        if not records:
            raise _usage(f"verify: no runs in {args.db}")
        checked = [(r, _scenario_of_run(r, given)) for r in records]  # every run is checkable before one is checked
        for record, scenario in checked:
            series = store.series(record["key"])
            try:  # idm vehicles reacted to the ego: they are checked at the run's recorded states
                report = verify_episode(scenario, series["states"],
                                        obstacles=series.get("obstacles") if scenario.reactive else None)
            except ValueError as exc:
                raise _usage(exc) from None
            rows.append((record, report))
    for t in sorted({tuple(r["time"].items()) for _, r in rows}):
        t = dict(t)
        if t["dt"] != t["file_dt"] or t["initial_time_step"] != 0:
            print(f"enkmp step k is file time step {t['initial_time_step']} + k * {t['dt']:g} / {t['file_dt']:g}"
                  + (" (obstacles interpolated between the file's time steps)" if t["interpolated"] else ""))
    head = (f"{'run':<12}  {'planner':<28} {'states':>6}  {'collisions enkmp/cr':>19}  {'off road enkmp/cr':>17}  "
            f"{'goal (cr)':>9}  verdict")
    print(head)
    for record, r in rows:
        if r["agree"]:
            verdict = "agree" + (f" (touching within tolerance at steps {r['touching_steps']})" if r["touching_steps"] else "")
        else:
            verdict = f"DISAGREE: collisions at steps {r['collision_steps']}, off road at steps {r['off_road_steps']}"
            if r["touching_steps"]:
                verdict += f"; {len(r['touching_steps'])} more within tolerance"
            if r["off_road_detail"]:
                worst = max(r["off_road_detail"], key=lambda d: abs(d["footprint_excess_m"] - d["road_excess_m"]))
                verdict += (f" (step {worst['step']}: a corner {worst['footprint_excess_m']:+.3f} m beyond the edge, "
                            f"enkmp's road excess {worst['road_excess_m']:.3f} m)")
        print(f"{record['key'][:12]:<12}  {record['planner']:<28} {r['steps']:>6}  "
              f"{r['collisions']:>9} / {r['cr_collisions']:<7}  {r['off_road']:>8} / {r['cr_off_road']:<6}  "
              f"{'step ' + str(r['goal_reached_step']) if r['goal_reached_step'] is not None else 'not reached':>11}  {verdict}")
    return 0 if all(r["agree"] for _, r in rows) else 1


def add_commands(sub) -> None:
    """Register `export-commonroad` and `verify` on the `enkmp` subparsers."""
    ex = sub.add_parser("export-commonroad", help="write a scenario (and a stored run's trajectory) as CommonRoad XML")
    ex.add_argument("scenario", help="built-in name, TOML or CommonRoad file")
    ex.add_argument("out", help="CommonRoad scenario file to write (.xml)")
    ex.add_argument("--steps", type=positive_int, default=None, help="obstacle trajectories cover steps + horizon (default: the scenario's)")
    ex.add_argument("--db", default="results.db", help="results store of --run (default: results.db)")
    ex.add_argument("--run", default=None, metavar="KEY", help="also write this stored run's ego trajectory as a CommonRoad solution "
                    "(to the source file's benchmark ID and planning problem when SCENARIO is a CommonRoad file)")
    ex.add_argument("--solution", default=None, help="solution file (default: OUT with .solution before the suffix)")
    ex.set_defaults(func=cmd_export_commonroad)

    ve = sub.add_parser("verify", help="check stored runs with CommonRoad's drivability checker against enkmp's metrics")
    ve.add_argument("--db", default="results.db", help="results store (default: results.db)")
    ve.add_argument("--run", action="append", default=[], metavar="KEY", help="a run's key, repeatable")
    ve.add_argument("--all", action="store_true", help="every run in the store")
    ve.add_argument("--scenario", default=None, help="the scenario file the runs drove on (needed for CommonRoad files)")
    ve.set_defaults(func=cmd_verify)
