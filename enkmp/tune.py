"""Equal tuning for every planner: one Optuna search per planner, one budget, one training set.

`tune(planner, trials=K)` searches the planner's documented space (`SPACES`) with Optuna's
seeded TPE sampler (sequential trials, so the same seed gives the same search). A trial is
`variants` x `horizons` x `seeds` closed-loop episodes of `steps` steps at ensemble size N
(each training variant at each horizon the tables report, H = 40 and 60, over seeds
0..S-1 for a stochastic planner; a deterministic one on a scenario without random
disturbances runs seed 0 alone, since every seed gives its one result) on the *training*
variants of `overtake` (`training_scenarios`: its family's "tune" split, a seed stream
that the evaluated variants never use). The first trial is always the planner's code
defaults. Every sampling planner gets the same K, the same episodes and the same N; a
planner without an ensemble (ipopt) has a handful of discrete options, evaluated
exhaustively on the same training episodes instead.

Safety is a constraint, not a price: a trial's score is the pair (unsafe steps, summed
cost) compared lexicographically (`rank`), so a trial with any collision, margin
violation, off-road step or rejected plan ranks below every safe one, and safe trials rank
by cost. The TPE sampler is told the same through Optuna's trial constraints
(``Trial.set_constraint``: unsafe steps <= 0 is feasible).

The search's best trials are then re-scored on what they were not chosen on (`rescore`):
the best `rescore` distinct trials and the code defaults, on `rescore_variants` training
variants the search never ran, at every horizon, over seeds S..2S-1. The chosen settings
are the best there (by `rank` again) unless they beat the code defaults by less than
`PER_HORIZON_GAIN` (then the defaults stay), so a setting that only fits its training
episodes is not kept. The re-score also ranks the candidates per horizon: a horizon whose
best beats the overall choice and the code defaults there by that gain gets settings of
its own (``by_horizon``, `per_horizon_choice`), which `solvers.make(..., horizon=H)` runs.

The result is a JSON record (`solvers/tuned/<planner>.json`) that `solvers.make` reads as
the planner's defaults, so `compare`, `sweep` and asv all use tuned settings. It holds the
options and everything needed to reproduce and audit them: the space, the budget, the
training set, every trial, the code digest.

Needs the `tune` extra (Optuna): ``pip install -e '.[tune]'``.
"""
from __future__ import annotations

import datetime
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Training variants: the "tune" split of `overtake`'s randomized family (its file's
# [family].ranges), which `scenarios.variants` draws from a seed stream that evaluated
# variants never use; the suite evaluates the "eval" split only.
TRAINING_FAMILY = "overtake"
PER_HORIZON_GAIN = 0.01  # a tuned setting replaces the code defaults, or a horizon gets its own, only with this gain
EDGE = 0.05  # a chosen value this close to a bound (as a fraction of the range, on its scale) is on the edge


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
# The spaces were widened where an earlier search's optimum sat on an edge (the particle
# planner's beta at 2.05 of [2, 100], the Gauss-Newton smoother's r_eta at 0.0014 of
# [0.001, 0.1], an iterative smoother's r_eta at 0.095 of [0.001, 0.1]); `on_edge` flags it
# in every new record.
SPACES = {
    "enks": {"beta": Param(0.5, 200.0, log=True), "r_eta": Param(1e-4, 1.0, log=True),
             "init_spread": Param(0.1, 10.0, log=True)},
    "ieks": {"beta": Param(0.5, 200.0, log=True), "r_eta": Param(1e-5, 1e-1, log=True)},
    "particle": {"beta": Param(0.2, 100.0, log=True), "r_eta": Param(1e-4, 1.0, log=True),
                 "kernel_width": Param(0.002, 0.5, log=True)},
    "mppi": {"temperature": Param(0.001, 10.0, log=True), "noise": Param(0.002, 0.3, log=True),
             "penalty": Param(10.0, 1e7, log=True)},
    "random_shooting": {"penalty": Param(10.0, 1e9, log=True)},
    "ipopt": {"dual_warm_start": Param(choices=(False, True)), "mu_strategy": Param(choices=("adaptive", "monotone"))},
}


