"""The README's tuning table, from the committed records (`solvers/tuned/*.json`).

    python -m paper_figures.tuning_table [--dir solvers/tuned]

One row per record (a variant record's ``fixed_options``, such as ``passes = 2``, named
beside the planner): the space, the budget, the code defaults' score (trial 0, which
`enkmp tune` always enqueues) and the chosen settings' score as summed cost with the unsafe
steps (collision, margin violation, off-road state or failure) summed over the episodes,
and both again on the re-score (training variants the search never ran, fresh seeds).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _value(v) -> str:
    if isinstance(v, bool) or not isinstance(v, float):
        return str(v)
    return f"{v:.3g}"


def _settings(options: dict) -> str:
    return ", ".join(f"{k} = {_value(v)}" for k, v in options.items())


def _code_defaults_trial(record: dict) -> dict:
    """The trial that ran the planner's code defaults: trial 0 for a TPE search (enqueued),
    the matching grid point for a grid."""
    import solvers

    code = solvers.code_defaults(record["planner"])
    for h in record["history"]:
        if all(h["options"][k] == code.get(k) for k in h["options"]):
            return h
    return record["history"][0]


def _score(entry: dict) -> str:
    return f"{entry['cost']:,.1f} ({entry['unsafe']} unsafe)"


def row(record: dict) -> str:
    """One record's row. A record of the lexicographic protocol (``score`` in it) shows the
    search scores and the re-score on held-out variants and fresh seeds; an older record
    (a penalised ``objective``) shows its two search scores."""
    history = record["history"]
    first = _code_defaults_trial(record)
    space = "; ".join(f"{k} {v}" for k, v in record["space"].items())
    b = record["budget"]
    fixed = record.get("fixed_options", {})
    name = f"`{record['planner']}`" + (f" ({_settings(fixed)})" if fixed else "")
    if "score" not in record:  # a record of the old protocol: 100 per unsafe step in the objective
        chosen = next(h for h in history if h["options"] == record["options"])
        default = (f"{_settings(first['options'])}: penalised objective {first['objective']:,.1f} "
                   f"({sum(first['unsafe_steps'])} unsafe)")
        tuned = ("unchanged (no trial beat the code defaults)" if chosen is first else
                 f"{_settings(chosen['options'])}: penalised objective {chosen['objective']:,.1f} "
                 f"({sum(chosen['unsafe_steps'])} unsafe)")
        budget = f"{b['trials']} x {b['episodes_per_trial']} x {b['steps']}, seed 0, penalty 100 per unsafe step"
        return f"| {name} | {space} | {budget} | {default} | {tuned} | not re-scored |"
    chosen = next(h for h in history if h["trial"] == record["chosen_trial"])
    seeds = record["training"]["seeds"]
    budget = f"{b['trials']} x {b['episodes_per_trial']} x {b['steps']}, seeds {seeds[0]}-{seeds[-1]}" \
        if len(seeds) > 1 else f"{b['trials']} x {b['episodes_per_trial']} x {b['steps']}, seed {seeds[0]}"
    default = f"{_settings(first['options'])}: {_score(first)}"
    tuned = ("the code defaults kept (no trial beat them by 1 % on the re-score)" if chosen is first else f"{_settings(chosen['options'])}: {_score(chosen)}")
    rescored = {c["trial"]: c for c in record["rescore"]["candidates"]}
    if rescored:
        parts = [f"defaults {_score(rescored[first['trial']])}" if first["trial"] in rescored else "defaults not re-scored"]
        if chosen is not first:
            parts.append(f"chosen {_score(rescored[chosen['trial']])}")
        re = "; ".join(parts) + f" ({len(rescored)} trials re-scored)"
    else:
        re = "not re-scored"
    if record.get("on_edge"):
        tuned += f" (on the edge: {', '.join(record['on_edge'])})"
    if record.get("by_horizon"):  # tuned per H: what each horizon runs
        tuned += "; per horizon: " + "; ".join(
            f"H = {H}: trial {record['per_horizon']['best_trial'][H]}"
            + (" (the code defaults)" if o == first["options"] else f" ({_settings(o)})")
            for H, o in record["by_horizon"].items())
    return f"| {name} | {space} | {budget} | {default} | {tuned} | {re} |"


def table(directory: Path) -> str:
    lines = ["| planner | space | trials x episodes x steps | code defaults: search score | chosen: search score "
             "| re-score (held-out variants, fresh seeds) |",
             "|---|---|---|---|---|---|"]
    for path in sorted(Path(directory).glob("*.json")):
        lines.append(row(json.loads(path.read_text())))
    return "\n".join(lines)


def main(argv=None) -> None:
    import solvers

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=solvers.TUNED_DIR)
    print(table(parser.parse_args(argv).dir))


if __name__ == "__main__":
    main()
