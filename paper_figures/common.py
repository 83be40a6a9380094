"""What the figure scripts share: which runs they need, fetching them, labels, saving."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

PAPER_ENSEMBLES = (50, 100, 200)
PAPER_HORIZONS = (40, 60)
# the table's order: the gradient planners (Ipopt, the paper's baseline, then the real-time
# iterations: SQP on hard constraints, the Gauss-Newton smoother on soft barriers), the
# paper's EnKS, then the sampling planners
LEADING_PLANNERS = ("ipopt", "sqp_rti", "ieks", "enks")


def _extra_planners() -> tuple:
    import solvers

    return tuple(p for p in solvers.available() if p not in LEADING_PLANNERS)


EXTRA_PLANNERS = _extra_planners()  # every registered planner beyond those
EV_COLOUR, OV_COLOURS = "tab:blue", ("tab:green", "tab:red", "tab:purple", "tab:brown")


def spec(planner: str, horizon: int, ensemble: int | None, steps: int, seed: int = 0, scenario: str = "overtake",
         options: dict | None = None):
    """The RunSpec of one run of the comparison (ensemble None for a planner without one)."""
    import scenarios
    import solvers
    from enkmp.sweep import RunSpec

    sc = scenarios.load(scenario)
    return RunSpec(sc.name, sc.config, sc.source, planner, dict(options or {}), int(horizon),
                   ensemble if solvers.takes(planner, "ensemble") else None, int(seed), int(steps))


def ensure(store, specs, workers: int = 1, progress: bool = True, timed=None) -> list[dict]:
    """The store's records for `specs`, in order, running (and storing) the missing ones
    first (on `workers` processes). The runs whose times are shown (`timed`, default every
    spec) are then rerun alone and replaced where they were not timed alone (other runs
    beside them, or the machine's load above `enkmp.store.LOAD_ALONE`)."""
    from enkmp.sweep import SweepError, run_sweep

    run_sweep(specs, store, workers=workers, progress=progress)
    run_sweep(list(specs if timed is None else timed), store, workers=1, progress=progress, alone=True)
    by_key = {r["key"]: r for r in store.runs(errors=True)}
    failed = [by_key[s.key] for s in specs if by_key[s.key]["error"] is not None]
    if failed:
        raise SweepError(f"{len(failed)} run(s) of this figure failed, e.g. {failed[0]['config']['planner']} at "
                         f"H = {failed[0]['horizon']}: {failed[0]['error']}")
    return [by_key[s.key] for s in specs]


def label(record: dict) -> str:
    """The paper's names: "Optimization" for Ipopt, "EnKS (N = 200)", and ours beside them."""
    planner, N = record["config"]["planner"], record["ensemble"]
    names = {"ipopt": "Optimization (Ipopt)", "enks": "EnKS", "particle": "Particle", "mppi": "MPPI",
             "random_shooting": "Random shooting", "sqp_rti": "SQP-RTI (OSQP)",
             "ieks": "IEKS (Gauss-Newton smoother)"}
    name = names.get(planner, planner)
    options = record["config"].get("planner_options", {})
    if planner == "enks" and options.get("scheme") == "iterative":  # not Algorithm 1: never its label
        extras = [f"K = {options.get('iterations') or 3}"]
        if options.get("relaxation"):
            extras.append(f"relaxation {options['relaxation']:g}")
        if options.get("localisation", "none") != "none":
            extras.append(f"{options['localisation']} localisation")
        if options.get("draw_correlation"):
            extras.append(f"draws correlated {options['draw_correlation']:g}")
        if options.get("cold_iterations"):
            extras.append(f"{options['cold_iterations']} cold")
        import solvers

        defaults = solvers.options_of("enks", scheme="iterative")  # its own: Algorithm 1's record is not
        # the barrier and the draws' scale, where they are not the scheme's defaults
        extras += [f"{key} {options[key]:g}" for key in ("init_spread", "beta", "r_eta", "alpha")
                   if key in options and options[key] != defaults.get(key)]
        name = "IES-LM, " + ", ".join(extras)
    return name if N is None else f"{name} (N = {N})"


def conditions(records: list[dict], timed: list[dict] | None = None) -> str:
    """One line saying how the runs behind a table were made: steps, seeds, settings,
    threads, dtype, machine, code, and whether every time shown (`timed`, default every
    record) was taken alone."""
    def one(values, what):
        values = sorted({str(v) for v in values})
        return values[0] if len(values) == 1 else f"mixed {what}: " + ", ".join(values)

    import solvers

    from enkmp.store import LOAD_ALONE, timed_alone

    timed = records if timed is None else timed
    shared = sum(not timed_alone(r) for r in timed)

    def tuned(r):
        return solvers.tuned(r["config"]["planner"], r["config"]["planner_options"], r["horizon"])

    untuned = sorted({r["config"]["planner"] for r in records
                      if not tuned(r) or any(r["config"]["planner_options"].get(k) != v for k, v in tuned(r).items())})
    settings = "tuned settings (solvers/tuned)" + (f", except {', '.join(untuned)}" if untuned else "")
    dtypes = (r["config"]["planner_options"].get("dtype", "float64") for r in records)
    if shared:
        timing = f"{shared} OF {len(timed)} TIMED RUNS NOT TIMED ALONE (other runs, or load average > {LOAD_ALONE:g})"
    else:
        timing = f"times from runs timed alone (one worker, load average <= {LOAD_ALONE:g})"
    if timed is not records:
        several = len({int(r["seed"]) for r in timed}) > 1
        timing += f", seed{'s' if several else ''} {_seeds(timed)}"
    walls = [r.get("wall_time_s") for r in records]
    # what the table cost to make: every run's own wall time, summed (not the sweep's elapsed
    # time, which depends on the workers and on what was reused from the store)
    spent = "" if any(w is None for w in walls) else f"{_duration(sum(walls))} of runs summed over {len(walls)}; "
    return (f"{one((r['steps'] for r in records), 'steps')} steps of {one((r['scenario'] for r in records), 'scenarios')}, "
            f"seeds {_seeds(records)}; {spent}{settings}; "
            f"{one((r['threads'] for r in records), 'threads')} thread(s) per run; {one(dtypes, 'dtypes')}; "
            f"{timing}; machine: {one((r['machine'] for r in records), 'machines')}; "
            f"code sha256 {one((r['config']['code'][:12] for r in records), 'code')}")


def _duration(seconds: float) -> str:
    """'2 h 05 min', '13 min', '42 s', '3.2 s'."""
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes = int(round(seconds / 60))
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def _seeds(records: list[dict]) -> str:
    """The seeds behind a table: "0" or "0-9" (a range) or "0, 3, 7"."""
    return seed_list(int(r["seed"]) for r in records)


def seed_list(seeds) -> str:
    """Seeds as a table or a title names them: "0" or "0-9" (a range) or "0, 3, 7"."""
    seeds = sorted(set(seeds))
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))


def scenario_of(record: dict):
    import scenarios

    return scenarios.Scenario(scenarios.parse(record["config"]["scenario"], "store"), "store")


def save(fig, out: str | Path, name: str) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.png", out / f"{name}.pdf"]
    for path in paths:
        fig.savefig(path, dpi=150, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return paths


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--db", default="results.db", help="results store (default: results.db)")
    p.add_argument("--out", default="out/figures", help="folder for the PNG and PDF files")
    p.add_argument("--steps", type=int, default=500, help="episode length of the runs to draw (default: 500)")
    p.add_argument("--workers", type=int, default=1, help="processes for runs that are missing")
    p.add_argument("--threads", type=int, default=1, help="BLAS/torch threads per run (default: 1)")
    return p


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def time_axis(n: int, dt: float) -> np.ndarray:
    return np.arange(n) * dt


def run_main(make, doc: str, argv=None) -> None:
    """The command line of a figure script: parse the common options, draw, print what it wrote."""
    from enkmp.store import ResultsStore

    from enkmp.threads import pin

    args = parser(doc.splitlines()[0]).parse_args(argv)
    pin(args.threads)
    with ResultsStore(args.db) as store:
        print("\n".join(map(str, make(store, args.out, args.steps, args.workers))))