# Options that select a planner variant with settings of its own: a record is tuned for the
# variant its search ran and says so (``fixed_options``), see `solvers.tuned`. enks's
# `scheme`: Algorithm 1's record must not apply to the iterative scheme, nor one tuned for
# that scheme to Algorithm 1. (A variant that changes what a method is becomes a planner of
# its own, as the Gauss-Newton smoother became `ieks`.)
VARIANT_KEYS: dict[str, tuple[str, ...]] = {"enks": ("scheme",)}


class TuneError(ValueError):
    """A tuning request that cannot be carried out; the message names the field."""


CONDITIONS = ("paper", "suite")  # what a search trains on: `training_scenarios`


def training_scenarios(count: int, conditions: str = "paper") -> list:
    """The first `count` training variants, (name, validated config, source) triples, as
    sweeps use: under the paper's conditions `TRAINING_FAMILY`'s (split "tune", seed 0, the
    kinematic plant, no comfort limits); under the suite's (`enkmp.suite.suite_training`) the
    "tune" split of the scripted families in turn, on the dynamic plant with the suite's
    comfort limits."""
    import scenarios

    if conditions == "suite":
        from .suite import suite_training

        return suite_training(count)
    return scenarios.variants(TRAINING_FAMILY, count, seed=0, split="tune")


def unsafe_steps(summary: dict) -> int:
    """Steps with a collision, a margin violation, an off-road state or a failure (a rejected plan)."""
    return int(summary["collisions"] + summary["margin_violations"] + summary["off_road"] + summary["failures"])


def score(summaries: list[dict]) -> dict:
    """What a trial is judged by: its unsafe steps and its summed closed-loop cost over the
    episodes (a non-finite cost counts as unsafe: the planner blew up)."""
    cost = float(sum(m["total_cost"] for m in summaries))
    unsafe = sum(unsafe_steps(m) for m in summaries)
    if not math.isfinite(cost):
        cost, unsafe = float("inf"), unsafe + 1
    return {"cost": cost, "unsafe": int(unsafe)}


def rank(entry: dict) -> tuple:
    """The lexicographic order of trials: fewer unsafe steps first (so every safe trial
    ranks above every unsafe one), then lower cost."""
    return (entry["unsafe"], entry["cost"])


def on_edge(options: dict, space: dict) -> list[str]:
    """The float options of `options` within `EDGE` of their space's bounds (on the
    space's scale): a search whose optimum sits there should have been wider."""
    out = []
    for name, p in space.items():
        if p.choices or name not in options:
            continue
        f = (lambda v: math.log(v)) if p.log else (lambda v: v)
        lo, hi, v = f(p.low), f(p.high), f(options[name])
        if min(v - lo, hi - v) <= EDGE * (hi - lo):
            out.append(name)
    return out


def _episodes(planner: str, options: dict, training: list, steps: int, horizons: tuple, ensemble: int | None,
              seeds=(0,)) -> list:
    import scenarios
    import solvers

    from .closed_loop import closed_loop
    from .metrics import summarize
    from .sweep import seeds_to_run

    made = dict(options, **({"ensemble": ensemble} if ensemble is not None else {}))
    out = []
    for name, config, source in training:
        scenario = scenarios.Scenario(scenarios.parse(config, source), source)
        for horizon in horizons:
            for seed in seeds_to_run(planner, config, seeds):
                episode = closed_loop(scenario, solvers.make(planner, **made), steps=steps, seed=seed, horizon=horizon)
                summary = summarize(episode, scenario)
                iterations = [info["iterations"] for info in episode.plan_info if "iterations" in info]
                summary["mean_iterations"] = float(np.mean(iterations)) if iterations else None
                summary.update(variant=name, horizon=int(horizon), seed=int(seed))
                out.append(summary)
    return out


