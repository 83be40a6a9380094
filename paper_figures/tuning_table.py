"""The README's tuning table, from the committed records (`solvers/tuned/*.json`).

    python -m paper_figures.tuning_table [--dir solvers/tuned]

One row per record (a variant record's ``fixed_options``, such as ``passes = 2``, named
beside the planner): the space, the budget, the code defaults' score (trial 0, which
`enkmp tune` always enqueues) and the chosen settings' score, with the unsafe steps
(collision, margin violation, off-road state or failure) summed over the episodes.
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


def row(record: dict) -> str:
    history = record["history"]
    first = _code_defaults_trial(record)
    chosen = next(h for h in history if h["options"] == record["options"])
    space = "; ".join(f"{k} {v}" for k, v in record["space"].items())
    default = f"{_settings(first['options'])}: {first['objective']:,.1f} ({sum(first['unsafe_steps'])} unsafe)"
    if chosen is first:
        tuned = "unchanged (no trial beat the code defaults)"
    else:
        tuned = f"{_settings(chosen['options'])}: {chosen['objective']:,.1f} ({sum(chosen['unsafe_steps'])} unsafe)"
    b = record["budget"]
    budget = f"{b['trials']} x {b['episodes_per_trial']} x {b['steps']}"
    fixed = record.get("fixed_options", {})
    name = f"`{record['planner']}`" + (f" ({_settings(fixed)})" if fixed else "")
    return f"| {name} | {space} | {budget} | {default} | {tuned} |"


def table(directory: Path) -> str:
    lines = ["| planner | space | trials x episodes x steps | code defaults: score | chosen: score |",
             "|---|---|---|---|---|"]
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
