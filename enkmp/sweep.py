"""Sweeps: the grid of scenarios x planners x H x N x seeds, run through the one closed loop.

Runs go to local processes by default, or to a Dask cluster given its scheduler address;
either way each run is a pure function of its `RunSpec` and the main process alone writes
the results store, one transaction per run as it arrives. A sweep that is killed and
started again skips every run already stored: at most the runs in flight are lost.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .store import ResultsStore, run_key


def _requested_threads() -> int:
    from .threads import requested

    return requested()


def seeds_to_run(planner: str, config: dict, seeds) -> tuple:
    """The seeds a planner's runs on a scenario need: all of `seeds` when its plans depend on
    the seed (`solvers.stochastic`) or the scenario draws from it (`scenarios.is_random`),
    else the first alone (every seed would give the same run). One rule for tuning, Table I,
    the suite and the tuning evaluation."""
    import scenarios
    import solvers

    seeds = tuple(seeds)
    return seeds if solvers.stochastic(planner) or scenarios.is_random(config) else seeds[:1]


class SweepError(ValueError):
    """A sweep file that cannot be used; the message names the field."""


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run. `scenario` is the validated scenario config (all fields).

    threads: BLAS and torch threads the run is pinned to (`enkmp.threads.pin`; default:
             what this process is pinned to, 1 unless ``--threads`` said otherwise): part
             of the key, since thread counts change timings and can change floating-point sums.
    """

    scenario_name: str
    scenario: dict
    source: str
    planner: str
    options: dict = field(default_factory=dict)
    horizon: int = 40
    ensemble: int | None = None
    seed: int = 0
    steps: int | None = None
    threads: int = field(default_factory=lambda: _requested_threads())

    @property
    def make_options(self) -> dict:
        """The keyword options `solvers.make` gets: the spec's options and its ensemble size."""
        return dict(self.options, **({"ensemble": self.ensemble} if self.ensemble is not None else {}))

    def config(self) -> dict:
        """Everything that determines the run's result, in one canonical spelling: its key.

        The scenario's contents and the digest of the NN weights it uses; the planner and
        every option it runs with (defaults, tuned ones included, filled in); H, N, seed,
        steps, threads; the digest of enkmp's own source, the versions of the numerical
        libraries and the platform (CPU model, BLAS builds, Python: `enkmp.provenance`). How many runs shared the machine is not part of
        the key: it is stored beside the row (see `ResultsStore.put`).
        """
        import solvers
        from scenarios.nn_model import weights_path

        from . import __version__
        from .provenance import canonical_options, code_digest, file_digest, library_versions, platform_key

        weights = weights_path(self.scenario.get("model", "nn"), self.source)
        if weights is None:
            model = "none"
        elif weights.is_file():
            model = file_digest(weights)
        else:
            model = f"missing: {weights}"
        options = solvers.key_options(self.planner, solvers.options_of(self.planner, horizon=self.horizon,
                                                                       **self.make_options))
        return {"scenario_name": self.scenario_name, "scenario": self.scenario, "model_weights": model,
                "planner": self.planner, "planner_options": canonical_options(options, solvers.defaults(self.planner)),
                "horizon": int(self.horizon),
                "ensemble": None if "ensemble" not in self.make_options else int(self.make_options["ensemble"]),
                "seed": int(self.seed), "steps": int(self.steps if self.steps is not None else self.scenario["steps"]),
                "threads": int(self.threads), "code": code_digest(), "libraries": library_versions(),
                "platform": platform_key(), "version": __version__}

    @property
    def key(self) -> str:
        return run_key(self.config())