def _entry(summaries: list[dict]) -> dict:
    iterations = [s.get("mean_iterations") for s in summaries]
    return {**score(summaries),
            "episodes": [{"variant": s["variant"], "horizon": s["horizon"], "seed": s["seed"],
                          "total_cost": s["total_cost"], "unsafe_steps": unsafe_steps(s),
                          "mean_solve_time_s": s["mean_solve_time_s"],
                          **({"mean_iterations": s["mean_iterations"]} if s.get("mean_iterations") is not None else {})}
                         for s in summaries],
            **({"mean_iterations": float(np.mean([i for i in iterations if i is not None]))}
               if any(i is not None for i in iterations) else {})}


def _order(entries: list[dict], exhaustive: bool) -> list[dict]:
    """Trials best first by `rank`. For a grid of discrete solver options (which change speed
    more than cost) those as safe as the best and within 0.1 % of its cost come first, fewest
    iterations per step first (a count, not a timing): a 1e-6 cost difference does not pick a
    setting that takes 3x the iterations."""
    ordered = sorted(entries, key=lambda h: (rank(h), h["trial"]))
    if exhaustive and ordered and "mean_iterations" in ordered[0]:
        best = ordered[0]
        close = [h for h in ordered if h["unsafe"] == best["unsafe"] and h["cost"] <= best["cost"] * 1.001]
        close.sort(key=lambda h: (h["mean_iterations"], h["trial"]))
        ordered = close + [h for h in ordered if h not in close]
    return ordered


def _beats(a: dict, b: dict, exhaustive: bool = False) -> bool:
    """Whether score `a` is really better than `b`: fewer unsafe steps, or as safe and cheaper
    by more than `PER_HORIZON_GAIN`; for a grid of solver options also as safe, within 0.1 %
    of the cost, with fewer iterations per step (`_order`'s rule)."""
    if a["unsafe"] != b["unsafe"]:
        return a["unsafe"] < b["unsafe"]
    if a["cost"] < b["cost"] * (1 - PER_HORIZON_GAIN):
        return True
    return (exhaustive and "mean_iterations" in a and "mean_iterations" in b and a["cost"] <= b["cost"] * 1.001
            and a["mean_iterations"] < b["mean_iterations"])


def per_horizon_choice(rescored: list[dict], chosen: dict, exhaustive: bool, defaults: dict | None = None) -> dict:
    """{H: trial} the re-score's choice per horizon: the best candidate at H (`_order` on its
    per-horizon score) where it really beats (`_beats`) the overall `chosen` there and the
    code defaults (`defaults`, a re-scored entry) too; else `chosen`, or the code defaults
    where they are as good as the H's best (a split on equal scores, as a flat search gives,
    would be noise)."""
    def at(r, H):
        return {**r["per_horizon"][H], "trial": r["trial"],
                **({"mean_iterations": r["mean_iterations"]} if "mean_iterations" in r else {})}

    out = {}
    for H in chosen["per_horizon"]:
        best = _order([at(r, H) for r in rescored], exhaustive)[0]
        pick = best["trial"] if _beats(best, at(chosen, H), exhaustive) else chosen["trial"]
        if defaults is not None and pick != chosen["trial"] and not _beats(best, at(defaults, H), exhaustive):
            pick = defaults["trial"]
        out[H] = pick
    return out


def _plain(value):
    return value.item() if isinstance(value, np.generic) else value


