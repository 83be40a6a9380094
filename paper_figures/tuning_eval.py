"""Tuned settings against the code defaults on what the tuning never saw: the paper's
`overtake` (the evaluated scenario, not a "tune" variant), full length, at each H, at the
N the search ran (its record's budget), over seeds 0..S-1.

    python -m paper_figures.tuning_eval [--db results.db] [--seeds 5] [--steps 500] [--workers 2]

One row per planner with a committed record (`solvers/tuned/*.json`) and H: the mean
[95 % bootstrap interval] over seeds of the total cost and the rejected plans under each
setting, and the paired cost change (tuned over code defaults, per seed). A deterministic
planner on this seed-free scenario runs seed 0 alone. The code defaults are the searched
options at the constructor's defaults (`solvers.code_defaults`); every other option is the
same on both sides. The runs go through the results store, so Table I's tuned runs at that
N are reused.
"""
from __future__ import annotations

import json
from pathlib import Path

import scenarios
import solvers
from enkmp.sweep import seeds_to_run

from paper_figures.common import PAPER_HORIZONS, conditions, ensure, parser, spec
from paper_figures.table1 import _cell, _interval


def records_on_disk(directory: Path | None = None) -> list[dict]:
    """The committed tuning records that `solvers.make` applies (the default variant's)."""
    directory = solvers.TUNED_DIR if directory is None else Path(directory)
    out = []
    for path in sorted(directory.glob("*.json")):
        record = json.loads(path.read_text())
        if path.stem == record.get("planner") and record.get("planner") in solvers.available():
            out.append(record)
    return out


def code_options(record: dict) -> dict:
    """The searched options at the constructor's defaults."""
    code = solvers.code_defaults(record["planner"])
    return {k: code[k] for k in record["options"] if k in code}


def specs(records: list[dict], steps: int, horizons=PAPER_HORIZONS, seeds=range(5), scenario: str = "overtake"):
    """(planner, H, setting, RunSpec) for each record, H, setting ("tuned", "code") and seed
    (the first seed alone for a deterministic planner on a seed-free scenario)."""
    base = scenarios.load(scenario)
    seeds = tuple(seeds)
    out = []
    for record in records:
        planner = record["planner"]
        N = record["budget"].get("ensemble")
        for H in horizons:
            for setting, options in (("tuned", {}), ("code", code_options(record))):
                for seed in seeds_to_run(planner, base.config, seeds):
                    out.append((planner, int(H), setting, spec(planner, H, N, steps, seed=seed, scenario=scenario,
                                                               options=options)))
    return out


def rows(entries: list[tuple]) -> list[dict]:
    """entries: (planner, H, setting, store record). One row per planner and H."""
    groups: dict = {}
    for planner, H, setting, r in entries:
        groups.setdefault((planner, H), {}).setdefault(setting, []).append(r)
    out = []
    for (planner, H), by in groups.items():
        tuned = sorted(by["tuned"], key=lambda r: r["seed"])
        code = {r["seed"]: r for r in by["code"]}
        pairs = [(r["total_cost"], code[r["seed"]]["total_cost"]) for r in tuned if r["seed"] in code]
        same = all(r["key"] == code[r["seed"]]["key"] for r in tuned if r["seed"] in code)  # tuned = code defaults here
        out.append({"planner": planner, "horizon": H, "ensemble": tuned[0]["ensemble"], "seeds": len(tuned),
                    "tuned_cost": _interval([r["total_cost"] for r in tuned]),
                    "code_cost": _interval([r["total_cost"] for r in by["code"]]),
                    "tuned_rejected": _interval([r["failures"] for r in tuned]),
                    "code_rejected": _interval([r["failures"] for r in by["code"]]),
                    "same": same,
                    "change": None if same else _interval([100 * (t / c - 1) for t, c in pairs])
                    if pairs and all(c > 0 for _, c in pairs) else None})
    return out


def markdown(table: list[dict], made: str = "") -> str:
    lines = ["| planner | H | N | seeds | cost, code defaults | cost, tuned | paired change (%) | "
             "rejected plans, code defaults | rejected plans, tuned |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| `{r['planner']}` | {r['horizon']} | {r['ensemble'] or '---'} | {r['seeds']} | "
                     f"{_cell(r['code_cost'])} | {_cell(r['tuned_cost'])} | "
                     f"{'same settings' if r['same'] else _cell(r['change'], '.1f', signed=True)} | "
                     f"{_cell(r['code_rejected'], '.1f')} | {_cell(r['tuned_rejected'], '.1f')} |")
    if made:
        lines += ["", f"_{made}_"]
    return "\n".join(lines) + "\n"


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, seeds=range(5),
         planners=None, horizons=PAPER_HORIZONS) -> list[Path]:
    records = [r for r in records_on_disk() if planners is None or r["planner"] in planners]
    planned = specs(records, steps, horizons=horizons, seeds=seeds)
    # costs only: no time is shown, so nothing is rerun alone
    found = ensure(store, [s for *_, s in planned], workers=workers, progress=progress, timed=[])
    entries = [(p, H, setting, r) for (p, H, setting, _), r in zip(planned, found)]
    tuned_runs = [r for (_, _, setting, _), r in zip(planned, found) if setting == "tuned"]
    made = conditions(tuned_runs, timed=[]).split("; times")[0]
    made += "; code defaults: the searched options at the constructor's defaults, every other option as tuned"
    text = markdown(rows(entries), made)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "tuning_eval.md"
    path.write_text(text)
    return [path]


def main(argv=None) -> None:
    from enkmp.store import ResultsStore
    from enkmp.threads import pin

    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..S-1 (default 5)")
    p.add_argument("--planners", default=None, help="comma-separated planners (default: every record)")
    args = p.parse_args(argv)
    pin(args.threads)
    planners = None if args.planners is None else args.planners.split(",")
    with ResultsStore(args.db) as store:
        for path in make(store, args.out, steps=args.steps, workers=args.workers, seeds=range(args.seeds),
                         planners=planners):
            print(path.read_text())
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
