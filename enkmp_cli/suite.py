"""`enkmp compare --suite` (enkmp_cli.suite): every planner on evaluation variants of every scenario family.

Wired into `enkmp compare` by `add_suite_options` (its options) and `cmd_compare_suite`
(the command). The options `compare` shares with Table I keep their Table I defaults for
Table I; with --suite, an option left at its default takes the suite's default instead
(H = 40, N = 200, every registered planner, 150 steps), so the defaults are marked.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from enkmp.suite import DEFAULT_SEEDS, DEFAULT_STEPS, DEFAULT_VARIANTS, PLANTS

from .common import UsageError, positive_int


class _DefaultInt(int):
    """An int that is the parser's default, not the user's choice."""


class _DefaultList(list):
    """A list that is the parser's default, not the user's choice."""


def add_suite_options(parser: argparse.ArgumentParser) -> None:
    """Add --suite, --variants, --seeds, --families, --hard-only, --no-comfort, --no-certify, --untimed and
    --plant to the `compare` parser."""
    parser.add_argument("--suite", action="store_true",
                        help="run the scenario suite instead of Table I: every planner on K evaluation variants of "
                             "every family; prints safe and clean rates, rejected plans, paired cost ratio, time and driving metrics")
    parser.add_argument("--variants", type=positive_int, default=DEFAULT_VARIANTS,
                        help=f"with --suite: evaluation variants per family (default {DEFAULT_VARIANTS})")
    parser.add_argument("--seeds", type=positive_int, default=DEFAULT_SEEDS,
                        help=f"seeds 0..S-1 for every stochastic planner (deterministic ones run once): per cell of "
                             f"Table I, per variant with --suite (default {DEFAULT_SEEDS})")
    parser.add_argument("--families", default=None,
                        help="with --suite: comma-separated suite entries (default: all; see enkmp.suite.SUITE)")
    parser.add_argument("--hard-only", action="store_true",
                        help="with --suite: run ipopt and sqp_rti with hard state constraints only (default: both "
                             "hard and L1-slacked, rows <planner>+slack)")
    parser.add_argument("--no-comfort", action="store_true",
                        help="with --suite: leave out the comfort and actuator limits every suite variant is held to "
                             "(enkmp.suite.COMFORT: lateral acceleration, steering rate, jerk, acceleration bounds)")
    parser.add_argument("--no-certify", action="store_true",
                        help="with --suite: skip the feasibility certificates (enkmp.suite.certificates: a variant is "
                             "certified by any safe run within the limits, a planner's or an oracle's, Ipopt over H = 60 "
                             "told the true futures); every variant then counts, and the certified column reads ---")
    parser.add_argument("--untimed", action="store_true",
                        help="with --suite: keep the runs as they ran with --workers, without rerunning alone those "
                             "timed beside others; the time cells then say how many of their runs were timed alone "
                             "(the verdicts do not read the clock, but Ipopt's CPU cap gets fewer iterations beside another run)")
    parser.add_argument("--plant", choices=PLANTS, default=PLANTS[0],
                        help="with --suite: the plant the scripted families drive: the dynamic single-track model of "
                             "the BMW 320i planned on its seven-state network (single_track, the default; the "
                             "commonroad extra), or each file's kinematic bicycle and the paper's network (bicycle)")
    for action in parser._actions:  # mark the shared defaults, see the module docstring
        if action.dest == "steps" and isinstance(action.default, int):
            action.default = _DefaultInt(action.default)
        elif action.dest in ("planners", "horizons", "ensembles") and isinstance(action.default, list):
            action.default = _DefaultList(action.default)


def write_tables(records: list[dict], times: dict, out: Path) -> tuple[list[dict], list[Path]]:
    """The suite's outputs in `out`: records.json (the records themselves, for `enkmp
    suite-report`), suite.md, suite.tex, suite_pairs.md and the figures. Returns the table's
    rows and the files written."""
    from enkmp import suite
    from enkmp.atomic import write_json_atomic, write_text_atomic
    from paper_figures.suite import make_figures

    rows = suite.suite_rows(records, times)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_json_atomic(out / "records.json", records, indent=None),
               write_text_atomic(out / "suite.md", suite.markdown(rows)),
               write_text_atomic(out / "suite.tex", suite.latex(rows)),
               # planner against planner on the same variants: the differences the table's intervals cannot show
               write_text_atomic(out / "suite_pairs.md", suite.paired_markdown(suite.paired_differences(records)))]
    return rows, written + make_figures(rows, out)


def add_report_parser(sub) -> None:
    """`enkmp suite-report`: the suite's tables and figures again from records files."""
    rep = sub.add_parser("suite-report", help="the suite's tables, pairs and figures from records.json files "
                                               "(one or more batches of `compare --suite`)")
    rep.add_argument("records", nargs="+", help="records.json files written by `enkmp compare --suite` (--out)")
    rep.add_argument("--out", default="out/suite", help="folder for the tables and figures (default: out/suite)")
    rep.set_defaults(func=cmd_suite_report)


def cmd_suite_report(args) -> int:
    from enkmp import suite

    try:
        records = suite.load_records(args.records)
    except suite.RecordsError as exc:
        raise UsageError(str(exc)) from None
    if not records:
        raise UsageError(f"records: {', '.join(args.records)} hold no record")
    rows, written = write_tables(records, {}, Path(args.out))
    print(suite.markdown(rows))
    versions = suite.record_versions(records)
    print(f"{len(records)} runs from {len(args.records)} file(s); code "
          + ", ".join(f"{code[:12]} ({n} runs)" for code, n in versions.items())
          + "; records hold no per-step times, so the time cells read ---")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def cmd_compare_suite(args) -> int:
    import solvers

    from enkmp import suite
    from enkmp.store import ResultsStore, StoreError

    planners = (solvers.available() if args.planners is None or isinstance(args.planners, _DefaultList)
                else list(args.planners))
    for name in planners:
        base = name.partition("+")[0]
        if base not in solvers.available():
            raise UsageError(f"--planners: {name!r} is not one of {', '.join(solvers.available())}")
        labels = [suite.planner_label(base, options) for options in suite.forms(base, not args.hard_only)]
        if name != base and name not in labels:
            raise UsageError(f"--planners: {name!r} is no row of {base} in the suite; its rows: {', '.join(labels)}")
    horizons = [40] if isinstance(args.horizons, _DefaultList) else list(args.horizons)
    ensembles = [200] if isinstance(args.ensembles, _DefaultList) else list(args.ensembles)
    steps = DEFAULT_STEPS if isinstance(args.steps, _DefaultInt) else int(args.steps)
    entries = suite.SUITE
    if args.families:
        known = {e.name: e for e in suite.SUITE}
        wanted = [t for t in args.families.replace(" ", "").split(",") if t]
        for name in wanted:
            if name not in known:
                raise UsageError(f"--families: {name!r} is not one of {', '.join(known)}")
        entries = tuple(known[n] for n in wanted)
    if args.plant == "single_track" and any(e.family != suite.RECORDED for e in entries):
        import importlib.util

        if importlib.util.find_spec("vehiclemodels") is None:
            raise UsageError("--plant single_track (the suite's default) needs the commonroad extra "
                             "(pip install -e '.[commonroad]'); or run the kinematic plant: --plant bicycle")
    try:
        store = ResultsStore(args.db)
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    with store:
        runs = suite.run_suite(planners, entries, args.variants, args.seeds, horizons, ensembles, store,
                               workers=args.workers, steps=steps, progress=not args.quiet, slacked=not args.hard_only,
                               comfort=not args.no_comfort, plant=args.plant, certify=not args.no_certify,
                               timed=not args.untimed)
        records, times = suite.suite_records(runs, store, certify=not args.no_certify)
    rows, written = write_tables(records, times, Path(args.out))
    print(suite.markdown(rows))
    print(f"{len(runs)} runs: {len(entries)} families x {args.variants} variants x {args.seeds} seeds x "
          f"{len(planners)} planners (H = {','.join(map(str, horizons))}, N = {','.join(map(str, ensembles))}), "
          f"{steps} steps each, the scripted families on the "
          + ("dynamic single-track plant (nn_single_track)" if args.plant == "single_track" else "kinematic bicycle (nn)")
          + ("; the commonroad entry's files each to their own end"
                                   if any(e.family == suite.RECORDED for e in entries) else "")
          + (f"; {len(runs) - len(records)} of them raised (named in the warnings above) and are not in the table"
             if len(records) < len(runs) else ""))
    every = next((r for r in rows if r["entry"] == "all"), None)
    if every is not None and every["certified"] != "---":
        print(f"feasibility certificates: {every['certified']} variants (some run, a planner's or the oracle's, "
              f"{suite.CERTIFIER} over H = {suite.CERTIFY_HORIZON} with the true futures where they exist, drove them "
              "safely within the lateral-acceleration and jerk limits); runs on the others are in the rows "
              "'<family> (not certified)' and not in 'all'")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