def _check_count(field: str, value, low: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise TuneError(f"tune: {field} must be an integer >= {low}, got {value!r}")


def tune(planner: str, trials: int = 20, variants: int = 2, steps: int = 150, horizons=(40, 60), ensemble: int = 100,
         seed: int = 0, seeds: int = 3, rescore: int = 5, rescore_variants: int = 2, progress: bool = True,
         conditions: str = "paper") -> dict:
    """Search `planner`'s space; returns the record `write_record` stores (see the module doc).
    `conditions` (`CONDITIONS`) picks the training variants (`training_scenarios`)."""
    import solvers

    from .provenance import code_digest, library_versions, machine
    from .sweep import seeds_to_run
    from .threads import requested

    if planner not in SPACES:
        raise TuneError(f"tune: planner {planner!r} has no search space; spaces: {', '.join(sorted(SPACES))}")
    if planner not in solvers.available():
        raise TuneError(f"tune: planner {planner!r} is not registered")
    horizons = tuple(horizons) if isinstance(horizons, (list, tuple)) else (horizons,)
    for field, value in (("trials", trials), ("variants", variants), ("steps", steps), ("ensemble", ensemble),
                         ("seeds", seeds), *((f"horizons[{i}]", H) for i, H in enumerate(horizons))):
        _check_count(field, value)
    if conditions not in CONDITIONS:
        raise TuneError(f"tune: conditions = {conditions!r}: must be one of {', '.join(CONDITIONS)}")
    _check_count("rescore", rescore, 0)
    _check_count("rescore_variants", rescore_variants, 0)
    if rescore and not rescore_variants:
        raise TuneError("tune: rescore_variants must be >= 1 when rescore is >= 1, got 0")
    try:
        import optuna
    except ImportError:
        raise TuneError("tune needs Optuna: pip install 'enkmp[tune]'") from None
    digest = code_digest()  # the source the trials run, read before they start
    space = SPACES[planner]
    N = ensemble if solvers.takes(planner, "ensemble") else None
    every = training_scenarios(variants + rescore_variants, conditions)
    training, held_out = every[:variants], every[variants:]
    search_seeds, fresh_seeds = tuple(range(seeds)), tuple(range(seeds, 2 * seeds))
    exhaustive = all(p.choices for p in space.values())
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if exhaustive:  # a few discrete options: every combination, once, on the same episodes
        grid = {name: list(p.choices) for name, p in space.items()}
        sampler = optuna.samplers.GridSampler(grid, seed=seed)
        trials = int(np.prod([len(v) for v in grid.values()]))
    else:
        sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(8, trials))
    study = optuna.create_study(direction="minimize", sampler=sampler)
    code = solvers.code_defaults(planner)
    if not exhaustive:
        # the first trial is the planner's code defaults: the search can only improve on what the
        # planner would run untuned, for every planner alike (a space must hold them)
        outside = [name for name, p in space.items() if not p.choices and name in code and not p.low <= code[name] <= p.high]
        if outside:
            raise TuneError(f"tune: the code default of {outside[0]} ({code[outside[0]]!r}) is outside its space "
                            f"{space[outside[0]].describe()}")
        study.enqueue_trial({name: code[name] for name in space if name in code})
    history = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=trials, desc=f"tune {planner}", unit="trial", dynamic_ncols=True)

    def run(trial):
        options = {name: _plain(p.suggest(trial, name)) for name, p in space.items()}
        entry = {"trial": trial.number, "options": options,
                 **_entry(_episodes(planner, options, training, steps, horizons, N, search_seeds))}
        history.append(entry)
        trial.set_constraint("unsafe_steps", float(entry["unsafe"]))  # feasible (<= 0): no unsafe step
        if bar is not None:
            bar.update(1)
            best = min(history, key=rank)
            bar.set_postfix(best=f"{best['cost']:.1f} ({best['unsafe']} unsafe)", refresh=False)
        return entry["cost"] if math.isfinite(entry["cost"]) else 1e300

    try:
        study.optimize(run, n_trials=trials)
    finally:
        if bar is not None:
            bar.close()
    ordered = _order(history, exhaustive)
    candidates = []
    for h in ordered:
        if len(candidates) < rescore and h["options"] not in [c["options"] for c in candidates]:
            candidates.append(h)
    # the code defaults: the enqueued trial 0 of a search, the matching point of a grid
    defaults_trial = history[0] if not exhaustive else next(
        (h for h in history if all(h["options"][k] == code.get(k) for k in h["options"])), None)
    if rescore and defaults_trial is not None and defaults_trial["options"] not in [c["options"] for c in candidates]:
        candidates.append(defaults_trial)
    rescored = []
    for h in candidates:
        summaries = _episodes(planner, h["options"], held_out, steps, horizons, N, fresh_seeds)
        per_horizon = {str(H): score([s for s in summaries if s["horizon"] == H]) for H in horizons}
        rescored.append({"trial": h["trial"], "options": h["options"], "search": {"cost": h["cost"], "unsafe": h["unsafe"]},
                         **_entry(summaries), "per_horizon": per_horizon})
    if rescored:
        chosen = _order(rescored, exhaustive)[0]
        kept = next((r for r in rescored if defaults_trial is not None and r["trial"] == defaults_trial["trial"]), None)
        if kept is not None and not _beats(chosen, kept, exhaustive):
            chosen = kept  # no real gain over the code defaults on held-out data: keep them
        by_horizon = per_horizon_choice(rescored, chosen, exhaustive, kept)
    else:
        chosen, by_horizon = ordered[0], {}
    return {
        "planner": planner, "options": chosen["options"], "chosen_trial": chosen["trial"],
        "score": {"cost": chosen["cost"], "unsafe": chosen["unsafe"]},
        "selection": ("lexicographic: fewest unsafe steps (collision, margin violation, off-road, rejected plan), "
                      "then least summed cost; " + (f"the best of the re-scored trials on held-out variants and fresh "
                                                    f"seeds, unless it beats the code defaults there by less than "
                                                    f"{100 * PER_HORIZON_GAIN:g} % (then the defaults)"
                                                    if rescored else "the best search trial (no re-score)")),
        "per_horizon": {"best_trial": by_horizon, "differs": len(set(by_horizon.values())) > 1,
                        "rule": f"a horizon keeps its own best only if it is safer, or cheaper by more than "
                                f"{100 * PER_HORIZON_GAIN:g} %, than the overall choice and the code defaults there"},
        # tuned per H where the re-score's best differs by H: `solvers.tuned(..., horizon)` reads these
        **({"by_horizon": {H: next(r for r in rescored if r["trial"] == t)["options"] for H, t in by_horizon.items()}}
           if len(set(by_horizon.values())) > 1 else {}),
        "on_edge": on_edge(chosen["options"], space),
        # the variant the search ran (its code defaults): `solvers.tuned` applies the record to it only
        "fixed_options": {k: code[k] for k in VARIANT_KEYS.get(planner, ()) if k in code},
        "method": "grid (every combination)" if exhaustive else
                  f"Optuna {optuna.__version__} TPESampler(seed={seed}), constraint: unsafe steps <= 0",
        "budget": {"trials": trials, "episodes_per_trial": len(history[0]["episodes"]), "steps": steps,
                   "horizons": list(horizons), "ensemble": N, "seeds": list(search_seeds), "variants": variants},
        "space": {name: p.describe() for name, p in space.items()},
        "training": {"conditions": conditions,
                     "family": TRAINING_FAMILY if conditions == "paper" else list(_suite_families()),
                     "split": "tune", "variants": [name for name, _, _ in training],
                     "seeds": list(seeds_to_run(planner, training[0][1], search_seeds)),
                     "safety": "constraint (unsafe steps <= 0), ranked lexicographically"},
        "rescore": {"variants": [name for name, _, _ in held_out],
                    "seeds": list(seeds_to_run(planner, held_out[0][1], fresh_seeds)) if held_out else [],
                    "candidates": rescored},
        "history": history, "code": digest, "libraries": library_versions(), "threads": requested(),
        "machine": machine(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _suite_families() -> tuple:
    from .suite import TUNE_FAMILIES

    return TUNE_FAMILIES


def tuned_path(planner: str, conditions: str = "paper") -> Path:
    """Where `solvers.make` reads `planner`'s tuned defaults (the paper's conditions), or
    where the suite reads the settings tuned under its own (``suite/<planner>.json``, which
    `solvers.make` never reads: `enkmp.suite.suite_tuned`)."""
    import solvers

    if conditions == "suite":
        from .suite import suite_tuned_path

        return suite_tuned_path(planner)
    return solvers.TUNED_DIR / f"{planner}.json"


def write_record(record: dict, path: str | os.PathLike) -> Path:
    """Write a tuning record as JSON, atomically."""
    from .atomic import write_json_atomic

    return write_json_atomic(path, record, indent=1)