def execute(spec: RunSpec):
    """Run one spec: (config, summary, episode), or (config, None, "<why>") when the run
    raised. Runs in a worker process or on a Dask worker, pinned to ``spec.threads``."""
    import os
    import time

    from .provenance import machine
    from .threads import pin

    pin(spec.threads)
    try:
        import scenarios
        import solvers

        from .closed_loop import closed_loop
        from .metrics import summarize

        if "commonroad" in spec.scenario:  # an imported CommonRoad file: its config names the file and its digest
            scenario = scenarios.load(spec.source)
            if scenario.config != spec.scenario:
                raise ValueError(f"scenario {spec.source}: the file changed since the sweep was planned")
        else:
            scenario = scenarios.Scenario(scenarios.parse(spec.scenario, spec.source), spec.source)
        planner = solvers.make(spec.planner, horizon=spec.horizon, **spec.make_options)
        load_before, cpu, wall = os.getloadavg()[0], time.process_time(), time.perf_counter()
        episode = closed_loop(scenario, planner, steps=spec.steps, seed=spec.seed, horizon=spec.horizon)
        cpu, wall, load_after = time.process_time() - cpu, time.perf_counter() - wall, os.getloadavg()[0]
        summary = summarize(episode, scenario)
        # how it was timed, beside its times: a table trusts them only when the machine was idle
        summary.update(machine=machine(), wall_time_s=wall, cpu_time_s=cpu, load_before=load_before,
                       load_after=load_after)
    except Exception as exc:  # noqa: BLE001 - one failing run is a recorded error row, never a dead sweep
        try:
            config = spec.config()
        except Exception:  # noqa: BLE001 - even the configuration could not be read: the parent's key stands
            config = None
        return config, None, f"{type(exc).__name__}: {exc}"
    summary["scenario"] = spec.scenario_name
    return spec.config(), summary, episode


# --- sweep files -----------------------------------------------------------------------------
TOP = {"scenarios", "planners", "horizons", "ensembles", "seeds", "steps", "options", "families", "threads"}
FAMILY = {"base", "count", "seed", "ranges"}


def _int_list(name, value, low):
    if not isinstance(value, list) or not value or not all(isinstance(v, int) and not isinstance(v, bool) and v >= low
                                                          for v in value):
        raise SweepError(f"sweep field {name} = {value!r} must be a non-empty list of integers >= {low}")
    return value


def family_variants(base, count: int, seed: int, ranges: dict, where: str) -> list:
    """`count` scenarios drawn from `base` with each field in `ranges` ("a.b.0": [low, high])
    uniform in its range (`scenarios.variants`, the "eval" split); each is validated again."""
    import scenarios

    try:
        return scenarios.variants(base, count, seed, split="eval", ranges=ranges, where=where)
    except scenarios.ScenarioError as exc:
        raise SweepError(str(exc)) from None


