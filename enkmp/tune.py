"""Equal tuning for every planner: one Optuna search per planner, one budget, one training set.

`tune(planner, trials=K)` searches the planner's documented space (`SPACES`) with Optuna's
seeded TPE sampler (sequential trials, so the same seed gives the same search). A trial is
`variants` x `horizons` closed-loop episodes of `steps` steps at ensemble size N (each
training variant at each horizon the tables report, H = 40 and 60) on the *training*
variants of `overtake` (`training_scenarios`: its family's "tune" split, a seed stream
that the evaluated variants never use), scored by `objective`; the first trial is always
the planner's code defaults. Every sampling planner gets the same K, the same episodes and
the same N; a planner without an ensemble (ipopt) has a handful of
discrete options, evaluated exhaustively on the same training episodes instead.

The result is a JSON record (`solvers/tuned/<planner>.json`) that `solvers.make` reads as
the planner's defaults, so `compare`, `sweep` and asv all use tuned settings. It holds the
options and everything needed to reproduce and audit them: the space, the budget, the
training set, every trial, the code digest.

Needs the `tune` extra (Optuna): ``pip install -e '.[tune]'``.
"""
from __future__ import annotations

import datetime
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Training variants: the "tune" split of `overtake`'s randomized family (its file's
# [family].ranges), which `scenarios.variants` draws from a seed stream that evaluated
# variants never use; the suite evaluates the "eval" split only.
TRAINING_FAMILY = "overtake"
SAFETY_PENALTY = 100.0  # cost units per unsafe or failed step (a whole step's stage cost is ~0.1-1 here)


@dataclass(frozen=True)
class Param:
    """One dimension of a search space: a float on a log or linear scale, or a choice."""

    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple = ()

    def suggest(self, trial, name: str):
        if self.choices:
            return trial.suggest_categorical(name, list(self.choices))
        return trial.suggest_float(name, self.low, self.high, log=self.log)

    def describe(self) -> str:
        if self.choices:
            return "{" + ", ".join(map(str, self.choices)) + "}"
        return f"[{self.low:g}, {self.high:g}]" + (" log" if self.log else "")


# The documented search spaces. EnKS and the particle planner share the barrier's (beta,
# r_eta); alpha is left at 1 since only alpha * sqrt(r_eta) enters their likelihood.
SPACES = {
    "enks": {"beta": Param(2.0, 100.0, log=True), "r_eta": Param(1e-3, 1e-1, log=True),
             "init_spread": Param(0.2, 5.0, log=True)},
    "ieks": {"beta": Param(2.0, 100.0, log=True), "r_eta": Param(1e-3, 1e-1, log=True)},
    "particle": {"beta": Param(2.0, 100.0, log=True), "r_eta": Param(1e-3, 1e-1, log=True),
                 "kernel_width": Param(0.01, 0.3, log=True)},
    "mppi": {"temperature": Param(0.01, 10.0, log=True), "noise": Param(0.005, 0.2, log=True),
             "penalty": Param(1e2, 1e6, log=True)},
    "random_shooting": {"penalty": Param(1e2, 1e8, log=True)},
    "ipopt": {"dual_warm_start": Param(choices=(False, True)), "mu_strategy": Param(choices=("adaptive", "monotone"))},
}


# Options that select a planner variant with settings of its own: a record is tuned for the
# variant its search ran and says so (``fixed_options``), see `solvers.tuned`. None today: a
# variant that changes what a method is becomes a planner of its own (`ieks`).
VARIANT_KEYS: dict[str, tuple[str, ...]] = {}


class TuneError(ValueError):
    """A tuning request that cannot be carried out; the message names the field."""


def training_scenarios(count: int) -> list:
    """The first `count` training variants (`TRAINING_FAMILY`, split "tune", seed 0):
    (name, validated config, source) triples, as sweeps use."""
    import scenarios

    return scenarios.variants(TRAINING_FAMILY, count, seed=0, split="tune")


def objective(summaries: list[dict]) -> float:
    """What a trial minimises: the summed closed-loop cost of its episodes plus
    `SAFETY_PENALTY` for every step with a collision, a margin violation, an off-road
    state or a failure (a planner is not rewarded for cutting corners)."""
    total = 0.0
    for m in summaries:
        unsafe = m["collisions"] + m["margin_violations"] + m["off_road"] + m["failures"]
        total += m["total_cost"] + SAFETY_PENALTY * unsafe
    return float(total) if math.isfinite(total) else float("inf")


def _episodes(planner: str, options: dict, training: list, steps: int, horizons: tuple, ensemble: int | None) -> list:
    import scenarios
    import solvers

    from .closed_loop import closed_loop
    from .metrics import summarize

    made = dict(options, **({"ensemble": ensemble} if ensemble is not None else {}))
    out = []
    for (name, config, source), horizon in ((t, H) for t in training for H in horizons):
        scenario = scenarios.Scenario(scenarios.parse(config, source), source)
        episode = closed_loop(scenario, solvers.make(planner, **made), steps=steps, seed=0, horizon=horizon)
        summary = summarize(episode, scenario)
        iterations = [info["iterations"] for info in episode.plan_info if "iterations" in info]
        summary["mean_iterations"] = float(np.mean(iterations)) if iterations else None
        out.append(summary)
    return out


