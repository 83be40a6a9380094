"""Score one option set on a tuning record's own episodes: the search's (its training variants
and seeds) and the re-score's (its held-out variants and fresh seeds), as `enkmp tune` scored
its trials, so that a point the search never tried (a previous record's, say) can be set
beside the record's candidates.

    python scripts/rescore_point.py RECORD -o KEY=VALUE [-o ...]

Prints, for each of the two episode sets, the summed cost and the unsafe steps (the record's
score, `enkmp.tune.score`), and the record's code defaults' and chosen trial's figures beside
them. Run it with the code the record was made with (its `code` digest), or the numbers need
not match the record's to the digit.
"""
from __future__ import annotations

import argparse
import json


def main(argv=None) -> None:
    from enkmp import tune
    from enkmp.provenance import code_digest
    from enkmp.threads import pin
    from enkmp_cli.common import key_value

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("record")
    p.add_argument("--option", "-o", type=key_value, action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    record = json.load(open(args.record))
    pin(record.get("threads", 1))
    options = dict(args.option)
    budget, training = record["budget"], record["training"]
    rescore = record["rescore"]
    every = tune.training_scenarios(budget["variants"] + len(rescore["variants"]), training.get("conditions", "paper"))
    if [name for name, _, _ in every] != training["variants"] + rescore["variants"]:
        raise SystemExit("rescore_point: this code draws other training variants than the record's")
    if code_digest() != record["code"]:
        print(f"note: code digest {code_digest()[:12]} is not the record's {record['code'][:12]}")
    N, H = budget["ensemble"], tuple(budget["horizons"])
    parts = (("search", every[:budget["variants"]], training["seeds"], {h["trial"]: h for h in record["history"]}),
             ("re-score", every[budget["variants"]:], rescore["seeds"], {c["trial"]: c for c in rescore["candidates"]}))
    for label, variants, seeds, scored in parts:
        entry = tune._entry(tune._episodes(record["planner"], options, variants, budget["steps"], H, N, tuple(seeds)))
        print(f"{label}: {options}: cost {entry['cost']:,.1f}, {entry['unsafe']} unsafe steps "
              f"({len(entry['episodes'])} episodes)")
        for name, trial in (("code defaults (trial 0)", 0), ("chosen", record["chosen_trial"])):
            if trial in scored:
                print(f"  {name}: cost {scored[trial]['cost']:,.1f}, {scored[trial]['unsafe']} unsafe steps")


if __name__ == "__main__":
    main()