def load_sweep(path: str | Path, threads: int | None = None) -> list[RunSpec]:
    """The runs a sweep file asks for (see the README for the format); `threads` (per
    run) overrides the file's ``threads`` (default 1)."""
    import scenarios
    import solvers

    path = Path(path)
    if not path.is_file():
        raise SweepError(f"sweep file {path}: does not exist")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SweepError(f"sweep file {path}: not valid TOML ({exc})") from None
    unknown = set(raw) - TOP
    if unknown:
        raise SweepError(f"sweep field {sorted(unknown)[0]} is unknown; known: {', '.join(sorted(TOP))}")
    planners = raw.get("planners")
    if not isinstance(planners, list) or not planners or not all(isinstance(p, str) for p in planners):
        raise SweepError(f"sweep field planners = {planners!r} must be a non-empty list of names")
    for p in planners:
        if p not in solvers.available():
            raise SweepError(f"sweep field planners: {p!r} is not one of {', '.join(solvers.available())}")
    horizons = _int_list("horizons", raw.get("horizons", [40]), 1)
    ensembles = _int_list("ensembles", raw.get("ensembles", [200]), 1)
    seeds = _int_list("seeds", raw.get("seeds", [0]), 0)
    if threads is None:
        threads = _int_list("threads", [raw.get("threads", _requested_threads())], 1)[0]
    steps = raw.get("steps")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        raise SweepError(f"sweep field steps = {steps!r} must be an integer >= 1")
    options = raw.get("options", {})
    if not isinstance(options, dict) or not all(k in planners and isinstance(v, dict) for k, v in options.items()):
        raise SweepError("sweep field options must be tables [options.<planner>] for planners in the sweep")

    scenario_list = []
    names = raw.get("scenarios", ["overtake"] if "families" not in raw else [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise SweepError(f"sweep field scenarios = {names!r} must be a list of names or paths")
    for name in names:
        target = name if name in scenarios.BUILTIN else str((path.parent / name).resolve())
        try:
            sc = scenarios.load(target)
        except scenarios.ScenarioError as exc:
            raise SweepError(f"sweep field scenarios: {exc}") from None
        scenario_list.append((sc.name, sc.config, sc.source))
    for i, fam in enumerate(raw.get("families", [])):
        where = f"families[{i}]"
        if not isinstance(fam, dict) or set(fam) - FAMILY:
            raise SweepError(f"sweep field {where}: must be a table with {', '.join(sorted(FAMILY))}")
        count, fseed, ranges = fam.get("count", 1), fam.get("seed", 0), fam.get("ranges", {})
        _int_list(f"{where}.count", [count], 1)
        _int_list(f"{where}.seed", [fseed], 0)
        if not isinstance(ranges, dict) or not all(
                isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
                and v[0] <= v[1] for v in ranges.values()):
            raise SweepError(f"sweep field {where}.ranges must map field paths to [low, high]")
        try:
            base = scenarios.load(fam.get("base", "overtake"))
        except scenarios.ScenarioError as exc:
            raise SweepError(f"sweep field {where}.base: {exc}") from None
        scenario_list.extend(family_variants(base, count, fseed, ranges, where))
    if not scenario_list:
        raise SweepError("sweep: no scenarios (give scenarios or families)")

    specs = []
    for name, config, source in scenario_list:
        for planner in planners:
            takes_ensemble = solvers.takes(planner, "ensemble")
            for H in horizons:
                for N in (ensembles if takes_ensemble else [None]):
                    for seed in seeds:
                        specs.append(RunSpec(name, config, source, planner, dict(options.get(planner, {})),
                                             H, N, seed, steps, threads))
    for spec in specs:  # bad planner options fail here, before anything runs
        try:
            solvers.make(spec.planner, horizon=spec.horizon, **spec.make_options)
        except (ValueError, TypeError) as exc:
            raise SweepError(f"sweep field options.{spec.planner}: {exc}") from None
    return specs


# --- running ---------------------------------------------------------------------------------
def pending(specs: list[RunSpec], store: ResultsStore, alone: bool = False) -> list[RunSpec]:
    """The specs `store` does not hold yet; with `alone`, also those whose stored timing
    was not taken alone (`enkmp.store.timed_alone`: other runs or other work shared the
    machine), to be rerun alone and replaced. A spec listed twice (two suite entries whose
    runs coincide, as the oracle's runs of an entry and its /cv twin) is returned once, at its
    first place."""
    from .store import timed_alone

    done = store.keys()
    shared = set()
    if alone:
        shared = {r["key"] for r in store.runs() if not timed_alone(r)}
    first = {}
    for s in specs:
        first.setdefault(s.key, s)
    return [s for key, s in first.items() if key not in done or key in shared]


def exit_with_parent() -> None:
    """A local worker's initializer: a daemon thread that ends the worker when the sweep's
    process, its parent, is gone (killed: it cannot shut its pool down), so that no orphaned
    run goes on burning a core and spoiling the next sweep's timings. It blocks on the
    parent's sentinel (`multiprocessing.parent_process`), which becomes ready when the parent
    ends: no polling, no process IDs. A killed sweep still loses only the runs in flight; run
    it again to resume."""
    import multiprocessing
    import os
    import threading
    from multiprocessing.connection import wait

    parent = multiprocessing.parent_process()
    if parent is None:  # not a multiprocessing child: nothing to watch
        return

    def watch():
        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def run_sweep(specs: list[RunSpec], store: ResultsStore, workers: int = 2, scheduler: str | None = None,
              progress: bool = True, alone: bool = False) -> int:
    """Run every spec not yet in `store`; returns how many ran. Parallel on `workers` local
    processes, or on the Dask cluster at `scheduler` (needs the `dask` extra). Each run is
    pinned to its `RunSpec.threads`; each row records how many runs shared the machine
    (`workers`, or the cluster's worker threads). A run that raises becomes an error row
    and one printed line; the others go on. With `alone` (which needs ``workers == 1``
    and no scheduler), rows timed beside other runs are rerun alone and replaced."""
    todo = pending(specs, store, alone=alone)
    if not todo:
        return 0
    if alone and (workers != 1 or scheduler):
        raise SweepError("timings taken alone need workers = 1 and no scheduler")
    from .threads import pin

    pin(max(s.threads for s in todo))  # children inherit the environment; each run pins itself again
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="sweep", unit="run", dynamic_ncols=True)
    say = bar.write if bar is not None else print
    concurrent = 1 if workers <= 1 else min(workers, len(todo))

    def record(spec, result):
        config, summary, episode = result
        if config is None:
            config = spec.config()
        if summary is not None and run_key(config) != spec.key:
            # the worker ran other code, libraries or weights than this process planned for:
            # its numbers belong to no key this sweep asked for
            summary, episode = None, ("the worker's configuration differs from the one planned (other code, "
                                      "libraries or weights installed there)")
            config = spec.config()
        if summary is None:
            say(f"run failed ({config['planner']} on {config['scenario_name']}, H = {config['horizon']}, "
                f"seed {config['seed']}): {' '.join(str(episode).split())}")
            if alone and spec.key in store.keys():
                return  # a rerun that fails keeps the result it was meant to re-time
        store.put(config, summary, episode, concurrent=concurrent, machine=(summary or {}).get("machine"),
                  replace=alone)
        if bar is not None:
            bar.update(1)

    try:
        if scheduler:
            try:
                from dask.distributed import Client, as_completed
            except ImportError:
                raise SweepError("--scheduler needs dask.distributed: pip install 'enkmp[dask]'") from None
            with Client(scheduler) as client:
                concurrent = max(1, sum(client.nthreads().values()))
                futures = {client.submit(execute, spec, pure=False): spec for spec in todo}
                for future in as_completed(futures):
                    try:
                        result = future.result()
                    except Exception as exc:  # noqa: BLE001 - a lost worker: what finished is kept, a rerun resumes
                        raise SweepError(f"a Dask worker was lost ({type(exc).__name__}: {exc}); the finished runs "
                                         "are stored, run the sweep again to resume") from None
                    record(futures[future], result)
        elif workers <= 1:
            for spec in todo:
                record(spec, execute(spec))
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed as done
            from concurrent.futures.process import BrokenProcessPool

            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=exit_with_parent) as pool:
                futures = {pool.submit(execute, spec): spec for spec in todo}
                for future in done(futures):
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        raise SweepError("a worker process died (killed, or out of memory); the finished runs are "
                                         "stored, run the sweep again to resume") from None
                    record(futures[future], result)
    finally:
        if bar is not None:
            bar.close()
    return len(todo)


def summary_table(records: list[dict]) -> list[dict]:
    """Per planner: runs, collision rate, violation rate, failures, cost and time distribution."""
    by_planner: dict[str, list[dict]] = {}
    for r in records:
        by_planner.setdefault(r["planner"], []).append(r)
    rows = []
    for planner, rs in sorted(by_planner.items()):
        cost = np.array([r["total_cost"] for r in rs])
        t = np.array([r["mean_solve_time_s"] for r in rs])
        rows.append({
            "planner": planner, "runs": len(rs),
            "collision_rate": float(np.mean([r["collisions"] > 0 for r in rs])),
            "violation_rate": float(np.mean([r["margin_violations"] > 0 or r["off_road"] > 0 for r in rs])),
            "failures": int(sum(r["failures"] for r in rs)),
            "cost_median": float(np.median(cost)), "cost_p10": float(np.percentile(cost, 10)),
            "cost_p90": float(np.percentile(cost, 90)),
            "time_median_s": float(np.median(t)), "time_p90_s": float(np.percentile(t, 90)),
        })
    return rows
