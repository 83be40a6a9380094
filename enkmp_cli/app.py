"""The `enkmp` command line. Exit 0 on success, 2 on bad input (one line on stderr), nothing written then.

The commands run, sweep, tune, compare, figures and train-model, the parser and `main`;
`compare --suite` is `enkmp_cli.suite`'s, export-commonroad and verify `enkmp_cli.commonroad`'s.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from enkmp.atomic import write_json_atomic

from . import commonroad, suite
from .common import (RunFailed, UsageError, comma_ints, comma_names, key_value, nonneg_int, positive_int,
                     writable_target)


def _summary_text(summary: dict) -> str:
    rows = [
        ("planner", summary["planner"]),
        ("scenario", f"{summary['scenario']}  (H = {summary['horizon']}, seed = {summary['seed']}, {summary['steps']} steps)"),
        ("total cost", f"{summary['total_cost']:,.1f}"),
        ("solve time / step", f"mean {summary['mean_solve_time_s'] * 1e3:.1f} ms, median {summary['median_solve_time_s'] * 1e3:.1f} ms, "
                              f"p95 {summary['p95_solve_time_s'] * 1e3:.1f} ms, max {summary['max_solve_time_s'] * 1e3:.1f} ms"),
        ("closest approach", "no obstacles" if summary["min_obstacle_distance_m"] is None
         else f"{summary['min_obstacle_distance_m']:.2f} m between footprints"),
        ("collisions", summary["collisions"]),
        ("margin violations", f"{summary['margin_violations']} steps closer than d_min"),
        ("off road", f"{summary['off_road']} steps"),
        ("max violation", f"{summary['max_violation']:.3f} m"),
        ("failures", f"{summary['failures']} fallback steps, {summary['not_ok']} steps not 'ok'"),
        ("control change / step", f"mean |a_k - a_k-1| {summary['mean_abs_du_0']:.4f} m/s^2, "
                                  f"|delta_k - delta_k-1| {summary['mean_abs_du_1']:.4f} rad"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def cmd_run(args) -> int:
    import scenarios
    import solvers
    from enkmp import closed_loop, metrics

    if args.json:
        writable_target(args.json)
    options = dict(args.option)
    if args.ensemble is not None:
        options["ensemble"] = args.ensemble
    try:  # everything the user chose is checked before the first step runs
        scenario = scenarios.load(args.scenario)
        H = args.horizon if args.horizon is not None else scenario.horizon
        planner = solvers.make(args.planner, horizon=H, **options)  # tuned settings for this H
        scenario.problem_at(0, scenario.x0, args.horizon)
    except (ValueError, TypeError) as exc:
        raise UsageError(str(exc)) from None
    episode = closed_loop(scenario, planner, steps=args.steps, seed=args.seed, horizon=args.horizon,
                          time_limit=args.time_limit, progress=not args.quiet)
    summary = metrics.summarize(episode, scenario)
    summary["ensemble"] = args.ensemble if args.ensemble is not None else options.get("ensemble")
    summary["options"] = {k: v for k, v in options.items() if k != "ensemble"}
    summary["scenario_source"] = scenario.source
    print(_summary_text(summary))
    if args.json:
        write_json_atomic(args.json, summary)
    return 0


def cmd_train_model(args) -> int:
    from scenarios.nn_model import accuracy, default_weights_path, train, weights_path

    shipped = {default_weights_path().resolve(), weights_path("nn_single_track", "").resolve()}
    if Path(args.out).resolve() in shipped:
        raise UsageError(f"--out {args.out}: that is a shipped weights file; write elsewhere and name the file "
                         "in a scenario's model field")
    writable_target(args.out, "--out")
    plant = None
    if args.plant == "single_track":
        try:
            from scenarios.single_track import SingleTrackPlant
        except ImportError:
            raise UsageError("--plant single_track needs the commonroad extra: pip install -e '.[commonroad]'") from None
        plant = SingleTrackPlant(vehicle=args.vehicle, full=args.state != "observed")
    elif args.vehicle != 2:
        raise UsageError(f"--vehicle {args.vehicle}: only with --plant single_track")
    elif args.state is not None:
        raise UsageError(f"--state {args.state}: only with --plant single_track")
    model = train(path=args.out, seed=args.seed, samples=args.samples, epochs=args.epochs, plant=plant,
                  log=None if args.quiet else print)
    report = accuracy(model, plant)
    print(f"wrote {args.out}")
    rel = ", ".join(f"{v * 100:.2f} %" for v in report["one_step_rel"])
    names = "px, py, psi, v" + (", delta, yaw rate, slip" if model.nx == 7 else "")
    print(f"one-step error (RMSE / spread of the increment) on [{names}]: {rel}")
    for L in (40, 60):
        print(f"position drift over {L} steps: mean {report[f'drift_mean_m_{L}']:.2f} m, max {report[f'drift_max_m_{L}']:.2f} m")
    return 0


def cmd_sweep(args) -> int:
    from enkmp.store import ResultsStore, StoreError
    from enkmp.sweep import SweepError, load_sweep, pending, run_sweep, summary_table

    try:
        specs = load_sweep(args.file, threads=args.threads)
        store = ResultsStore(args.db)
    except (SweepError, StoreError) as exc:
        raise UsageError(str(exc)) from None
    with store:
        if args.status:
            left = len(pending(specs, store))
            print(f"{len(specs) - left} of {len(specs)} runs done, {left} to go ({args.db})")
            return 0
        if not args.summary:
            try:
                ran = run_sweep(specs, store, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet)
            except SweepError as exc:
                raise UsageError(str(exc)) from None
            print(f"ran {ran} runs; {len(specs)} in the sweep are in {args.db}")
        keys = {s.key for s in specs}
        rows = summary_table([r for r in store.runs() if r["key"] in keys])
        if rows:
            head = f"{'planner':<32} {'runs':>4} {'collide':>8} {'violate':>8} {'fail':>5} {'cost median [p10, p90]':>28} {'time median / p90':>20}"
            print(head)
            for r in rows:
                cost = f"{r['cost_median']:,.1f} [{r['cost_p10']:,.1f}, {r['cost_p90']:,.1f}]"
                tm = f"{r['time_median_s'] * 1e3:.1f} / {r['time_p90_s'] * 1e3:.1f} ms"
                print(f"{r['planner']:<32} {r['runs']:>4} {r['collision_rate']:>8.0%} {r['violation_rate']:>8.0%} "
                      f"{r['failures']:>5} {cost:>28} {tm:>20}")
        errors = [r for r in store.runs(errors=True) if r["key"] in keys and r["error"] is not None]
        if errors:  # a planner that crashes on hard runs must not look better for it
            counts = {}
            for r in errors:
                counts[r["config"]["planner"]] = counts.get(r["config"]["planner"], 0) + 1
            print(f"{len(errors)} run(s) ended in an error and are not in the rows above: "
                  + ", ".join(f"{p} {n}" for p, n in sorted(counts.items())))
    return 0


def cmd_tune(args) -> int:
    from enkmp.tune import TuneError, tune, tuned_path, write_record

    out = args.out or tuned_path(args.planner, args.conditions)
    writable_target(str(out), "--out")
    try:
        record = tune(args.planner, trials=args.trials, variants=args.variants, steps=args.steps,
                      horizons=args.horizons, ensemble=args.ensemble, seed=args.seed, seeds=args.seeds,
                      rescore=args.rescore, rescore_variants=args.rescore_variants, progress=not args.quiet,
                      conditions=args.conditions)
    except TuneError as exc:
        raise UsageError(str(exc)) from None
    write_record(record, out)
    budget, best = record["budget"], record["score"]
    where = "on the re-score" if record["rescore"]["candidates"] else "in the search"
    print(f"{args.planner}: chose trial {record['chosen_trial']} {where}: cost {best['cost']:,.1f}, "
          f"{best['unsafe']} unsafe steps; {budget['trials']} trials x {budget['episodes_per_trial']} episodes "
          f"x {budget['steps']} steps (H = {', '.join(map(str, budget['horizons']))}; N = {budget['ensemble']})")
    if record["on_edge"]:
        print(f"warning: {', '.join(record['on_edge'])} chosen at the edge of the search space: widen it",
              file=sys.stderr)
    if record["per_horizon"]["differs"]:
        print("note: tuned per horizon (a horizon's best beat the overall choice there by 1 %): "
              + ", ".join(f"H = {H}: trial {t}" for H, t in record["per_horizon"]["best_trial"].items()))
    print("options: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                  for k, v in record["options"].items()))
    print(f"wrote {out}")
    return 0


def _figures(args, names, **grid) -> list:
    import importlib
    import inspect

    import paper_figures

    from enkmp.store import ResultsStore, StoreError
    from enkmp.sweep import SweepError

    unknown = [n for n in names if n not in paper_figures.FIGURES]
    if unknown:
        raise UsageError(f"figures: unknown figure {unknown[0]!r}; known: {', '.join(paper_figures.FIGURES)}")
    try:
        store = ResultsStore(args.db)
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    written = []
    with store:
        for name in names:
            module = importlib.import_module(f"paper_figures.{name}")
            params = inspect.signature(module.make).parameters
            takes_any = any(p.kind is p.VAR_KEYWORD for p in params.values())
            kw = {k: v for k, v in grid.items() if takes_any or k in params}
            try:
                written += module.make(store, args.out, steps=args.steps, workers=args.workers,
                                       progress=not args.quiet, **kw)
            except SweepError as exc:  # a run the figure needs failed: say which, in one line
                raise RunFailed(str(exc)) from None
    return written


def cmd_compare(args) -> int:
    import solvers

    if args.suite:  # enkmp compare --suite: the scenario suite (enkmp_cli/suite.py)
        if args.time_every_seed:
            raise UsageError("--time-every-seed is Table I's; the suite times its runs with --untimed or not")
        return suite.cmd_compare_suite(args)

    if args.planners is None:  # the table's order: the reference (ipopt) on top
        from paper_figures.common import LEADING_PLANNERS

        paper = [p for p in LEADING_PLANNERS if p in solvers.available()]
        args.planners = paper + [p for p in solvers.available() if p not in paper]
    for name in args.planners:
        if name not in solvers.available():
            raise UsageError(f"--planners: {name!r} is not one of {', '.join(solvers.available())}")
    grid = dict(horizons=tuple(args.horizons), ensembles=tuple(args.ensembles), planners=tuple(args.planners))
    figure_grid = dict(horizons=grid["horizons"], ensembles=grid["ensembles"], horizon=grid["horizons"][0])
    # every stochastic planner over seeds 0..S-1 (the deterministic ones once); the times shown
    # are seed 0's, timed alone, or with --time-every-seed every seed's, each timed alone
    written = _figures(args, ["table1"], seeds=tuple(range(args.seeds)), time_every_seed=args.time_every_seed, **grid)
    print(Path(written[0]).read_text())
    if "ipopt" in args.planners and "enks" in args.planners:
        written += _figures(args, ["fig1_trajectories", "fig2_controls", "fig3_cost", "uncertainty"],
                            ensemble=max(args.ensembles), **figure_grid)
    written += _figures(args, ["pareto"], seeds=tuple(range(args.seeds)), **grid)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def cmd_figures(args) -> int:
    import paper_figures

    # table1 and pareto over seeds 0..S-1 (every stochastic planner's; the deterministic ones
    # once), as `compare --seeds S` drew them; the other figures draw one run (seed 0)
    written = _figures(args, args.names or list(paper_figures.FIGURES), seeds=tuple(range(args.seeds)))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _add_threads(command) -> None:
    command.add_argument("--threads", type=positive_int, default=None,
                         help="BLAS/torch threads per run (default: 1; a sweep: its file's, else 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="enkmp", description="NMPC motion planning benchmarks over a neural-network vehicle model.")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run one planner in closed loop on one scenario")
    run.add_argument("--scenario", default="overtake", help="built-in name or TOML file (default: overtake)")
    run.add_argument("--planner", default="random_shooting", help="registry name (see solvers.available())")
    run.add_argument("--horizon", type=positive_int, default=None, help="H (default: the scenario's)")
    run.add_argument("--ensemble", type=positive_int, default=None, help="N samples / particles / ensemble members")
    run.add_argument("--steps", type=positive_int, default=None, help="episode length (default: the scenario's)")
    run.add_argument("--seed", type=nonneg_int, default=0)
    run.add_argument("--option", "-o", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                     help="any other planner option, repeatable (e.g. -o penalty=1e5)")
    run.add_argument("--time-limit", type=float, default=None, help="seconds; a slower plan counts as failed")
    run.add_argument("--json", default=None, help="write the summary as JSON here")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_threads(run)
    run.set_defaults(func=cmd_run)

    sw = sub.add_parser("sweep", help="run a grid of scenarios x planners x H x N x seeds into the results store")
    sw.add_argument("file", help="sweep file (TOML)")
    sw.add_argument("--db", default="results.db", help="results store (default: results.db)")
    sw.add_argument("--workers", type=positive_int, default=2, help="local processes (default: 2)")
    sw.add_argument("--scheduler", default=None, metavar="ADDRESS", help="run on this Dask scheduler instead")
    sw.add_argument("--status", action="store_true", help="say how many runs are done, run nothing")
    sw.add_argument("--summary", action="store_true", help="print the per-planner summary, run nothing")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_threads(sw)
    sw.set_defaults(func=cmd_sweep)

    cmp = sub.add_parser("compare", help="the paper's comparison on overtake: Table I and the figures")
    cmp.add_argument("--steps", type=positive_int, default=500, help="episode length (default: 500, the paper's)")
    cmp.add_argument("--horizons", type=comma_ints, default=[40, 60], help="comma-separated H (default: 40,60)")
    cmp.add_argument("--ensembles", type=comma_ints, default=[50, 100, 200], help="comma-separated N (default: 50,100,200)")
    cmp.add_argument("--planners", type=comma_names, default=None,
                     help="comma-separated planners (default: every registered one)")
    cmp.add_argument("--db", default="results.db", help="results store (default: results.db)")
    cmp.add_argument("--out", default="out/compare", help="folder for the table and figures (default: out/compare)")
    cmp.add_argument("--workers", type=positive_int, default=1,
                     help="local processes for missing runs (default 1: parallel runs share cores and skew the times)")
    cmp.add_argument("--time-every-seed", action="store_true",
                     help="Table I: time every seed's run alone (rerun alone where it was not), so that the mean "
                          "step reads mean [95 %% interval] over the seeds; default: the first seed's runs only")
    cmp.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_threads(cmp)
    cmp.set_defaults(func=cmd_compare)
    suite.add_suite_options(cmp)  # --suite, --variants, --seeds, --families (enkmp_cli/suite.py)
    suite.add_report_parser(sub)  # enkmp suite-report: the suite's tables again from records files

    fig = sub.add_parser("figures", help="redraw the paper's figures from the results store")
    fig.add_argument("names", nargs="*", help="which (default: all): table1, fig1_trajectories, fig2_controls, "
                                              "fig3_cost, pareto, uncertainty")
    fig.add_argument("--steps", type=positive_int, default=500, help="episode length of the runs to draw")
    fig.add_argument("--db", default="results.db")
    fig.add_argument("--out", default="out/figures")
    fig.add_argument("--workers", type=positive_int, default=1)
    fig.add_argument("--seeds", type=positive_int, default=1,
                     help="table1 and pareto: seeds 0..S-1 per stochastic cell, as `compare --seeds S` (default 1)")
    fig.add_argument("--quiet", action="store_true")
    _add_threads(fig)
    fig.set_defaults(func=cmd_figures)

    tu = sub.add_parser("tune", help="tune a planner's options with Optuna on the training scenarios (needs [tune])")
    tu.add_argument("planner", help="registry name")
    tu.add_argument("--trials", type=positive_int, default=20, help="trials (default 20; a grid for ipopt)")
    tu.add_argument("--variants", type=positive_int, default=2, help="training variants per trial (default 2)")
    tu.add_argument("--steps", type=positive_int, default=150, help="steps per episode (default 150)")
    tu.add_argument("--seeds", type=positive_int, default=3,
                    help="seeds per episode for a stochastic planner (default 3; the re-score runs the next as many)")
    tu.add_argument("--rescore", type=nonneg_int, default=5,
                    help="best trials re-scored on held-out variants and fresh seeds, with the code defaults (default 5)")
    tu.add_argument("--rescore-variants", type=nonneg_int, default=2,
                    help="held-out training variants the re-score runs (default 2)")
    tu.add_argument("--horizons", type=comma_ints, default=[40, 60], help="every training variant at each H (default 40,60)")
    tu.add_argument("--ensemble", type=positive_int, default=100, help="N for every sampling planner (default 100)")
    tu.add_argument("--seed", type=nonneg_int, default=0, help="the sampler's seed")
    from enkmp.tune import CONDITIONS

    tu.add_argument("--conditions", choices=CONDITIONS, default=CONDITIONS[0],
                    help="train on overtake's tune split on the kinematic plant (paper, the default), or on the "
                         "scripted families' tune split on the suite's dynamic plant with its comfort limits (suite)")
    tu.add_argument("--out", default=None, help="record to write (default: solvers/tuned/<planner>.json, "
                                                "which solvers.make reads; with --conditions suite "
                                                "solvers/tuned/suite/<planner>.json, which the suite runs as "
                                                "the row <planner>+suite-tuned)")
    tu.add_argument("--quiet", action="store_true")
    _add_threads(tu)
    tu.set_defaults(func=cmd_tune)

    tm = sub.add_parser("train-model", help="retrain the NN vehicle model from a seed")
    tm.add_argument("--seed", type=nonneg_int, default=0)
    tm.add_argument("--samples", type=positive_int, default=200_000)
    tm.add_argument("--epochs", type=positive_int, default=60)
    tm.add_argument("--plant", choices=("bicycle", "single_track"), default="bicycle",
                    help="the data's plant: the kinematic bicycle (default), or the single-track model with tyres "
                         "behind a rate-limited steering actuator (scenarios.single_track; the commonroad extra)")
    tm.add_argument("--state", choices=("full", "observed"), default=None,
                    help="with --plant single_track: the network's state, the plant's seven [px, py, psi, v, delta, "
                         "yaw rate, slip] (full, the default: model = \"nn_single_track\" is one) or the four "
                         "[px, py, psi, v] it is seen by (observed: the paper's layout, which cannot predict the yaw)")
    tm.add_argument("--vehicle", type=int, choices=(1, 2, 3), default=2,
                    help="with --plant single_track: the commonroad-vehicle-models parameter set (default 2, BMW 320i)")
    tm.add_argument("--out", required=True, help="weights file to write (never the one shipped in the package: "
                                                 "a scenario names it in its model field)")
    tm.add_argument("--quiet", action="store_true")
    tm.set_defaults(func=cmd_train_model)

    commonroad.add_commands(sub)  # export-commonroad, verify (the commonroad extra)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse itself exits 2 on a malformed command line
    if getattr(args, "time_limit", None) is not None and not args.time_limit > 0:
        parser.exit(2, f"enkmp: error: --time-limit: {args.time_limit} must be > 0\n")
    if hasattr(args, "threads"):  # before any planner runs: every entry point pins the same thread count
        from enkmp.threads import DEFAULT_THREADS, pin

        pin(args.threads or DEFAULT_THREADS)
    try:
        return args.func(args)
    except UsageError as exc:
        message = " ".join(str(exc).split())
        print(f"enkmp: error: {message}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"enkmp: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the output was piped into something that stopped reading (| head)
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