def _plain(value):
    return value.item() if isinstance(value, np.generic) else value


def tune(planner: str, trials: int = 30, variants: int = 4, steps: int = 200, horizons=(40, 60), ensemble: int = 100,
         seed: int = 0, progress: bool = True) -> dict:
    """Search `planner`'s space; returns the record `write_record` stores (see the module doc)."""
    import solvers

    from .provenance import code_digest, library_versions, machine
    from .threads import requested

    if planner not in SPACES:
        raise TuneError(f"tune: planner {planner!r} has no search space; spaces: {', '.join(sorted(SPACES))}")
    if planner not in solvers.available():
        raise TuneError(f"tune: planner {planner!r} is not registered")
    horizons = tuple(horizons) if isinstance(horizons, (list, tuple)) else (horizons,)
    for field, value in (("trials", trials), ("variants", variants), ("steps", steps), ("ensemble", ensemble),
                         *((f"horizons[{i}]", H) for i, H in enumerate(horizons))):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise TuneError(f"tune: {field} must be an integer >= 1, got {value!r}")
    try:
        import optuna
    except ImportError:
        raise TuneError("tune needs Optuna: pip install 'enkmp[tune]'") from None
    digest = code_digest()  # the source the trials run, read before they start
    space = SPACES[planner]
    N = ensemble if solvers.takes(planner, "ensemble") else None
    training = training_scenarios(variants)
    exhaustive = all(p.choices for p in space.values())
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if exhaustive:  # a few discrete options: every combination, once, on the same episodes
        grid = {name: list(p.choices) for name, p in space.items()}
        sampler = optuna.samplers.GridSampler(grid, seed=seed)
        trials = int(np.prod([len(v) for v in grid.values()]))
    else:
        sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(8, trials))
    study = optuna.create_study(direction="minimize", sampler=sampler)
    if not exhaustive:
        # the first trial is the planner's code defaults (clipped into the space): the search can
        # only improve on what the planner would run untuned, for every planner alike
        code = solvers.code_defaults(planner)
        study.enqueue_trial({name: min(max(code[name], p.low), p.high) for name, p in space.items() if name in code})
    history = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=trials, desc=f"tune {planner}", unit="trial", dynamic_ncols=True)

    def run(trial):
        options = {name: _plain(p.suggest(trial, name)) for name, p in space.items()}
        summaries = _episodes(planner, options, training, steps, horizons, N)
        value = objective(summaries)
        iterations = [s.get("mean_iterations") for s in summaries]
        history.append({"trial": trial.number, "options": options, "objective": value,
                        "total_cost": [s["total_cost"] for s in summaries],
                        "unsafe_steps": [s["collisions"] + s["margin_violations"] + s["off_road"] + s["failures"]
                                         for s in summaries],
                        "mean_solve_time_s": [s["mean_solve_time_s"] for s in summaries],
                        **({"mean_iterations": iterations} if any(i is not None for i in iterations) else {})})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(best=f"{min(h['objective'] for h in history):.1f}", refresh=False)
        return value

    try:
        study.optimize(run, n_trials=trials)
    finally:
        if bar is not None:
            bar.close()
    best = min(history, key=lambda h: (h["objective"], h["trial"]))
    if exhaustive and "mean_iterations" in best:
        # discrete solver options change speed more than cost: among those within 0.1 % of the
        # best objective, the one with the fewest iterations per step (a count, not a timing)
        close = [h for h in history if h["objective"] <= best["objective"] * 1.001]
        best = min(close, key=lambda h: (float(np.mean(h["mean_iterations"])), h["trial"]))
    code = solvers.code_defaults(planner)
    return {
        "planner": planner, "options": best["options"], "objective": best["objective"],
        # the variant the search ran (its code defaults): `solvers.tuned` applies the record to it only
        "fixed_options": {k: code[k] for k in VARIANT_KEYS.get(planner, ()) if k in code},
        "method": "grid (every combination)" if exhaustive else f"Optuna {optuna.__version__} TPESampler(seed={seed})",
        "budget": {"trials": trials, "episodes_per_trial": variants * len(horizons), "steps": steps,
                   "horizons": list(horizons), "ensemble": N},
        "space": {name: p.describe() for name, p in space.items()},
        "training": {"family": TRAINING_FAMILY, "split": "tune", "variants": [name for name, _, _ in training],
                     "safety_penalty": SAFETY_PENALTY},
        "history": history, "code": digest, "libraries": library_versions(), "threads": requested(),
        "machine": machine(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def tuned_path(planner: str) -> Path:
    """Where `solvers.make` reads `planner`'s tuned defaults."""
    import solvers

    return solvers.TUNED_DIR / f"{planner}.json"


def write_record(record: dict, path: str | os.PathLike) -> Path:
    """Write a tuning record as JSON, atomically."""
    from .atomic import write_json_atomic

    return write_json_atomic(path, record, indent=1)
